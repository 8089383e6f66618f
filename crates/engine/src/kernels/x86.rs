//! x86-64 SIMD microkernels, one body for two vector widths: AVX-512F (16
//! lanes, 32 registers) and AVX2 with FMA (8 lanes, 16 registers: most
//! laptops, and AMD Zen 2 and 3). Each keeps a tile of outputs in registers:
//! pixels × output-channel vectors for the forward pass, taps ×
//! output-channel vectors for the weight gradient. Each returns `false` for
//! a geometry it has no instance for, and the caller uses the portable
//! kernel.
//!
//! The bodies are generic over [`Simd`] and always inlined into an entry
//! point compiled with that width's target features, so every intrinsic
//! becomes one instruction.

use std::arch::x86_64::*;

use super::conv::Geom;
use super::portable;

/// One vector width's registers and the five operations the tiles use.
pub(crate) trait Simd {
    type V: Copy;
    /// fp32 lanes per register.
    const LANES: usize;
    /// Output pixels per forward tile for `nv` channel vectors (the
    /// accumulators, `nv` weight vectors and a broadcast within the
    /// registers).
    fn pixels_for(nv: usize) -> usize;
    /// Candidate taps per weight-gradient tile for `nv` channel vectors.
    fn taps_for(nv: usize) -> &'static [usize];
    /// The most output-channel vectors one tile holds.
    const MAX_NV: usize;
    unsafe fn zero() -> Self::V;
    unsafe fn load(p: *const f32) -> Self::V;
    unsafe fn store(p: *mut f32, v: Self::V);
    unsafe fn splat(x: f32) -> Self::V;
    unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
    /// The sum of the lanes.
    unsafe fn sum(v: Self::V) -> f32;
}

pub(crate) struct Avx512;
pub(crate) struct Avx2;

