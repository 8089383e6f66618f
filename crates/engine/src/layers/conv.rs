//! 2-D convolution on channels-last tensors, with an optional fused ReLU.

use std::fmt;

use rayon::prelude::*;

use crate::kernels::conv::{self as kconv, Geom};
use crate::kernels::winograd;
use crate::kernels::{relu_passes, to_bf16, to_bf16_buf, Isa, Precision, BF16_SLACK};
use crate::{Layer, Param, Tensor};

/// Weights in the kernels' layouts, made when first needed after the
/// weights last changed (they change only through `params_mut`): once per
/// update in training, once per update of the weights in acting.
#[derive(Default)]
pub(crate) struct Packed {
    /// `[kh][kw][ci][co]`, fp32, for the forward kernel.
    pub fwd: Option<Vec<f32>>,
    /// Flipped `[kh'][kw'][co][ci]`, fp32, for the input gradient.
    pub flip: Option<Vec<f32>>,
    /// `fwd` as the bf16 kernel reads it.
    pub fwd_bf16: Option<Vec<u16>>,
    /// `flip` as the bf16 kernel reads it.
    pub flip_bf16: Option<Vec<u16>>,
    /// `fwd` transformed for Winograd's F(4×4, 3×3) (`kernels::winograd`).
    pub winograd: Option<Vec<f32>>,
    /// `flip` transformed the same way, for the input gradient.
    pub winograd_flip: Option<Vec<f32>>,
}

impl Packed {
    pub fn clear(&mut self) {
        *self = Packed::default();
    }
}

/// `nn.SpatialConvolution` on `[N, H, W, C]` tensors (channels last).
///
/// Parameters are kept in PyTorch's layout (`weight [out, in, kh, kw]`,
/// `bias [out]`); the kernels read a packed `[kh][kw][in][out]` copy (in
/// bf16, the tile layout), made when first needed after the weights changed.
/// With `relu` set the layer computes `relu(conv(x))` and its backward
/// applies the ReLU mask. In [`Precision::Bf16`] the forward product and the
/// input gradient and the weight gradient take bf16 operands where the
/// kernels have them (accumulation and the sum over the batch in fp32).
pub struct Conv2d {
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    relu: bool,
    /// Input given as `[N, C, H, W]` (PyTorch's layout) instead of
    /// channels-last; the layout change is fused into the padding copy.
    input_nchw: bool,
    isa: Isa,
    precision: Precision,
    weight: Param,
    bias: Param,
    /// The zero-padded channels-last input of the last forward in fp32
    /// (fp32 kernels, when the input is copied, see `copies_input`).
    padded: Vec<f32>,
    /// The last forward's input in bf16, padded and channels-last, as the
    /// bf16 kernels read it in forward and again for the weight gradient.
    input_bf16: Vec<u16>,
    /// The output gradient, masked and padded in bf16, for the input
    /// gradient's kernel (kept to be reused).
    grad_bf16: Vec<u16>,
    /// The last forward's input dimensions and whether it ran in bf16: the
    /// buffers above belong to it, and backward checks that it follows it.
    last_forward: Option<(Vec<usize>, bool)>,
    packed: Packed,
}

impl Conv2d {
    /// A convolution with zero weights; see [`Conv2d::params_mut`] or the
    /// model's initialisation to fill them.
    pub fn new(cin: usize, cout: usize, k: usize, stride: usize, pad: usize, relu: bool) -> Self {
        Self {
            cin,
            cout,
            k,
            stride,
            pad,
            relu,
            input_nchw: false,
            isa: Isa::detect(),
            precision: Precision::Fp32,
            weight: Param::new("weight", Tensor::zeros(&[cout, cin, k, k])),
            bias: Param::new("bias", Tensor::zeros(&[cout])),
            padded: Vec::new(),
            input_bf16: Vec::new(),
            grad_bf16: Vec::new(),
            last_forward: None,
            packed: Packed::default(),
        }
    }

