//! A state's frames as a judge sees them: each camera's eight frames as an
//! animation (GIF) and as a strip side by side (PNG), depth in the false
//! colours of `mdqn sim render`.

use mdqn_frames::{depth_colour, Frame, COLOUR_FAR_MM, COLOUR_NEAR_MM};

/// A camera of a step, by its name in the dataset.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Cam {
    /// The grey camera.
    Gray,
    /// The depth camera.
    Depth,
}

impl Cam {
    /// Its name in the dataset's `step_frames`.
    pub fn name(self) -> &'static str {
        match self {
            Cam::Gray => "gray",
            Cam::Depth => "depth",
        }
    }
}

/// What a picture of a state shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Picture {
    /// The eight frames playing.
    Animation,
    /// The eight frames side by side.
    Strip,
}

/// The picture a file name of the page names: `gray.gif`, `depth.gif`,
/// `gray-strip.png` or `depth-strip.png`, and nothing else.
pub fn parse_file(name: &str) -> Option<(Cam, Picture)> {
    Some(match name {
        "gray.gif" => (Cam::Gray, Picture::Animation),
        "depth.gif" => (Cam::Depth, Picture::Animation),
        "gray-strip.png" => (Cam::Gray, Picture::Strip),
        "depth-strip.png" => (Cam::Depth, Picture::Strip),
        _ => return None,
    })
}

/// The file name of a picture, as [`parse_file`] reads it.
pub fn file_name(cam: Cam, picture: Picture) -> String {
    match picture {
        Picture::Animation => format!("{}.gif", cam.name()),
        Picture::Strip => format!("{}-strip.png", cam.name()),
    }
}

/// Hundredths of a second each frame of an animation shows.
const FRAME_DELAY: u16 = 20;
/// Pixels between two frames of a strip.
const STRIP_GAP: usize = 4;
/// Levels of the depth palette for readings (index 0 is "no reading").
const DEPTH_LEVELS: usize = 255;

/// 256 colours (r, g, b) and each pixel's index into them: grey frames (and
/// 8-bit depth, which is already a picture) as grey levels, 16-bit depth in
/// millimetres in false colour.
fn indexed(cam: Cam, f: &Frame) -> (Vec<u8>, Vec<u8>) {
    if cam == Cam::Depth && f.bits == 16 {
        let palette: Vec<u8> = (0..=DEPTH_LEVELS)
            .flat_map(|i| {
                if i == 0 {
                    depth_colour(0)
                } else {
                    let t = (i - 1) as f32 / (DEPTH_LEVELS - 1) as f32;
                    let mm = COLOUR_NEAR_MM + t * (COLOUR_FAR_MM - COLOUR_NEAR_MM);
                    depth_colour(mm.round().max(1.0) as u16)
                }
            })
            .collect();
        let index = f
            .pixels
            .iter()
            .map(|&d| {
                if d == 0 {
                    return 0;
                }
                let t = ((d as f32 - COLOUR_NEAR_MM) / (COLOUR_FAR_MM - COLOUR_NEAR_MM))
                    .clamp(0.0, 1.0);
                1 + (t * (DEPTH_LEVELS - 1) as f32).round() as u8
            })
            .collect();
        (palette, index)
    } else {
        let palette = (0..=255u8).flat_map(|v| [v, v, v]).collect();
        let shift = if f.bits == 16 { 8 } else { 0 };
        let index = f.pixels.iter().map(|&p| (p >> shift) as u8).collect();
        (palette, index)
    }
}

/// The size the frames share.
fn size_of(frames: &[Frame]) -> Result<(usize, usize), String> {
    let first = frames.first().ok_or("no frames")?;
    let (w, h) = (first.width, first.height);
    if w == 0 || h == 0 || w > u16::MAX as usize / 8 || h > u16::MAX as usize {
        return Err(format!("frames of {w}×{h} pixels cannot be shown"));
    }
    if let Some(f) = frames.iter().find(|f| (f.width, f.height) != (w, h)) {
        return Err(format!(
            "frames of different sizes ({w}×{h} and {}×{})",
            f.width, f.height
        ));
    }
    Ok((w, h))
}

/// A camera's frames as the picture: GIF bytes for an animation, PNG for a
/// strip.
pub fn render(cam: Cam, picture: Picture, frames: &[Frame]) -> Result<Vec<u8>, String> {
    let (w, h) = size_of(frames)?;
    match picture {
        Picture::Animation => animation(cam, frames, w, h),
        Picture::Strip => strip(cam, frames, w, h),
    }
}

