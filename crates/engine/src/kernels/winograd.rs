//! Winograd's minimal filtering F(4×4, 3×3) (Lavin and Gray, 2016) for a
//! convolution whose kernel splits into 3×3 pieces: three strides wide
//! (the network's first, 9×9 at stride 3 on eight frames), or five or six
//! taps at stride 1 (its second, 5×5 on 16 channels).
//!
//! Split by the phase of each tap within a stride (`kh = s·a + p`,
//! `kw = s·b + q`), a kernel three strides wide is a 3×3, stride-1
//! convolution with `s²·cin` input channels over the `s²` subsampled
//! images. A 5×5 or 6×6 kernel at stride 1, padded to 6×6 with zeros,
//! splits the same way into four pieces three taps apart (`kh = a + 3p`):
//! a 3×3 convolution over four shifted copies of the image, which the
//! transforms read in place (a 5×5 kernel's zero sixth tap reads one
//! column and row past the image: those come from a copy with a zero
//! margin). Winograd's form computes each 4×4 block of outputs (a tile)
//! from a 6×6 block of those images with 36 products for each pair of
//! input and output channel instead of 144: four times fewer multiply-adds
//! for the first convolution, 2.8 times fewer than the 5×5 kernel's 400 a
//! tile for the second. The transforms are sums with small integer weights
//! (the weights' with fractions); what is left is 36 small matrix products
//! per block of tiles, vectorised over output channels like the direct
//! kernels. The weight gradient runs the same transforms the other way
//! round; the input gradient at stride 1 is the forward on the padded
//! output gradient with flipped weights, as for the direct kernels.
//!
//! Its sums are rounded in another order than the direct kernels', and the
//! transforms scale values up to 100 times before the products bring them
//! back, so its results differ from theirs by more than the last bit: by
//! up to about 1e-5 of the outputs' scale (the tests hold them within 1e-5
//! of Σ|x·w|); for a given instruction set they do not depend on the
//! threads.
//!
//! Names: a tile's row is `ty`, its column `tx`; `ξ = 6i + j` is one of the
//! 36 positions of a transformed block; `p` and `q` a piece's row and
//! column (`np` of each, see [`split`]); `k = (p·np + q)·cin + c` one of
//! the `np²·cin` channels of the pieces' images.

use std::cell::RefCell;

use rayon::prelude::*;

use super::conv::Geom;
use super::Isa;

/// Outputs along a tile's side.
const T: usize = 4;
/// A block's side.
const B: usize = T + 2;
/// Positions of a transformed block.
const XI: usize = B * B;
/// The weight gradient's tasks (see [`weight_grad`]).
/// A fixed number, so that the sums' order depends on the batch alone; it
/// caps the weight gradient at 8 threads a convolution (with two streams
/// side by side, 16), enough for the laptops' CPUs this form runs on.
const GRAD_TASKS: usize = 8;

/// Whether a convolution of this geometry can run here: a kernel of three
/// strides, or one of five or six taps at stride 1, and output rows and
/// columns in whole tiles.
pub(crate) fn fits(g: &Geom) -> bool {
    g.s >= 1
        && (g.k == 3 * g.s || (g.s == 1 && (g.k == 5 || g.k == 6)))
        && g.out_h >= T
        && g.out_w >= T
        && g.out_h.is_multiple_of(T)
        && g.out_w.is_multiple_of(T)
}

/// How the kernel splits into 3×3 pieces along each axis: `(np, d)`, `np`
/// pieces, tap `a` of piece `p` being the kernel's tap `s·a + d·p` (zero
/// past the kernel's end). Three strides wide, the pieces are the phases
/// within a stride (`np = s`, `d = 1`); at stride 1, a kernel of five or
/// six taps is two pieces three taps apart (`np = 2`, `d = 3`).
fn split(g: &Geom) -> (usize, usize) {
    if g.k == 3 * g.s {
        (g.s, 1)
    } else {
        (2, 3)
    }
}

/// Channels of the pieces' images (`np²·cin`).
fn channels(g: &Geom) -> usize {
    let (np, _) = split(g);
    np * np * g.cin
}

/// The image columns (and rows) past the input's that the last tile's
/// blocks read: one for a 5×5 kernel, whose sixth tap is a zero; none
/// otherwise. [`forward`] and [`weight_grad`] read such an input from a
/// copy with that many zero columns and rows added.
fn margin(g: &Geom) -> usize {
    let (np, d) = split(g);
    (g.s * (g.out_w + 1) + d * (np - 1) + 1)
        .saturating_sub(g.in_w)
        .max((g.s * (g.out_h + 1) + d * (np - 1) + 1).saturating_sub(g.in_h))
}

/// Floats of the transformed weights ([`pack`]).
pub(crate) fn packed_len(g: &Geom) -> usize {
    XI * channels(g) * g.cout
}

/// G r of three weights along one axis.
fn g3(r: [f32; 3]) -> [f32; B] {
    let (a, b, c) = (r[0], r[1], r[2]);
    [
        a / 4.0,
        -(a + b + c) / 6.0,
        -(a - b + c) / 6.0,
        a / 24.0 + b / 12.0 + c / 6.0,
        a / 24.0 - b / 12.0 + c / 6.0,
        c,
    ]
}

/// Gᵀ r of six values along one axis (the weight gradient's way back).
fn gt6(d: [f32; B]) -> [f32; 3] {
    [
        d[0] / 4.0 - (d[1] + d[2]) / 6.0 + (d[3] + d[4]) / 24.0,
        (d[2] - d[1]) / 6.0 + (d[3] - d[4]) / 12.0,
        (d[3] + d[4] - d[1] - d[2]) / 6.0 + d[5],
    ]
}

