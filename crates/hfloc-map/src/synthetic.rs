//! Deterministic synthetic maps that satisfy every [`MapData`] invariant, with realistic
//! structure (neighbouring images share points, tracks of several images, two camera models),
//! for tests, fuzz seeds and size/timing measurements without running the map compiler.

use half::f16;

use crate::map::{
    BuildParams, DescriptorEncoding, DetectorParams, MapCamera, MapData, MapImage, ObsDescriptors,
};

/// Shape of a synthetic map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SyntheticSpec {
    pub n_images: u32,
    /// Observations per image (capped at `n_points`: an image sees each point once).
    pub obs_per_image: u32,
    pub n_points: u32,
    pub local_desc_dim: u32,
    pub global_desc_dim: u32,
    pub reduced_global_dim: u32,
    pub encoding: DescriptorEncoding,
    pub seed: u64,
}

impl SyntheticSpec {
    /// A map of a few tens of kilobytes, the size of a unit-test fixture.
    pub fn small() -> Self {
        SyntheticSpec {
            n_images: 12,
            obs_per_image: 40,
            n_points: 150,
            local_desc_dim: 32,
            global_desc_dim: 64,
            reduced_global_dim: 16,
            encoding: DescriptorEncoding::F16,
            seed: 1,
        }
    }

    /// A map with HF-Net's dimensions (D = 256, G = 4096, k = 1024) whose file is roughly
    /// `target_bytes` long, dominated by the observation arrays as real maps are.
    pub fn hfnet_sized(target_bytes: u64, encoding: DescriptorEncoding) -> Self {
        let local_desc_dim = 256u32;
        let obs_per_image = 500u32;
        let per_obs = u64::from(local_desc_dim) * encoding.bytes_per_component() as u64 + 12;
        // Per image: observations plus its global descriptor; points add ~1/3 of that.
        let per_image = u64::from(obs_per_image) * per_obs + 2048;
        let n_images = (target_bytes / per_image).clamp(1, u64::from(u32::MAX / obs_per_image));
        let n_images = n_images as u32;
        SyntheticSpec {
            n_images,
            obs_per_image,
            n_points: (n_images.saturating_mul(obs_per_image) / 4).max(obs_per_image),
            local_desc_dim,
            global_desc_dim: 4096,
            reduced_global_dim: 1024,
            encoding,
            seed: 7,
        }
    }

    fn effective_obs_per_image(&self) -> u32 {
        self.obs_per_image.min(self.n_points)
    }
}

/// SplitMix64: tiny, deterministic and good enough for fill data.
#[derive(Debug, Clone)]
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// A finite f16 of magnitude in about [2^-7, 1), built from bits for speed.
    fn f16_from(bits: u16) -> f16 {
        let sign = bits & 0x8000;
        let exponent = 8 + (bits >> 10) % 7; // 8..=14, never 31 (inf/NaN)
        f16::from_bits(sign | (exponent << 10) | (bits & 0x03FF))
    }

    fn fill_f16(&mut self, out: &mut Vec<f16>, n: usize) {
        out.reserve(n);
        while out.len() < n {
            let word = self.next_u64();
            for lane in 0..4 {
                if out.len() < n {
                    out.push(Self::f16_from((word >> (16 * lane)) as u16));
                }
            }
        }
    }

    fn fill_i8(&mut self, out: &mut Vec<i8>, n: usize) {
        out.reserve(n);
        while out.len() < n {
            for byte in self.next_u64().to_le_bytes() {
                if out.len() < n {
                    out.push(byte as i8);
                }
            }
        }
    }
}

