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
    /// Delta prefilter, then zstd level 3.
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
    let (w, n) = (f.width, f.pixels.len());
    let delta = |i: usize| -> u16 {
        if i % w == 0 {
            f.pixels[i]
        } else {
            f.pixels[i].wrapping_sub(f.pixels[i - 1])
        }
    };
    if f.bits == 16 {
        let mut out = vec![0u8; 2 * n];
        for i in 0..n {
            let d = delta(i);
            out[i] = d as u8;
            out[n + i] = (d >> 8) as u8;
        }
        out
    } else {
        (0..n).map(|i| delta(i) as u8).collect()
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
    for i in 0..n {
        let d = if bits == 16 {
            bytes[i] as u16 | (bytes[n + i] as u16) << 8
        } else {
            bytes[i] as u16
        };
        px[i] = if i % w == 0 {
            d
        } else if bits == 16 {
            px[i - 1].wrapping_add(d)
        } else {
            (px[i - 1] as u8).wrapping_add(d as u8) as u16
        };
    }
    Ok(px)
}

/// Encodes a frame.
pub fn encode(f: &Frame, codec: Codec) -> Vec<u8> {
    match codec {
        Codec::Png => {
            let mut out = Vec::new();
            let mut enc = png::Encoder::new(&mut out, f.width as u32, f.height as u32);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(if f.bits == 16 {
                png::BitDepth::Sixteen
            } else {
                png::BitDepth::Eight
            });
            let data: Vec<u8> = if f.bits == 16 {
                f.pixels.iter().flat_map(|p| p.to_be_bytes()).collect()
            } else {
                f.pixels.iter().map(|&p| p as u8).collect()
            };
            let mut w = enc.write_header().expect("PNG header into memory");
            w.write_image_data(&data).expect("PNG data into memory");
            w.finish().expect("PNG end into memory");
            out
        }
        Codec::Zstd => zstd::bulk::compress(&prefilter(f), 3).expect("zstd into memory"),
        Codec::Lz4 => lz4_flex::compress_prepend_size(&prefilter(f)),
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
