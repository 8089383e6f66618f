//! Camera frames and their preprocessing.
//!
//! A frame is a grey or depth image at the camera's size (320×240 on Pepper).
//! The network sees each frame scaled to 198×198 by Torch7's
//! `image.scale(img, 198, 198, 'bilinear')`, with 8-bit pixels divided by 255
//! as `image.load` gives them ([`scale_bilinear_torch`], [`to_unit`]).

#![warn(missing_docs)]

use std::fs;
use std::path::{Path, PathBuf};

/// What went wrong with a frame.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not a usable PNG.
    #[error("{path}: {message}")]
    Decode {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A step directory lacks frames or mixes steps.
    #[error("{0}")]
    Layout(String),
}

impl FrameError {
    /// Whether the frames themselves are wrong (not a usable PNG, a step
    /// directory without its frames) rather than unreadable.
    pub fn is_bad_input(&self) -> bool {
        !matches!(self, FrameError::Io { .. })
    }
}

/// A single-channel frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Bits per sample of the source (8 or 16).
    pub bits: u8,
    /// Samples, row-major (u16 holds 8-bit samples too).
    pub pixels: Vec<u16>,
}

impl Frame {
    /// Samples scaled to [0, 1], as Torch7's `image.load` gives them.
    pub fn to_unit(&self) -> Vec<f32> {
        let max = if self.bits == 16 { 65535.0 } else { 255.0 };
        self.pixels.iter().map(|&p| p as f32 / max).collect()
    }
}

/// The most pixels a frame may have: a camera frame has a few megapixels,
/// and a decoded 60000×60000 image would take 21 GB and a minute.
pub const MAX_FRAME_PIXELS: u64 = 4096 * 4096;

/// Reads a grey (or colour, converted with Rec. 601 luma) PNG of 8 or 16
/// bits, of at most [`MAX_FRAME_PIXELS`].
pub fn read_png(path: &Path) -> Result<Frame, FrameError> {
    let file = fs::File::open(path).map_err(|source| FrameError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let derr = |message: String| FrameError::Decode {
        path: path.to_path_buf(),
        message,
    };
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder
        .read_info()
        .map_err(|e| derr(format!("not a readable PNG ({e})")))?;
    let (w, h) = (reader.info().width as u64, reader.info().height as u64);
    if w * h > MAX_FRAME_PIXELS {
        return Err(derr(format!(
            "{w}×{h} pixels is no camera frame (at most {MAX_FRAME_PIXELS} pixels, \
             4096×4096); scale it down to the camera's size"
        )));
    }
    let mut buf = vec![
        0;
        reader
            .output_buffer_size()
            .ok_or_else(|| derr("image too large".into()))?
    ];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| derr(format!("corrupt PNG data ({e})")))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let bits = match info.bit_depth {
        png::BitDepth::Sixteen => 16u8,
        _ => 8,
    };
    let channels = info.color_type.samples();
    let bytes = &buf[..info.buffer_size()];
    let samples: Vec<u16> = if bits == 16 {
        bytes
            .chunks_exact(2)
            .map(|c| u16::from_be_bytes([c[0], c[1]]))
            .collect()
    } else {
        bytes.iter().map(|&b| b as u16).collect()
    };
    let pixels = match channels {
        1 => samples,
        2 => samples.chunks_exact(2).map(|c| c[0]).collect(),
        3 | 4 => samples
            .chunks_exact(channels)
            .map(|c| {
                (0.299 * c[0] as f32 + 0.587 * c[1] as f32 + 0.114 * c[2] as f32).round() as u16
            })
            .collect(),
        n => return Err(derr(format!("{n} channels per pixel"))),
    };
    Ok(Frame {
        width: w,
        height: h,
        bits,
        pixels,
    })
}

/// A frame as a grey PNG of its bit depth, in memory.
pub fn encode_png(frame: &Frame) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, frame.width as u32, frame.height as u32);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(if frame.bits == 16 {
        png::BitDepth::Sixteen
    } else {
        png::BitDepth::Eight
    });
    let data: Vec<u8> = if frame.bits == 16 {
        frame.pixels.iter().flat_map(|p| p.to_be_bytes()).collect()
    } else {
        frame.pixels.iter().map(|&p| p as u8).collect()
    };
    let mut w = enc.write_header().map_err(|e| e.to_string())?;
    w.write_image_data(&data).map_err(|e| e.to_string())?;
    w.finish().map_err(|e| e.to_string())?;
    Ok(out)
}