impl Simd for Avx512 {
    type V = __m512;
    const LANES: usize = 16;
    const MAX_NV: usize = 4;
    fn pixels_for(nv: usize) -> usize {
        // At most 28 accumulators of the 32 registers.
        match nv {
            1 => 16,
            2 => 14,
            _ => 5,
        }
    }
    fn taps_for(nv: usize) -> &'static [usize] {
        match nv {
            1 => &[24, 16, 12, 8],
            2 => &[12, 10, 8],
            _ => &[6, 5, 4],
        }
    }
    #[inline(always)]
    unsafe fn zero() -> __m512 {
        _mm512_setzero_ps()
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m512 {
        _mm512_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: __m512) {
        _mm512_storeu_ps(p, v)
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m512 {
        _mm512_set1_ps(x)
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m512, b: __m512, c: __m512) -> __m512 {
        _mm512_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn max(a: __m512, b: __m512) -> __m512 {
        _mm512_max_ps(a, b)
    }
    #[inline(always)]
    unsafe fn sum(v: __m512) -> f32 {
        _mm512_reduce_add_ps(v)
    }
}

impl Simd for Avx2 {
    type V = __m256;
    const LANES: usize = 8;
    const MAX_NV: usize = 2;
    fn pixels_for(nv: usize) -> usize {
        // At most 12 accumulators of the 16 registers.
        match nv {
            1 => 12,
            _ => 6,
        }
    }
    fn taps_for(nv: usize) -> &'static [usize] {
        match nv {
            1 => &[12, 8, 6],
            _ => &[6, 5, 4],
        }
    }
    #[inline(always)]
    unsafe fn zero() -> __m256 {
        _mm256_setzero_ps()
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m256 {
        _mm256_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: __m256) {
        _mm256_storeu_ps(p, v)
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m256 {
        _mm256_set1_ps(x)
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m256, b: __m256, c: __m256) -> __m256 {
        _mm256_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn max(a: __m256, b: __m256) -> __m256 {
        _mm256_max_ps(a, b)
    }
    #[inline(always)]
    unsafe fn sum(v: __m256) -> f32 {
        let h = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let h = _mm_add_ps(h, _mm_movehl_ps(h, h));
        _mm_cvtss_f32(_mm_add_ss(h, _mm_movehdup_ps(h)))
    }
}

/// Output-channel vectors per tile for a channel count.
pub(crate) fn vectors_for<S: Simd>(cout: usize) -> Option<usize> {
    if !cout.is_multiple_of(S::LANES) {
        return None;
    }
    let v = cout / S::LANES;
    Some(if S::MAX_NV >= 4 && v.is_multiple_of(4) {
        4
    } else if v.is_multiple_of(2) {
        2
    } else {
        1
    })
}

/// The forward pass of one output row with AVX-512F.
pub(crate) fn forward_row_avx512(
    g: &Geom,
    xrow: &[f32],
    w: &[f32],
    bias: &[f32],
    relu: bool,
    yrow: &mut [f32],
) -> bool {
    // SAFETY: the caller runs this only where `Isa::detect` found AVX-512F.
    unsafe { forward_row_512(g, xrow, w, bias, relu, yrow) }
}

/// The forward pass of one output row with AVX2 and FMA.
pub(crate) fn forward_row_avx2(
    g: &Geom,
    xrow: &[f32],
    w: &[f32],
    bias: &[f32],
    relu: bool,
    yrow: &mut [f32],
) -> bool {
    // SAFETY: the caller runs this only where `Isa::detect` found AVX2 and FMA.
    unsafe { forward_row_256(g, xrow, w, bias, relu, yrow) }
}

#[target_feature(enable = "avx512f")]
unsafe fn forward_row_512(
    g: &Geom,
    xrow: &[f32],
    w: &[f32],
    bias: &[f32],
    relu: bool,
    yrow: &mut [f32],
) -> bool {
    forward_row::<Avx512>(g, xrow, w, bias, relu, yrow)
}

#[target_feature(enable = "avx2,fma")]
unsafe fn forward_row_256(
    g: &Geom,
    xrow: &[f32],
    w: &[f32],
    bias: &[f32],
    relu: bool,
    yrow: &mut [f32],
) -> bool {
    forward_row::<Avx2>(g, xrow, w, bias, relu, yrow)
}

#[inline(always)]
fn forward_row<S: Simd>(
    g: &Geom,
    xrow: &[f32],
    w: &[f32],
    bias: &[f32],
    relu: bool,
    yrow: &mut [f32],
) -> bool {
    let Some(nv) = vectors_for::<S>(g.cout) else {
        return false;
    };
    let p = S::pixels_for(nv);
    if g.out_w < p {
        return false;
    }
    let ps = g.s * g.cin;
    let (rs, kc, cout) = (g.in_w * g.cin, g.kc(), g.cout);
    // The input row of the last tap the last tile reads must exist.
    assert!(xrow.len() >= (g.k - 1) * rs + (g.out_w - 1) * ps + kc);
    assert!(yrow.len() >= g.out_w * cout && w.len() >= g.k * kc * cout);
    macro_rules! run {
        ($nv:literal, $p:literal, $ps:literal) => {{
            for cb in (0..cout).step_by(S::LANES * $nv) {
                let mut ow = 0;
                loop {
                    // The last tile overlaps the one before it rather than
                    // running past the row.
                    let o = ow.min(g.out_w - $p);
                    // SAFETY: the entry point enabled this width's features;
                    // every address read or written lies inside `xrow`, `w`,
                    // `bias` and `yrow`, as the asserts above check.
                    unsafe {
                        fwd_tile::<S, $nv, $p, $ps>(
                            xrow.as_ptr().add(o * ps),
                            ps,
                            rs,
                            g.k,
                            kc,
                            w.as_ptr().add(cb),
                            cout,
                            bias.as_ptr().add(cb),
                            relu,
                            yrow.as_mut_ptr().add(o * cout + cb),
                        )
                    };
                    if o + $p >= g.out_w {
                        break;
                    }
                    ow += $p;
                }
            }
        }};
    }
    // Instances with the pixel distance known at compile time (the network's
    // five convolutions, forward and input-gradient) make every broadcast
    // address an immediate displacement; others take it at run time.
    match (S::LANES, nv, p, ps) {
        (16, 1, 16, 24) => run!(1, 16, 24),
        (16, 1, 16, 32) => run!(1, 16, 32),
        (16, 1, 16, 8) => run!(1, 16, 8),
        (16, 1, 16, _) => run!(1, 16, 0),
        (16, 2, 14, 16) => run!(2, 14, 16),
        (16, 2, 14, 64) => run!(2, 14, 64),
        (16, 2, 14, _) => run!(2, 14, 0),
        (16, 4, 5, 32) => run!(4, 5, 32),
        (16, 4, 5, _) => run!(4, 5, 0),
        (8, 1, 12, 32) => run!(1, 12, 32),
        (8, 1, 12, _) => run!(1, 12, 0),
        (8, 2, 6, 24) => run!(2, 6, 24),
        (8, 2, 6, 16) => run!(2, 6, 16),
        (8, 2, 6, 32) => run!(2, 6, 32),
        (8, 2, 6, 64) => run!(2, 6, 64),
        (8, 2, 6, _) => run!(2, 6, 0),
        _ => return false,
    }
    true
}

/// One forward tile: `P` consecutive output pixels × `NV` vectors of output
/// channels. `ps` is the input distance between neighbouring output pixels
/// (stride × input channels), fixed at compile time as `PS` unless `PS` is 0.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn fwd_tile<S: Simd, const NV: usize, const P: usize, const PS: usize>(
    x: *const f32,
    ps: usize,
    rs: usize,
    k: usize,
    kc: usize,
    w: *const f32,
    cout: usize,
    bias: *const f32,
    relu: bool,
    y: *mut f32,
) {
    let ps = if PS == 0 { ps } else { PS };
    let mut acc = [[S::zero(); NV]; P];
    for v in 0..NV {
        let b = S::load(bias.add(S::LANES * v));
        for a in acc.iter_mut() {
            a[v] = b;
        }
    }
    for kh in 0..k {
        let xr = x.add(kh * rs);
        let mut wp = w.add(kh * kc * cout);
        let mut xt = xr;
        for _ in 0..kc {
            let mut wv = [S::zero(); NV];
            for (v, wv) in wv.iter_mut().enumerate() {
                *wv = S::load(wp.add(S::LANES * v));
            }
            for (j, a) in acc.iter_mut().enumerate() {
                let xb = S::splat(*xt.add(j * ps));
                for v in 0..NV {
                    a[v] = S::fmadd(xb, wv[v], a[v]);
                }
            }
            wp = wp.add(cout);
            xt = xt.add(1);
        }
    }
    let zero = S::zero();
    for (j, a) in acc.iter().enumerate() {
        for (v, &a) in a.iter().enumerate() {
            let a = if relu { S::max(a, zero) } else { a };
            S::store(y.add(j * cout + S::LANES * v), a);
        }
    }
}

/// The weight-gradient tile instances, one for each `(lanes, vectors,
/// taps)` that [`Simd::taps_for`] offers: `$run!(NV, TT)` for the one
/// `$key` names, else `$none`. The direct and Winograd kernels share them.
macro_rules! tap_tiles {
    ($key:expr, $run:ident, $none:expr) => {
        match $key {
            (16, 1, 24) => $run!(1, 24),
            (16, 1, 16) => $run!(1, 16),
            (_, 1, 12) => $run!(1, 12),
            (_, 1, 8) => $run!(1, 8),
            (16, 2, 12) => $run!(2, 12),
            (16, 2, 10) => $run!(2, 10),
            (16, 2, 8) => $run!(2, 8),
            (8, 1, 6) => $run!(1, 6),
            (8, 2, 6) => $run!(2, 6),
            (8, 2, 5) => $run!(2, 5),
            (8, 2, 4) => $run!(2, 4),
            (16, 4, 6) => $run!(4, 6),
            (16, 4, 5) => $run!(4, 5),
            (16, 4, 4) => $run!(4, 4),
            _ => $none,
        }
    };
}
pub(crate) use tap_tiles;

/// Taps per weight-gradient tile: a divisor of `kc` where one is large
/// enough, so that no edge is left.
pub(crate) fn taps_for<S: Simd>(nv: usize, kc: usize) -> usize {
    let choices = S::taps_for(nv);
    choices
        .iter()
        .copied()
        .find(|&t| kc.is_multiple_of(t))
        .unwrap_or(choices[0])
}

/// Taps of one kernel row of one sample's weight gradient with AVX-512F.
pub(crate) fn weight_grad_row_avx512(
    g: &Geom,
    xs: &[f32],
    dys: &[f32],
    kh: usize,
    dw_kh: &mut [f32],
) -> bool {
    // SAFETY: the caller runs this only where `Isa::detect` found AVX-512F.
    unsafe { weight_grad_row_512(g, xs, dys, kh, dw_kh) }
}

/// Taps of one kernel row of one sample's weight gradient with AVX2 and FMA.
pub(crate) fn weight_grad_row_avx2(
    g: &Geom,
    xs: &[f32],
    dys: &[f32],
    kh: usize,
    dw_kh: &mut [f32],
) -> bool {
    // SAFETY: the caller runs this only where `Isa::detect` found AVX2 and FMA.
    unsafe { weight_grad_row_256(g, xs, dys, kh, dw_kh) }
}

#[target_feature(enable = "avx512f")]
unsafe fn weight_grad_row_512(
    g: &Geom,
    xs: &[f32],
    dys: &[f32],
    kh: usize,
    dw_kh: &mut [f32],
) -> bool {
    weight_grad_row::<Avx512>(g, xs, dys, kh, dw_kh)
}

#[target_feature(enable = "avx2,fma")]
unsafe fn weight_grad_row_256(
    g: &Geom,
    xs: &[f32],
    dys: &[f32],
    kh: usize,
    dw_kh: &mut [f32],
) -> bool {
    weight_grad_row::<Avx2>(g, xs, dys, kh, dw_kh)
}

#[inline(always)]
fn weight_grad_row<S: Simd>(
    g: &Geom,
    xs: &[f32],
    dys: &[f32],
    kh: usize,
    dw_kh: &mut [f32],
) -> bool {
    let Some(nv) = vectors_for::<S>(g.cout) else {
        return false;
    };
    let kc = g.kc();
    let tt = taps_for::<S>(nv, kc);
    let (rs, cout) = (g.in_w * g.cin, g.cout);
    assert!(xs.len() >= ((g.out_h - 1) * g.s + kh) * rs + (g.out_w - 1) * g.s * g.cin + kc);
    assert!(dys.len() >= g.out_h * g.out_w * cout && dw_kh.len() >= kc * cout);
    let full = kc / tt * tt;
    macro_rules! run {
        ($nv:literal, $tt:literal) => {{
            for cb in (0..cout).step_by(S::LANES * $nv) {
                for t0 in (0..full).step_by($tt) {
                    // SAFETY: the entry point enabled this width's features;
                    // reads stay inside the sample's input and output
                    // gradient, writes inside `dw_kh` (taps t0..t0+TT,
                    // channels cb..cb+LANES·NV), as the asserts above check.
                    unsafe {
                        wgrad_tile::<S, $nv, $tt>(
                            xs.as_ptr().add(kh * rs + t0),
                            g.s * rs,
                            g.s * g.cin,
                            g.out_h,
                            g.out_w,
                            dys.as_ptr().add(cb),
                            cout,
                            dw_kh.as_mut_ptr().add(t0 * cout + cb),
                        )
                    };
                }
            }
        }};
    }
    tap_tiles!((S::LANES, nv, tt), run, return false);
    if full < kc {
        portable::weight_grad_row(g, xs, dys, kh, dw_kh, full, kc);
    }
    true
}

/// One weight-gradient tile: `TT` consecutive taps × `NV` vectors of output
/// channels, summed over every output pixel of one sample.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn wgrad_tile<S: Simd, const NV: usize, const TT: usize>(
    x: *const f32,
    row_step: usize,
    px_step: usize,
    out_h: usize,
    out_w: usize,
    dy: *const f32,
    cout: usize,
    dw: *mut f32,
) {
    let mut acc = [[S::zero(); NV]; TT];
    for (j, a) in acc.iter_mut().enumerate() {
        for (v, a) in a.iter_mut().enumerate() {
            *a = S::load(dw.add(j * cout + S::LANES * v));
        }
    }
    let mut xr = x;
    let mut dp = dy;
    for _ in 0..out_h {
        let mut xp = xr;
        for _ in 0..out_w {
            let mut d = [S::zero(); NV];
            for (v, d) in d.iter_mut().enumerate() {
                *d = S::load(dp.add(S::LANES * v));
            }
            for (j, a) in acc.iter_mut().enumerate() {
                let xb = S::splat(*xp.add(j));
                for v in 0..NV {
                    a[v] = S::fmadd(xb, d[v], a[v]);
                }
            }
            xp = xp.add(px_step);
            dp = dp.add(cout);
        }
        xr = xr.add(row_step);
    }
    for (j, a) in acc.iter().enumerate() {
        for (v, &a) in a.iter().enumerate() {
            S::store(dw.add(j * cout + S::LANES * v), a);
        }
    }
}

/// Whether [`frames8_to_bf16_avx512`] runs on this CPU (AVX-512 BF16).
pub(crate) fn has_avx512_bf16() -> bool {
    is_x86_feature_detected!("avx512f")
        && is_x86_feature_detected!("avx512bw")
        && is_x86_feature_detected!("avx512bf16")
}

/// Eight rows of one channel each (`rows[ch][j]`) to channels-last bf16
/// (`out[j·8 + ch]`), rounded to nearest even, 16 pixels at a time; returns
/// how many pixels it wrote (a multiple of 16; the caller does the rest).
/// Unlike [`super::to_bf16`], `VCVTNE2PS2BF16` reads denormals as zero.
///
/// # Safety
/// The CPU must have what [`has_avx512_bf16`] checks.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(crate) unsafe fn frames8_to_bf16_avx512(rows: &[&[f32]; 8], out: &mut [u16]) -> usize {
    let w = rows
        .iter()
        .map(|r| r.len())
        .min()
        .unwrap_or(0)
        .min(out.len() / 8);
    // Output register k (pixels 4k..4k+4 of the block, eight channels
    // each) takes channel c % 4 of pixel 4k + p from the pair (z01, z23)
    // or (z45, z67): the low or high half of the first or second register.
    let idx: [__m512i; 4] = std::array::from_fn(|k| {
        let v: [i16; 32] = std::array::from_fn(|e| {
            let (p, c) = (e / 8, e % 8);
            (16 * (c % 4) + 4 * k + p) as i16
        });
        _mm512_loadu_si512(v.as_ptr() as *const __m512i)
    });
    let mut j = 0;
    while j + 16 <= w {
        let pair = |a: usize| -> __m512i {
            let lo = _mm512_loadu_ps(rows[a].as_ptr().add(j));
            let hi = _mm512_loadu_ps(rows[a + 1].as_ptr().add(j));
            std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(hi, lo))
        };
        let (z01, z23, z45, z67) = (pair(0), pair(2), pair(4), pair(6));
        for (k, ix) in idx.iter().enumerate() {
            let low = _mm512_permutex2var_epi16(z01, *ix, z23);
            let high = _mm512_permutex2var_epi16(z45, *ix, z67);
            let v = _mm512_mask_blend_epi16(0xF0F0_F0F0, low, high);
            _mm512_storeu_si512(out.as_mut_ptr().add((j + 4 * k) * 8) as *mut __m512i, v);
        }
        j += 16;
    }
    j
}

