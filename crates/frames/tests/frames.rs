//! Frames: Torch7's scaling, PNG reading and writing, the authors' naming.
#![allow(clippy::needless_range_loop)] // the reference is written as generic/image.c is

use mdqn_frames::{
    frame_path, load_state, quantise, read_png, scale_bilinear_torch, steps_in, write_png, Camera,
    Frame, FrameError, Preprocessor,
};

/// Torch7's algorithm written out directly, one line at a time with strides,
/// as generic/image.c does it: the reference for the planned version.
fn reference_line(src: &[f32], dl: usize) -> Vec<f32> {
    let sl = src.len();
    let mut dst = vec![0.0f32; dl];
    if dl > sl {
        let scale = (sl - 1) as f32 / (dl - 1) as f32;
        for di in 0..dl - 1 {
            let mut sf = di as f32 * scale;
            let si = sf as usize;
            sf -= si as f32;
            dst[di] = (1.0 - sf) * src[si] + sf * src[si + 1];
        }
        dst[dl - 1] = src[sl - 1];
    } else if dl < sl {
        let scale = sl as f32 / dl as f32;
        let (mut si0_i, mut si0_f) = (0usize, 0.0f32);
        for di in 0..dl {
            let mut si1_f = (di + 1) as f32 * scale;
            let si1_i = si1_f as usize;
            si1_f -= si1_i as f32;
            let mut acc = (1.0 - si0_f) * src[si0_i];
            let mut n = 1.0 - si0_f;
            for &v in &src[si0_i + 1..si1_i] {
                acc += v;
                n += 1.0;
            }
            if si1_i < sl {
                acc += si1_f * src[si1_i];
                n += si1_f;
            }
            dst[di] = acc / n;
            si0_i = si1_i;
            si0_f = si1_f;
        }
    } else {
        dst.copy_from_slice(src);
    }
    dst
}

fn reference_scale(src: &[f32], w: usize, h: usize, dw: usize, dh: usize) -> Vec<f32> {
    let mut tmp = vec![0.0; dw * h];
    for r in 0..h {
        tmp[r * dw..(r + 1) * dw].copy_from_slice(&reference_line(&src[r * w..(r + 1) * w], dw));
    }
    let mut out = vec![0.0; dw * dh];
    for c in 0..dw {
        let col: Vec<f32> = (0..h).map(|r| tmp[r * dw + c]).collect();
        for (r, v) in reference_line(&col, dh).into_iter().enumerate() {
            out[r * dw + c] = v;
        }
    }
    out
}

#[test]
fn scaling_matches_torch7_bit_for_bit() {
    let img: Vec<f32> = (0..320 * 240)
        .map(|i| ((i * 37 % 256) as f32) / 255.0)
        .collect();
    for (dw, dh) in [(198, 198), (640, 480), (320, 240), (100, 300)] {
        assert_eq!(
            scale_bilinear_torch(&img, 320, 240, dw, dh),
            reference_scale(&img, 320, 240, dw, dh),
            "{dw}x{dh}"
        );
    }
}

#[test]
fn scaling_by_hand() {
    // Shrinking 4 -> 2 averages pairs; 3 -> 2 weighs the middle sample half.
    assert_eq!(
        scale_bilinear_torch(&[1.0, 3.0, 5.0, 7.0], 4, 1, 2, 1),
        vec![2.0, 6.0]
    );
    let v = scale_bilinear_torch(&[0.0, 3.0, 6.0], 3, 1, 2, 1);
    assert!(
        (v[0] - 1.0).abs() < 1e-6 && (v[1] - 5.0).abs() < 1e-6,
        "{v:?}"
    );
    // Enlarging 2 -> 3 keeps the ends and interpolates the middle.
    assert_eq!(
        scale_bilinear_torch(&[0.0, 1.0], 2, 1, 3, 1),
        vec![0.0, 0.5, 1.0]
    );
    // A constant image stays constant.
    let c = scale_bilinear_torch(&vec![0.25; 320 * 240], 320, 240, 198, 198);
    assert!(c.iter().all(|&v| (v - 0.25).abs() < 1e-6));
}