/// The weights (packed `[kh][kw][ci][co]`, as the direct forward kernel
/// reads them) transformed, `G g Gᵀ` for each pair of channels, as
/// `u[ξ][k][co]`.
pub(crate) fn pack(g: &Geom, w: &[f32]) -> Vec<f32> {
    assert!(fits(g));
    assert_eq!(w.len(), g.k * g.kc() * g.cout);
    let (s, cin, cout, kk) = (g.s, g.cin, g.cout, channels(g));
    let (np, d) = split(g);
    let mut u = vec![0.0; packed_len(g)];
    for p in 0..np {
        for q in 0..np {
            for c in 0..cin {
                let k = (p * np + q) * cin + c;
                for co in 0..cout {
                    let at = |a: usize, b: usize| {
                        let (kh, kw) = (s * a + d * p, s * b + d * q);
                        if kh < g.k && kw < g.k {
                            w[((kh * g.k + kw) * cin + c) * cout + co]
                        } else {
                            0.0
                        }
                    };
                    // G g, then (G g) Gᵀ.
                    let cols: [[f32; B]; 3] =
                        std::array::from_fn(|b| g3([at(0, b), at(1, b), at(2, b)]));
                    for i in 0..B {
                        let row = g3([cols[0][i], cols[1][i], cols[2][i]]);
                        for (j, &v) in row.iter().enumerate() {
                            u[((i * B + j) * kk + k) * cout + co] = v;
                        }
                    }
                }
            }
        }
    }
    u
}