    /// Takes its input as `[N, C, H, W]`, the layout of PyTorch and of the
    /// network's input, and moves it to channels-last while padding it (one
    /// pass instead of two). Its input gradient, if asked for, is `[N, C, H, W]` too.
    pub fn with_nchw_input(mut self) -> Self {
        self.input_nchw = true;
        self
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

    /// Packs PyTorch-layout weights `[co][ci][kh][kw]` as `[kh][kw][ci][co]`;
    /// with `flip`, as the input-gradient kernel wants them:
    /// `[kh'][kw'][co][ci] = w[co][ci][k-1-kh'][k-1-kw']`.
    fn pack_weights(&self, flip: bool) -> Vec<f32> {
        let (ci_n, co_n, k) = (self.cin, self.cout, self.k);
        let w = self.weight.value.data();
        let mut p = vec![0.0; w.len()];
        for co in 0..co_n {
            for ci in 0..ci_n {
                for kh in 0..k {
                    for kw in 0..k {
                        let v = w[((co * ci_n + ci) * k + kh) * k + kw];
                        let idx = if flip {
                            (((k - 1 - kh) * k + (k - 1 - kw)) * co_n + co) * ci_n + ci
                        } else {
                            ((kh * k + kw) * ci_n + ci) * co_n + co
                        };
                        p[idx] = v;
                    }
                }
            }
        }
        p
    }

    /// `[N, H, W, C]` of the input, whatever its layout.
    fn nhwc_dims(&self, d: &[usize]) -> [usize; 4] {
        if self.input_nchw {
            [d[0], d[2], d[3], d[1]]
        } else {
            [d[0], d[1], d[2], d[3]]
        }
    }

    fn geom(&self, dims: &[usize]) -> Geom {
        let d = self.nhwc_dims(dims);
        let p2 = 2 * self.pad;
        Geom::new(
            d[0],
            d[1] + p2,
            d[2] + p2,
            self.cin,
            self.k,
            self.stride,
            self.cout,
        )
    }

    /// Whether forward keeps its own padded channels-last copy of the input.
    fn copies_input(&self) -> bool {
        self.pad > 0 || self.input_nchw
    }
}

/// Copies `[n, c, h, w]` into the middle of `[n, h+2p, w+2p, c]` zeros,
/// each value converted by `conv` (the identity, or rounding to bf16); `out`
/// is resized to the padded length plus `slack` zeros. For eight channels
/// (the network's input), `frames8` converts the first pixels of a row
/// faster where it can and says how many it did.
///
/// Each output row is written once, borders included, so the buffer needs
/// no clearing when it is reused.
#[allow(clippy::too_many_arguments)]
fn pad_from_nchw<T: Copy + Default + Send + Sync>(
    x: &[f32],
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    p: usize,
    slack: usize,
    conv: impl Fn(f32) -> T + Sync,
    frames8: impl Fn(&[&[f32]; 8], &mut [T]) -> usize + Sync,
    out: &mut Vec<T>,
) {
    let (ph, pw) = (h + 2 * p, w + 2 * p);
    let len = n * ph * pw * c;
    out.resize(len + slack, T::default());
    out[len..].fill(T::default());
    out[..len]
        .par_chunks_mut(pw * c)
        .enumerate()
        .for_each(|(row, o)| {
            let (s, r) = (row / ph, row % ph);
            if r < p || r >= h + p {
                o.fill(T::default());
                return;
            }
            o[..p * c].fill(T::default());
            o[(w + p) * c..].fill(T::default());
            let xs = &x[s * c * h * w..(s + 1) * c * h * w];
            let r = r - p;
            let mid = &mut o[p * c..(w + p) * c];
            if c == 8 {
                // The network's input: eight frames. Gathering a pixel's eight
                // values and storing them together is several times faster
                // than eight strided passes.
                let rows: [&[f32]; 8] =
                    std::array::from_fn(|ch| &xs[(ch * h + r) * w..(ch * h + r + 1) * w]);
                let done = frames8(&rows, mid);
                for (j, px) in mid.chunks_exact_mut(8).enumerate().skip(done) {
                    let v: [T; 8] = std::array::from_fn(|ch| conv(rows[ch][j]));
                    px.copy_from_slice(&v);
                }
            } else {
                for ch in 0..c {
                    let src = &xs[(ch * h + r) * w..(ch * h + r + 1) * w];
                    for (j, &v) in src.iter().enumerate() {
                        mid[j * c + ch] = conv(v);
                    }
                }
            }
        });
}

/// The first pixels of eight channel rows to channels-last bf16, with
/// AVX-512 BF16 where the CPU has it; how many it did.
fn frames8_to_bf16(rows: &[&[f32]; 8], out: &mut [u16]) -> usize {
    #[cfg(target_arch = "x86_64")]
    {
        static FAST: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        if *FAST.get_or_init(crate::kernels::x86::has_avx512_bf16) {
            // SAFETY: the CPU has the instructions (checked above).
            return unsafe { crate::kernels::x86::frames8_to_bf16_avx512(rows, out) };
        }
    }
    let _ = (rows, out);
    0
}

/// Copies `[n, h, w, c]` into the middle of `[n, h+2p, w+2p, c]` zeros,
/// each value converted by `conv` (the identity, or rounding to bf16) and
/// zero where `mask` is given and the ReLU passes no gradient
/// ([`relu_passes`]); `out` is resized to the padded length plus `slack`
/// zeros.
#[allow(clippy::too_many_arguments)]
fn pad_nhwc<T: Copy + Default + Send + Sync>(
    x: &[f32],
    mask: Option<&[f32]>,
    n: usize,
    h: usize,
    w: usize,
    c: usize,
    p: usize,
    slack: usize,
    conv: impl Fn(f32) -> T + Sync,
    out: &mut Vec<T>,
) {
    let (ph, pw) = (h + 2 * p, w + 2 * p);
    let len = n * ph * pw * c;
    out.resize(len + slack, T::default());
    out[len..].fill(T::default());
    // Every value is written, borders included: a reused buffer needs no
    // clearing.
    out[..len]
        .par_chunks_mut(ph * pw * c)
        .enumerate()
        .for_each(|(s, o)| {
            o[..p * pw * c].fill(T::default());
            o[(h + p) * pw * c..].fill(T::default());
            for r in 0..h {
                let src = (s * h + r) * w * c;
                let row = &mut o[(r + p) * pw * c..(r + p + 1) * pw * c];
                row[..p * c].fill(T::default());
                row[(w + p) * c..].fill(T::default());
                let d = &mut row[p * c..(w + p) * c];
                let xs = &x[src..src + w * c];
                match mask {
                    Some(m) => d
                        .iter_mut()
                        .zip(xs.iter().zip(&m[src..src + w * c]))
                        .for_each(|(d, (&v, &y))| {
                            *d = if relu_passes(y) {
                                conv(v)
                            } else {
                                T::default()
                            }
                        }),
                    None => d.iter_mut().zip(xs).for_each(|(d, &v)| *d = conv(v)),
                }
            }
        });
}

impl Layer for Conv2d {
    fn output_dims(&self, dims: &[usize]) -> Result<Vec<usize>, String> {
        if dims.len() != 4 || self.nhwc_dims(dims)[3] != self.cin {
            let want = if self.input_nchw {
                format!("[N, {}, H, W]", self.cin)
            } else {
                format!("[N, H, W, {}]", self.cin)
            };
            return Err(format!("{self} wants {want}, got {dims:?}"));
        }
        let d = self.nhwc_dims(dims);
        if d[1] + 2 * self.pad < self.k || d[2] + 2 * self.pad < self.k {
            return Err(format!(
                "{self}: input {}x{} is smaller than the kernel",
                d[1], d[2]
            ));
        }
        let g = self.geom(dims);
        Ok(vec![d[0], g.out_h, g.out_w, self.cout])
    }