fn animation(cam: Cam, frames: &[Frame], w: usize, h: usize) -> Result<Vec<u8>, String> {
    let err = |e: gif::EncodingError| format!("encoding a GIF: {e}");
    let mut out = Vec::new();
    {
        let mut enc = gif::Encoder::new(&mut out, w as u16, h as u16, &[]).map_err(err)?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(err)?;
        for f in frames {
            let (palette, index) = indexed(cam, f);
            let frame = gif::Frame {
                width: w as u16,
                height: h as u16,
                delay: FRAME_DELAY,
                palette: Some(palette),
                buffer: std::borrow::Cow::Owned(index),
                ..gif::Frame::default()
            };
            enc.write_frame(&frame).map_err(err)?;
        }
    }
    Ok(out)
}

fn strip(cam: Cam, frames: &[Frame], w: usize, h: usize) -> Result<Vec<u8>, String> {
    let n = frames.len();
    let width = n * w + (n - 1) * STRIP_GAP;
    let mut rgb = vec![255u8; width * h * 3];
    for (k, f) in frames.iter().enumerate() {
        let (palette, index) = indexed(cam, f);
        let x0 = k * (w + STRIP_GAP);
        for y in 0..h {
            for x in 0..w {
                let c = index[y * w + x] as usize * 3;
                let o = (y * width + x0 + x) * 3;
                rgb[o..o + 3].copy_from_slice(&palette[c..c + 3]);
            }
        }
    }
    let err = |e: png::EncodingError| format!("encoding a PNG: {e}");
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, width as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc.write_header().map_err(err)?;
    wr.write_image_data(&rgb).map_err(err)?;
    wr.finish().map_err(err)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(bits: u8, f: impl Fn(usize, usize) -> u16) -> Vec<Frame> {
        (0..8)
            .map(|k| Frame {
                width: 6,
                height: 4,
                bits,
                pixels: (0..24).map(|i| f(k, i)).collect(),
            })
            .collect()
    }

    /// The animation holds the eight frames, each pixel in the colour of its
    /// reading; the strip is eight frames wide with gaps between them.
    #[test]
    fn pictures_decode_to_the_frames() {
        let depth = frames(16, |k, i| if i == 0 { 0 } else { 500 + 400 * k as u16 });
        let gif_bytes = render(Cam::Depth, Picture::Animation, &depth).unwrap();
        let mut opts = gif::DecodeOptions::new();
        opts.set_color_output(gif::ColorOutput::RGBA);
        let mut dec = opts.read_info(&gif_bytes[..]).unwrap();
        let mut n = 0;
        while let Some(frame) = dec.read_next_frame().unwrap() {
            assert_eq!((frame.width, frame.height), (6, 4));
            assert_eq!(&frame.buffer[..3], &[0, 0, 0], "no reading is black");
            let want = depth_colour(500 + 400 * n as u16);
            for (c, w) in frame.buffer[4..7].iter().zip(want) {
                assert!((*c as i32 - w as i32).abs() <= 3, "frame {n}: {c} vs {w}");
            }
            n += 1;
        }
        assert_eq!(n, 8);

        let grey = frames(8, |k, i| (10 * k + i) as u16);
        let png_bytes = render(Cam::Gray, Picture::Strip, &grey).unwrap();
        let mut reader = png::Decoder::new(std::io::Cursor::new(png_bytes))
            .read_info()
            .unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (8 * 6 + 7 * 4, 4));
        // Frame 3's pixel 5 (row 0, column 5), grey 35.
        let x = 3 * (6 + 4) + 5;
        assert_eq!(&buf[x * 3..x * 3 + 3], &[35, 35, 35]);
    }

    #[test]
    fn only_the_four_pictures_have_names() {
        for cam in [Cam::Gray, Cam::Depth] {
            for p in [Picture::Animation, Picture::Strip] {
                assert_eq!(parse_file(&file_name(cam, p)), Some((cam, p)));
            }
        }
        for bad in [
            "",
            "gray",
            "../gray.gif",
            "gray.gif/",
            "GRAY.GIF",
            "colour.gif",
        ] {
            assert_eq!(parse_file(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn frames_of_different_sizes_are_refused() {
        let mut fs = frames(8, |_, _| 0);
        fs[7].width = 5;
        fs[7].pixels.truncate(20);
        assert!(render(Cam::Gray, Picture::Strip, &fs)
            .unwrap_err()
            .contains("different sizes"));
    }
}
