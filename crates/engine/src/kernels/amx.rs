//! AMX kernels: bf16 products with fp32 accumulation on tiles (`TDPBF16PS`).
//!
//! The tile instructions have no stable intrinsics, so each is one `asm!`
//! line with its tile registers written out. A task loads the tile
//! configuration, runs its output rows and releases the tiles. Forward
//! tiles: `tmm0..3` accumulators (pixel block p, channel block c at
//! `2p + c`), `tmm4..5` input blocks (16 pixels × 32 taps, read from the
//! padded image with the pixel distance as row stride), `tmm6..7` weight
//! blocks (32 taps × 16 channels in the pairs layout `TDPBF16PS` wants).
//! The weight gradient's are in [`weight_grad`].

use std::arch::asm;
use std::sync::OnceLock;

use rayon::prelude::*;

use super::conv::Geom;

/// Taps per tile product.
const K: usize = 32;

/// Whether the CPU has AMX-BF16 and the operating system lets this process
/// use the tile data (Linux: `arch_prctl(ARCH_REQ_XCOMP_PERM,
/// XFEATURE_XTILEDATA)`, asked once).
pub(crate) fn available() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        // CPUID.(EAX=7, ECX=0):EDX bit 22 AMX-BF16, bit 24 AMX-TILE.
        // SAFETY: CPUID leaf 7 exists on every x86-64 CPU that has AVX-512,
        // which the caller checked first.
        let edx = std::arch::x86_64::__cpuid_count(7, 0).edx;
        if edx & (1 << 22) == 0 || edx & (1 << 24) == 0 {
            return false;
        }
        request_tile_permission()
    })
}

#[cfg(target_os = "linux")]
fn request_tile_permission() -> bool {
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: the arch_prctl system call (158 on x86-64) with this request
    // only changes which state components the kernel saves for this process.
    unsafe {
        asm!(
            "syscall",
            inlateout("rax") 158i64 => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack)
        );
    }
    ret == 0
}

#[cfg(not(target_os = "linux"))]
fn request_tile_permission() -> bool {
    false
}

/// The tile configuration (palette 1): accumulators and input blocks of
/// `m` rows, weight blocks of 16 pair rows, all 64 bytes wide.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl TileConfig {
    fn new(m: usize) -> Self {
        let mut c = TileConfig {
            palette: 1,
            start_row: 0,
            reserved: [0; 14],
            colsb: [0; 16],
            rows: [0; 16],
        };
        for t in 0..8 {
            c.colsb[t] = 64;
            c.rows[t] = if t >= 6 { 16 } else { m as u8 };
        }
        c
    }
}

/// Whether the AMX forward kernel has an instance for this geometry.
pub(crate) fn fits(g: &Geom) -> bool {
    g.cout.is_multiple_of(16) && g.out_w > 0
}

/// The weights `w(tap, co)` (`tap` running over `[kh][kc]`) as the kernel
/// reads them: `[kh][chunk of 32 taps][16 channels][16 tap pairs][16
/// channels][2]` in bf16, taps past `kc` zero.
pub(crate) fn pack_with(g: &Geom, w: impl Fn(usize, usize) -> f32) -> Vec<u16> {
    let (kc, cout) = (g.kc(), g.cout);
    let (nch, ncb) = (kc.div_ceil(K), cout / 16);
    let mut out = vec![0u16; g.k * nch * ncb * 512];
    for kh in 0..g.k {
        for c in 0..nch {
            for cb in 0..ncb {
                let tile = &mut out[((kh * nch + c) * ncb + cb) * 512..][..512];
                for r in 0..16 {
                    for j in 0..2 {
                        let t = c * K + 2 * r + j;
                        if t >= kc {
                            continue;
                        }
                        for n in 0..16 {
                            let v = w(kh * kc + t, cb * 16 + n);
                            tile[(r * 16 + n) * 2 + j] = super::to_bf16(v);
                        }
                    }
                }
            }
        }
    }
    out
}

macro_rules! tload {
    ($t:literal, $p:expr, $s:expr) => {
        asm!(
            concat!("tileloadd tmm", $t, ", [{p} + {s}*1]"),
            p = in(reg) $p,
            s = in(reg) $s,
            options(nostack, readonly)
        )
    };
}

macro_rules! tstore {
    ($t:literal, $p:expr, $s:expr) => {
        asm!(
            concat!("tilestored [{p} + {s}*1], tmm", $t),
            p = in(reg) $p,
            s = in(reg) $s,
            options(nostack)
        )
    };
}

