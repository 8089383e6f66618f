//! AVX-512F microkernels. Each keeps a tile of outputs in registers: pixels ×
//! output-channel vectors for the forward pass, taps × output-channel vectors
//! for the weight gradient. Each returns `false` for a geometry it has no
//! instance for, and the caller uses the portable kernel.

use std::arch::x86_64::*;

use super::conv::Geom;
use super::portable;

/// Output-channel vectors per tile for a channel count.
fn vectors_for(cout: usize) -> Option<usize> {
    if !cout.is_multiple_of(16) {
        return None;
    }
    let v = cout / 16;
    Some(if v.is_multiple_of(4) {
        4
    } else if v.is_multiple_of(2) {
        2
    } else {
        1
    })
}

/// Pixels per forward tile for `nv` channel vectors (at most 28 accumulators
/// of the 32 registers).
fn pixels_for(nv: usize) -> usize {
    match nv {
        1 => 16,
        2 => 14,
        _ => 5,
    }
}

pub(crate) fn forward_row(
    g: &Geom,
    xrow: &[f32],
    w: &[f32],
    bias: &[f32],
    relu: bool,
    yrow: &mut [f32],
) -> bool {
    let Some(nv) = vectors_for(g.cout) else {
        return false;
    };
    let p = pixels_for(nv);
    if g.out_w < p {
        return false;
    }
    let ps = g.s * g.cin;
    let (rs, kc, cout) = (g.in_w * g.cin, g.kc(), g.cout);
    // The input row of the last tap the last tile reads must exist.
    debug_assert!(xrow.len() >= (g.k - 1) * rs + (g.out_w - 1) * ps + kc);
    macro_rules! run {
        ($nv:literal, $p:literal, $ps:literal) => {{
            for cb in (0..cout).step_by(16 * $nv) {
                let mut ow = 0;
                loop {
                    // The last tile overlaps the one before it rather than
                    // running past the row.
                    let o = ow.min(g.out_w - $p);
                    // SAFETY: AVX-512F was detected by `Isa::detect`; every
                    // address read or written lies inside `xrow`, `w`,
                    // `bias` and `yrow`, as the geometry asserts above check.
                    unsafe {
                        fwd_tile::<$nv, $p, $ps>(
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
    match (nv, p, ps) {
        (1, 16, 24) => run!(1, 16, 24),
        (1, 16, 32) => run!(1, 16, 32),
        (1, 16, 8) => run!(1, 16, 8),
        (1, 16, _) => run!(1, 16, 0),
        (2, 14, 16) => run!(2, 14, 16),
        (2, 14, 64) => run!(2, 14, 64),
        (2, 14, _) => run!(2, 14, 0),
        (4, 5, 32) => run!(4, 5, 32),
        (4, 5, _) => run!(4, 5, 0),
        _ => return false,
    }
    true
}

/// One forward tile: `P` consecutive output pixels × `NV` vectors of 16
/// output channels. `ps` is the input distance between neighbouring output
/// pixels (stride × input channels), fixed at compile time as `PS` unless
/// `PS` is 0.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn fwd_tile<const NV: usize, const P: usize, const PS: usize>(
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
    let mut acc = [[_mm512_setzero_ps(); NV]; P];
    for v in 0..NV {
        let b = _mm512_loadu_ps(bias.add(16 * v));
        for a in acc.iter_mut() {
            a[v] = b;
        }
    }
    for kh in 0..k {
        let xr = x.add(kh * rs);
        let mut wp = w.add(kh * kc * cout);
        let mut xt = xr;
        for _ in 0..kc {
            let mut wv = [_mm512_setzero_ps(); NV];
            for (v, wv) in wv.iter_mut().enumerate() {
                *wv = _mm512_loadu_ps(wp.add(16 * v));
            }
            for (j, a) in acc.iter_mut().enumerate() {
                let xb = _mm512_set1_ps(*xt.add(j * ps));
                for v in 0..NV {
                    a[v] = _mm512_fmadd_ps(xb, wv[v], a[v]);
                }
            }
            wp = wp.add(cout);
            xt = xt.add(1);
        }
    }
    let zero = _mm512_setzero_ps();
    for (j, a) in acc.iter().enumerate() {
        for (v, &a) in a.iter().enumerate() {
            let a = if relu { _mm512_max_ps(a, zero) } else { a };
            _mm512_storeu_ps(y.add(j * cout + 16 * v), a);
        }
    }
}

/// Taps per weight-gradient tile for `nv` channel vectors and `kc` taps per
/// kernel row: a divisor of `kc` where one is large enough, so that no edge
/// is left.
fn taps_for(nv: usize, kc: usize) -> usize {
    let choices: &[usize] = match nv {
        1 => &[24, 16, 12, 8],
        2 => &[12, 10, 8],
        _ => &[6, 5, 4],
    };
    choices
        .iter()
        .copied()
        .find(|&t| kc.is_multiple_of(t))
        .unwrap_or(choices[0])
}

pub(crate) fn weight_grad_row(
    g: &Geom,
    xs: &[f32],
    dys: &[f32],
    kh: usize,
    dw_kh: &mut [f32],
) -> bool {
    let Some(nv) = vectors_for(g.cout) else {
        return false;
    };
    let kc = g.kc();
    let tt = taps_for(nv, kc);
    let (rs, cout) = (g.in_w * g.cin, g.cout);
    debug_assert!(xs.len() >= ((g.out_h - 1) * g.s + kh) * rs + (g.out_w - 1) * g.s * g.cin + kc);
    let full = kc / tt * tt;
    macro_rules! run {
        ($nv:literal, $tt:literal) => {{
            for cb in (0..cout).step_by(16 * $nv) {
                for t0 in (0..full).step_by($tt) {
                    // SAFETY: AVX-512F was detected; reads stay inside the
                    // sample's input and output gradient, writes inside
                    // `dw_kh` (taps t0..t0+TT, channels cb..cb+16·NV).
                    unsafe {
                        wgrad_tile::<$nv, $tt>(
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
    match (nv, tt) {
        (1, 24) => run!(1, 24),
        (1, 16) => run!(1, 16),
        (1, 12) => run!(1, 12),
        (1, 8) => run!(1, 8),
        (2, 12) => run!(2, 12),
        (2, 10) => run!(2, 10),
        (2, 8) => run!(2, 8),
        (4, 6) => run!(4, 6),
        (4, 5) => run!(4, 5),
        (4, 4) => run!(4, 4),
        _ => return false,
    }
    if full < kc {
        portable::weight_grad_row(g, xs, dys, kh, dw_kh, full, kc);
    }
    true
}

/// One weight-gradient tile: `TT` consecutive taps × `NV` vectors of 16
/// output channels, summed over every output pixel of one sample.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn wgrad_tile<const NV: usize, const TT: usize>(
    x: *const f32,
    row_step: usize,
    px_step: usize,
    out_h: usize,
    out_w: usize,
    dy: *const f32,
    cout: usize,
    dw: *mut f32,
) {
    let mut acc = [[_mm512_setzero_ps(); NV]; TT];
    for (j, a) in acc.iter_mut().enumerate() {
        for (v, a) in a.iter_mut().enumerate() {
            *a = _mm512_loadu_ps(dw.add(j * cout + 16 * v));
        }
    }
    let mut xr = x;
    let mut dp = dy;
    for _ in 0..out_h {
        let mut xp = xr;
        for _ in 0..out_w {
            let mut d = [_mm512_setzero_ps(); NV];
            for (v, d) in d.iter_mut().enumerate() {
                *d = _mm512_loadu_ps(dp.add(16 * v));
            }
            for (j, a) in acc.iter_mut().enumerate() {
                let xb = _mm512_set1_ps(*xp.add(j));
                for v in 0..NV {
                    a[v] = _mm512_fmadd_ps(xb, d[v], a[v]);
                }
            }
            xp = xp.add(px_step);
            dp = dp.add(cout);
        }
        xr = xr.add(row_step);
    }
    for (j, a) in acc.iter().enumerate() {
        for (v, &a) in a.iter().enumerate() {
            _mm512_storeu_ps(dw.add(j * cout + 16 * v), a);
        }
    }
}
