//! Lossless frame codecs for dataset blobs.
//!
//! `zstd` and `lz4` run on a prefiltered frame: each pixel minus its left
//! neighbour (wrapping), 16-bit frames split into a low-byte and a high-byte
//! plane, so that the smooth surfaces of depth frames become long runs of
//! small values. `png` is the frame as a grey PNG. `mdqn dataset codecs`
//! measures the three on real or simulated frames; the default is zstd.

use mdqn_frames::Frame;

/// A frame codec.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Codec {
    /// Grey PNG (8 or 16 bits).
    Png,
    /// Delta prefilter, then zstd (level [`ZSTD_LEVEL`]).
    Zstd,
    /// Delta prefilter, then LZ4.
    Lz4,
}

impl Codec {
    /// All codecs, for measurements.
    pub const ALL: [Codec; 3] = [Codec::Png, Codec::Zstd, Codec::Lz4];

    /// Name stored in the dataset.
    pub fn name(self) -> &'static str {
        match self {
            Codec::Png => "png",
            Codec::Zstd => "zstd-delta",
            Codec::Lz4 => "lz4-delta",
        }
    }

    /// The codec of a stored name.
    pub fn from_name(s: &str) -> Option<Codec> {
        Codec::ALL.into_iter().find(|c| c.name() == s)
    }
}

/// A frame that does not decode.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct CodecError(pub String);

fn prefilter(f: &Frame) -> Vec<u8> {
    let (w, n) = (f.width.max(1), f.pixels.len());
    if f.bits == 16 {
        let mut out = vec![0u8; 2 * n];
        let (lo, hi) = out.split_at_mut(n);
        for (r, row) in f.pixels.chunks(w).enumerate() {
            let mut prev = 0u16;
            for (x, &p) in row.iter().enumerate() {
                let d = p.wrapping_sub(prev);
                lo[r * w + x] = d as u8;
                hi[r * w + x] = (d >> 8) as u8;
                prev = p;
            }
        }
        out
    } else {
        let mut out = vec![0u8; n];
        for (r, row) in f.pixels.chunks(w).enumerate() {
            let mut prev = 0u8;
            for (x, &p) in row.iter().enumerate() {
                out[r * w + x] = (p as u8).wrapping_sub(prev);
                prev = p as u8;
            }
        }
        out
    }
}

fn unfilter(bytes: &[u8], w: usize, h: usize, bits: u8) -> Result<Vec<u16>, CodecError> {
    let n = w * h;
    let want = if bits == 16 { 2 * n } else { n };
    if bytes.len() != want {
        return Err(CodecError(format!(
            "{} bytes for a {w}x{h} {bits}-bit frame ({want} expected)",
            bytes.len()
        )));
    }
    let mut px = vec![0u16; n];
    if n == 0 {
        return Ok(px);
    }
    // A running sum along each row undoes the left-neighbour difference.
    if bits == 16 {
        let (lo, hi) = bytes.split_at(n);
        for ((row, l), hh) in px.chunks_mut(w).zip(lo.chunks(w)).zip(hi.chunks(w)) {
            let mut acc = 0u16;
            for ((p, &a), &b) in row.iter_mut().zip(l).zip(hh) {
                acc = acc.wrapping_add(a as u16 | (b as u16) << 8);
                *p = acc;
            }
        }
    } else {
        for (row, d) in px.chunks_mut(w).zip(bytes.chunks(w)) {
            let mut acc = 0u8;
            for (p, &v) in row.iter_mut().zip(d) {
                acc = acc.wrapping_add(v);
                *p = acc as u16;
            }
        }
    }
    Ok(px)
}

/// zstd's level for frames and states. Level 1 (zstd's fast strategy)
/// compressed a simulated day's frames and states slightly smaller than
/// level 3 (151.1 against 151.9 MB, 54.8 against 57.3 MB for 300 steps)
/// and its data-generation phase ran 10 % faster.
pub const ZSTD_LEVEL: i32 = 1;

thread_local! {
    /// A thread's zstd context at [`ZSTD_LEVEL`], reused: a fresh one for
    /// each frame allocated and cleared its tables every time.
    static COMPRESSOR: std::cell::RefCell<Option<zstd::bulk::Compressor<'static>>> =
        const { std::cell::RefCell::new(None) };
}

/// `bytes` compressed by zstd at [`ZSTD_LEVEL`] (the same bytes as
/// `zstd::bulk::compress`).
fn zstd_compress(bytes: &[u8]) -> Vec<u8> {
    COMPRESSOR.with(|c| {
        c.borrow_mut()
            .get_or_insert_with(|| zstd::bulk::Compressor::new(ZSTD_LEVEL).expect("a zstd context"))
            .compress(bytes)
            .expect("zstd into memory")
    })
}