macro_rules! tdp {
    ($c:literal, $a:literal, $b:literal) => {
        asm!(
            concat!("tdpbf16ps tmm", $c, ", tmm", $a, ", tmm", $b),
            options(nostack, nomem)
        )
    };
}

/// `NP` pixel blocks × `NC` channel blocks of one output row.
///
/// `a`: the first tap of each pixel block's first pixel (bytes apart by
/// `sa` from pixel to pixel, `rs` from kernel row to kernel row); `b`: the
/// first weight block of the channel block; `bstep`: bytes between the
/// weight blocks of successive chunks; `bias` at the channel block; `y`:
/// each pixel block's first output, `sy` bytes from pixel to pixel.
///
/// # Safety
/// The tile configuration must be loaded (rows of `m` ≤ 16) and every block
/// read or written must lie inside its buffer.
#[allow(clippy::too_many_arguments)]
unsafe fn block<const NP: usize, const NC: usize>(
    a: [*const u8; 2],
    sa: usize,
    rs: usize,
    k: usize,
    nch: usize,
    b: *const u8,
    bstep: usize,
    bias: *const f32,
    y: [*mut f32; 2],
    sy: usize,
) {
    // The accumulators start at the bias: every row reads the same 16 values.
    tload!(0, bias, 0usize);
    if NC == 2 {
        tload!(1, bias.add(16), 0usize);
    }
    if NP == 2 {
        tload!(2, bias, 0usize);
        if NC == 2 {
            tload!(3, bias.add(16), 0usize);
        }
    }
    for kh in 0..k {
        for c in 0..nch {
            let off = kh * rs + c * 2 * K;
            tload!(4, a[0].add(off), sa);
            if NP == 2 {
                tload!(5, a[1].add(off), sa);
            }
            let bp = b.add((kh * nch + c) * bstep);
            tload!(6, bp, 64usize);
            if NC == 2 {
                tload!(7, bp.add(1024), 64usize);
            }
            tdp!(0, 4, 6);
            if NC == 2 {
                tdp!(1, 4, 7);
            }
            if NP == 2 {
                tdp!(2, 5, 6);
                if NC == 2 {
                    tdp!(3, 5, 7);
                }
            }
        }
    }
    tstore!(0, y[0], sy);
    if NC == 2 {
        tstore!(1, y[0].add(16), sy);
    }
    if NP == 2 {
        tstore!(2, y[1], sy);
        if NC == 2 {
            tstore!(3, y[1].add(16), sy);
        }
    }
}

/// The forward convolution (see [`super::conv::forward`]) on bf16 input `x`
/// (with [`super::BF16_SLACK`] zeros after it) and weights from [`pack`].
///
/// # Panics
/// If AMX is not [`available`] or the geometry does not [`fits`].
pub(crate) fn forward(g: &Geom, x: &[u16], wb: &[u16], bias: &[f32], relu: bool, y: &mut [f32]) {
    assert!(available() && fits(g), "AMX kernel called without AMX");
    let (kc, cout) = (g.kc(), g.cout);
    let (nch, ncb) = (kc.div_ceil(K), cout / 16);
    assert_eq!(x.len(), g.n * g.in_sample() + super::BF16_SLACK);
    assert_eq!(wb.len(), g.k * nch * ncb * 512);
    assert_eq!(bias.len(), cout);
    assert_eq!(y.len(), g.n * g.out_sample());
    let m = g.out_w.min(16);
    let nblocks = g.out_w.div_ceil(m);
    let row_len = g.out_w * cout;
    let rows = g.n * g.out_h;
    let per_task = (rows / (8 * rayon::current_num_threads())).max(1);
    let (ps, rs) = (g.s * g.cin, g.in_w * g.cin);
    y.par_chunks_mut(row_len * per_task)
        .enumerate()
        .for_each(|(task, ys)| {
            let cfg = TileConfig::new(m);
            // SAFETY: AMX is available (asserted) and the configuration is
            // valid for palette 1. Reads: block b's pixels o..o+m, taps
            // kh·rs + chunk·32 .. +32 lie inside `x`, whose last read is
            // at most 31 taps past the image into the slack; weights inside
            // `wb` by the length asserted; writes inside this task's rows.
            unsafe {
                asm!("ldtilecfg [{}]", in(reg) &cfg as *const TileConfig, options(nostack, readonly));
                for (i, yrow) in ys.chunks_exact_mut(row_len).enumerate() {
                    let r = task * per_task + i;
                    let (n, oh) = (r / g.out_h, r % g.out_h);
                    let xrow = x.as_ptr().add(n * g.in_sample() + oh * g.s * rs);
                    let start = |blk: usize| (blk * m).min(g.out_w - m);
                    let yp = yrow.as_mut_ptr();
                    let nc = if ncb.is_multiple_of(2) { 2 } else { 1 };
                    for cb in (0..ncb).step_by(nc) {
                        let b = wb.as_ptr().add(cb * 512) as *const u8;
                        let bstep = ncb * 1024;
                        let bb = bias.as_ptr().add(cb * 16);
                        let mut blk = 0;
                        while blk < nblocks {
                            let o0 = start(blk);
                            let a0 = xrow.add(o0 * ps) as *const u8;
                            let y0 = yp.add(o0 * cout + cb * 16);
                            if blk + 1 < nblocks {
                                let o1 = start(blk + 1);
                                let a = [a0, xrow.add(o1 * ps) as *const u8];
                                let yy = [y0, yp.add(o1 * cout + cb * 16)];
                                if nc == 2 {
                                    block::<2, 2>(a, 2 * ps, 2 * rs, g.k, nch, b, bstep, bb, yy, 4 * cout);
                                } else {
                                    block::<2, 1>(a, 2 * ps, 2 * rs, g.k, nch, b, bstep, bb, yy, 4 * cout);
                                }
                                blk += 2;
                            } else {
                                let a = [a0, a0];
                                let yy = [y0, y0];
                                if nc == 2 {
                                    block::<1, 2>(a, 2 * ps, 2 * rs, g.k, nch, b, bstep, bb, yy, 4 * cout);
                                } else {
                                    block::<1, 1>(a, 2 * ps, 2 * rs, g.k, nch, b, bstep, bb, yy, 4 * cout);
                                }
                                blk += 1;
                            }
                        }
                    }
                    if relu {
                        yrow.iter_mut().for_each(|v| *v = v.max(0.0));
                    }
                }
                asm!("tilerelease", options(nostack, nomem));
            }
        });
}

