//! Fully connected layer on `[N, in]` tensors, products by `matrixmultiply`.

use std::fmt;

use crate::kernels::conv::{self as kconv, Geom};
use crate::kernels::{self, to_bf16_buf, Isa, Precision};
use crate::{Layer, Param, Tensor};

/// `nn.Linear(in, out)`: `y = x · Wᵀ + b`, `weight [out, in]`, `bias [out]`.
///
/// In [`Precision::Bf16`], where the kernels have bf16 products, the
/// forward product and the input gradient run on the convolution's bf16
/// kernel as 1×1 convolutions over a row of `N` pixels (the samples); the
/// weight gradient stays fp32.
pub struct Linear {
    inputs: usize,
    outputs: usize,
    isa: Isa,
    precision: Precision,
    weight: Param,
    bias: Param,
    /// `Wᵀ` (`[in][out]`) in the bf16 kernel's layout, for the forward.
    fwd_bf16: Option<Vec<u16>>,
    /// `W` (`[out][in]`) in the bf16 kernel's layout, for the input gradient.
    back_bf16: Option<Vec<u16>>,
}

impl Linear {
    /// A linear layer with zero parameters.
    pub fn new(inputs: usize, outputs: usize) -> Self {
        Self {
            inputs,
            outputs,
            isa: Isa::detect(),
            precision: Precision::Fp32,
            weight: Param::new("weight", Tensor::zeros(&[outputs, inputs])),
            bias: Param::new("bias", Tensor::zeros(&[outputs])),
            fwd_bf16: None,
            back_bf16: None,
        }
    }

    /// Uses the given kernels instead of the detected ones.
    pub fn with_isa(mut self, isa: Isa) -> Self {
        self.isa = isa;
        self
    }

    /// Computes in `precision` (see [`Layer::set_precision`]).
    pub fn with_precision(mut self, precision: Precision) -> Self {
        self.precision = precision;
        self
    }

    /// `[n, k] · [k, m]` as a 1×1 convolution over `n` pixels of `k`
    /// channels into `m`.
    fn as_conv(n: usize, k: usize, m: usize) -> Geom {
        Geom::new(1, 1, n, k, 1, 1, m)
    }
}

/// Forwards of at most this many rows (a decision's one) take dot products
/// along the stored weight's rows ([`kernels::dense`]) instead of a matrix
/// product, which packs the whole weight for each call: on a Zen 3 core
/// the first linear layer of a decision took 0.22 ms, most of it packing.
/// Their sums run in another order than a batch's (in fp32 too), so a
/// decision's Q-values can differ from the same state's in a batch in the
/// last bits.
const DENSE_ROWS: usize = 2;

/// `y [n, m] = bias + x [n, k] · w`, `w` given `[k][m]` in the bf16 kernel's
/// layout (packed from `value(k, m)` when absent).
#[allow(clippy::too_many_arguments)]
fn gemm_bf16(
    n: usize,
    k: usize,
    m: usize,
    x: &[f32],
    w: &mut Option<Vec<u16>>,
    value: impl Fn(usize, usize) -> f32,
    bias: &[f32],
    y: &mut [f32],
) {
    let g = Linear::as_conv(n, k, m);
    let w = w.get_or_insert_with(|| kconv::pack_bf16_with(&g, value));
    let mut xb = Vec::new();
    to_bf16_buf(x, &mut xb);
    kconv::forward_bf16(&g, &xb, w, bias, false, y);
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
        if kconv::bf16_fits(self.isa, self.precision, &Self::as_conv(n, i, o)) {
            // Wᵀ [i][o], read from W [o][i] where it is.
            let w = self.weight.value.data();
            let wt = |r: usize, c: usize| w[c * i + r];
            let (x, b) = (input.data(), self.bias.value.data());
            gemm_bf16(n, i, o, x, &mut self.fwd_bf16, wt, b, y.data_mut());
            return y;
        }
        if n <= DENSE_ROWS {
            let (x, w, b) = (
                input.data(),
                self.weight.value.data(),
                self.bias.value.data(),
            );
            kernels::dense(self.isa, i, o, x, w, b, y.data_mut());
            return y;
        }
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
        if kconv::bf16_fits(self.isa, self.precision, &Self::as_conv(n, o, i)) {
            let w = self.weight.value.data();
            let zero = vec![0.0; i];
            let at = |r: usize, c: usize| w[r * i + c];
            gemm_bf16(n, o, i, gy, &mut self.back_bf16, at, &zero, dx.data_mut());
            return Some(dx);
        }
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
        // The values may change: the packed copies are made again.
        (self.fwd_bf16, self.back_bf16) = (None, None);
        vec![&mut self.weight, &mut self.bias]
    }

    fn zero_grad(&mut self) {
        self.weight.grad.fill_zero();
        self.bias.grad.fill_zero();
    }

    fn set_precision(&mut self, precision: Precision) {
        self.precision = precision;
    }
}

impl fmt::Display for Linear {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "nn.Linear({} -> {})", self.inputs, self.outputs)
    }
}
