//! Convolution drivers: geometry, threading and the choice of microkernel.

use rayon::prelude::*;

use super::{portable, Isa};

/// Geometry of a stride-`s` valid convolution on a channels-last input that is
/// already padded.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Geom {
    pub n: usize,
    pub in_h: usize,
    pub in_w: usize,
    pub cin: usize,
    pub k: usize,
    pub s: usize,
    pub cout: usize,
    pub out_h: usize,
    pub out_w: usize,
}

impl Geom {
    pub fn new(
        n: usize,
        in_h: usize,
        in_w: usize,
        cin: usize,
        k: usize,
        s: usize,
        cout: usize,
    ) -> Self {
        Self {
            n,
            in_h,
            in_w,
            cin,
            k,
            s,
            cout,
            out_h: (in_h - k) / s + 1,
            out_w: (in_w - k) / s + 1,
        }
    }
    pub fn in_sample(&self) -> usize {
        self.in_h * self.in_w * self.cin
    }
    pub fn out_sample(&self) -> usize {
        self.out_h * self.out_w * self.cout
    }
    /// Floats in one kernel row of taps: `k` columns of `cin` channels.
    pub fn kc(&self) -> usize {
        self.k * self.cin
    }
}

/// `y[n, oh, ow, co] = bias[co] + Σ w[kh][kw][ci][co] · x[n, oh·s+kh, ow·s+kw, ci]`,
/// then ReLU if asked. `w` is packed `[kh][kw][ci][co]`.
pub(crate) fn forward(
    isa: Isa,
    g: &Geom,
    x: &[f32],
    w: &[f32],
    bias: &[f32],
    relu: bool,
    y: &mut [f32],
) {
    assert_eq!(x.len(), g.n * g.in_sample());
    assert_eq!(y.len(), g.n * g.out_sample());
    assert_eq!(w.len(), g.k * g.kc() * g.cout);
    assert_eq!(bias.len(), g.cout);
    let row_len = g.out_w * g.cout;
    y.par_chunks_mut(row_len).enumerate().for_each(|(r, yrow)| {
        let (n, oh) = (r / g.out_h, r % g.out_h);
        let xrow = &x[n * g.in_sample() + oh * g.s * g.in_w * g.cin..];
        forward_row(isa, g, xrow, w, bias, relu, yrow);
    });
}

fn forward_row(
    isa: Isa,
    g: &Geom,
    xrow: &[f32],
    w: &[f32],
    bias: &[f32],
    relu: bool,
    yrow: &mut [f32],
) {
    // With AMX, everything that is not a bf16 tile product runs on AVX-512.
    #[cfg(target_arch = "x86_64")]
    if match isa {
        Isa::Amx | Isa::Avx512 => super::x86::forward_row_avx512(g, xrow, w, bias, relu, yrow),
        Isa::Avx2 => super::x86::forward_row_avx2(g, xrow, w, bias, relu, yrow),
        Isa::Portable => false,
    } {
        return;
    }
    let _ = isa;
    portable::forward_row(g, xrow, w, bias, relu, yrow, 0, g.out_w);
}

/// Adds to `dw` (packed `[kh][kw][ci][co]`) the weight gradient
/// `Σ_{n,oh,ow} x[n, oh·s+kh, ow·s+kw, ci] · dy[n, oh, ow, co]`.
pub(crate) fn weight_grad(isa: Isa, g: &Geom, x: &[f32], dy: &[f32], dw: &mut [f32]) {
    assert_eq!(x.len(), g.n * g.in_sample());
    assert_eq!(dy.len(), g.n * g.out_sample());
    assert_eq!(dw.len(), g.k * g.kc() * g.cout);
    let slab = g.kc() * g.cout;
    // One task per (sample, kernel row), each into its own slab, summed in
    // sample order afterwards: the result does not depend on how the work
    // was split between threads, so runs are reproducible bit for bit.
    let mut partial = vec![0.0f32; g.n * dw.len()];
    partial
        .par_chunks_mut(slab)
        .enumerate()
        .for_each(|(task, acc)| {
            let (n, kh) = (task / g.k, task % g.k);
            let xs = &x[n * g.in_sample()..(n + 1) * g.in_sample()];
            let dys = &dy[n * g.out_sample()..(n + 1) * g.out_sample()];
            weight_grad_row(isa, g, xs, dys, kh, acc);
        });
    for p in partial.chunks_exact(dw.len()) {
        dw.iter_mut().zip(p).for_each(|(d, v)| *d += v);
    }
}

fn weight_grad_row(isa: Isa, g: &Geom, xs: &[f32], dys: &[f32], kh: usize, dw_kh: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if match isa {
        Isa::Amx | Isa::Avx512 => super::x86::weight_grad_row_avx512(g, xs, dys, kh, dw_kh),
        Isa::Avx2 => super::x86::weight_grad_row_avx2(g, xs, dys, kh, dw_kh),
        Isa::Portable => false,
    } {
        return;
    }
    let _ = isa;
    portable::weight_grad_row(g, xs, dys, kh, dw_kh, 0, g.kc());
}