#[test]
fn png_round_trip_and_errors() {
    let dir = tempfile::tempdir().unwrap();
    let f8 = Frame {
        width: 5,
        height: 3,
        bits: 8,
        pixels: (0..15).map(|i| i * 17).collect(),
    };
    let f16 = Frame {
        width: 4,
        height: 2,
        bits: 16,
        pixels: vec![0, 1, 500, 1000, 4000, 65535, 12, 7],
    };
    for f in [&f8, &f16] {
        let p = dir.path().join(format!("f{}.png", f.bits));
        write_png(&p, f).unwrap();
        assert_eq!(&read_png(&p).unwrap(), f);
    }
    assert_eq!(f8.to_unit()[1], 17.0 / 255.0);
    let bad = dir.path().join("bad.png");
    std::fs::write(&bad, b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let e = read_png(&bad).unwrap_err();
    assert!(
        matches!(e, FrameError::Decode { .. }) && e.to_string().contains("bad.png"),
        "{e}"
    );
    assert!(matches!(
        read_png(&dir.path().join("absent.png")).unwrap_err(),
        FrameError::Io { .. }
    ));
}

#[test]
fn steps_are_found_and_incomplete_steps_refused() {
    let dir = tempfile::tempdir().unwrap();
    let f = Frame {
        width: 320,
        height: 240,
        bits: 8,
        pixels: vec![128; 320 * 240],
    };
    for i in 1..=8 {
        write_png(&frame_path(dir.path(), Camera::Depth, 42, i), &f).unwrap();
    }
    for i in 1..=7 {
        write_png(&frame_path(dir.path(), Camera::Gray, 42, i), &f).unwrap();
    }
    assert_eq!(steps_in(dir.path(), Camera::Depth).unwrap(), vec![42]);
    let s = load_state(dir.path(), Camera::Depth, 42, &Preprocessor::default()).unwrap();
    assert_eq!(s.len(), 8 * 198 * 198);
    assert!(s.iter().all(|&v| (v - 128.0 / 255.0).abs() < 1e-6));
    let e = load_state(dir.path(), Camera::Gray, 42, &Preprocessor::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("image_42_8.png is missing"), "{e}");
    // One frame of another size among a step's: refused, naming it.
    let small = Frame {
        width: 50,
        height: 40,
        bits: 8,
        pixels: vec![128; 50 * 40],
    };
    write_png(&frame_path(dir.path(), Camera::Gray, 42, 8), &small).unwrap();
    write_png(&frame_path(dir.path(), Camera::Gray, 42, 3), &small).unwrap();
    let e = load_state(dir.path(), Camera::Gray, 42, &Preprocessor::default()).unwrap_err();
    assert!(e.is_bad_input());
    let e = e.to_string();
    assert!(
        e.contains("image_42_3.png is 50×40, but") && e.contains("image_42_1.png is 320×240"),
        "{e}"
    );
}

/// CRC-32 of PNG chunks (ISO 3309), bit by bit.
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

#[test]
fn a_huge_png_is_refused_before_it_is_decoded() {
    // A few hundred bytes that claim 60000×60000 grey pixels.
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut chunk = |kind: &[u8], data: &[u8]| {
        png.extend((data.len() as u32).to_be_bytes());
        let body: Vec<u8> = kind.iter().chain(data).copied().collect();
        png.extend(&body);
        png.extend(crc32(&body).to_be_bytes());
    };
    let mut ihdr = Vec::new();
    ihdr.extend(60_000u32.to_be_bytes());
    ihdr.extend(60_000u32.to_be_bytes());
    ihdr.extend([8, 0, 0, 0, 0]);
    chunk(b"IHDR", &ihdr);
    chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]);
    chunk(b"IEND", &[]);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.png");
    std::fs::write(&path, &png).unwrap();
    let t = std::time::Instant::now();
    let e = read_png(&path).unwrap_err().to_string();
    assert!(
        e.contains("huge.png") && e.contains("60000×60000") && e.contains("scale it down"),
        "{e}"
    );
    assert!(t.elapsed() < std::time::Duration::from_secs(1));
}