    fn forward(&mut self, input: &Tensor) -> Tensor {
        let d = input.dims();
        let g = self.geom(d);
        let bf16 = kconv::bf16_fits(self.isa, self.precision, &g);
        if self.packed.fwd.is_none() {
            self.packed.fwd = Some(self.pack_weights(false));
        }
        if bf16 && self.packed.fwd_bf16.is_none() {
            let w = kconv::pack_bf16(&g, self.packed.fwd.as_ref().expect("packed above"));
            self.packed.fwd_bf16 = Some(w);
        }
        // Every kernel writes each output (the direct ones the bias first,
        // then the products; Winograd's the sum of both once).
        let mut y = Tensor::for_overwrite(&[g.n, g.out_h, g.out_w, g.cout]);
        self.last_forward = Some((d.to_vec(), bf16));
        if bf16 {
            // The bf16 kernels read (and the weight gradient reads again)
            // only the bf16 copy: from the network's NCHW input it is made
            // in one pass, with no fp32 copy.
            if self.input_nchw {
                pad_from_nchw(
                    input.data(),
                    d[0],
                    d[1],
                    d[2],
                    d[3],
                    self.pad,
                    BF16_SLACK,
                    to_bf16,
                    frames8_to_bf16,
                    &mut self.input_bf16,
                );
            } else if self.pad > 0 {
                let [n, h, w, c] = [d[0], d[1], d[2], d[3]];
                let (x, p) = (input.data(), self.pad);
                pad_nhwc(
                    x,
                    None,
                    n,
                    h,
                    w,
                    c,
                    p,
                    BF16_SLACK,
                    to_bf16,
                    &mut self.input_bf16,
                );
            } else {
                to_bf16_buf(input.data(), &mut self.input_bf16);
            }
            kconv::forward_bf16(
                &g,
                &self.input_bf16,
                self.packed.fwd_bf16.as_ref().expect("packed above"),
                self.bias.value.data(),
                self.relu,
                y.data_mut(),
            );
            return y;
        }
        let x = if self.copies_input() {
            let mut padded = std::mem::take(&mut self.padded);
            if self.input_nchw {
                pad_from_nchw(
                    input.data(),
                    d[0],
                    d[1],
                    d[2],
                    d[3],
                    self.pad,
                    0,
                    |v| v,
                    |_, _| 0,
                    &mut padded,
                );
            } else {
                let [n, h, w, c] = [d[0], d[1], d[2], d[3]];
                pad_nhwc(
                    input.data(),
                    None,
                    n,
                    h,
                    w,
                    c,
                    self.pad,
                    0,
                    |v| v,
                    &mut padded,
                );
            }
            self.padded = padded;
            &self.padded[..]
        } else {
            input.data()
        };
        forward_fp32(
            self.isa,
            self.precision,
            &g,
            x,
            self.packed.fwd.as_ref().expect("packed above"),
            &mut self.packed.winograd,
            self.bias.value.data(),
            self.relu,
            y.data_mut(),
        );
        y
    }