/// Writes a frame as a grey PNG of its bit depth.
pub fn write_png(path: &Path, frame: &Frame) -> Result<(), FrameError> {
    let bytes = encode_png(frame).map_err(|message| FrameError::Decode {
        path: path.to_path_buf(),
        message,
    })?;
    fs::write(path, bytes).map_err(|source| FrameError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// How each output of a resampled line is made from the input: a run of
/// consecutive inputs with their weights, and a divisor.
///
/// It follows Torch7's `image.scale` bilinear mode: linear interpolation with
/// the end points aligned when enlarging; when shrinking, each output is the
/// mean of the input span it covers, fractional at both ends. Terms are
/// summed in Torch7's order, so results are the same to the last bit.
struct LinePlan {
    /// (first input, weights of the consecutive inputs from it, divisor).
    taps: Vec<(usize, Vec<f32>, f32)>,
}

impl LinePlan {
    fn new(sl: usize, dl: usize) -> LinePlan {
        let mut taps = Vec::with_capacity(dl);
        if dl > sl {
            if sl == 1 {
                taps.resize(dl, (0, vec![1.0], 1.0));
                return LinePlan { taps };
            }
            let scale = (sl - 1) as f32 / (dl - 1) as f32;
            for di in 0..dl - 1 {
                let sf = di as f32 * scale;
                let si = sf as usize;
                let f = sf - si as f32;
                taps.push((si, vec![1.0 - f, f], 1.0));
            }
            taps.push((sl - 1, vec![1.0], 1.0));
        } else if dl < sl {
            let scale = sl as f32 / dl as f32;
            let (mut si0_i, mut si0_f) = (0usize, 0.0f32);
            for di in 0..dl {
                let s1 = (di + 1) as f32 * scale;
                let si1_i = s1 as usize;
                let si1_f = s1 - si1_i as f32;
                let mut w = vec![1.0 - si0_f];
                let mut n = 1.0 - si0_f;
                let interior = (si0_i + 1..si1_i.min(sl)).len();
                w.extend(std::iter::repeat_n(1.0, interior));
                // Torch7 adds the ones one at a time; so does this, for the same divisor.
                for _ in 0..interior {
                    n += 1.0;
                }
                if si1_i < sl {
                    w.push(si1_f);
                    n += si1_f;
                }
                taps.push((si0_i, w, n));
                si0_i = si1_i;
                si0_f = si1_f;
            }
        } else {
            taps.extend((0..sl).map(|i| (i, vec![1.0], 1.0)));
        }
        LinePlan { taps }
    }
}

/// A reusable scaler from `w×h` to `dw×dh` (Torch7's bilinear mode): the
/// per-line plans are computed once.
pub struct Scaler {
    w: usize,
    h: usize,
    dw: usize,
    dh: usize,
    /// Row pass, tap k of every output column (padded with zero weights,
    /// index the column's first): input indices and weights, so that a
    /// vector build gathers 16 (AVX-512) or 8 (AVX2) columns at a time; and
    /// each column's divisor.
    row_idx: [Vec<u32>; TAPS],
    row_wt: [Vec<f32>; TAPS],
    row_n: Vec<f32>,
    cols: LinePlan,
    /// Whether every row output fits in `TAPS` taps (else the general path).
    rows_fit: bool,
    rows_plan: LinePlan,
}

/// Taps of the fast row pass: enough for any shrink by up to 2.5×, and for
/// every enlargement.
const TAPS: usize = 4;

impl Scaler {
    /// A scaler between two sizes.
    pub fn new(w: usize, h: usize, dw: usize, dh: usize) -> Scaler {
        let rows_plan = LinePlan::new(w, dw);
        let rows_fit = rows_plan.taps.iter().all(|(_, wts, _)| wts.len() <= TAPS);
        let mut row_idx: [Vec<u32>; TAPS] = Default::default();
        let mut row_wt: [Vec<f32>; TAPS] = Default::default();
        for (start, wts, _) in &rows_plan.taps {
            for k in 0..TAPS {
                let wt = wts.get(k).copied().filter(|_| rows_fit);
                row_idx[k].push(if wt.is_some() { start + k } else { *start } as u32);
                row_wt[k].push(wt.unwrap_or(0.0));
            }
        }
        assert!(
            row_idx.iter().flatten().all(|&i| (i as usize) < w),
            "a row tap inside the image"
        );
        Scaler {
            w,
            h,
            dw,
            dh,
            row_idx,
            row_wt,
            row_n: rows_plan.taps.iter().map(|t| t.2).collect(),
            cols: LinePlan::new(h, dh),
            rows_fit,
            rows_plan,
        }
    }

    /// Scales one image (`w·h` values, row-major) into `out` (`dw·dh`).
    pub fn scale_into(&self, src: &[f32], out: &mut [f32]) {
        assert_eq!(src.len(), self.w * self.h, "image size");
        self.scale_rows_with(
            |r, row| row.copy_from_slice(&src[r * self.w..(r + 1) * self.w]),
            out,
        );
    }

    /// Scales an image whose rows `row(r, buf)` writes into `buf` (`w`
    /// values), so that callers can convert samples a row at a time.
    #[inline(always)]
    pub fn scale_rows_with(&self, row: impl FnMut(usize, &mut [f32]), out: &mut [f32]) {
        self.scale_rows_in(VectorBuild::Portable, row, out)
    }

    /// [`Self::scale_rows_with`], the row pass gathering in `build` (AVX-512
    /// or AVX2), which the caller has checked the CPU for.
    #[inline(always)]
    fn scale_rows_in(
        &self,
        build: VectorBuild,
        mut row: impl FnMut(usize, &mut [f32]),
        out: &mut [f32],
    ) {
        let (w, h, dw) = (self.w, self.h, self.dw);
        assert_eq!(out.len(), dw * self.dh, "output size");
        let mut tmp = vec![0.0; dw * h];
        let mut s = vec![0.0f32; w];
        for r in 0..h {
            row(r, &mut s);
            let d = &mut tmp[r * dw..(r + 1) * dw];
            #[cfg(target_arch = "x86_64")]
            if self.rows_fit && build != VectorBuild::Portable {
                // SAFETY: the caller checked the CPU has the build's
                // features; the indices are below `w` (checked in `new`).
                unsafe {
                    if build == VectorBuild::Avx512 {
                        row_pass_avx512(&s, &self.row_idx, &self.row_wt, &self.row_n, d)
                    } else {
                        row_pass_avx2(&s, &self.row_idx, &self.row_wt, &self.row_n, d)
                    }
                };
                continue;
            }
            #[cfg(not(target_arch = "x86_64"))]
            let _ = build;
            if self.rows_fit {
                // Padding taps add 0·x = +0, so the sum is Torch7's exactly.
                for (j, (o, &n)) in d.iter_mut().zip(&self.row_n).enumerate() {
                    let tap = |k: usize| self.row_wt[k][j] * s[self.row_idx[k][j] as usize];
                    let mut acc = tap(0);
                    for k in 1..TAPS {
                        acc += tap(k);
                    }
                    *o = acc / n;
                }
            } else {
                for (o, (start, wts, n)) in d.iter_mut().zip(&self.rows_plan.taps) {
                    let mut acc = wts[0] * s[*start];
                    for (k, &wt) in wts.iter().enumerate().skip(1) {
                        acc += wt * s[start + k];
                    }
                    *o = acc / n;
                }
            }
        }
        // Columns: whole rows at a time, so that the inner loop runs along
        // memory; each output keeps Torch7's order of terms.
        for (orow, (start, wts, n)) in out.chunks_exact_mut(dw).zip(&self.cols.taps) {
            for (k, &wt) in wts.iter().enumerate() {
                let trow = &tmp[(start + k) * dw..(start + k + 1) * dw];
                if k == 0 {
                    orow.iter_mut().zip(trow).for_each(|(o, &t)| *o = wt * t);
                } else {
                    orow.iter_mut().zip(trow).for_each(|(o, &t)| *o += wt * t);
                }
            }
            orow.iter_mut().for_each(|o| *o /= n);
        }
    }
}

/// The row pass 16 output columns at a time: each tap's inputs gathered,
/// its products added in the scalar loop's order, then the division, all
/// IEEE single precision lane by lane: the same floats as the scalar loop.
///
/// # Safety
/// The CPU must have AVX-512 F, and every index must be below `s.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn row_pass_avx512(
    s: &[f32],
    idx: &[Vec<u32>; TAPS],
    wt: &[Vec<f32>; TAPS],
    n: &[f32],
    d: &mut [f32],
) {
    use std::arch::x86_64::*;
    for j in (0..d.len()).step_by(16) {
        let k = (d.len() - j).min(16);
        let m: __mmask16 = if k == 16 { !0 } else { (1u16 << k) - 1 };
        let mut acc = _mm512_setzero_ps();
        for t in 0..TAPS {
            // SAFETY: the mask covers columns j..j + k of the plans, whose
            // indices lie inside `s` (the caller's promise).
            let p = unsafe {
                let i = _mm512_maskz_loadu_epi32(m, idx[t].as_ptr().add(j) as *const i32);
                let w = _mm512_maskz_loadu_ps(m, wt[t].as_ptr().add(j));
                let x = _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), m, i, s.as_ptr());
                _mm512_mul_ps(w, x)
            };
            acc = if t == 0 { p } else { _mm512_add_ps(acc, p) };
        }
        // SAFETY: as above, for the divisors and the outputs.
        unsafe {
            let nn = _mm512_maskz_loadu_ps(m, n.as_ptr().add(j));
            _mm512_mask_storeu_ps(d.as_mut_ptr().add(j), m, _mm512_maskz_div_ps(m, acc, nn));
        }
    }
}