/// [`super::dense`] with AVX-512F.
pub(crate) fn dense_avx512(k: usize, m: usize, x: &[f32], w: &[f32], bias: &[f32], y: &mut [f32]) {
    // SAFETY: the caller runs this only where `Isa::detect` found AVX-512F.
    unsafe { dense_512(k, m, x, w, bias, y) }
}

/// [`super::dense`] with AVX2 and FMA.
pub(crate) fn dense_avx2(k: usize, m: usize, x: &[f32], w: &[f32], bias: &[f32], y: &mut [f32]) {
    // SAFETY: the caller runs this only where `Isa::detect` found AVX2 and FMA.
    unsafe { dense_256(k, m, x, w, bias, y) }
}

#[target_feature(enable = "avx512f")]
unsafe fn dense_512(k: usize, m: usize, x: &[f32], w: &[f32], bias: &[f32], y: &mut [f32]) {
    dense::<Avx512>(k, m, x, w, bias, y)
}

#[target_feature(enable = "avx2,fma")]
unsafe fn dense_256(k: usize, m: usize, x: &[f32], w: &[f32], bias: &[f32], y: &mut [f32]) {
    dense::<Avx2>(k, m, x, w, bias, y)
}

/// Four outputs at a time, each a dot product of a row of `x` with a row
/// of `w` in two vectors of partial sums (eight chains of multiply-adds in
/// flight), the loads of `x` shared by the four. The outputs left over, and
/// an input width that is not a whole number of vector pairs, go to the
/// portable loop.
#[inline(always)]
fn dense<S: Simd>(k: usize, m: usize, x: &[f32], w: &[f32], bias: &[f32], y: &mut [f32]) {
    const R: usize = 4;
    let step = 2 * S::LANES;
    if !k.is_multiple_of(step) {
        return portable::dense_rows(k, m, x, w, bias, y, 0);
    }
    assert!(x.len() * m == y.len() * k && w.len() == m * k && bias.len() == m);
    let whole = m - m % R;
    for (xr, yr) in x.chunks_exact(k).zip(y.chunks_exact_mut(m)) {
        for o in (0..whole).step_by(R) {
            // SAFETY: the entry point enabled this width's features; rows
            // o..o+R of `w` and the `k` values of `xr` are in bounds (checked
            // above), read `step` at a time with `k` a multiple of `step`.
            unsafe {
                let mut acc = [[S::zero(); 2]; R];
                let (xp, wp) = (xr.as_ptr(), w.as_ptr().add(o * k));
                for i in (0..k).step_by(step) {
                    let xv = [S::load(xp.add(i)), S::load(xp.add(i + S::LANES))];
                    for (r, a) in acc.iter_mut().enumerate() {
                        let wr = wp.add(r * k + i);
                        a[0] = S::fmadd(xv[0], S::load(wr), a[0]);
                        a[1] = S::fmadd(xv[1], S::load(wr.add(S::LANES)), a[1]);
                    }
                }
                for (r, a) in acc.iter().enumerate() {
                    yr[o + r] = bias[o + r] + S::sum(a[0]) + S::sum(a[1]);
                }
            }
        }
    }
    if whole < m {
        portable::dense_rows(k, m, x, w, bias, y, whole);
    }
}