    fn backward(
        &mut self,
        input: &Tensor,
        output: &Tensor,
        grad_output: &Tensor,
        need_input_grad: bool,
    ) -> Option<Tensor> {
        let d = input.dims();
        let g = self.geom(d);
        let bf16 = kconv::bf16_fits(self.isa, self.precision, &g);
        self.check_last_forward(d, bf16);
        // The ReLU's mask: where the output is not positive, no gradient.
        let mask = self.relu.then(|| output.data());
        // Bias gradient: the masked output gradient summed over every pixel.
        bias_grad(
            grad_output.data(),
            mask,
            g.out_sample(),
            self.bias.grad.data_mut(),
        );
        // Weight gradient, packed [kh][kw][ci][co], unpacked into PyTorch's layout.
        let mut dwp = vec![0.0; self.weight.value.len()];
        // The bf16 kernels apply the mask as they read the gradient; the
        // fp32 ones read a masked copy.
        let mut masked = None;
        if bf16 {
            kconv::weight_grad_bf16(&g, &self.input_bf16, grad_output.data(), mask, &mut dwp);
        } else {
            let dy = masked_copy(grad_output.data(), mask);
            let x = if self.copies_input() {
                &self.padded[..]
            } else {
                input.data()
            };
            if kconv::winograd_fits(self.isa, self.precision, &g) {
                winograd::weight_grad(self.isa, &g, x, &dy, &mut dwp);
            } else {
                kconv::weight_grad(self.isa, &g, x, &dy, &mut dwp);
            }
            masked = Some(dy);
        }
        self.unpack_weight_grad(&dwp);
        if !need_input_grad {
            return None;
        }
        let dx = self.input_grad(&self.nhwc_dims(d), &g, grad_output.data(), mask, masked);
        if !self.input_nchw {
            return Some(dx);
        }
        // Back to [N, C, H, W].
        let [n, h, w, c] = self.nhwc_dims(d);
        let mut out = Tensor::for_overwrite(d);
        let (src, dst) = (dx.data(), out.data_mut());
        for s in 0..n {
            for px in 0..h * w {
                for ch in 0..c {
                    dst[(s * c + ch) * h * w + px] = src[(s * h * w + px) * c + ch];
                }
            }
        }
        Some(out)
    }

    fn params(&self) -> Vec<&Param> {
        vec![&self.weight, &self.bias]
    }

