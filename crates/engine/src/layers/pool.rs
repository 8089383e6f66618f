//! Max pooling on channels-last tensors, remembering each window's argmax.

use std::fmt;

use rayon::prelude::*;

use crate::{Layer, Tensor};

/// `nn.SpatialMaxPooling(k, k, s, s)` on `[N, H, W, C]` (floor mode).
///
/// The forward pass records which element of each window won (first on
/// ties, as Torch7 and PyTorch do), so that the backward pass routes the whole
/// gradient there.
pub struct MaxPool2d {
    k: usize,
    stride: usize,
    argmax: Vec<u8>,
}

impl MaxPool2d {
    /// A `k`×`k` pooling with stride `stride` (k ≤ 15).
    pub fn new(k: usize, stride: usize) -> Self {
        assert!(k * k <= 255, "pooling window too large");
        Self {
            k,
            stride,
            argmax: Vec::new(),
        }
    }
}

impl Layer for MaxPool2d {
    fn output_dims(&self, d: &[usize]) -> Result<Vec<usize>, String> {
        if d.len() != 4 || d[1] < self.k || d[2] < self.k {
            return Err(format!(
                "{self} wants [N, H, W, C] with H, W >= {}, got {d:?}",
                self.k
            ));
        }
        Ok(vec![
            d[0],
            (d[1] - self.k) / self.stride + 1,
            (d[2] - self.k) / self.stride + 1,
            d[3],
        ])
    }

    fn forward(&mut self, input: &Tensor) -> Tensor {
        let d = input.dims();
        let od = self.output_dims(d).expect("shape checked by the network");
        let (h, w, c) = (d[1], d[2], d[3]);
        let (oh, ow) = (od[1], od[2]);
        // Each output and its argmax is written below.
        let mut y = Tensor::for_overwrite(&od);
        self.argmax.resize(y.len(), 0);
        let (k, s) = (self.k, self.stride);
        let x = input.data();
        y.data_mut()
            .par_chunks_mut(oh * ow * c)
            .zip(self.argmax.par_chunks_mut(oh * ow * c))
            .enumerate()
            .for_each(|(n, (ys, am))| {
                let xs = &x[n * h * w * c..(n + 1) * h * w * c];
                for ph in 0..oh {
                    for pw in 0..ow {
                        let o = (ph * ow + pw) * c;
                        let (yo, ao) = (&mut ys[o..o + c], &mut am[o..o + c]);
                        let tap = |kh: usize, kw: usize| ((ph * s + kh) * w + pw * s + kw) * c;
                        if c % 16 == 0 {
                            // Sixteen channels at a time in fixed-size arrays,
                            // which the compiler turns into vector compares
                            // and blends.
                            for c0 in (0..c).step_by(16) {
                                let mut m = [f32::NEG_INFINITY; 16];
                                let mut a = [0u8; 16];
                                for kh in 0..k {
                                    for kw in 0..k {
                                        let xv: &[f32; 16] =
                                            xs[tap(kh, kw) + c0..][..16].try_into().expect("16");
                                        let idx = (kh * k + kw) as u8;
                                        for l in 0..16 {
                                            let gt = xv[l] > m[l];
                                            m[l] = if gt { xv[l] } else { m[l] };
                                            a[l] = if gt { idx } else { a[l] };
                                        }
                                    }
                                }
                                yo[c0..c0 + 16].copy_from_slice(&m);
                                ao[c0..c0 + 16].copy_from_slice(&a);
                            }
                            continue;
                        }
                        yo.fill(f32::NEG_INFINITY);
                        ao.fill(0);
                        for kh in 0..k {
                            for kw in 0..k {
                                let xi = tap(kh, kw);
                                let idx = (kh * k + kw) as u8;
                                for ((yv, av), &xv) in
                                    yo.iter_mut().zip(ao.iter_mut()).zip(&xs[xi..xi + c])
                                {
                                    if xv > *yv {
                                        *yv = xv;
                                        *av = idx;
                                    }
                                }
                            }
                        }
                    }
                }
            });
        y
    }

    fn backward(
        &mut self,
        input: &Tensor,
        output: &Tensor,
        grad_output: &Tensor,
        need_input_grad: bool,
    ) -> Option<Tensor> {
        if !need_input_grad {
            return None;
        }
        let d = input.dims();
        let (h, w, c) = (d[1], d[2], d[3]);
        let (oh, ow) = (output.dims()[1], output.dims()[2]);
        let (k, s) = (self.k, self.stride);
        // Windows that do not overlap and tile the input write each value
        // once; otherwise the gradients add into zeros.
        let tiled = k == s && h.is_multiple_of(s) && w.is_multiple_of(s);
        let mut dx = if tiled {
            Tensor::for_overwrite(d)
        } else {
            Tensor::zeros(d)
        };
        let gy = grad_output.data();
        let am = &self.argmax;
        dx.data_mut()
            .par_chunks_mut(h * w * c)
            .enumerate()
            .for_each(|(n, dxs)| {
                let base = n * oh * ow * c;
                for ph in 0..oh {
                    for pw in 0..ow {
                        let o = base + (ph * ow + pw) * c;
                        let (g, a) = (&gy[o..o + c], &am[o..o + c]);
                        if k == s {
                            // Windows that do not overlap: each input
                            // element gets its window's gradient or zero,
                            // written once, a channel vector at a time.
                            for kh in 0..k {
                                for kw in 0..k {
                                    let idx = (kh * k + kw) as u8;
                                    let at = ((ph * s + kh) * w + pw * s + kw) * c;
                                    for ((d, &gv), &av) in dxs[at..at + c].iter_mut().zip(g).zip(a)
                                    {
                                        *d = if av == idx { gv } else { 0.0 };
                                    }
                                }
                            }
                            continue;
                        }
                        for ch in 0..c {
                            let a = am[o + ch] as usize;
                            let (kh, kw) = (a / k, a % k);
                            dxs[((ph * s + kh) * w + pw * s + kw) * c + ch] += gy[o + ch];
                        }
                    }
                }
            });
        Some(dx)
    }
}

impl fmt::Display for MaxPool2d {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "nn.SpatialMaxPooling({}x{}, {},{})",
            self.k, self.k, self.stride, self.stride
        )
    }
}
