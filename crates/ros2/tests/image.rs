//! Images to frames: every encoding mdqn reads, and the errors of those it
//! cannot.

use mdqn_ros2::image::{depth_frame, grey_frame, image_of};
use mdqn_ros2::msgs::{Header, Image};

fn image(w: u32, h: u32, encoding: &str, step: u32, data: Vec<u8>) -> Image {
    Image {
        header: Header::default(),
        height: h,
        width: w,
        encoding: encoding.into(),
        is_bigendian: 0,
        step,
        data,
    }
}

#[test]
fn grey_from_mono8_rgb8_and_bgr8_with_row_padding() {
    // 2x2 with 2 bytes of padding per row.
    let m = image(2, 2, "mono8", 4, vec![10, 20, 0, 0, 30, 40, 0, 0]);
    assert_eq!(grey_frame(&m).unwrap().pixels, vec![10, 20, 30, 40]);
    let rgb = image(2, 1, "rgb8", 6, vec![255, 0, 0, 0, 0, 255]);
    let bgr = image(2, 1, "bgr8", 6, vec![0, 0, 255, 255, 0, 0]);
    // Luma 0.299 R + 0.587 G + 0.114 B: pure red 76, pure blue 29.
    assert_eq!(grey_frame(&rgb).unwrap().pixels, vec![76, 29]);
    assert_eq!(grey_frame(&bgr).unwrap().pixels, vec![76, 29]);
}

#[test]
fn depth_from_16uc1_either_endianness_and_32fc1_in_metres() {
    let le = image(
        2,
        1,
        "16UC1",
        4,
        [1500u16, 0].iter().flat_map(|v| v.to_le_bytes()).collect(),
    );
    assert_eq!(depth_frame(&le).unwrap().pixels, vec![1500, 0]);
    let mut be = image(
        2,
        1,
        "16UC1",
        4,
        [1500u16, 7].iter().flat_map(|v| v.to_be_bytes()).collect(),
    );
    be.is_bigendian = 1;
    assert_eq!(depth_frame(&be).unwrap().pixels, vec![1500, 7]);
    let m = [1.25f32, f32::NAN, -1.0, 80.0];
    let f = image(
        4,
        1,
        "32FC1",
        16,
        m.iter().flat_map(|v| v.to_le_bytes()).collect(),
    );
    let d = depth_frame(&f).unwrap();
    assert_eq!(d.bits, 16);
    assert_eq!(
        d.pixels,
        vec![1250, 0, 0, 65535],
        "NaN and negative: no reading; beyond 65.5 m saturates"
    );
}

#[test]
fn wrong_encodings_and_short_images_are_errors_that_say_so() {
    let e = grey_frame(&image(2, 2, "yuv422", 4, vec![0; 8])).unwrap_err();
    assert!(e.0.contains("\"yuv422\"") && e.0.contains("mono8"), "{e}");
    let e = depth_frame(&image(2, 2, "mono8", 2, vec![0; 4])).unwrap_err();
    assert!(e.0.contains("16UC1"), "{e}");
    let e = grey_frame(&image(4, 4, "mono8", 4, vec![0; 10])).unwrap_err();
    assert!(e.0.contains("10 bytes"), "{e}");
    let e = grey_frame(&image(4, 4, "mono8", 2, vec![0; 16])).unwrap_err();
    assert!(e.0.contains("step 2"), "{e}");
    assert!(grey_frame(&image(0, 4, "mono8", 0, vec![])).is_err());
}

#[test]
fn frames_round_trip_through_images() {
    let g = mdqn_frames::Frame {
        width: 3,
        height: 2,
        bits: 8,
        pixels: vec![1, 2, 3, 4, 5, 255],
    };
    let d = mdqn_frames::Frame {
        width: 3,
        height: 2,
        bits: 16,
        pixels: vec![0, 400, 4500, 65535, 1, 2],
    };
    let gi = image_of(&g, Header::default());
    let di = image_of(&d, Header::default());
    assert_eq!(
        (gi.encoding.as_str(), gi.step, di.encoding.as_str(), di.step),
        ("mono8", 3, "16UC1", 6)
    );
    assert_eq!(grey_frame(&gi).unwrap(), g);
    assert_eq!(depth_frame(&di).unwrap(), d);
}