/// [`row_pass_avx512`] 8 columns at a time with AVX2's gathers. Whole
/// groups of 8 load and store plainly (AMD's masked stores are slow), the
/// rest of the row masked; the lanes compute the same either way.
///
/// # Safety
/// The CPU must have AVX2, and every index must be below `s.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn row_pass_avx2(
    s: &[f32],
    idx: &[Vec<u32>; TAPS],
    wt: &[Vec<f32>; TAPS],
    n: &[f32],
    d: &mut [f32],
) {
    use std::arch::x86_64::*;
    let whole = d.len() / 8 * 8;
    for j in (0..whole).step_by(8) {
        let mut acc = _mm256_setzero_ps();
        for t in 0..TAPS {
            // SAFETY: columns j..j + 8 are inside the plans, whose indices
            // lie inside `s` (the caller's promise).
            let p = unsafe {
                let i = _mm256_loadu_si256(idx[t].as_ptr().add(j) as *const __m256i);
                let w = _mm256_loadu_ps(wt[t].as_ptr().add(j));
                _mm256_mul_ps(w, _mm256_i32gather_ps::<4>(s.as_ptr(), i))
            };
            acc = if t == 0 { p } else { _mm256_add_ps(acc, p) };
        }
        // SAFETY: as above, for the divisors and the outputs.
        unsafe {
            let nn = _mm256_loadu_ps(n.as_ptr().add(j));
            _mm256_storeu_ps(d.as_mut_ptr().add(j), _mm256_div_ps(acc, nn));
        }
    }
    if whole == d.len() {
        return;
    }
    let j = whole;
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    // All ones in the lanes of columns j..d.len().
    let m = _mm256_cmpgt_epi32(_mm256_set1_epi32((d.len() - j) as i32), lane);
    let mut acc = _mm256_setzero_ps();
    for t in 0..TAPS {
        // SAFETY: the mask covers columns j..d.len() of the plans, whose
        // indices lie inside `s` (the caller's promise).
        let p = unsafe {
            let i = _mm256_maskload_epi32(idx[t].as_ptr().add(j) as *const i32, m);
            let w = _mm256_maskload_ps(wt[t].as_ptr().add(j), m);
            let x = _mm256_mask_i32gather_ps::<4>(
                _mm256_setzero_ps(),
                s.as_ptr(),
                i,
                _mm256_castsi256_ps(m),
            );
            _mm256_mul_ps(w, x)
        };
        acc = if t == 0 { p } else { _mm256_add_ps(acc, p) };
    }
    // SAFETY: as above, for the divisors and the outputs. Lanes past the
    // row divide 0 by 1 and are not stored.
    unsafe {
        let one = _mm256_set1_ps(1.0);
        let nn = _mm256_blendv_ps(
            one,
            _mm256_maskload_ps(n.as_ptr().add(j), m),
            _mm256_castsi256_ps(m),
        );
        _mm256_maskstore_ps(d.as_mut_ptr().add(j), m, _mm256_div_ps(acc, nn));
    }
}