/// The input gradient of one sample of a stride-1, unpadded convolution
/// with AVX2 and FMA, scattered from its output gradient: `dx[oh+kh,
/// ow+kw, ci] = Σ dy[oh, ow, co] · w[kh][kw][co][ci]` over `co` and the taps
/// that reach each input pixel. Only the products of the gradient itself,
/// where the forward kernel on the zero-padded gradient also multiplies its
/// margin (half the products of the network's third convolution). `wf` is
/// flipped `[kh'][kw'][co][ci]`, as that kernel reads it. False where `cin`
/// is not a whole number of tiles (16 channels).
pub(crate) fn input_grad_scatter_avx2(g: &Geom, dy: &[f32], wf: &[f32], dx: &mut [f32]) -> bool {
    // SAFETY: the caller runs this only where `Isa::detect` found AVX2 and FMA.
    unsafe { input_grad_scatter_256(g, dy, wf, dx) }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn input_grad_scatter_256(g: &Geom, dy: &[f32], wf: &[f32], dx: &mut [f32]) -> bool {
    const NV: usize = 2;
    let (ci_n, co_n, k) = (g.cin, g.cout, g.k);
    if g.s != 1 || !ci_n.is_multiple_of(NV * Avx2::LANES) {
        return false;
    }
    let pixels = g.out_h * g.out_w;
    assert_eq!(dy.len(), pixels * co_n);
    assert_eq!(dx.len(), g.in_h * g.in_w * ci_n);
    assert_eq!(wf.len(), k * k * co_n * ci_n);
    assert!(g.in_h == g.out_h + k - 1 && g.in_w == g.out_w + k - 1);
    dx.fill(0.0);
    // Where each output pixel's taps start in `dx`.
    let base: Vec<usize> = (0..pixels)
        .map(|p| ((p / g.out_w) * g.in_w + p % g.out_w) * ci_n)
        .collect();
    macro_rules! tile {
        ($p:literal, $p0:expr, $w:expr, $off:expr) => {
            // SAFETY: pixels p0..p0 + P lie in `dy`; the taps' block of `wf`
            // and each pixel's tap in `dx` (an input pixel, the channels
            // cb..cb + 16) are inside, as the asserts above check.
            unsafe {
                scatter_tile::<Avx2, NV, $p>(
                    dy.as_ptr().add($p0 * co_n),
                    co_n,
                    $w,
                    ci_n,
                    dx.as_mut_ptr().add($off),
                    &base[$p0..$p0 + $p],
                )
            }
        };
    }
    for cb in (0..ci_n).step_by(NV * Avx2::LANES) {
        for kh in 0..k {
            for kw in 0..k {
                let tap = (k - 1 - kh) * k + (k - 1 - kw);
                // SAFETY: the tap's [co][ci] block, from channel cb.
                let w = unsafe { wf.as_ptr().add(tap * co_n * ci_n + cb) };
                let off = (kh * g.in_w + kw) * ci_n + cb;
                let mut p0 = 0;
                while p0 + 6 <= pixels {
                    tile!(6, p0, w, off);
                    p0 += 6;
                }
                match pixels - p0 {
                    0 => {}
                    1 => tile!(1, p0, w, off),
                    2 => tile!(2, p0, w, off),
                    3 => tile!(3, p0, w, off),
                    4 => tile!(4, p0, w, off),
                    _ => tile!(5, p0, w, off),
                }
            }
        }
    }
    true
}

/// `P` output pixels' gradients times one tap's weights, `NV` vectors of
/// input channels, added into each pixel's input at `dx + base[j]`.
#[inline(always)]
unsafe fn scatter_tile<S: Simd, const NV: usize, const P: usize>(
    dy: *const f32,
    cout: usize,
    w: *const f32,
    cin: usize,
    dx: *mut f32,
    base: &[usize],
) {
    let mut acc = [[S::zero(); NV]; P];
    for co in 0..cout {
        let mut wv = [S::zero(); NV];
        for (v, wv) in wv.iter_mut().enumerate() {
            *wv = S::load(w.add(co * cin + S::LANES * v));
        }
        for (j, a) in acc.iter_mut().enumerate() {
            let g = S::splat(*dy.add(j * cout + co));
            for v in 0..NV {
                a[v] = S::fmadd(g, wv[v], a[v]);
            }
        }
    }
    // a·1 + x is rounded once: the sum a + x.
    let one = S::splat(1.0);
    for (a, &b) in acc.iter().zip(base) {
        for (v, &a) in a.iter().enumerate() {
            let p = dx.add(b + S::LANES * v);
            S::store(p, S::fmadd(a, one, S::load(p)));
        }
    }
}