thread_local! {
    /// [`weight_grad`]'s paired input rows, kept by each thread.
    static PAIRS: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Adds to `dw` (packed `[kh][kw][ci][co]`) the weight gradient
/// `Σ_{n,oh,ow} x[n, oh·s+kh, ow·s+kw, ci] · dy[n, oh, ow, co]` with bf16
/// operands and fp32 accumulation, where [`fits`]; `x` is the padded input
/// in bf16 as the forward kernel read it; `dy` counts as zero where `mask`
/// (the layer's output, for its ReLU) is given and not positive.
///
/// Tiles: `C[co][tap] += A[co][k] · B[k][tap]` for each kernel row `kh`,
/// `tap = kw·cin + ci`, the products running over output pixels 16 at a
/// time, taken from two output rows at once (`k = 2·q + h`: pixel `q` of
/// rows `2j` and `2j + 1`). `A` is the output gradient transposed,
/// `[row pair][pixel chunk][cb][co][q][h]`; `B` reads the input with each
/// element paired with the one `s` rows below it (`P[r][e] = (x[r][e],
/// x[r + s][e])`), so that its rows are pixels `s·cin` pairs apart and its
/// columns consecutive taps: one pass over the input, no im2col. Up to five
/// tap blocks accumulate at once, sharing each `A`. One task per sample,
/// each into its own slab, the slabs summed in sample order: reproducible
/// whatever the threads.
pub(crate) fn weight_grad(g: &Geom, x: &[u16], dy: &[f32], mask: Option<&[f32]>, dw: &mut [f32]) {
    assert!(available() && fits(g), "AMX kernel called without AMX");
    assert_eq!(x.len(), g.n * g.in_sample() + super::BF16_SLACK);
    assert_eq!(dy.len(), g.n * g.out_sample());
    assert!(mask.is_none_or(|m| m.len() == dy.len()));
    assert_eq!(dw.len(), g.k * g.kc() * g.cout);
    let (s, cin, cout, k, kc) = (g.s, g.cin, g.cout, g.k, g.kc());
    let nq = g.out_w.div_ceil(16);
    let npair = g.out_h.div_ceil(2);
    let ntb = kc.div_ceil(16);
    let ncb = cout / 16;
    let ps = s * cin;
    let row = g.in_w * cin;
    // Pairs in one row of P: every tap block of every pixel chunk, zero
    // past the image (those pixels' gradients are zero, their taps unused).
    let plen = row.max((nq * 16 - 1) * ps + ntb * 16);
    let mut partial = vec![0.0f32; g.n * dw.len()];
    partial
        .par_chunks_mut(dw.len())
        .enumerate()
        .for_each(|(n, slab)| {
            let xs = &x[n * g.in_sample()..(n + 1) * g.in_sample()];
            let dys = &dy[n * g.out_sample()..(n + 1) * g.out_sample()];
            let ms = mask.map(|m| &m[n * g.out_sample()..(n + 1) * g.out_sample()]);
            // Each thread's P is kept from call to call and overwritten
            // whole (zeroing 1.3 MB a sample had cost a few percent).
            let mut p = PAIRS.with(|b| std::mem::take(&mut *b.borrow_mut()));
            p.resize(g.in_h * plen, 0);
            for (r, pr) in p[..g.in_h * plen].chunks_exact_mut(plen).enumerate() {
                let a = &xs[r * row..(r + 1) * row];
                let (pa, tail) = pr.split_at_mut(row);
                if r + s < g.in_h {
                    let b = &xs[(r + s) * row..(r + s + 1) * row];
                    for ((d, &lo), &hi) in pa.iter_mut().zip(a).zip(b) {
                        *d = lo as u32 | (hi as u32) << 16;
                    }
                } else {
                    pa.iter_mut().zip(a).for_each(|(d, &lo)| *d = lo as u32);
                }
                tail.fill(0);
            }
            let mut at = vec![0u16; npair * nq * ncb * 512];
            for oh in 0..g.out_h {
                let (j, h) = (oh / 2, oh % 2);
                for ow in 0..g.out_w {
                    let (qc, q) = (ow / 16, ow % 16);
                    let px = (oh * g.out_w + ow) * cout;
                    let src = &dys[px..][..cout];
                    let keep = |c: usize| ms.is_none_or(|m| super::relu_passes(m[px + c]));
                    for cb in 0..ncb {
                        let tile = &mut at[((j * nq + qc) * ncb + cb) * 512..][..512];
                        for co in 0..16 {
                            let c = cb * 16 + co;
                            if keep(c) {
                                tile[co * 32 + 2 * q + h] = super::to_bf16(src[c]);
                            }
                        }
                    }
                }
            }
            let cfg = TileConfig::new(16);
            let mut tile = [0.0f32; 256];
            let bs = ps * 4;
            // SAFETY: AMX is available (asserted). A reads whole tiles of
            // `at`; B reads rows r = 2j·s + kh < in_h of `p`, pairs
            // (qc·16 + i)·ps + tb·16 .. +16 for i < 16, at most plen by its
            // definition; C is stored into `tile`.
            unsafe {
                asm!("ldtilecfg [{}]", in(reg) &cfg as *const TileConfig, options(nostack, readonly));
                for cb in 0..ncb {
                    for kh in 0..k {
                        for tb0 in (0..ntb).step_by(5) {
                            let nt = (ntb - tb0).min(5);
                            asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", "tilezero tmm4", options(nostack, nomem));
                            for j in 0..npair {
                                let prow = p.as_ptr().add((2 * j * s + kh) * plen + tb0 * 16);
                                for qc in 0..nq {
                                    let a = at.as_ptr().add(((j * nq + qc) * ncb + cb) * 512);
                                    tload!(5, a, 64usize);
                                    let b = prow.add(qc * 16 * ps);
                                    tload!(6, b, bs);
                                    tdp!(0, 5, 6);
                                    if nt > 1 {
                                        tload!(7, b.add(16), bs);
                                        tdp!(1, 5, 7);
                                    }
                                    if nt > 2 {
                                        tload!(6, b.add(32), bs);
                                        tdp!(2, 5, 6);
                                    }
                                    if nt > 3 {
                                        tload!(7, b.add(48), bs);
                                        tdp!(3, 5, 7);
                                    }
                                    if nt > 4 {
                                        tload!(6, b.add(64), bs);
                                        tdp!(4, 5, 6);
                                    }
                                }
                            }
                            for t in 0..nt {
                                let tp = tile.as_mut_ptr();
                                match t {
                                    0 => tstore!(0, tp, 64usize),
                                    1 => tstore!(1, tp, 64usize),
                                    2 => tstore!(2, tp, 64usize),
                                    3 => tstore!(3, tp, 64usize),
                                    _ => tstore!(4, tp, 64usize),
                                }
                                let t0 = (tb0 + t) * 16;
                                for tt in 0..16.min(kc - t0) {
                                    let d = &mut slab[(kh * kc + t0 + tt) * cout + cb * 16..][..16];
                                    d.iter_mut()
                                        .enumerate()
                                        .for_each(|(co, d)| *d += tile[co * 16 + tt]);
                                }
                            }
                        }
                    }
                }
                asm!("tilerelease", options(nostack, nomem));
            }
            PAIRS.with(|b| *b.borrow_mut() = p);
        });
    for p in partial.chunks_exact(dw.len()) {
        dw.iter_mut().zip(p).for_each(|(d, v)| *d += v);
    }
}