#[test]
fn quantising_rounds_as_round_then_clamp_does() {
    let reference = |v: f32| (v * 255.0).round().clamp(0.0, 255.0) as u8;
    let check = |v: f32| assert_eq!(quantise(v), reference(v), "{v:e} ({:#x})", v.to_bits());
    // Every f32 of 255·v in [0, 1) and in [127, 256), where ties to ½ lie
    // closest together, then a thousand ulps each side of every k + ½.
    let dense = |lo: f32, hi: f32| (lo.to_bits()..hi.to_bits()).map(|b| f32::from_bits(b) / 255.0);
    dense(0.0, 1.0).step_by(7).for_each(check);
    dense(127.0, 256.0).for_each(check);
    for k in 0..=256 {
        let tie = (k as f32 + 0.5).to_bits();
        for b in tie - 1000..tie + 1000 {
            check(f32::from_bits(b) / 255.0);
            check(f32::from_bits(b));
        }
    }
    for v in [
        0.0,
        -0.0,
        -1e-9,
        -0.5 / 255.0,
        1.0,
        1.0 + f32::EPSILON,
        2.0,
        1e30,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        f32::MIN_POSITIVE,
    ] {
        check(v);
    }
}

#[test]
fn preprocessing_is_scaling_then_quantising_each_frame() {
    // The reference: each frame in [0, 1], scaled, rounded, one at a time.
    let range = mdqn_frames::DepthRange::default();
    let reference = |frames: &[Frame], side: usize| -> Vec<u8> {
        frames
            .iter()
            .flat_map(|f| {
                let unit = mdqn_frames::frame_unit(f, &range);
                scale_bilinear_torch(&unit, f.width, f.height, side, side)
                    .into_iter()
                    .map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8)
            })
            .collect()
    };
    let mut x = 12345u32;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        x
    };
    // Shrinking 8- and 16-bit frames, frames of two sizes in one state,
    // enlarging, and shrinking by more than the fast row pass's 2.5×.
    for (sizes, bits) in [
        (vec![(640, 480), (640, 480)], 8u8),
        (vec![(320, 240); 8], 8u8),
        (vec![(320, 240); 8], 16),
        (vec![(320, 240), (160, 120), (320, 240)], 8),
        (vec![(100, 90), (100, 90)], 16),
        (vec![(320, 240); 4], 0), // 8 and 16 bits alternating, one scaler
    ] {
        let frames: Vec<Frame> = sizes
            .iter()
            .enumerate()
            .map(|(k, &(width, height))| {
                let bits = if bits == 0 { [8, 16][k % 2] } else { bits };
                Frame {
                    width,
                    height,
                    bits,
                    pixels: (0..width * height)
                        .map(|_| {
                            let r = next();
                            if bits == 8 {
                                (r % 256) as u16
                            } else if r % 7 == 0 {
                                0
                            } else {
                                (r % 9000) as u16
                            }
                        })
                        .collect(),
                }
            })
            .collect();
        // The network's side (198: a row pass's last group of 8 is part
        // full), and one of whole groups.
        for side in [198, 200] {
            let want = reference(&frames, side);
            assert_eq!(
                mdqn_frames::preprocess_u8(&frames, side, &range),
                want,
                "{sizes:?}, {bits} bits, side {side}"
            );
            // Each vector build this CPU runs gives the same bytes.
            for build in mdqn_frames::VectorBuild::available() {
                let got = mdqn_frames::preprocess_u8_in(build, &frames, side, &range);
                assert!(
                    got == want,
                    "{build:?}: {sizes:?}, {bits} bits, side {side}"
                );
            }
        }
    }
}

/// Every build converts a state's bytes to the same floats, each the byte
/// over 255 rounded once, for every byte value and at every length (the
/// vector loops' tails).
#[test]
fn every_build_converts_state_bytes_to_the_same_input() {
    for v in 0..=255u8 {
        assert_eq!(mdqn_frames::input_value(v), v as f32 / 255.0, "byte {v}");
    }
    let bytes: Vec<u8> = (0..1000u32).map(|i| (i * 97 % 256) as u8).collect();
    for len in [0, 1, 15, 16, 17, 63, 64, 65, 255, 256, 1000] {
        let want: Vec<f32> = bytes[..len]
            .iter()
            .map(|&b| mdqn_frames::input_value(b))
            .collect();
        for build in mdqn_frames::VectorBuild::available() {
            let mut got = vec![f32::NAN; len];
            mdqn_frames::input_values_in(build, &bytes[..len], &mut got);
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{build:?} at length {len}"
            );
        }
    }
}