/// Encodes a frame.
pub fn encode(f: &Frame, codec: Codec) -> Vec<u8> {
    match codec {
        Codec::Png => mdqn_frames::encode_png(f).expect("PNG into memory"),
        Codec::Zstd => zstd_compress(&prefilter(f)),
        Codec::Lz4 => lz4_flex::compress_prepend_size(&prefilter(f)),
    }
}

/// Compresses an 8-bit plane of rows `width` wide (the replay memory's
/// preprocessed states): the left-neighbour prefilter, then zstd.
pub fn encode_plane(plane: &[u8], width: usize) -> Vec<u8> {
    let mut delta = vec![0u8; plane.len()];
    for (d, row) in delta
        .chunks_mut(width.max(1))
        .zip(plane.chunks(width.max(1)))
    {
        let mut prev = 0u8;
        for (o, &p) in d.iter_mut().zip(row) {
            *o = p.wrapping_sub(prev);
            prev = p;
        }
    }
    zstd_compress(&delta)
}

/// Undoes [`encode_plane`]: exactly `len` bytes, rows `width` wide.
pub fn decode_plane(bytes: &[u8], width: usize, len: usize) -> Result<Vec<u8>, CodecError> {
    let mut plane = vec![0u8; len];
    let n = zstd::bulk::decompress_to_buffer(bytes, &mut plane[..])
        .map_err(|e| CodecError(format!("zstd: {e}")))?;
    if n != len {
        return Err(CodecError(format!("{n} bytes where {len} were expected")));
    }
    undo_left_delta(&mut plane, width);
    Ok(plane)
}

/// Undoes [`encode_plane`]'s prefilter in place, rows `width` wide: each
/// byte becomes the wrapping sum of its row up to it. The replay memory
/// runs this on each state of every minibatch, so it is vectorised where
/// the CPU has AVX-512 BW (a prefix sum 64 bytes at a time) or AVX2 (32).
pub fn undo_left_delta(plane: &mut [u8], width: usize) {
    undo_left_delta_in(mdqn_frames::VectorBuild::detected(), plane, width)
}

/// [`undo_left_delta`] in a given build (the tests hold each to the byte
/// loop); panics where the CPU cannot run it.
pub fn undo_left_delta_in(build: mdqn_frames::VectorBuild, plane: &mut [u8], width: usize) {
    let width = width.max(1);
    build.assert_available();
    match build {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the AVX-512 build's CPU has AVX-512 F and BW (asserted).
        mdqn_frames::VectorBuild::Avx512 => unsafe { undo_left_delta_avx512(plane, width) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the AVX2 build's CPU has AVX2 (asserted).
        mdqn_frames::VectorBuild::Avx2 => unsafe { undo_left_delta_avx2(plane, width) },
        _ => undo_left_delta_portable(plane, width),
    }
}

/// [`undo_left_delta`] one byte at a time (the reference of the tests).
pub fn undo_left_delta_portable(plane: &mut [u8], width: usize) {
    for row in plane.chunks_mut(width.max(1)) {
        running_sum(row, 0);
    }
}

/// Each byte of `bytes` becomes the wrapping sum of `acc` and the bytes up
/// to it.
fn running_sum(bytes: &mut [u8], mut acc: u8) {
    for p in bytes {
        acc = acc.wrapping_add(*p);
        *p = acc;
    }
}

/// Each 32 bytes: prefix sums within the two 128-bit lanes, the low lane's
/// total added to the high lane, then the row's sum so far; the row's last
/// bytes past a whole block one at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn undo_left_delta_avx2(plane: &mut [u8], width: usize) {
    use std::arch::x86_64::*;
    let last_of_lane = _mm256_set1_epi8(15);
    for row in plane.chunks_mut(width) {
        let mut carry = _mm256_setzero_si256();
        let whole = row.len() / 32 * 32;
        for block in row[..whole].chunks_exact_mut(32) {
            let p = block.as_mut_ptr() as *mut __m256i;
            // SAFETY: the block is 32 bytes.
            let mut v = unsafe { _mm256_loadu_si256(p) };
            v = _mm256_add_epi8(v, _mm256_bslli_epi128::<1>(v));
            v = _mm256_add_epi8(v, _mm256_bslli_epi128::<2>(v));
            v = _mm256_add_epi8(v, _mm256_bslli_epi128::<4>(v));
            v = _mm256_add_epi8(v, _mm256_bslli_epi128::<8>(v));
            // The low lane's total over the high lane (zeros below).
            let t = _mm256_shuffle_epi8(v, last_of_lane);
            v = _mm256_add_epi8(v, _mm256_permute2x128_si256::<0x08>(t, t));
            v = _mm256_add_epi8(v, carry);
            // SAFETY: as the load.
            unsafe { _mm256_storeu_si256(p, v) };
            let l = _mm256_shuffle_epi8(v, last_of_lane);
            carry = _mm256_permute2x128_si256::<0x11>(l, l);
        }
        let acc = if whole > 0 { row[whole - 1] } else { 0 };
        running_sum(&mut row[whole..], acc);
    }
}