/// Whether the fp32 kernels run this geometry by Winograd's F(4×4, 3×3)
/// ([`super::winograd`]): in [`super::Precision::Bf16`] where it runs no
/// bf16 kernel, for a kernel of three strides (the network's first
/// convolution) or of five or six taps at stride 1 (its second, and that
/// one's input gradient) whose outputs come in whole 4×4 tiles, with AVX2
/// or the portable loops. Its rounding (up to about 1e-5 of the outputs'
/// scale) is far inside bf16's (4e-3), and it does a quarter of the direct
/// kernels' multiply-adds for the first convolution, 36 % for the second:
/// on a Zen 3 core the first convolution's forward ran 1.8 times faster,
/// its weight gradient 2.2 times (the portable loops: 3.6 and 2.8 times).
/// The third convolution's 10×10 outputs are not whole tiles. The AVX-512
/// kernels keep the direct convolution until the same is measured there.
pub(crate) fn winograd_fits(isa: Isa, precision: super::Precision, g: &Geom) -> bool {
    precision == super::Precision::Bf16
        && matches!(isa, Isa::Avx2 | Isa::Portable)
        && super::winograd::fits(g)
}

/// Whether `forward` in `precision` with these kernels runs in bf16 for
/// this geometry (else the fp32 kernels run).
pub(crate) fn bf16_fits(isa: Isa, precision: super::Precision, g: &Geom) -> bool {
    #[cfg(target_arch = "x86_64")]
    if isa.bf16(precision) {
        return super::amx::fits(g);
    }
    let _ = (isa, precision, g);
    false
}

/// Weights packed `[kh][kw][ci][co]` (fp32), as the bf16 kernel reads them.
pub(crate) fn pack_bf16(g: &Geom, w: &[f32]) -> Vec<u16> {
    assert_eq!(w.len(), g.k * g.kc() * g.cout);
    pack_bf16_with(g, |tap, co| w[tap * g.cout + co])
}

/// [`pack_bf16`] of the weights `w(tap, co)` (`tap` over `[kh][kw][ci]`),
/// read where they are, in whatever layout.
pub(crate) fn pack_bf16_with(g: &Geom, w: impl Fn(usize, usize) -> f32) -> Vec<u16> {
    #[cfg(target_arch = "x86_64")]
    return super::amx::pack_with(g, w);
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (g, w);
        unreachable!("no bf16 kernel on this architecture")
    }
}

/// [`forward`] with bf16 operands (the input as [`super::to_bf16_buf`]
/// writes it, the weights from [`pack_bf16`]) and fp32 accumulation, where
/// [`bf16_fits`].
pub(crate) fn forward_bf16(
    g: &Geom,
    x: &[u16],
    w: &[u16],
    bias: &[f32],
    relu: bool,
    y: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    super::amx::forward(g, x, w, bias, relu, y);
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (g, x, w, bias, relu, y);
        unreachable!("no bf16 kernel on this architecture")
    }
}

/// [`weight_grad`] with bf16 operands (the padded input as the bf16
/// forward kernel read it) and fp32 accumulation, where [`bf16_fits`]; `dy`
/// counts as zero where `mask` is given and not positive.
pub(crate) fn weight_grad_bf16(
    g: &Geom,
    x: &[u16],
    dy: &[f32],
    mask: Option<&[f32]>,
    dw: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    super::amx::weight_grad(g, x, dy, mask, dw);
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (g, x, dy, mask, dw);
        unreachable!("no bf16 kernel on this architecture")
    }
}

/// The input gradient of a stride-1 convolution without padding (`g` its
/// forward geometry), scattered from the output gradient `dy` so that only
/// its own products are made, with the flipped weights `wf` (`[kh'][kw'][co][ci]`)
/// into `dx`, every value written. AVX2 alone: false, `dx` untouched,
/// where it has no kernel for this geometry.
pub(crate) fn input_grad_scatter(
    isa: Isa,
    g: &Geom,
    dy: &[f32],
    wf: &[f32],
    dx: &mut [f32],
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx2 && g.s == 1 && g.cin.is_multiple_of(16) {
        assert_eq!(dy.len(), g.n * g.out_sample());
        assert_eq!(dx.len(), g.n * g.in_sample());
        dx.par_chunks_mut(g.in_sample())
            .zip(dy.par_chunks(g.out_sample()))
            .for_each(|(dx, dy)| {
                let one = Geom { n: 1, ..*g };
                assert!(super::x86::input_grad_scatter_avx2(&one, dy, wf, dx));
            });
        return true;
    }
    let _ = (isa, g, dy, wf, dx);
    false
}