/// Builds the map `spec` describes. Image `i` sees a window of points starting at
/// `i × n_points / n_images`, so consecutive images overlap like frames along a path.
pub fn synthetic_map(spec: &SyntheticSpec) -> MapData {
    let mut rng = Rng(spec.seed);
    let n_images = spec.n_images as usize;
    let n_points = spec.n_points as usize;
    let obs_per_image = spec.effective_obs_per_image() as usize;
    let dim = spec.local_desc_dim as usize;

    let cameras = vec![
        MapCamera {
            model: "PINHOLE".into(),
            width: 640,
            height: 480,
            params: vec![520.0, 521.5, 320.0, 240.0],
        },
        MapCamera {
            model: "OPENCV".into(),
            width: 1024,
            height: 683,
            params: vec![919.8, 921.8, 506.6, 335.4, -0.05, 0.01, 0.001, -0.0005],
        },
    ];

    let mut images = Vec::with_capacity(n_images);
    let mut obs_point = Vec::with_capacity(n_images * obs_per_image);
    let mut obs_xy = Vec::with_capacity(n_images * obs_per_image);
    for i in 0..n_images {
        let camera = (i % cameras.len()) as u32;
        let (width, height) = (
            cameras[camera as usize].width,
            cameras[camera as usize].height,
        );
        let q = [
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
        ];
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-9);
        let obs_start = obs_point.len() as u32;
        let first_point = i * n_points / n_images; // i < n_images, so n_images > 0
        for j in 0..obs_per_image {
            obs_point.push(((first_point + j) % n_points) as u32);
            obs_xy.push([
                rng.range(0.0, f64::from(width)) as f32,
                rng.range(0.0, f64::from(height)) as f32,
            ]);
        }
        images.push(MapImage {
            name: format!("synthetic/{i:06}.png"),
            camera,
            qvec: q.map(|v| v / norm),
            tvec: [
                rng.range(-20.0, 20.0),
                rng.range(-2.0, 2.0),
                rng.range(-20.0, 20.0),
            ],
            obs_start,
            obs_end: obs_point.len() as u32,
        });
    }

    // Point → images CSR by counting sort; images are visited in order, so every list comes
    // out strictly ascending.
    let mut point_image_offsets = vec![0u32; n_points + 1];
    for &p in &obs_point {
        point_image_offsets[p as usize + 1] += 1;
    }
    for p in 0..n_points {
        point_image_offsets[p + 1] += point_image_offsets[p];
    }
    let mut cursor = point_image_offsets.clone();
    let mut point_image_indices = vec![0u32; obs_point.len()];
    for (i, image) in images.iter().enumerate() {
        for &p in &obs_point[image.obs_start as usize..image.obs_end as usize] {
            point_image_indices[cursor[p as usize] as usize] = i as u32;
            cursor[p as usize] += 1;
        }
    }

    let points_xyz = (0..n_points)
        .map(|_| {
            [
                rng.range(-20.0, 20.0) as f32,
                rng.range(-3.0, 3.0) as f32,
                rng.range(-20.0, 20.0) as f32,
            ]
        })
        .collect();

    let k = spec.reduced_global_dim as usize;
    let g = spec.global_desc_dim as usize;
    let pca_mean = (0..g).map(|_| rng.range(-0.01, 0.01) as f32).collect();
    let pca_basis = (0..k * g).map(|_| rng.range(-0.05, 0.05) as f32).collect();
    let mut global_descriptors = Vec::new();
    rng.fill_f16(&mut global_descriptors, n_images * k);

    let n_components = obs_point.len() * dim;
    let obs_desc = match spec.encoding {
        DescriptorEncoding::F16 => {
            let mut data = Vec::new();
            rng.fill_f16(&mut data, n_components);
            ObsDescriptors::F16(data)
        }
        DescriptorEncoding::I8 => {
            let mut data = Vec::new();
            rng.fill_i8(&mut data, n_components);
            ObsDescriptors::I8 {
                data,
                scale: 1.0 / (127.0 * (dim as f32).sqrt()),
            }
        }
    };

    MapData {
        params: BuildParams {
            model_name: "synthetic-hfnet.onnx".into(),
            model_xxh3: spec.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15),
            global_model_xxh3: 0,
            input_width: 640,
            input_height: 480,
            global_input_width: 640,
            global_input_height: 480,
            detector: DetectorParams {
                nms_radius: 4,
                max_keypoints: 2000,
                threshold: 0.005,
                border: 4,
                subpixel: false,
                exposure_target: 0.0,
            },
            local_desc_dim: spec.local_desc_dim,
            global_desc_dim: spec.global_desc_dim,
            reduced_global_dim: spec.reduced_global_dim,
            tool_version: concat!("hfloc-map ", env!("CARGO_PKG_VERSION"), " synthetic").into(),
        },
        cameras,
        images,
        pca_mean,
        pca_basis,
        global_descriptors,
        points_xyz,
        point_image_offsets,
        point_image_indices,
        obs_point,
        obs_xy,
        obs_stand_in: Vec::new(),
        obs_desc,
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn synthetic_maps_satisfy_every_invariant() {
        for encoding in [DescriptorEncoding::F16, DescriptorEncoding::I8] {
            let map = synthetic_map(&SyntheticSpec {
                encoding,
                ..SyntheticSpec::small()
            });
            assert!(map.validate().is_ok(), "{:?}", map.validate());
            assert_eq!(map.obs_desc.encoding(), encoding);
        }
    }

    #[test]
    fn synthetic_map_is_deterministic() {
        assert_eq!(
            synthetic_map(&SyntheticSpec::small()),
            synthetic_map(&SyntheticSpec::small())
        );
    }

    #[test]
    fn map_without_points_has_images_without_observations() {
        let map = synthetic_map(&SyntheticSpec {
            n_points: 0,
            ..SyntheticSpec::small()
        });
        assert!(map.validate().is_ok());
        assert!(map.obs_point.is_empty());
        assert_eq!(map.point_image_offsets, vec![0]);
    }

    #[test]
    fn hfnet_sized_spec_lands_near_its_target() {
        let spec = SyntheticSpec::hfnet_sized(64 << 20, DescriptorEncoding::F16);
        let per_obs = 256 * 2 + 12;
        let approx = u64::from(spec.n_images) * u64::from(spec.obs_per_image) * per_obs;
        assert!(approx > 48 << 20 && approx < 80 << 20, "{approx}");
    }
}