/// Each 64 bytes: prefix sums within the four 128-bit lanes (shifts by 1,
/// 2, 4 and 8 bytes), then each lane's total added to the lanes above it,
/// then the sum of the row so far (`carry`, the previous block's last byte).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn undo_left_delta_avx512(plane: &mut [u8], width: usize) {
    use std::arch::x86_64::*;
    let zero = _mm512_setzero_si512();
    let last_of_lane = _mm512_set1_epi8(15);
    for row in plane.chunks_mut(width) {
        let mut carry = zero;
        for block in row.chunks_mut(64) {
            let mask: __mmask64 = if block.len() == 64 {
                !0
            } else {
                (1u64 << block.len()) - 1
            };
            let p = block.as_mut_ptr() as *mut i8;
            // SAFETY: the mask covers only the block's bytes.
            let mut v = unsafe { _mm512_maskz_loadu_epi8(mask, p) };
            v = _mm512_add_epi8(v, _mm512_bslli_epi128::<1>(v));
            v = _mm512_add_epi8(v, _mm512_bslli_epi128::<2>(v));
            v = _mm512_add_epi8(v, _mm512_bslli_epi128::<4>(v));
            v = _mm512_add_epi8(v, _mm512_bslli_epi128::<8>(v));
            // Lane totals, each broadcast over its lane, moved up one, two
            // and three lanes (zeros shifted in).
            let t = _mm512_shuffle_epi8(v, last_of_lane);
            v = _mm512_add_epi8(v, _mm512_alignr_epi64::<6>(t, zero));
            v = _mm512_add_epi8(v, _mm512_alignr_epi64::<4>(t, zero));
            v = _mm512_add_epi8(v, _mm512_alignr_epi64::<2>(t, zero));
            v = _mm512_add_epi8(v, carry);
            // SAFETY: as the load.
            unsafe { _mm512_mask_storeu_epi8(p, mask, v) };
            let l = _mm512_shuffle_epi8(v, last_of_lane);
            carry = _mm512_shuffle_i32x4::<0xFF>(l, l);
        }
    }
}

/// Decodes a frame of known size and depth.
pub fn decode(
    bytes: &[u8],
    codec: Codec,
    width: usize,
    height: usize,
    bits: u8,
) -> Result<Frame, CodecError> {
    let raw_len = width * height * if bits == 16 { 2 } else { 1 };
    let pixels = match codec {
        Codec::Png => {
            let dec = png::Decoder::new(std::io::Cursor::new(bytes));
            let mut r = dec
                .read_info()
                .map_err(|e| CodecError(format!("PNG: {e}")))?;
            let mut buf = vec![
                0;
                r.output_buffer_size()
                    .ok_or_else(|| CodecError("PNG too large".into()))?
            ];
            let info = r
                .next_frame(&mut buf)
                .map_err(|e| CodecError(format!("PNG: {e}")))?;
            if (info.width as usize, info.height as usize) != (width, height) {
                return Err(CodecError(format!(
                    "PNG is {}x{}, expected {width}x{height}",
                    info.width, info.height
                )));
            }
            let data = &buf[..info.buffer_size()];
            if bits == 16 {
                data.chunks_exact(2)
                    .map(|c| u16::from_be_bytes([c[0], c[1]]))
                    .collect()
            } else {
                data.iter().map(|&b| b as u16).collect()
            }
        }
        Codec::Zstd => {
            let raw = zstd::bulk::decompress(bytes, raw_len)
                .map_err(|e| CodecError(format!("zstd: {e}")))?;
            unfilter(&raw, width, height, bits)?
        }
        Codec::Lz4 => {
            let raw = lz4_flex::decompress_size_prepended(bytes)
                .map_err(|e| CodecError(format!("lz4: {e}")))?;
            unfilter(&raw, width, height, bits)?
        }
    };
    if pixels.len() != width * height {
        return Err(CodecError(format!(
            "{} pixels for a {width}x{height} frame",
            pixels.len()
        )));
    }
    Ok(Frame {
        width,
        height,
        bits,
        pixels,
    })
}