/// Scales a `w×h` image to `dw×dh` as Torch7's `image.scale(src, dw, dh,
/// 'bilinear')`: rows first, then columns, in f32.
pub fn scale_bilinear_torch(src: &[f32], w: usize, h: usize, dw: usize, dh: usize) -> Vec<f32> {
    let mut out = vec![0.0; dw * dh];
    Scaler::new(w, h, dw, dh).scale_into(src, &mut out);
    out
}

/// A camera, and the stream of the network that sees it: the one type
/// that frames, states, replay batches and checkpoints all name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Camera {
    /// The grey ("y-channel") camera: `image_<step>_<i>.png`.
    Gray,
    /// The depth camera: `depth_<step>_<i>.png`.
    Depth,
}

impl Camera {
    /// Both, in checkpoint order.
    pub const BOTH: [Camera; 2] = [Camera::Gray, Camera::Depth];

    /// Name used in checkpoints and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Camera::Gray => "gray",
            Camera::Depth => "depth",
        }
    }

    /// File name prefix in the authors' layout.
    pub fn prefix(self) -> &'static str {
        match self {
            Camera::Gray => "image",
            Camera::Depth => "depth",
        }
    }
}

impl std::str::FromStr for Camera {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "gray" | "grey" => Ok(Self::Gray),
            "depth" => Ok(Self::Depth),
            _ => Err(format!("unknown stream {s:?}: use gray or depth")),
        }
    }
}

