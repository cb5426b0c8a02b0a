//! Measures what MJPEG costs: `zune-jpeg` decodes into the caller's buffer but allocates its
//! own scratch per frame. GREY and YUYV conversions allocate nothing. Counted per thread.
#![allow(clippy::unwrap_used)]

use hfloc_camera::convert::{MjpegDecoder, grey_to_gray, yuyv_to_gray};
use hfloc_testkit::{CountingAllocator, allocations_during};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn grey_and_yuyv_conversions_allocate_nothing() {
    let (width, height) = (640u32, 480u32);
    let grey = vec![7u8; (width * height) as usize];
    let yuyv = vec![7u8; (width * height * 2) as usize];
    let mut out = vec![0u8; (width * height) as usize];
    let (count, ()) = allocations_during(|| {
        grey_to_gray(&grey, width as usize, width, height, &mut out).unwrap();
        yuyv_to_gray(&yuyv, width as usize * 2, width, height, &mut out).unwrap();
    });
    assert_eq!(count, 0);
}

#[test]
fn mjpeg_decoding_allocates_a_bounded_scratch_per_frame() {
    let (width, height) = (640u32, 480u32);
    let gray: Vec<u8> = (0..width * height).map(|i| (i % 251) as u8).collect();
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 85)
        .encode(&gray, width, height, image::ExtendedColorType::L8)
        .unwrap();
    let decoder = MjpegDecoder::new();
    let mut out = vec![0u8; (width * height) as usize];
    decoder.decode_into(&jpeg, width, height, &mut out).unwrap();
    let frames = 10;
    let (count, ()) = allocations_during(|| {
        for _ in 0..frames {
            decoder.decode_into(&jpeg, width, height, &mut out).unwrap();
        }
    });
    let per_frame = count / frames;
    eprintln!("MJPEG 640x480: {per_frame} allocations per frame (zune-jpeg scratch)");
    // Documented cost, not zero: a change here should be noticed and the docs updated.
    assert!(
        per_frame > 0 && per_frame < 64,
        "{per_frame} allocations per frame"
    );
}
