//! Arbitrary bytes through the map validator, checksum off (the device's path, and the one
//! where structural validation alone must stand between a damaged file and out-of-bounds
//! reads). Whatever validates must then be safe to walk with every accessor.
#![no_main]

use hfloc_map::map::header::{HEADER_LEN, Header};
use hfloc_map::map::{MapView, OpenOptions};
use libfuzzer_sys::fuzz_target;
use rkyv::util::AlignedVec;

fuzz_target!(|data: &[u8]| {
    // Mappings are page aligned; give the validator the same alignment.
    let mut buffer = AlignedVec::<16>::with_capacity(data.len());
    buffer.extend_from_slice(data);
    check(&buffer);
    // Most mutations break the header's exact length first; also try the same bytes behind a
    // header that matches them, so mutations reach bytecheck and the index checks.
    if buffer.len() >= HEADER_LEN {
        let payload_len = (buffer.len() - HEADER_LEN) as u64;
        buffer[..HEADER_LEN].copy_from_slice(&Header::for_payload(payload_len, 0).encode());
        check(&buffer);
    }
});

fn check(buffer: &[u8]) {
    let Ok(view) = MapView::from_bytes(
        buffer,
        OpenOptions {
            verify_checksum: false,
        },
    ) else {
        return;
    };
    let mut touched = 0usize;
    for image in 0..view.n_images() {
        let meta = view.image(image).expect("image in range");
        touched += meta.name().len() + meta.camera() as usize;
        let camera = &view.cameras()[meta.camera() as usize];
        touched += camera.params().len() + camera.model().len();
        let obs = view
            .image_observations(image)
            .expect("observations in range");
        assert_eq!(obs.points.len(), obs.xy.len());
        assert_eq!(obs.desc.len(), obs.points.len() * obs.dim);
        for &point in obs.points {
            let xyz = view.points_xyz()[point as usize];
            touched += xyz.len();
            let images = view.point_images(point as usize).expect("point in range");
            touched += images.len();
        }
        touched += view
            .global_descriptor(image)
            .expect("global descriptor in range")
            .len();
    }
    for point in 0..view.n_points() {
        for &image in view.point_images(point).expect("point in range") {
            assert!((image as usize) < view.n_images());
        }
    }
    touched += view.pca_mean().len() + view.pca_basis().len();
    let sizes = view.component_sizes();
    let total: u64 = sizes.iter().map(|(_, size)| size).sum();
    assert_eq!(total, view.header().file_len());
    std::hint::black_box((touched, view.stats()));
}