/// The path of frame `i` (1…8) of `step` in the authors' naming.
pub fn frame_path(dir: &Path, camera: Camera, step: u64, i: usize) -> PathBuf {
    dir.join(format!("{}_{step}_{i}.png", camera.prefix()))
}

/// Steps present in `dir` for a camera (from file names), sorted.
pub fn steps_in(dir: &Path, camera: Camera) -> Result<Vec<u64>, FrameError> {
    let rd = fs::read_dir(dir).map_err(|source| FrameError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let prefix = format!("{}_", camera.prefix());
    let mut steps: Vec<u64> = rd
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let rest = name.strip_prefix(&prefix)?.strip_suffix(".png")?;
            let (step, _) = rest.split_once('_')?;
            step.parse().ok()
        })
        .collect();
    steps.sort_unstable();
    steps.dedup();
    Ok(steps)
}

/// Reads the frames of one step of one camera (the authors' naming) and
/// preprocesses them as `pre` does for acting and learning: the network's
/// input, `frames × side × side` values in [0, 1].
pub fn load_state(
    dir: &Path,
    camera: Camera,
    step: u64,
    pre: &Preprocessor,
) -> Result<Vec<f32>, FrameError> {
    let frames = pre.frames;
    let mut read: Vec<Frame> = Vec::with_capacity(frames);
    for i in 1..=frames {
        let path = frame_path(dir, camera, step, i);
        if !path.exists() {
            return Err(FrameError::Layout(format!(
                "{} is missing: a step needs {frames} frames {}_{step}_1.png … {}_{step}_{frames}.png",
                path.display(),
                camera.prefix(),
                camera.prefix()
            )));
        }
        let frame = read_png(&path)?;
        // One camera's frames: another size is another camera's (or a
        // damaged) frame, which scaling would hide.
        if let Some(first) = read.first() {
            let (w, h) = (first.width, first.height);
            if (frame.width, frame.height) != (w, h) {
                return Err(FrameError::Layout(format!(
                    "{} is {}×{}, but {} is {w}×{h}: a step's frames come from one camera",
                    path.display(),
                    frame.width,
                    frame.height,
                    frame_path(dir, camera, step, 1).display()
                )));
            }
        }
        read.push(frame);
    }
    Ok(pre.to_input(&pre.state_u8(&read)))
}

/// Frames stacked in one state (the paper's eight).
pub const FRAMES: usize = 8;

/// Side of a preprocessed frame (the paper's 198).
pub const SIDE: usize = 198;

/// A state byte's value in the network's input: v / 255, rounded once (an
/// IEEE division, so that every build gives the same float): the one map
/// from a state's bytes to the input, so that acting, learning, evaluating
/// and judging see the very same floats.
#[inline(always)]
pub fn input_value(v: u8) -> f32 {
    v as f32 / 255.0
}

/// A state's bytes as the network's input ([`input_value`] of each), into
/// `out`; in the widest [`VectorBuild`] (16 divisions at a time with
/// AVX-512: a state is 313 632 values, converted for every minibatch).
pub fn input_values(state: &[u8], out: &mut [f32]) {
    input_values_in(VectorBuild::detected(), state, out)
}

vector_dispatch! {
    /// [`input_values`] in a given build (tests hold each to the portable
    /// one); panics where the CPU cannot run it.
    pub fn input_values_in(state: &[u8], out: &mut [f32]) => input_values_impl
}

#[inline(always)]
fn input_values_impl(_: VectorBuild, state: &[u8], out: &mut [f32]) {
    assert_eq!(state.len(), out.len(), "a float for each byte");
    for (o, &b) in out.iter_mut().zip(state) {
        *o = input_value(b);
    }
}