    fn params_mut(&mut self) -> Vec<&mut Param> {
        // The values may change: the packed copies are made again.
        self.packed.clear();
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

/// The fp32 forward product of `g` (the layer's, or its input gradient's):
/// by Winograd's form where [`kconv::winograd_fits`], from `w` (packed
/// `[kh][kw][ci][co]`) transformed once into `transformed`; else the direct
/// kernel on `w`.
#[allow(clippy::too_many_arguments)]
fn forward_fp32(
    isa: Isa,
    precision: Precision,
    g: &Geom,
    x: &[f32],
    w: &[f32],
    transformed: &mut Option<Vec<f32>>,
    bias: &[f32],
    relu: bool,
    y: &mut [f32],
) {
    if kconv::winograd_fits(isa, precision, g) {
        let u = transformed.get_or_insert_with(|| winograd::pack(g, w));
        winograd::forward(isa, g, x, u, bias, relu, y);
    } else {
        kconv::forward(isa, g, x, w, bias, relu, y);
    }
}

/// `dy`, zero where `mask` is given and the ReLU passes no gradient.
fn masked_copy(dy: &[f32], mask: Option<&[f32]>) -> Vec<f32> {
    let mut out = dy.to_vec();
    if let Some(m) = mask {
        out.par_iter_mut().zip(m.par_iter()).for_each(|(g, &y)| {
            if !relu_passes(y) {
                *g = 0.0;
            }
        });
    }
    out
}

/// Adds to `db` the sum over every pixel of every sample of `dy` (zero where
/// `mask` is given and the ReLU passes no gradient); per sample in parallel, the samples summed in
/// order, so that the result does not depend on the threads.
fn bias_grad(dy: &[f32], mask: Option<&[f32]>, sample: usize, db: &mut [f32]) {
    let c = db.len();
    let per_sample: Vec<Vec<f32>> = dy
        .par_chunks(sample)
        .enumerate()
        .map(|(n, ds)| {
            let mut acc = vec![0.0f32; c];
            let ms = mask.map(|m| &m[n * sample..(n + 1) * sample]);
            for (i, px) in ds.chunks_exact(c).enumerate() {
                match ms {
                    Some(m) => acc
                        .iter_mut()
                        .zip(px.iter().zip(&m[i * c..(i + 1) * c]))
                        .for_each(|(a, (&v, &y))| *a += if relu_passes(y) { v } else { 0.0 }),
                    None => acc.iter_mut().zip(px).for_each(|(a, v)| *a += v),
                }
            }
            acc
        })
        .collect();
    for acc in per_sample {
        db.iter_mut().zip(&acc).for_each(|(d, v)| *d += v);
    }
}

impl Conv2d {
    /// Panics unless the last forward had input of these dimensions and
    /// ran in this precision: backward reads the copies of its input that
    /// forward kept (the `Layer` contract: backward gets forward's input).
    fn check_last_forward(&self, d: &[usize], bf16: bool) {
        let ran = self.last_forward.as_ref().map(|(dims, b)| (&dims[..], *b));
        assert_eq!(
            ran,
            Some((d, bf16)),
            "{self}: backward must follow the forward of the same input, in the same precision"
        );
    }

    /// Adds the packed `[kh][kw][ci][co]` weight gradient to the parameter's,
    /// in PyTorch's layout.
    fn unpack_weight_grad(&mut self, dwp: &[f32]) {
        let (ci_n, co_n, k) = (self.cin, self.cout, self.k);
        let dw = self.weight.grad.data_mut();
        for co in 0..co_n {
            for ci in 0..ci_n {
                for kh in 0..k {
                    for kw in 0..k {
                        dw[((co * ci_n + ci) * k + kh) * k + kw] +=
                            dwp[((kh * k + kw) * ci_n + ci) * co_n + co];
                    }
                }
            }
        }
    }

    /// Input gradient. For stride 1 it is the forward kernel run on the output
    /// gradient padded by `k-1`, with flipped, transposed weights, cropped by
    /// the layer's padding; other strides scatter with the portable loop.
    ///
    /// `dy` is the output gradient, zero where `mask` is given and not
    /// positive; `masked` the same with the mask applied, if made already.
    fn input_grad(
        &mut self,
        d: &[usize],
        g: &Geom,
        dy: &[f32],
        mask: Option<&[f32]>,
        mut masked: Option<Vec<f32>>,
    ) -> Tensor {
        let (n, h, w) = (d[0], d[1], d[2]);
        // Stride 1 writes each value (the kernel, or the crop below); other
        // strides add into zeros.
        let mut dx = if self.stride == 1 {
            Tensor::for_overwrite(d)
        } else {
            Tensor::zeros(d)
        };
        if self.stride == 1 {
            let e = self.k - 1;
            let gb = Geom::new(
                n,
                g.out_h + 2 * e,
                g.out_w + 2 * e,
                g.cout,
                self.k,
                1,
                g.cin,
            );
            if self.packed.flip.is_none() {
                self.packed.flip = Some(self.pack_weights(true));
            }
            let wf = self.packed.flip.as_ref().expect("packed above");
            // Without padding, and where the padded gradient's forward would
            // run the direct kernel, only the gradient's own products.
            let (isa, precision) = (self.isa, self.precision);
            if self.pad == 0
                && !kconv::bf16_fits(isa, precision, &gb)
                && !kconv::winograd_fits(isa, precision, &gb)
            {
                let dy = masked.take().unwrap_or_else(|| masked_copy(dy, mask));
                if kconv::input_grad_scatter(isa, g, &dy, wf, dx.data_mut()) {
                    return dx;
                }
                masked = Some(dy);
            }
            let zero = vec![0.0; g.cin];
            let (hp, wp) = (gb.out_h, gb.out_w); // = padded input size
            let p = self.pad;
            // Without padding the full gradient is the input gradient.
            let mut full = if p == 0 {
                Vec::new()
            } else {
                vec![0.0; n * hp * wp * g.cin]
            };
            let out = if p == 0 { dx.data_mut() } else { &mut full[..] };
            if kconv::bf16_fits(self.isa, self.precision, &gb) {
                if self.packed.flip_bf16.is_none() {
                    self.packed.flip_bf16 = Some(kconv::pack_bf16(&gb, wf));
                }
                let wb = self.packed.flip_bf16.as_ref().expect("packed above");
                let mut dyb = std::mem::take(&mut self.grad_bf16);
                let (oh, ow, co) = (g.out_h, g.out_w, g.cout);
                pad_nhwc(dy, mask, n, oh, ow, co, e, BF16_SLACK, to_bf16, &mut dyb);
                kconv::forward_bf16(&gb, &dyb, wb, &zero, false, out);
                self.grad_bf16 = dyb;
            } else {
                let dy = masked.unwrap_or_else(|| masked_copy(dy, mask));
                let mut dyp = Vec::new();
                pad_nhwc(
                    &dy,
                    None,
                    n,
                    g.out_h,
                    g.out_w,
                    g.cout,
                    e,
                    0,
                    |v| v,
                    &mut dyp,
                );
                let u = &mut self.packed.winograd_flip;
                forward_fp32(isa, precision, &gb, &dyp, wf, u, &zero, false, out);
            }
            if p == 0 {
                return dx;
            }
            let c = g.cin;
            dx.data_mut()
                .par_chunks_mut(h * w * c)
                .enumerate()
                .for_each(|(s, o)| {
                    let fs = &full[s * hp * wp * c..];
                    for r in 0..h {
                        let src = ((r + p) * wp + p) * c;
                        o[r * w * c..(r + 1) * w * c].copy_from_slice(&fs[src..src + w * c]);
                    }
                });
        } else {
            let dy = &masked.unwrap_or_else(|| masked_copy(dy, mask))[..];
            let wts = self.weight.value.data();
            let (k, s, p, ci_n, co_n) = (self.k, self.stride, self.pad, self.cin, self.cout);
            dx.data_mut()
                .par_chunks_mut(h * w * ci_n)
                .enumerate()
                .for_each(|(sm, o)| {
                    for oh in 0..g.out_h {
                        for ow in 0..g.out_w {
                            let gy = &dy[((sm * g.out_h + oh) * g.out_w + ow) * co_n..][..co_n];
                            for kh in 0..k {
                                let ih = (oh * s + kh) as isize - p as isize;
                                if ih < 0 || ih >= h as isize {
                                    continue;
                                }
                                for kw in 0..k {
                                    let iw = (ow * s + kw) as isize - p as isize;
                                    if iw < 0 || iw >= w as isize {
                                        continue;
                                    }
                                    let px =
                                        &mut o[(ih as usize * w + iw as usize) * ci_n..][..ci_n];
                                    for (co, &gv) in gy.iter().enumerate() {
                                        for (ci, v) in px.iter_mut().enumerate() {
                                            *v += gv * wts[((co * ci_n + ci) * k + kh) * k + kw];
                                        }
                                    }
                                }
                            }
                        }
                    }
                });
        }
        dx
    }
}

impl fmt::Display for Conv2d {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "nn.SpatialConvolution({} -> {}, {}x{}, {},{}, {},{})",
            self.cin, self.cout, self.k, self.k, self.stride, self.stride, self.pad, self.pad
        )?;
        if self.relu {
            write!(f, " + nn.ReLU")?;
        }
        if self.input_nchw {
            write!(f, " [NCHW input]")?;
        }
        Ok(())
    }
}
