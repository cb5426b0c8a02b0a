//! Covisibility clustering of the 10 retrieved priors into places, on a synthetic map of
//! 4,000 references x 500 observations whose consecutive images share points (mean track
//! length 4, like frames along a path): priors from three stretches of the path (three
//! places, the usual case) and ten scattered priors (ten places). Also gathering the points
//! of the largest place.

use criterion::{Criterion, criterion_group, criterion_main};
use hfloc_benches as support;
use hfloc_core::covis::{CovisClusterer, Place};
use hfloc_core::retrieval::{MAX_PRIORS, Prior};
use hfloc_map::map::{DescriptorEncoding, MapData};
use hfloc_map::synthetic::{SyntheticSpec, synthetic_map};

fn map() -> MapData {
    let (n_images, obs_per_image) = if support::measuring() {
        (4_000u32, 500u32)
    } else {
        (200, 500)
    };
    synthetic_map(&SyntheticSpec {
        n_images,
        obs_per_image,
        n_points: n_images * obs_per_image / 4,
        // Only the observation indices matter here; keep the descriptor arrays tiny.
        local_desc_dim: 1,
        global_desc_dim: 8,
        reduced_global_dim: 4,
        encoding: DescriptorEncoding::I8,
        seed: 3,
    })
}

fn priors(images: &[u32]) -> Vec<Prior> {
    images
        .iter()
        .enumerate()
        .map(|(rank, &image)| Prior {
            image,
            score: 1.0 - rank as f32 * 0.01,
        })
        .collect()
}

fn cluster(c: &mut Criterion) {
    let data = map();
    let n_images = data.images.len() as u32;
    let image_points = |i: u32| {
        let image = &data.images[i as usize];
        &data.obs_point[image.obs_start as usize..image.obs_end as usize]
    };
    let point_images = |p: u32| {
        let (a, b) = (
            data.point_image_offsets[p as usize],
            data.point_image_offsets[p as usize + 1],
        );
        &data.point_image_indices[a as usize..b as usize]
    };
    let at = |fraction: f64| ((f64::from(n_images) * fraction) as u32).min(n_images - 10);
    let (a, b, c3) = (at(0.25), at(0.5), at(0.9));
    let clustered = priors(&[a, a + 1, b, a + 2, b + 2, c3, a + 3, b + 1, c3 + 1, a + 5]);
    let scattered = priors(&(0..10).map(|k| at(0.09 * f64::from(k))).collect::<Vec<_>>());

    let mut clusterer = CovisClusterer::new(data.images.len(), data.points_xyz.len());
    let mut places: heapless::Vec<Place, MAX_PRIORS> = heapless::Vec::new();
    let mut group = c.benchmark_group("covis");
    for (name, priors) in [
        ("cluster_10_priors_3_places", &clustered),
        ("cluster_10_priors_scattered", &scattered),
    ] {
        match clusterer.cluster(priors, image_points, point_images, &mut places) {
            Ok(_) if support::measuring() => eprintln!("covis/{name}: {} places", places.len()),
            Ok(_) => {}
            Err(e) => {
                support::skip(&format!("covis/{name}"), e);
                continue;
            }
        }
        group.bench_function(name, |b| {
            b.iter(|| clusterer.cluster(priors, image_points, point_images, &mut places));
        });
    }
    if clusterer
        .cluster(&clustered, image_points, point_images, &mut places)
        .is_ok()
        && let Some(largest) = places.iter().max_by_key(|p| p.frames.len()).cloned()
    {
        let mut points = vec![0u32; largest.frames.len() * 500];
        group.bench_function("gather_place_points_largest", |b| {
            b.iter(|| clusterer.gather_place_points(&largest, image_points, &mut points));
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = support::criterion();
    targets = cluster
}
criterion_main!(benches);
