//! Layers without parameters: ReLU and the layout changes.

use std::fmt;

use rayon::prelude::*;

use crate::kernels::relu_passes;
use crate::{Layer, Tensor};

/// `nn.ReLU`: `max(0, x)`, any shape.
#[derive(Default)]
pub struct Relu;

impl Layer for Relu {
    fn output_dims(&self, d: &[usize]) -> Result<Vec<usize>, String> {
        Ok(d.to_vec())
    }

    fn forward(&mut self, input: &Tensor) -> Tensor {
        let mut y = input.clone();
        y.data_mut().iter_mut().for_each(|v| *v = v.max(0.0));
        y
    }

    fn backward(
        &mut self,
        _input: &Tensor,
        output: &Tensor,
        grad_output: &Tensor,
        need_input_grad: bool,
    ) -> Option<Tensor> {
        if !need_input_grad {
            return None;
        }
        let mut dx = grad_output.clone();
        dx.data_mut()
            .iter_mut()
            .zip(output.data())
            .for_each(|(g, &y)| {
                if !relu_passes(y) {
                    *g = 0.0;
                }
            });
        Some(dx)
    }
}

impl fmt::Display for Relu {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("nn.ReLU")
    }
}

/// Moves `[N, C, H, W]` to `[N, H, W, C]`: the network takes PyTorch's layout
/// and computes channels-last.
#[derive(Default)]
pub struct ToChannelsLast;

/// Permutes each sample of a batch from `[a, b]` (as matrices `a×b`) to `[b, a]`.
fn transpose_samples(x: &[f32], n: usize, a: usize, b: usize, out: &mut [f32]) {
    out.par_chunks_mut(a * b)
        .enumerate()
        .take(n)
        .for_each(|(s, o)| {
            let xs = &x[s * a * b..(s + 1) * a * b];
            // Blocked so that both sides stay in cache.
            const B: usize = 32;
            for i0 in (0..a).step_by(B) {
                for j0 in (0..b).step_by(B) {
                    for i in i0..(i0 + B).min(a) {
                        for j in j0..(j0 + B).min(b) {
                            o[j * a + i] = xs[i * b + j];
                        }
                    }
                }
            }
        });
}

impl Layer for ToChannelsLast {
    fn output_dims(&self, d: &[usize]) -> Result<Vec<usize>, String> {
        if d.len() != 4 {
            return Err(format!("{self} wants [N, C, H, W], got {d:?}"));
        }
        Ok(vec![d[0], d[2], d[3], d[1]])
    }

    fn forward(&mut self, input: &Tensor) -> Tensor {
        let d = input.dims();
        let mut y = Tensor::for_overwrite(&[d[0], d[2], d[3], d[1]]);
        transpose_samples(input.data(), d[0], d[1], d[2] * d[3], y.data_mut());
        y
    }

    fn backward(
        &mut self,
        input: &Tensor,
        _output: &Tensor,
        grad_output: &Tensor,
        need_input_grad: bool,
    ) -> Option<Tensor> {
        if !need_input_grad {
            return None;
        }
        let d = input.dims();
        let mut dx = Tensor::for_overwrite(d);
        transpose_samples(grad_output.data(), d[0], d[2] * d[3], d[1], dx.data_mut());
        Some(dx)
    }
}

impl fmt::Display for ToChannelsLast {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("mdqn.ToChannelsLast")
    }
}

/// `nn.View(C·H·W)` of a channels-last `[N, H, W, C]` tensor, in PyTorch's
/// `[C, H, W]` order, so that the next `Linear` has PyTorch's weight layout.
#[derive(Default)]
pub struct Flatten;

impl Layer for Flatten {
    fn output_dims(&self, d: &[usize]) -> Result<Vec<usize>, String> {
        if d.len() != 4 {
            return Err(format!("{self} wants [N, H, W, C], got {d:?}"));
        }
        Ok(vec![d[0], d[1] * d[2] * d[3]])
    }

    fn forward(&mut self, input: &Tensor) -> Tensor {
        let d = input.dims();
        let mut y = Tensor::for_overwrite(&[d[0], d[1] * d[2] * d[3]]);
        transpose_samples(input.data(), d[0], d[1] * d[2], d[3], y.data_mut());
        y
    }

    fn backward(
        &mut self,
        input: &Tensor,
        _output: &Tensor,
        grad_output: &Tensor,
        need_input_grad: bool,
    ) -> Option<Tensor> {
        if !need_input_grad {
            return None;
        }
        let d = input.dims();
        let mut dx = Tensor::for_overwrite(d);
        transpose_samples(grad_output.data(), d[0], d[3], d[1] * d[2], dx.data_mut());
        Some(dx)
    }
}

impl fmt::Display for Flatten {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("nn.View(-1) [C, H, W order]")
    }
}