/// How camera frames become the network's input, the one owner of that
/// fact: each frame scaled to `side`×`side` as Torch7's `image.scale`
/// (bilinear), 16-bit depth mapped through `depth`, quantised to 8 bits,
/// `frames` of them stacked; the network sees the bytes divided by 255.
/// Acting, learning, `infer`, evaluation and judging use it, and each
/// checkpoint records it ([`Preprocessor::to_note`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Preprocessor {
    /// How 16-bit depth becomes 8 bits.
    pub depth: DepthRange,
    /// Frames per state (8).
    pub frames: usize,
    /// Side of each scaled frame (198).
    pub side: usize,
}

impl Default for Preprocessor {
    fn default() -> Self {
        Preprocessor::new(DepthRange::default())
    }
}

impl Preprocessor {
    /// The paper's 8 frames of 198×198, with `depth`.
    pub fn new(depth: DepthRange) -> Preprocessor {
        Preprocessor {
            depth,
            frames: FRAMES,
            side: SIDE,
        }
    }

    /// Bytes of one camera's state.
    pub fn state_len(&self) -> usize {
        self.frames * self.side * self.side
    }

    /// One camera's state as bytes (what the replay memory and the
    /// dataset's `states` cache hold).
    pub fn state_u8(&self, frames: &[Frame]) -> Vec<u8> {
        preprocess_u8(frames, self.side, &self.depth)
    }

    /// The network's input from a state's bytes.
    pub fn to_input(&self, state: &[u8]) -> Vec<f32> {
        let mut out = vec![0.0; state.len()];
        input_values(state, &mut out);
        out
    }

    /// The checkpoint metadata entry (JSON) that records this preprocessing.
    pub fn to_note(&self) -> String {
        serde_json::json!({
            "scale": "torch7-bilinear",
            "quantise": "u8",
            "frames": self.frames,
            "side": self.side,
            "depth_near_mm": self.depth.near_mm,
            "depth_far_mm": self.depth.far_mm,
        })
        .to_string()
    }

    /// Reads [`Preprocessor::to_note`]'s entry, refusing one this code
    /// does not compute the same way.
    pub fn from_note(note: &str) -> Result<Preprocessor, String> {
        let v: serde_json::Value =
            serde_json::from_str(note).map_err(|e| format!("preprocessing entry {note:?}: {e}"))?;
        let num = |k: &str| {
            v[k].as_f64()
                .ok_or_else(|| format!("preprocessing entry {note:?} lacks {k}"))
        };
        for (k, want) in [("scale", "torch7-bilinear"), ("quantise", "u8")] {
            if v[k].as_str() != Some(want) {
                return Err(format!(
                    "preprocessing entry {note:?}: {k} is not {want:?}, the only one this mdqn computes"
                ));
            }
        }
        let p = Preprocessor {
            depth: DepthRange {
                near_mm: num("depth_near_mm")? as f32,
                far_mm: num("depth_far_mm")? as f32,
            },
            frames: num("frames")? as usize,
            side: num("side")? as usize,
        };
        p.depth.check()?;
        Ok(p)
    }
}

/// How 16-bit depth (millimetres) becomes the network's 8-bit input.
///
/// 0 (no return) stays 0; `near..=far` maps linearly onto 1…255 and values
/// outside it are clamped, so that a valid reading is never mistaken for a
/// missing one. 8-bit depth (as the original recorded it) is used as is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthRange {
    /// Nearest distance kept apart, mm (default 400).
    pub near_mm: f32,
    /// Farthest distance kept apart, mm (default 4500).
    pub far_mm: f32,
}

impl Default for DepthRange {
    fn default() -> Self {
        Self {
            near_mm: 400.0,
            far_mm: 4500.0,
        }
    }
}

impl DepthRange {
    /// Refuses a range that maps nothing: both ends finite, near < far.
    pub fn check(&self) -> Result<(), String> {
        let (n, f) = (self.near_mm, self.far_mm);
        if n.is_finite() && f.is_finite() && n >= 0.0 && n < f {
            Ok(())
        } else {
            Err(format!(
                "depth range {n}…{f} mm: near and far must be finite, 0 ≤ near < far"
            ))
        }
    }

    /// A 16-bit depth sample in [0, 1].
    #[inline(always)]
    pub fn unit(&self, mm: u16) -> f32 {
        if mm == 0 {
            return 0.0;
        }
        let t = ((mm as f32 - self.near_mm) / (self.far_mm - self.near_mm)).clamp(0.0, 1.0);
        (1.0 + 254.0 * t) / 255.0
    }
}

