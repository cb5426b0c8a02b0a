//! Feature extraction of every reference image with the device's runtime and model.
//!
//! One [`FeatureExtractor`] per worker thread of a rayon pool, each running its tract models
//! single-threaded: images are independent, so image-level parallelism uses every core without
//! tract's intra-op threading overheads, and the features are exactly the device's (same
//! runtime, same pre- and post-processing).

use std::sync::Mutex;
use std::time::Instant;

use hfloc_net::{FeatureExtractor, Features, load_gray};
use hfloc_runtime::settings::ExtractorSettings;
use rayon::prelude::*;

use crate::error::BuildError;
use crate::input::ReferenceImage;
use crate::stages::StageProgress;

/// Features of one reference image.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImageFeatures {
    /// Keypoints in source-image pixels, COLMAP's convention (upper-left corner at (0, 0)).
    pub keypoints: Vec<[f32; 2]>,
    /// `keypoints.len() × dim`, each row L2-normalised.
    pub descriptors: Vec<f32>,
    /// The model's global descriptor (before PCA); empty without a global model.
    pub global: Vec<f32>,
}

/// Features of all references, in reference order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FeatureSet {
    /// Local descriptor dimension `D`.
    pub dim: usize,
    /// Global descriptor dimension `G`; 0 without a global model.
    pub global_dim: usize,
    pub images: Vec<ImageFeatures>,
}

impl FeatureSet {
    pub fn keypoint_counts(&self) -> Vec<usize> {
        self.images.iter().map(|f| f.keypoints.len()).collect()
    }

    pub fn total_keypoints(&self) -> usize {
        self.images.iter().map(|f| f.keypoints.len()).sum()
    }

    /// Global descriptors stacked row-major, `images × global_dim`.
    pub fn stacked_globals(&self) -> Vec<f32> {
        self.images
            .iter()
            .flat_map(|f| f.global.iter().copied())
            .collect()
    }
}

/// What extraction produced, with the identity of the model set that produced it.
#[derive(Debug, Clone, PartialEq)]
pub struct Extraction {
    pub features: FeatureSet,
    /// [`hfloc_net::ModelSet::identity`] of the networks.
    pub model_identity: String,
    pub seconds: f64,
}

struct Worker {
    extractor: FeatureExtractor,
    buffer: Features,
}

/// Extracts features of every image on `pool` (one extractor per worker thread), advancing
/// `progress` per image. Each image must have its camera's size: keypoints are returned in
/// source pixels and interpreted with that camera. With `require_global`, a model set without
/// a global descriptor is refused before any image is processed.
pub fn extract_all(
    spec: &ExtractorSettings,
    images: &[ReferenceImage],
    cameras: &[hfloc_map::map::MapCamera],
    pool: &rayon::ThreadPool,
    progress: &StageProgress,
    require_global: bool,
) -> Result<Extraction, BuildError> {
    let start = Instant::now();
    // One extractor per worker thread, loaded on that thread.
    // One tract thread per worker: image-level parallelism uses the cores.
    let single = spec.clone().with_threads(1);
    let loaded: Vec<Result<Worker, BuildError>> = pool.broadcast(|_| {
        let extractor = single.load()?;
        let buffer = extractor.new_features();
        Ok(Worker { extractor, buffer })
    });
    let workers: Vec<Mutex<Worker>> = loaded
        .into_iter()
        .map(|w| w.map(Mutex::new))
        .collect::<Result<_, _>>()?;
    let first = workers.first().and_then(|w| w.lock().ok()).map(|w| {
        (
            w.extractor.dim(),
            w.extractor.global_dim(),
            w.extractor.models().identity(),
        )
    });
    let Some((dim, global_dim, model_identity)) = first else {
        return Err(BuildError::ThreadPool(
            "the worker pool has no threads".into(),
        ));
    };
    if require_global && global_dim == 0 {
        return Err(BuildError::NoGlobalDescriptor {
            identity: model_identity,
        });
    }
    log::info!(
        "extracting features of {} images on {} threads with {model_identity} (D = {dim}, G = {global_dim})",
        images.len(),
        workers.len()
    );
    let results: Vec<Result<ImageFeatures, BuildError>> = pool.install(|| {
        images
            .par_iter()
            .map(|image| {
                // Decode before taking the extractor: a decoder that uses rayon could run
                // another image's task on this thread while it waits.
                let gray = load_gray(&image.path).map_err(|source| BuildError::Extraction {
                    name: image.name.clone(),
                    source,
                })?;
                if let Some(camera) = cameras.get(image.camera as usize)
                    && (gray.width != camera.width as usize
                        || gray.height != camera.height as usize)
                {
                    return Err(BuildError::ImageSizeMismatch {
                        name: image.name.clone(),
                        path: image.path.clone(),
                        actual_width: gray.width,
                        actual_height: gray.height,
                        camera_id: image.colmap_camera_id,
                        camera_width: camera.width,
                        camera_height: camera.height,
                    });
                }
                let slot = rayon::current_thread_index()
                    .unwrap_or(0)
                    .min(workers.len() - 1);
                let mut guard = workers[slot]
                    .lock()
                    .map_err(|_| BuildError::ThreadPool("a feature extractor panicked".into()))?;
                let Worker { extractor, buffer } = &mut *guard;
                extractor
                    .extract(&gray.pixels, gray.width, gray.height, gray.width, buffer)
                    .map_err(|source| BuildError::Extraction {
                        name: image.name.clone(),
                        source,
                    })?;
                let features = ImageFeatures {
                    keypoints: buffer.keypoints.clone(),
                    descriptors: buffer.descriptors.clone(),
                    global: buffer.global.clone(),
                };
                drop(guard);
                progress.inc();
                Ok(features)
            })
            .collect()
    });
    let images = results.into_iter().collect::<Result<Vec<_>, _>>()?;
    Ok(Extraction {
        features: FeatureSet {
            dim,
            global_dim,
            images,
        },
        model_identity,
        seconds: start.elapsed().as_secs_f64(),
    })
}
