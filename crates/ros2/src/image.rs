//! `sensor_msgs/Image` to and from mdqn's frames.

use mdqn_frames::Frame;

use crate::msgs::{Header, Image};

/// An image mdqn cannot use as a camera frame.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("{0}")]
pub struct ImageError(pub String);

/// A grey frame from `mono8`, `rgb8` or `bgr8` (luma, ITU-R BT.601).
pub fn grey_frame(m: &Image) -> Result<Frame, ImageError> {
    let (w, h) = (m.width as usize, m.height as usize);
    let channels = match m.encoding.as_str() {
        "mono8" | "8UC1" => 1,
        "rgb8" | "bgr8" => 3,
        other => {
            return Err(ImageError(format!(
                "encoding {other:?}; a grey camera must send mono8, rgb8 or bgr8"
            )))
        }
    };
    let row = check(m, channels)?;
    let mut pixels = Vec::with_capacity(w * h);
    for r in 0..h {
        let line = &m.data[r * row..r * row + w * channels];
        if channels == 1 {
            pixels.extend(line.iter().map(|&v| v as u16));
        } else {
            let (ri, bi) = if m.encoding == "rgb8" { (0, 2) } else { (2, 0) };
            pixels.extend(line.chunks_exact(3).map(|p| {
                ((299 * p[ri] as u32 + 587 * p[1] as u32 + 114 * p[bi] as u32 + 500) / 1000) as u16
            }));
        }
    }
    Ok(Frame {
        width: w,
        height: h,
        bits: 8,
        pixels,
    })
}

/// A 16-bit depth frame in millimetres from `16UC1` (mm) or `32FC1`
/// (metres; NaN and non-positive readings become 0, no reading).
pub fn depth_frame(m: &Image) -> Result<Frame, ImageError> {
    let (w, h) = (m.width as usize, m.height as usize);
    let bytes = match m.encoding.as_str() {
        "16UC1" | "mono16" => 2,
        "32FC1" => 4,
        other => {
            return Err(ImageError(format!(
                "encoding {other:?}; a depth camera must send 16UC1 (mm) or 32FC1 (m)"
            )))
        }
    };
    let row = check(m, bytes)?;
    let big = m.is_bigendian != 0;
    let mut pixels = Vec::with_capacity(w * h);
    for r in 0..h {
        let line = &m.data[r * row..r * row + w * bytes];
        if bytes == 2 {
            pixels.extend(line.chunks_exact(2).map(|p| {
                if big {
                    u16::from_be_bytes([p[0], p[1]])
                } else {
                    u16::from_le_bytes([p[0], p[1]])
                }
            }));
        } else {
            pixels.extend(line.chunks_exact(4).map(|p| {
                let b = [p[0], p[1], p[2], p[3]];
                let metres = if big {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                };
                if metres.is_finite() && metres > 0.0 {
                    (metres * 1000.0).round().min(65535.0) as u16
                } else {
                    0
                }
            }));
        }
    }
    Ok(Frame {
        width: w,
        height: h,
        bits: 16,
        pixels,
    })
}

fn check(m: &Image, bytes_per_pixel: usize) -> Result<usize, ImageError> {
    let (w, h) = (m.width as usize, m.height as usize);
    if w == 0 || h == 0 || w > 8192 || h > 8192 {
        return Err(ImageError(format!("a {w}x{h} image")));
    }
    let row = m.step as usize;
    if row < w * bytes_per_pixel {
        return Err(ImageError(format!(
            "step {row} is shorter than a row of {w} pixels of {bytes_per_pixel} bytes"
        )));
    }
    if m.data.len() < row * (h - 1) + w * bytes_per_pixel {
        return Err(ImageError(format!(
            "{} bytes of data for {h} rows of step {row}",
            m.data.len()
        )));
    }
    Ok(row)
}

/// An image message of a frame: 8-bit as `mono8`, 16-bit as `16UC1`.
pub fn image_of(f: &Frame, header: Header) -> Image {
    let (encoding, data): (&str, Vec<u8>) = if f.bits == 16 {
        (
            "16UC1",
            f.pixels.iter().flat_map(|p| p.to_le_bytes()).collect(),
        )
    } else {
        ("mono8", f.pixels.iter().map(|&p| p as u8).collect())
    };
    Image {
        header,
        height: f.height as u32,
        width: f.width as u32,
        encoding: encoding.into(),
        is_bigendian: 0,
        step: (f.width * if f.bits == 16 { 2 } else { 1 }) as u32,
        data,
    }
}