/// A frame's samples in [0, 1]: 8-bit ones divided by 255, 16-bit depth
/// through `range`.
pub fn frame_unit(f: &Frame, range: &DepthRange) -> Vec<f32> {
    if f.bits == 16 {
        f.pixels.iter().map(|&p| range.unit(p)).collect()
    } else {
        f.to_unit()
    }
}

/// A build of the pixel loops (preprocessing here; the simulator's renderer
/// and coverage): the same code compiled for wider vectors. Rust neither
/// reorders nor fuses float operations, so every build gives the same
/// bytes, only faster.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VectorBuild {
    /// AVX-512 (F, BW, DQ, VL) with AVX2 and FMA.
    Avx512,
    /// AVX2 with FMA.
    Avx2,
    /// The target's baseline.
    Portable,
}

impl VectorBuild {
    /// The widest build this CPU has every feature of.
    pub fn detected() -> VectorBuild {
        *Self::on_this_cpu().first().expect("the portable build")
    }

    /// The builds this CPU can run, widest first (the portable one last).
    pub fn available() -> Vec<VectorBuild> {
        Self::on_this_cpu().to_vec()
    }

    /// [`Self::available`], found once (the dispatchers ask for every state).
    fn on_this_cpu() -> &'static [VectorBuild] {
        static BUILDS: std::sync::OnceLock<Vec<VectorBuild>> = std::sync::OnceLock::new();
        BUILDS.get_or_init(Self::detect)
    }

    fn detect() -> Vec<VectorBuild> {
        let mut v = Vec::new();
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            let avx2 = has!("avx2") && has!("fma");
            if avx2 && has!("avx512f") && has!("avx512bw") && has!("avx512dq") && has!("avx512vl") {
                v.push(VectorBuild::Avx512);
            }
            if avx2 {
                v.push(VectorBuild::Avx2);
            }
        }
        v.push(VectorBuild::Portable);
        v
    }

    /// Panics unless this CPU can run the build: what makes calling its
    /// `target_feature` functions sound.
    pub fn assert_available(self) {
        assert!(
            Self::on_this_cpu().contains(&self),
            "this CPU cannot run the {self:?} build"
        );
    }
}

