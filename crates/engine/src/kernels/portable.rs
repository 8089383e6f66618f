//! Portable kernels: the same loops as the SIMD microkernels, written for the
//! compiler to vectorise over output channels. They also finish the edges
//! that the microkernels leave.

use super::conv::Geom;

/// Output pixels `ow0..ow1` of one output row. `xrow` starts at the first input
/// row of that output row; `yrow` is the whole output row.
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward_row(
    g: &Geom,
    xrow: &[f32],
    w: &[f32],
    bias: &[f32],
    relu: bool,
    yrow: &mut [f32],
    ow0: usize,
    ow1: usize,
) {
    let (kc, cout, rs) = (g.kc(), g.cout, g.in_w * g.cin);
    for ow in ow0..ow1 {
        let acc = &mut yrow[ow * cout..(ow + 1) * cout];
        acc.copy_from_slice(bias);
        for kh in 0..g.k {
            let xs = &xrow[kh * rs + ow * g.s * g.cin..][..kc];
            let ws = &w[kh * kc * cout..(kh + 1) * kc * cout];
            for (t, &xv) in xs.iter().enumerate() {
                let wt = &ws[t * cout..(t + 1) * cout];
                for (a, &wv) in acc.iter_mut().zip(wt) {
                    *a += xv * wv;
                }
            }
        }
        if relu {
            acc.iter_mut().for_each(|a| *a = a.max(0.0));
        }
    }
}

/// Taps `t0..t1` (of the `k·cin` taps of kernel row `kh`) of the weight
/// gradient of one sample, added into `dw_kh` (`[kc][cout]`).
pub(crate) fn weight_grad_row(
    g: &Geom,
    xs: &[f32],
    dys: &[f32],
    kh: usize,
    dw_kh: &mut [f32],
    t0: usize,
    t1: usize,
) {
    let (cout, rs) = (g.cout, g.in_w * g.cin);
    for oh in 0..g.out_h {
        let xr = &xs[(oh * g.s + kh) * rs..];
        for ow in 0..g.out_w {
            let xp = &xr[ow * g.s * g.cin..];
            let d = &dys[(oh * g.out_w + ow) * cout..][..cout];
            for t in t0..t1 {
                let xv = xp[t];
                let acc = &mut dw_kh[t * cout..(t + 1) * cout];
                for (a, &dv) in acc.iter_mut().zip(d) {
                    *a += xv * dv;
                }
            }
        }
    }
}

/// `y[r][o] = bias[o] + Σ_i x[r][i] · w[o][i]` for rows `o0..` of `w`
/// (`[m][k]`, as PyTorch stores a linear layer's weight), one dot product
/// per output in eight interleaved partial sums.
pub(crate) fn dense_rows(
    k: usize,
    m: usize,
    x: &[f32],
    w: &[f32],
    bias: &[f32],
    y: &mut [f32],
    o0: usize,
) {
    for (xr, yr) in x.chunks_exact(k).zip(y.chunks_exact_mut(m)) {
        for o in o0..m {
            let wr = &w[o * k..(o + 1) * k];
            let mut acc = [0.0f32; 8];
            let (xc, wc) = (xr.chunks_exact(8), wr.chunks_exact(8));
            let tail: f32 = xc
                .remainder()
                .iter()
                .zip(wc.remainder())
                .map(|(a, b)| a * b)
                .sum();
            for (a, b) in xc.zip(wc) {
                for l in 0..8 {
                    acc[l] += a[l] * b[l];
                }
            }
            yr[o] = bias[o] + acc.iter().sum::<f32>() + tail;
        }
    }
}
