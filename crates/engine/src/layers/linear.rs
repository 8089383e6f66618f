//! Fully connected layer on `[N, in]` tensors, products by `matrixmultiply`.

use std::fmt;

use crate::{Layer, Param, Tensor};

/// `nn.Linear(in, out)`: `y = x · Wᵀ + b`, `weight [out, in]`, `bias [out]`.
pub struct Linear {
    inputs: usize,
    outputs: usize,
    weight: Param,
    bias: Param,
}

impl Linear {
    /// A linear layer with zero parameters.
    pub fn new(inputs: usize, outputs: usize) -> Self {
        Self {
            inputs,
            outputs,
            weight: Param::new("weight", Tensor::zeros(&[outputs, inputs])),
            bias: Param::new("bias", Tensor::zeros(&[outputs])),
        }
    }
}

/// `c = alpha·a·b + beta·c` for row-major `a [m,k]` and `c [m,n]`, and `b`
/// given by its row and column strides (so that transposes cost nothing).
#[allow(clippy::too_many_arguments)]
fn sgemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &[f32],
    (rsb, csb): (usize, usize),
    beta: f32,
    c: &mut [f32],
) {
    debug_assert!(c.len() >= m * n);
    // SAFETY: the strides describe matrices inside `a`, `b` and `c`, whose
    // lengths the callers derive from the same m, k and n.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            rsa as isize,
            csa as isize,
            b.as_ptr(),
            rsb as isize,
            csb as isize,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        )
    }
}

impl Layer for Linear {
    fn output_dims(&self, d: &[usize]) -> Result<Vec<usize>, String> {
        if d.len() != 2 || d[1] != self.inputs {
            return Err(format!("{self} wants [N, {}], got {d:?}", self.inputs));
        }
        Ok(vec![d[0], self.outputs])
    }

    fn forward(&mut self, input: &Tensor) -> Tensor {
        let n = input.dims()[0];
        let (i, o) = (self.inputs, self.outputs);
        let mut y = Tensor::zeros(&[n, o]);
        for row in y.data_mut().chunks_exact_mut(o) {
            row.copy_from_slice(self.bias.value.data());
        }
        sgemm(
            n,
            i,
            o,
            input.data(),
            (i, 1),
            self.weight.value.data(),
            (1, i),
            1.0,
            y.data_mut(),
        );
        y
    }

    fn backward(
        &mut self,
        input: &Tensor,
        _output: &Tensor,
        grad_output: &Tensor,
        need_input_grad: bool,
    ) -> Option<Tensor> {
        let n = input.dims()[0];
        let (i, o) = (self.inputs, self.outputs);
        let gy = grad_output.data();
        // dW [o, i] += dYᵀ [o, n] · X [n, i]
        sgemm(
            o,
            n,
            i,
            gy,
            (1, o),
            input.data(),
            (i, 1),
            1.0,
            self.weight.grad.data_mut(),
        );
        let db = self.bias.grad.data_mut();
        for row in gy.chunks_exact(o) {
            db.iter_mut().zip(row).for_each(|(b, g)| *b += g);
        }
        if !need_input_grad {
            return None;
        }
        // dX [n, i] = dY [n, o] · W [o, i]
        let mut dx = Tensor::zeros(&[n, i]);
        sgemm(
            n,
            o,
            i,
            gy,
            (o, 1),
            self.weight.value.data(),
            (i, 1),
            0.0,
            dx.data_mut(),
        );
        Some(dx)
    }

    fn params(&self) -> Vec<&Param> {
        vec![&self.weight, &self.bias]
    }

    fn params_mut(&mut self) -> Vec<&mut Param> {
        vec![&mut self.weight, &mut self.bias]
    }
}

impl fmt::Display for Linear {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "nn.Linear({} -> {})", self.inputs, self.outputs)
    }
}