/// Each thread's buffers for one block of tiles: one row piece's columns
/// transformed (`col`), the blocks transformed (`v[t][ξ][k]`: every piece's
/// channels in the forward, one row piece's in the gradient), and the
/// products or the output gradient's transform (`m[t][ξ][co]`).
#[derive(Default)]
struct Scratch {
    col: Vec<f32>,
    v: Vec<f32>,
    m: Vec<f32>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// `y = bias + conv(x, w)` (ReLU if asked), as [`super::conv::forward`],
/// from the weights as [`pack`] made them.
pub(crate) fn forward(
    isa: Isa,
    g: &Geom,
    x: &[f32],
    u: &[f32],
    bias: &[f32],
    relu: bool,
    y: &mut [f32],
) {
    assert!(fits(g) && isa.supported());
    assert_eq!(x.len(), g.n * g.in_sample());
    let wide = with_margin(g, x);
    let (g, x) = wide.as_ref().map_or((g, x), |(h, v)| (h, &v[..]));
    assert_eq!(y.len(), g.n * g.out_sample());
    assert_eq!(u.len(), packed_len(g));
    assert_eq!(bias.len(), g.cout);
    let rows = g.out_h / T;
    y.par_chunks_mut(T * g.out_w * g.cout)
        .enumerate()
        .for_each(|(r, yr)| {
            let (n, ty) = (r / rows, r % rows);
            let xs = &x[n * g.in_sample()..(n + 1) * g.in_sample()];
            SCRATCH.with(|s| {
                let s = &mut *s.borrow_mut();
                forward_tile_row(isa, g, xs, ty, u, bias, relu, yr, s);
            });
        });
}

/// `x` with [`margin`] zero columns and rows after each sample's, and its
/// geometry (the same outputs); `None` where the margin is zero.
fn with_margin(g: &Geom, x: &[f32]) -> Option<(Geom, Vec<f32>)> {
    let m = margin(g);
    if m == 0 {
        return None;
    }
    let mut h = *g;
    (h.in_h, h.in_w) = (g.in_h + m, g.in_w + m);
    let (row, wide_row) = (g.in_w * g.cin, h.in_w * g.cin);
    let mut v = vec![0.0; g.n * h.in_sample()];
    v.par_chunks_mut(h.in_sample())
        .zip(x.par_chunks(g.in_sample()))
        .for_each(|(o, xs)| {
            for (o, r) in o.chunks_exact_mut(wide_row).zip(xs.chunks_exact(row)) {
                o[..row].copy_from_slice(r);
            }
        });
    Some((h, v))
}

/// Adds to `dw` (packed `[kh][kw][ci][co]`) the weight gradient, as
/// [`super::conv::weight_grad`] does.
pub(crate) fn weight_grad(isa: Isa, g: &Geom, x: &[f32], dy: &[f32], dw: &mut [f32]) {
    assert!(fits(g) && isa.supported());
    assert_eq!(x.len(), g.n * g.in_sample());
    assert_eq!(dy.len(), g.n * g.out_sample());
    assert_eq!(dw.len(), g.k * g.kc() * g.cout);
    if g.n == 0 {
        return;
    }
    let wide = with_margin(g, x);
    let (g, x) = wide.as_ref().map_or((g, x), |(h, v)| (h, &v[..]));
    // At most `GRAD_TASKS` tasks, each over consecutive (sample, tile row)
    // pairs into its own transformed gradient, summed in order afterwards:
    // the result does not depend on how many threads ran them, and the
    // partial sums stay small (one for each half of a sample's tile rows
    // meant 15 MB zeroed and summed a call for the second convolution at
    // batch 25).
    let rows = g.out_h / T;
    let units = g.n * rows;
    let tasks = units.min(GRAD_TASKS);
    let per = packed_len(g);
    let mut partial = vec![0.0f32; tasks * per];
    partial
        .par_chunks_mut(per)
        .enumerate()
        .for_each(|(task, du)| {
            SCRATCH.with(|s| {
                let s = &mut *s.borrow_mut();
                for unit in task * units / tasks..(task + 1) * units / tasks {
                    let (n, ty) = (unit / rows, unit % rows);
                    let xs = &x[n * g.in_sample()..(n + 1) * g.in_sample()];
                    let dys = &dy[n * g.out_sample()..(n + 1) * g.out_sample()];
                    weight_grad_tile_row(isa, g, xs, dys, ty, du, s);
                }
            });
        });
    let (du, rest) = partial.split_at_mut(per);
    for p in rest.chunks_exact(per) {
        du.iter_mut().zip(p).for_each(|(d, v)| *d += v);
    }
    untransform_grad(g, du, dw);
}

/// `dw += Gᵀ du G` for each pair of channels, back in `[kh][kw][ci][co]`.
// The column index reads one value of each row: no iterator is simpler.
#[allow(clippy::needless_range_loop)]
fn untransform_grad(g: &Geom, du: &[f32], dw: &mut [f32]) {
    let (s, cin, cout, kk) = (g.s, g.cin, g.cout, channels(g));
    let (np, d) = split(g);
    for p in 0..np {
        for q in 0..np {
            for c in 0..cin {
                let k = (p * np + q) * cin + c;
                for co in 0..cout {
                    let at = |i: usize, j: usize| du[((i * B + j) * kk + k) * cout + co];
                    let rows: [[f32; 3]; B] =
                        std::array::from_fn(|i| gt6(std::array::from_fn(|j| at(i, j))));
                    for b in 0..3 {
                        let col = gt6(std::array::from_fn(|i| rows[i][b]));
                        for (a, &v) in col.iter().enumerate() {
                            let (kh, kw) = (s * a + d * p, s * b + d * q);
                            if kh < g.k && kw < g.k {
                                dw[((kh * g.k + kw) * cin + c) * cout + co] += v;
                            }
                        }
                    }
                }
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn forward_tile_row(
    isa: Isa,
    g: &Geom,
    xs: &[f32],
    ty: usize,
    u: &[f32],
    bias: &[f32],
    relu: bool,
    yr: &mut [f32],
    s: &mut Scratch,
) {
    #[cfg(target_arch = "x86_64")]
    match isa {
        // SAFETY: `Isa::detect` (or the caller's choice, which the tests
        // make only where `supported`) found these instructions.
        Isa::Amx | Isa::Avx512 => {
            return unsafe { x86::forward_512(g, xs, ty, u, bias, relu, yr, s) }
        }
        Isa::Avx2 => return unsafe { x86::forward_256(g, xs, ty, u, bias, relu, yr, s) },
        Isa::Portable => {}
    }
    let _ = isa;
    forward_in::<Plain>(g, xs, ty, u, bias, relu, yr, s);
}

fn weight_grad_tile_row(
    isa: Isa,
    g: &Geom,
    xs: &[f32],
    dys: &[f32],
    ty: usize,
    du: &mut [f32],
    s: &mut Scratch,
) {
    #[cfg(target_arch = "x86_64")]
    match isa {
        // SAFETY: as in `forward_tile_row`.
        Isa::Amx | Isa::Avx512 => return unsafe { x86::weight_grad_512(g, xs, dys, ty, du, s) },
        Isa::Avx2 => return unsafe { x86::weight_grad_256(g, xs, dys, ty, du, s) },
        Isa::Portable => {}
    }
    let _ = isa;
    weight_grad_in::<Plain>(g, xs, dys, ty, du, s);
}

/// The small matrix products of one position ξ over a block of tiles.
trait Products {
    /// Tiles a block for `cout` output channels.
    fn block(cout: usize) -> usize;
    /// `m[t·ms + co] = Σ_k v[t·vs + k] · u[k·cout + co]` for `tiles` tiles.
    #[allow(clippy::too_many_arguments)]
    fn forward(
        v: &[f32],
        vs: usize,
        tiles: usize,
        kk: usize,
        u: &[f32],
        cout: usize,
        m: &mut [f32],
        ms: usize,
    );
    /// `du[k·cout + co] += Σ_t v[t·vs + k] · dm[t·ms + co]`.
    #[allow(clippy::too_many_arguments)]
    fn gradient(
        v: &[f32],
        vs: usize,
        tiles: usize,
        kk: usize,
        dm: &[f32],
        ms: usize,
        cout: usize,
        du: &mut [f32],
    );
}

/// Plain loops, vectorised over output channels as the compiler can.
struct Plain;

impl Plain {
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn gradient_taps(
        v: &[f32],
        vs: usize,
        tiles: usize,
        taps: std::ops::Range<usize>,
        dm: &[f32],
        ms: usize,
        cout: usize,
        du: &mut [f32],
    ) {
        for t in 0..tiles {
            let d = &dm[t * ms..t * ms + cout];
            for k in taps.clone() {
                let x = v[t * vs + k];
                let acc = &mut du[k * cout..(k + 1) * cout];
                acc.iter_mut().zip(d).for_each(|(a, &d)| *a += x * d);
            }
        }
    }
}

impl Products for Plain {
    fn block(_: usize) -> usize {
        4
    }

    #[inline(always)]
    fn forward(
        v: &[f32],
        vs: usize,
        tiles: usize,
        kk: usize,
        u: &[f32],
        cout: usize,
        m: &mut [f32],
        ms: usize,
    ) {
        for t in 0..tiles {
            let acc = &mut m[t * ms..t * ms + cout];
            acc.fill(0.0);
            for k in 0..kk {
                let x = v[t * vs + k];
                let w = &u[k * cout..(k + 1) * cout];
                acc.iter_mut().zip(w).for_each(|(a, &w)| *a += x * w);
            }
        }
    }

    #[inline(always)]
    fn gradient(
        v: &[f32],
        vs: usize,
        tiles: usize,
        kk: usize,
        dm: &[f32],
        ms: usize,
        cout: usize,
        du: &mut [f32],
    ) {
        Plain::gradient_taps(v, vs, tiles, 0..kk, dm, ms, cout, du);
    }
}

/// `W` consecutive channels, one vector of the transforms (8: one AVX2
/// register; 1 where the channel count is not a multiple of 8).
type Lanes<const W: usize> = [f32; W];

/// `a·x + b·y`, lane by lane (the transforms' one operation; `a` and `b`
/// are small integers, so their products are exact).
#[inline(always)]
fn lin<const W: usize>(a: f32, x: Lanes<W>, b: f32, y: Lanes<W>) -> Lanes<W> {
    let mut r = [0.0; W];
    for i in 0..W {
        r[i] = a * x[i] + b * y[i];
    }
    r
}

#[inline(always)]
fn add<const W: usize>(x: Lanes<W>, y: Lanes<W>) -> Lanes<W> {
    lin(1.0, x, 1.0, y)
}

#[inline(always)]
fn sub<const W: usize>(x: Lanes<W>, y: Lanes<W>) -> Lanes<W> {
    lin(1.0, x, -1.0, y)
}

/// `W` values at `p`.
///
/// # Safety
/// `p..p + W` must be readable.
#[inline(always)]
unsafe fn load<const W: usize>(p: *const f32) -> Lanes<W> {
    std::ptr::read_unaligned(p as *const Lanes<W>)
}

/// # Safety
/// `p..p + W` must be writable.
#[inline(always)]
unsafe fn store<const W: usize>(p: *mut f32, v: Lanes<W>) {
    std::ptr::write_unaligned(p as *mut Lanes<W>, v)
}

/// Bᵀ r of six values along one axis.
#[inline(always)]
fn bt<const W: usize>(r: [Lanes<W>; B]) -> [Lanes<W>; B] {
    let a = lin(1.0, r[4], -4.0, r[2]);
    let b = lin(1.0, r[3], -4.0, r[1]);
    let c = sub(r[4], r[2]);
    let d = lin(2.0, r[3], -2.0, r[1]);
    [
        add(c, lin(4.0, r[0], -4.0, r[2])),
        add(a, b),
        sub(a, b),
        add(c, d),
        sub(c, d),
        add(sub(r[5], r[3]), lin(4.0, r[1], -4.0, r[3])),
    ]
}

/// Aᵀ m of six values along one axis.
#[inline(always)]
fn at<const W: usize>(m: [Lanes<W>; B]) -> [Lanes<W>; T] {
    let (s12, d12) = (add(m[1], m[2]), sub(m[1], m[2]));
    let (s34, d34) = (add(m[3], m[4]), sub(m[3], m[4]));
    [
        add(add(m[0], s12), s34),
        lin(1.0, d12, 2.0, d34),
        lin(1.0, s12, 4.0, s34),
        add(lin(1.0, d12, 8.0, d34), m[5]),
    ]
}

/// A y of four values along one axis (the output gradient's transform).
#[inline(always)]
fn a6<const W: usize>(y: [Lanes<W>; T]) -> [Lanes<W>; B] {
    let (s02, s13) = (add(y[0], y[2]), add(y[1], y[3]));
    let (q02, q13) = (lin(1.0, y[0], 4.0, y[2]), lin(2.0, y[1], 8.0, y[3]));
    [
        y[0],
        add(s02, s13),
        sub(s02, s13),
        add(q02, q13),
        sub(q02, q13),
        y[3],
    ]
}

/// For tiles `tx0..tx0 + nb` of tile row `ty` and row piece `p`: Bᵀ d B
/// of each tile's blocks of the `np` images of that row piece, as
/// `v[(t·36 + ξ)·vk + q·cin + c]` (`vk`: `np·cin` for this piece's
/// channels alone, or all `np²·cin`, the caller offsetting `v` by the
/// piece's). Bᵀ along the columns first, over the image columns the tiles
/// read (neighbouring tiles share some), into `col[a][x][c]`; then along
/// each block's rows. `W` channels at a time; `S` and `C`, the stride and
/// channels of a phase split where known at compile time (0: not), make
/// every offset a constant.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn phase_tiles<const W: usize, const S: usize, const C: usize>(
    g: &Geom,
    xs: &[f32],
    ty: usize,
    p: usize,
    tx0: usize,
    nb: usize,
    vk: usize,
    col: &mut Vec<f32>,
    v: &mut [f32],
) {
    let s = if S == 0 { g.s } else { S };
    let (np, d) = if S == 0 { split(g) } else { (S, 1) };
    let cin = if C == 0 { g.cin } else { C };
    assert!((S == 0 || S == g.s) && (C == 0 || C == g.cin) && cin.is_multiple_of(W));
    let (kp, rs) = (np * cin, g.in_w * cin);
    // Image columns the tiles read, from T·s·tx0.
    let width = s * (T * nb + 1) + d * (np - 1) + 1;
    assert!(p < np && tx0 + nb <= g.out_w / T && margin(g) == 0);
    // The last row any block of the tile row reads.
    assert!(xs.len() >= (s * (T * ty + B - 1) + d * (np - 1) + 1) * rs);
    assert!(vk >= kp && v.len() >= (nb * XI - 1) * vk + kp);
    col.resize(B * width * cin, 0.0);
    let (x, cp, v) = (xs.as_ptr(), col.as_mut_ptr(), v.as_mut_ptr());
    // SAFETY: rows T·s·ty + d·p + s·a (a < B) and columns T·s·tx0 + x
    // (x < width) lie inside the sample; `col` holds B rows of `width`
    // pixels; tile t's writes stay inside its XI·vk values of `v` (asserts
    // above).
    unsafe {
        let x0 = x.add((T * s * ty + d * p) * rs + T * s * tx0 * cin);
        for i in (0..width * cin).step_by(W) {
            let t = bt::<W>(std::array::from_fn(|a| load(x0.add(a * s * rs + i))));
            for (a, &t) in t.iter().enumerate() {
                store(cp.add(a * width * cin + i), t);
            }
        }
        for t in 0..nb {
            for q in 0..np {
                for c in (0..cin).step_by(W) {
                    let c0 = cp.add((T * s * t + d * q) * cin + c);
                    let o = v.add(t * XI * vk + q * cin + c);
                    for i in 0..B {
                        let r = c0.add(i * width * cin);
                        let row = bt::<W>(std::array::from_fn(|b| load(r.add(b * s * cin))));
                        for (j, &val) in row.iter().enumerate() {
                            store(o.add((i * B + j) * vk), val);
                        }
                    }
                }
            }
        }
    }
}

/// Asks for the image rows that tile row `ty + 1` reads and `ty` did not
/// (into the second-level cache), while `ty` computes: the rows come from
/// memory, and the products hide the wait.
#[inline(always)]
fn prefetch_next_rows(g: &Geom, xs: &[f32], ty: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        let (rs, (np, d)) = (g.in_w * g.cin, split(g));
        // Past the last row that `ty` reads, the `T·s` more that `ty + 1` does.
        let from = (g.s * (T * ty + B - 1) + d * (np - 1) + 1) * rs;
        let to = (from + T * g.s * rs).min(xs.len());
        for i in (from..to).step_by(16) {
            // SAFETY: a prefetch does not fault, and `i` is inside `xs`.
            unsafe {
                std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T1 }>(
                    xs.as_ptr().add(i) as *const i8,
                )
            };
        }
    }
    let _ = (g, xs, ty);
}

/// [`phase_tiles`], with the network's first convolution's stride and
/// channels as constants where they are its.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn phase_tiles_for(
    g: &Geom,
    xs: &[f32],
    ty: usize,
    p: usize,
    tx0: usize,
    nb: usize,
    vk: usize,
    col: &mut Vec<f32>,
    v: &mut [f32],
) {
    match (g.s, g.cin) {
        (3, 8) => phase_tiles::<8, 3, 8>(g, xs, ty, p, tx0, nb, vk, col, v),
        (_, c) if c.is_multiple_of(8) => phase_tiles::<8, 0, 0>(g, xs, ty, p, tx0, nb, vk, col, v),
        _ => phase_tiles::<1, 0, 0>(g, xs, ty, p, tx0, nb, vk, col, v),
    }
}

/// How many of the `left` tiles go in the next block of at most `block`:
/// the last tiles go in two blocks of about the same size rather than a
/// whole one and a few (7 by 6: 4 + 3, not 6 + 1), so that every block
/// keeps enough sums in flight.
fn next_block(left: usize, block: usize) -> usize {
    if left > block && left < block + block / 2 {
        left.div_ceil(2)
    } else {
        left.min(block)
    }
}

/// Aᵀ m A of the products of tiles `tx0..tx0 + nb` (`m[t][ξ][co]`), plus
/// the bias (and the ReLU), into the tile row's output rows `yr`, `W`
/// channels at a time.
#[inline(always)]
// The row index reads one value of each column: no iterator is simpler.
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
fn output_tiles<const W: usize>(
    g: &Geom,
    m: &[f32],
    tx0: usize,
    nb: usize,
    bias: &[f32],
    relu: bool,
    yr: &mut [f32],
) {
    let (cout, ow) = (g.cout, g.out_w * g.cout);
    assert!(cout.is_multiple_of(W) && m.len() >= nb * XI * cout && bias.len() >= cout);
    assert!(tx0 + nb <= g.out_w / T && yr.len() >= T * ow);
    let (mp, y) = (m.as_ptr(), yr.as_mut_ptr());
    for t in 0..nb {
        let tx = tx0 + t;
        for co in (0..cout).step_by(W) {
            // SAFETY: reads inside block tile t's XI·cout products and the
            // bias, writes inside the tile row's output (asserts above).
            unsafe {
                let e = mp.add(t * XI * cout + co);
                // Aᵀ along each column, then along each row.
                let mut cols = [[[0.0; W]; T]; B];
                for (j, c) in cols.iter_mut().enumerate() {
                    *c = at::<W>(std::array::from_fn(|i| load(e.add((i * B + j) * cout))));
                }
                let b: Lanes<W> = load(bias.as_ptr().add(co));
                for r in 0..T {
                    let row = at::<W>(std::array::from_fn(|j| cols[j][r]));
                    for (c, &v) in row.iter().enumerate() {
                        let v = add(b, v);
                        let v = if relu { v.map(|x| x.max(0.0)) } else { v };
                        store(y.add(r * ow + (T * tx + c) * cout + co), v);
                    }
                }
            }
        }
    }
}

/// `m[t][ξ][co]`: A dY Aᵀ of the 4×4 output gradient of tiles
/// `tx0..tx0 + nb` (the tile row's gradient rows `dr`), `W` channels at a
/// time.
#[inline(always)]
// As in `output_tiles`.
#[allow(clippy::needless_range_loop)]
fn grad_tiles<const W: usize>(g: &Geom, dr: &[f32], tx0: usize, nb: usize, m: &mut [f32]) {
    let (cout, ow) = (g.cout, g.out_w * g.cout);
    assert!(cout.is_multiple_of(W) && m.len() >= nb * XI * cout);
    assert!(tx0 + nb <= g.out_w / T && dr.len() >= T * ow);
    let (d, mp) = (dr.as_ptr(), m.as_mut_ptr());
    for t in 0..nb {
        let tx = tx0 + t;
        for co in (0..cout).step_by(W) {
            // SAFETY: reads inside the tile row's gradient, writes inside
            // block tile t's XI·cout values (asserts above).
            unsafe {
                let d0 = d.add(T * tx * cout + co);
                let mut cols = [[[0.0; W]; B]; T];
                for (b, c) in cols.iter_mut().enumerate() {
                    *c = a6::<W>(std::array::from_fn(|a| load(d0.add(a * ow + b * cout))));
                }
                let e = mp.add(t * XI * cout + co);
                for i in 0..B {
                    let row = a6::<W>(std::array::from_fn(|b| cols[b][i]));
                    for (j, &val) in row.iter().enumerate() {
                        store(e.add((i * B + j) * cout), val);
                    }
                }
            }
        }
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn forward_in<P: Products>(
    g: &Geom,
    xs: &[f32],
    ty: usize,
    u: &[f32],
    bias: &[f32],
    relu: bool,
    yr: &mut [f32],
    s: &mut Scratch,
) {
    let (kk, cout, tiles) = (channels(g), g.cout, g.out_w / T);
    let (np, _) = split(g);
    let kp = np * g.cin;
    // Tiles a block: the products' register tile. Every piece's transformed
    // input of a block is made first, so that each position's product
    // sums over all `kk` channels in registers, its weights read once a
    // block in order (about 20 % faster for the first convolution than a
    // piece at a time, whose sums went back to memory between pieces).
    let block = P::block(cout).min(tiles);
    s.v.resize(block * XI * kk, 0.0);
    s.m.resize(block * XI * cout, 0.0);
    prefetch_next_rows(g, xs, ty);
    let mut tx0 = 0;
    while tx0 < tiles {
        let nb = next_block(tiles - tx0, block);
        for p in 0..np {
            phase_tiles_for(g, xs, ty, p, tx0, nb, kk, &mut s.col, &mut s.v[p * kp..]);
        }
        for xi in 0..XI {
            let w = xi * kk * cout;
            P::forward(
                &s.v[xi * kk..],
                XI * kk,
                nb,
                kk,
                &u[w..w + kk * cout],
                cout,
                &mut s.m[xi * cout..],
                XI * cout,
            );
        }
        if cout.is_multiple_of(8) {
            output_tiles::<8>(g, &s.m, tx0, nb, bias, relu, yr);
        } else {
            output_tiles::<1>(g, &s.m, tx0, nb, bias, relu, yr);
        }
        tx0 += nb;
    }
}

#[inline(always)]
fn weight_grad_in<P: Products>(
    g: &Geom,
    xs: &[f32],
    dys: &[f32],
    ty: usize,
    du: &mut [f32],
    s: &mut Scratch,
) {
    let (kk, cout, tiles) = (channels(g), g.cout, g.out_w / T);
    let (np, _) = split(g);
    let kp = np * g.cin;
    // The whole tile row at once: each product sums over as many tiles as
    // it can before its accumulators go back to memory.
    s.v.resize(tiles * XI * kp, 0.0);
    s.m.resize(tiles * XI * cout, 0.0);
    prefetch_next_rows(g, xs, ty);
    let ow = g.out_w * cout;
    let dr = &dys[T * ty * ow..(T * ty + T) * ow];
    if cout.is_multiple_of(8) {
        grad_tiles::<8>(g, dr, 0, tiles, &mut s.m);
    } else {
        grad_tiles::<1>(g, dr, 0, tiles, &mut s.m);
    }
    for p in 0..np {
        phase_tiles_for(g, xs, ty, p, 0, tiles, kp, &mut s.col, &mut s.v);
        for xi in 0..XI {
            let w = (xi * kk + p * kp) * cout;
            P::gradient(
                &s.v[xi * kp..],
                XI * kp,
                tiles,
                kp,
                &s.m[xi * cout..],
                XI * cout,
                cout,
                &mut du[w..w + kp * cout],
            );
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::marker::PhantomData;

    use super::super::x86::{tap_tiles, taps_for, vectors_for, Avx2, Avx512, Simd};
    use super::{forward_in, next_block, weight_grad_in, Geom, Plain, Products, Scratch};

    /// Tiles of the forward products' register tile for `nv` vectors.
    fn forward_tiles<S: Simd>(nv: usize) -> usize {
        match (S::LANES, nv) {
            (_, 4) => 5,
            (8, 2) => 6,
            _ => 8,
        }
    }

    /// The products in registers: a block of tiles × output-channel vectors
    /// in the forward, of channels × output-channel vectors in the gradient.
    pub(super) struct Tiles<S>(PhantomData<S>);

    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn forward_512(
        g: &Geom,
        xs: &[f32],
        ty: usize,
        u: &[f32],
        bias: &[f32],
        relu: bool,
        yr: &mut [f32],
        s: &mut Scratch,
    ) {
        forward_in::<Tiles<Avx512>>(g, xs, ty, u, bias, relu, yr, s)
    }

    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn forward_256(
        g: &Geom,
        xs: &[f32],
        ty: usize,
        u: &[f32],
        bias: &[f32],
        relu: bool,
        yr: &mut [f32],
        s: &mut Scratch,
    ) {
        forward_in::<Tiles<Avx2>>(g, xs, ty, u, bias, relu, yr, s)
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn weight_grad_512(
        g: &Geom,
        xs: &[f32],
        dys: &[f32],
        ty: usize,
        du: &mut [f32],
        s: &mut Scratch,
    ) {
        weight_grad_in::<Tiles<Avx512>>(g, xs, dys, ty, du, s)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn weight_grad_256(
        g: &Geom,
        xs: &[f32],
        dys: &[f32],
        ty: usize,
        du: &mut [f32],
        s: &mut Scratch,
    ) {
        weight_grad_in::<Tiles<Avx2>>(g, xs, dys, ty, du, s)
    }

    /// One block of the forward products: `P` tiles × `NV` vectors.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn forward_block<S: Simd, const NV: usize, const P: usize>(
        v: *const f32,
        vs: usize,
        kk: usize,
        u: *const f32,
        cout: usize,
        m: *mut f32,
        ms: usize,
    ) {
        let mut acc = [[S::zero(); NV]; P];
        for k in 0..kk {
            let mut w = [S::zero(); NV];
            for (n, w) in w.iter_mut().enumerate() {
                *w = S::load(u.add(k * cout + S::LANES * n));
            }
            for (j, a) in acc.iter_mut().enumerate() {
                let x = S::splat(*v.add(j * vs + k));
                for n in 0..NV {
                    a[n] = S::fmadd(x, w[n], a[n]);
                }
            }
        }
        for (j, a) in acc.iter().enumerate() {
            for (n, &a) in a.iter().enumerate() {
                S::store(m.add(j * ms + S::LANES * n), a);
            }
        }
    }

    /// One block of the gradient's products: `K` channels × `NV` vectors,
    /// summed over `tiles` tiles into `du`.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn gradient_block<S: Simd, const NV: usize, const K: usize>(
        v: *const f32,
        vs: usize,
        tiles: usize,
        dm: *const f32,
        ms: usize,
        cout: usize,
        du: *mut f32,
    ) {
        let mut acc = [[S::zero(); NV]; K];
        for (j, a) in acc.iter_mut().enumerate() {
            for (n, a) in a.iter_mut().enumerate() {
                *a = S::load(du.add(j * cout + S::LANES * n));
            }
        }
        for t in 0..tiles {
            let mut d = [S::zero(); NV];
            for (n, d) in d.iter_mut().enumerate() {
                *d = S::load(dm.add(t * ms + S::LANES * n));
            }
            for (j, a) in acc.iter_mut().enumerate() {
                let x = S::splat(*v.add(t * vs + j));
                for n in 0..NV {
                    a[n] = S::fmadd(x, d[n], a[n]);
                }
            }
        }
        for (j, a) in acc.iter().enumerate() {
            for (n, &a) in a.iter().enumerate() {
                S::store(du.add(j * cout + S::LANES * n), a);
            }
        }
    }

    impl<S: Simd> Products for Tiles<S> {
        #[inline(always)]
        fn block(cout: usize) -> usize {
            // The products' register tile: 6 tiles × 2 vectors with AVX2,
            // 8 × 1 with AVX-512 (the network's 16 channels): as many
            // accumulators as the registers hold beside the weights and a
            // broadcast.
            match vectors_for::<S>(cout) {
                Some(nv) => forward_tiles::<S>(nv),
                None => 4,
            }
        }

        #[inline(always)]
        fn forward(
            v: &[f32],
            vs: usize,
            tiles: usize,
            kk: usize,
            u: &[f32],
            cout: usize,
            m: &mut [f32],
            ms: usize,
        ) {
            let Some(nv) = vectors_for::<S>(cout) else {
                return Plain::forward(v, vs, tiles, kk, u, cout, m, ms);
            };
            let p = forward_tiles::<S>(nv);
            assert!(tiles == 0 || (v.len() > (tiles - 1) * vs + kk - 1 && u.len() >= kk * cout));
            assert!(tiles == 0 || m.len() >= (tiles - 1) * ms + cout);
            // Blocks of `p` tiles, then the tiles left over (fewer
            // accumulators, still in registers).
            macro_rules! run {
                ($nv:literal, $p:literal) => {{
                    for cb in (0..cout).step_by(S::LANES * $nv) {
                        let mut t0 = 0;
                        while t0 < tiles {
                            let nb = next_block(tiles - t0, $p);
                            // SAFETY: the entry point enabled this width's
                            // features; reads and writes stay inside `v`,
                            // `u` and `m` (tiles t0.. of `tiles`), as the
                            // asserts above check.
                            unsafe {
                                let (vp, up) = (v.as_ptr().add(t0 * vs), u.as_ptr().add(cb));
                                let mp = m.as_mut_ptr().add(t0 * ms + cb);
                                macro_rules! block {
                                    ($t:literal) => {
                                        forward_block::<S, $nv, $t>(vp, vs, kk, up, cout, mp, ms)
                                    };
                                }
                                match nb {
                                    8 => block!(8),
                                    7 => block!(7),
                                    6 => block!(6),
                                    5 => block!(5),
                                    4 => block!(4),
                                    3 => block!(3),
                                    2 => block!(2),
                                    _ => block!(1),
                                }
                            }
                            t0 += nb;
                        }
                    }
                }};
            }
            match (S::LANES, nv, p) {
                (16, 1, 8) => run!(1, 8),
                (16, 2, 8) => run!(2, 8),
                (16, 4, 5) => run!(4, 5),
                (8, 1, 8) => run!(1, 8),
                (8, 2, 6) => run!(2, 6),
                _ => Plain::forward(v, vs, tiles, kk, u, cout, m, ms),
            }
        }

        #[inline(always)]
        fn gradient(
            v: &[f32],
            vs: usize,
            tiles: usize,
            kk: usize,
            dm: &[f32],
            ms: usize,
            cout: usize,
            du: &mut [f32],
        ) {
            let Some(nv) = vectors_for::<S>(cout) else {
                return Plain::gradient(v, vs, tiles, kk, dm, ms, cout, du);
            };
            let tt = taps_for::<S>(nv, kk);
            let full = kk / tt * tt;
            assert!(v.len() > (tiles - 1) * vs + kk - 1 && dm.len() >= (tiles - 1) * ms + cout);
            assert!(du.len() >= kk * cout);
            macro_rules! run {
                ($nv:literal, $tt:literal) => {{
                    for cb in (0..cout).step_by(S::LANES * $nv) {
                        for k0 in (0..full).step_by($tt) {
                            // SAFETY: as in `forward`; writes stay inside
                            // `du` (channels k0..k0+TT).
                            unsafe {
                                gradient_block::<S, $nv, $tt>(
                                    v.as_ptr().add(k0),
                                    vs,
                                    tiles,
                                    dm.as_ptr().add(cb),
                                    ms,
                                    cout,
                                    du.as_mut_ptr().add(k0 * cout + cb),
                                )
                            };
                        }
                    }
                }};
            }
            tap_tiles!(
                (S::LANES, nv, tt),
                run,
                return Plain::gradient(v, vs, tiles, kk, dm, ms, cout, du)
            );
            if full < kk {
                Plain::gradient_taps(v, vs, tiles, full..kk, dm, ms, cout, du);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The direct convolution in f64, `[n][oh][ow][co]`.
    fn reference(g: &Geom, x: &[f32], w: &[f32], bias: &[f32], relu: bool) -> Vec<f64> {
        let mut y = vec![0.0f64; g.n * g.out_sample()];
        for n in 0..g.n {
            for oh in 0..g.out_h {
                for ow in 0..g.out_w {
                    for co in 0..g.cout {
                        let mut a = bias[co] as f64;
                        for kh in 0..g.k {
                            for kw in 0..g.k {
                                for c in 0..g.cin {
                                    let xi =
                                        ((n * g.in_h + oh * g.s + kh) * g.in_w + ow * g.s + kw)
                                            * g.cin
                                            + c;
                                    let wi = ((kh * g.k + kw) * g.cin + c) * g.cout + co;
                                    a += x[xi] as f64 * w[wi] as f64;
                                }
                            }
                        }
                        y[((n * g.out_h + oh) * g.out_w + ow) * g.cout + co] =
                            if relu { a.max(0.0) } else { a };
                    }
                }
            }
        }
        y
    }

    fn values(len: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s as f32 / u32::MAX as f32) * 2.0 - 1.0
            })
            .collect()
    }

    fn isas() -> Vec<Isa> {
        [Isa::Portable, Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|i| i.supported())
            .collect()
    }

    fn geoms() -> Vec<Geom> {
        // The network's first convolution (smaller), other strides, channel
        // counts off the vector widths, and too few tiles for a block.
        let g = |n, out: usize, cin, s: usize, cout| {
            let side = (out - 1) * s + 3 * s;
            Geom::new(n, side, side + s * 4, cin, 3 * s, s, cout)
        };
        vec![
            g(2, 8, 8, 3, 16),
            g(1, 36, 8, 3, 16),
            g(2, 12, 3, 2, 8),
            g(1, 4, 5, 1, 24),
            g(1, 4, 8, 3, 32),
            g(1, 28, 16, 1, 64),
            // Output channels off the vector width; nine tiles a row.
            g(1, 4, 3, 2, 5),
            g(1, 32, 8, 2, 8),
            // Five and six taps at stride 1, as two pieces: the network's
            // second convolution (read with a zero margin), wider than
            // high, and channels off the vector width.
            Geom::new(2, 32, 32, 16, 5, 1, 32),
            Geom::new(1, 13, 17, 8, 6, 1, 16),
            Geom::new(1, 8, 12, 3, 5, 1, 5),
        ]
    }

    #[test]
    fn forward_matches_the_direct_convolution() {
        for g in geoms() {
            assert!(fits(&g));
            let x = values(g.n * g.in_sample(), 1);
            let w = values(g.k * g.kc() * g.cout, 2);
            let bias = values(g.cout, 3);
            let want = reference(&g, &x, &w, &bias, false);
            // Σ|x·w| of each output: the transforms' rounding is bounded by
            // a small multiple of it.
            let abs_x: Vec<f32> = x.iter().map(|v| v.abs()).collect();
            let abs_w: Vec<f32> = w.iter().map(|v| v.abs()).collect();
            let size = reference(&g, &abs_x, &abs_w, &vec![0.0; g.cout], false);
            let u = pack(&g, &w);
            for isa in isas() {
                for relu in [false, true] {
                    let mut y = vec![f32::NAN; g.n * g.out_sample()];
                    forward(isa, &g, &x, &u, &bias, relu, &mut y);
                    for (i, ((&y, &r), &m)) in y.iter().zip(&want).zip(&size).enumerate() {
                        let r = if relu { r.max(0.0) } else { r };
                        assert!(
                            (y as f64 - r).abs() <= 1e-5 * m,
                            "{g:?} {isa} relu {relu}: output {i} is {y}, want {r}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn weight_grad_matches_the_direct_one() {
        for g in geoms() {
            let x = values(g.n * g.in_sample(), 4);
            let dy = values(g.n * g.out_sample(), 5);
            // The gradient in f64, and Σ|x·dy| of each weight.
            let mut want = vec![0.0f64; g.k * g.kc() * g.cout];
            let mut size = want.clone();
            for n in 0..g.n {
                for oh in 0..g.out_h {
                    for ow in 0..g.out_w {
                        for kh in 0..g.k {
                            for kw in 0..g.k {
                                for c in 0..g.cin {
                                    let xi =
                                        ((n * g.in_h + oh * g.s + kh) * g.in_w + ow * g.s + kw)
                                            * g.cin
                                            + c;
                                    for co in 0..g.cout {
                                        let d =
                                            dy[((n * g.out_h + oh) * g.out_w + ow) * g.cout + co];
                                        let wi = ((kh * g.k + kw) * g.cin + c) * g.cout + co;
                                        want[wi] += x[xi] as f64 * d as f64;
                                        size[wi] += (x[xi] as f64 * d as f64).abs();
                                    }
                                }
                            }
                        }
                    }
                }
            }
            for isa in isas() {
                let mut dw = vec![1.0f32; want.len()];
                weight_grad(isa, &g, &x, &dy, &mut dw);
                for (i, ((&d, &r), &m)) in dw.iter().zip(&want).zip(&size).enumerate() {
                    assert!(
                        (d as f64 - 1.0 - r).abs() <= 1e-5 * m + 1e-6,
                        "{g:?} {isa}: weight gradient {i} is {d}, want {}",
                        r + 1.0
                    );
                }
            }
        }
    }
}