/// Defines `fn NAME(build: VectorBuild, args…)`, which runs `IMPL(build,
/// args…)` compiled for `build`, after asserting the CPU can run it. This is
/// the one place that knows each build's target features (beside
/// [`VectorBuild::available`], which detects them). `IMPL` should be
/// `#[inline(always)]`, so that its loops are compiled inside each build.
#[macro_export]
macro_rules! vector_dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) $(-> $r:ty)? => $imp:path) => {
        $(#[$m])*
        $vis fn $name(build: $crate::VectorBuild, $($a: $t),*) $(-> $r)? {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
            unsafe fn avx512($($a: $t),*) $(-> $r)? {
                $imp($crate::VectorBuild::Avx512, $($a),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2($($a: $t),*) $(-> $r)? {
                $imp($crate::VectorBuild::Avx2, $($a),*)
            }
            build.assert_available();
            match build {
                // SAFETY: the CPU has every feature of the build (asserted above).
                #[cfg(target_arch = "x86_64")]
                $crate::VectorBuild::Avx512 => unsafe { avx512($($a),*) },
                #[cfg(target_arch = "x86_64")]
                $crate::VectorBuild::Avx2 => unsafe { avx2($($a),*) },
                _ => $imp($crate::VectorBuild::Portable, $($a),*),
            }
        }
    };
}

/// The network's view of eight frames: each scaled to `side`×`side` as
/// Torch7 does, then quantised to 8 bits (`round(255·v)`), frames stacked.
pub fn preprocess_u8(frames: &[Frame], side: usize, range: &DepthRange) -> Vec<u8> {
    preprocess_u8_in(VectorBuild::detected(), frames, side, range)
}

vector_dispatch! {
    /// [`preprocess_u8`] in a given build (tests hold each to the portable
    /// one); panics where the CPU cannot run it.
    pub fn preprocess_u8_in(frames: &[Frame], side: usize, range: &DepthRange) -> Vec<u8>
        => preprocess_u8_impl
}

/// In the vector builds the row pass gathers.
#[inline(always)]
fn preprocess_u8_impl(
    build: VectorBuild,
    frames: &[Frame],
    side: usize,
    range: &DepthRange,
) -> Vec<u8> {
    let n = side * side;
    let mut out = vec![0u8; frames.len() * n];
    let mut scaled = vec![0.0f32; n];
    // Frames of one size share a scaler (its plans are made once).
    let mut scaler: Option<Scaler> = None;
    for (f, o) in frames.iter().zip(out.chunks_exact_mut(n.max(1))) {
        assert_eq!(f.pixels.len(), f.width * f.height, "image size");
        let s = match scaler.take() {
            Some(s) if (s.w, s.h) == (f.width, f.height) => s,
            _ => Scaler::new(f.width, f.height, side, side),
        };
        if f.bits == 16 {
            scale_frame(&s, build, f, |p| range.unit(p), &mut scaled);
        } else {
            // As `Frame::to_unit`: 8-bit samples over 255.
            scale_frame(&s, build, f, |p| p as f32 / 255.0, &mut scaled);
        }
        for (q, &v) in o.iter_mut().zip(&scaled) {
            *q = quantise(v);
        }
        scaler = Some(s);
    }
    out
}

/// `f` scaled by `s`, each sample taken to [0, 1] by `unit` as its row is
/// read (one body per conversion, so the inner loop has no branch).
#[inline(always)]
fn scale_frame(
    s: &Scaler,
    build: VectorBuild,
    f: &Frame,
    unit: impl Fn(u16) -> f32,
    out: &mut [f32],
) {
    let w = f.width;
    s.scale_rows_in(
        build,
        |r, row| {
            for (v, &p) in row.iter_mut().zip(&f.pixels[r * w..(r + 1) * w]) {
                *v = unit(p);
            }
        },
        out,
    );
}

/// `(255·v).round().clamp(0, 255) as u8`, bit for bit, without a call to
/// `roundf` for every sample (x86-64's baseline has no rounding
/// instruction): below 2²³ `x − trunc(x)` is exact, so comparing it with
/// ½ rounds half away from zero as `round` does. Without branches, and
/// truncating a value known to be in [0, 255], so that a loop of it
/// vectorises (a saturating `as` went one lane at a time in AVX2).
#[inline(always)]
pub fn quantise(v: f32) -> u8 {
    // `max` gives 0 for NaN (as `NaN as u8`) and for x ≤ 0; `clamp` would
    // keep the NaN.
    #[allow(clippy::manual_clamp)]
    let x = (v * 255.0).max(0.0).min(255.0);
    // SAFETY: x is finite and in [0, 255].
    let t = unsafe { x.to_int_unchecked::<u32>() };
    (t + u32::from(x - t as f32 >= 0.5)) as u8
}

/// The false-colour scale of depth: red at this distance (mm) or nearer…
pub const COLOUR_NEAR_MM: f32 = 500.0;
/// …blue at this one or farther.
pub const COLOUR_FAR_MM: f32 = 4000.0;

/// A depth reading in mm as a colour a person can read: near red through
/// green to far blue ([`COLOUR_NEAR_MM`]…[`COLOUR_FAR_MM`]), black for no
/// reading.
pub fn depth_colour(d: u16) -> [u8; 3] {
    if d == 0 {
        return [0, 0, 0];
    }
    let t = ((d as f32 - COLOUR_NEAR_MM) / (COLOUR_FAR_MM - COLOUR_NEAR_MM)).clamp(0.0, 1.0);
    let r = (255.0 * (1.0 - t).powf(0.8)) as u8;
    let g = (255.0 * (1.0 - (2.0 * t - 1.0).abs())) as u8;
    let b = (255.0 * t.powf(0.8)) as u8;
    [r, g, b]
}

/// A depth frame in false colour ([`depth_colour`]), RGB bytes.
pub fn false_colour(f: &Frame) -> Vec<u8> {
    f.pixels.iter().flat_map(|&d| depth_colour(d)).collect()
}

/// A grey frame beside its depth frame in false colour ([`false_colour`]),
/// as one RGB picture of `height` × 2·`width` × 3 bytes. Both frames have
/// the grey frame's size.
pub fn side_by_side_rgb(gray: &Frame, depth: &Frame) -> Vec<u8> {
    let (w, h) = (gray.width, gray.height);
    let dc = false_colour(depth);
    let mut rgb = Vec::with_capacity(2 * w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let v = gray.pixels[y * w + x] as u8;
            rgb.extend([v, v, v]);
        }
        rgb.extend_from_slice(&dc[y * w * 3..(y + 1) * w * 3]);
    }
    rgb
}
