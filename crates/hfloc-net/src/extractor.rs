//! The feature extractor: one HF-Net model, or a local model plus a global model.

use std::path::Path;
use std::time::Instant;

use crate::NetError;
use crate::contract::OutputLayout;
use crate::model::{Model, ModelConfig};
use crate::postprocess::{DetectorConfig, KeypointDetector, sample_descriptors};
use crate::preprocess::{Resampler, normalize_exposure};

/// The networks one extractor runs: the paper's HF-Net, or its two-network configuration.
// One value per extractor, built at start-up and never moved on the hot path: boxing the
// two-network variant would buy nothing but an indirection.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum ModelSet {
    /// One model carrying keypoints, local and global descriptors.
    HfNet(Model),
    /// A local-feature model and a separate global-descriptor model (e.g. DISK + NetVLAD).
    TwoNetwork { local: Model, global: Model },
    /// Local features only (no retrieval): enough to build tracks or inspect a detector.
    LocalOnly(Model),
}

impl ModelSet {
    /// Loads `model` and, when given, `global_model`, checking that together they provide
    /// local features and at most one global descriptor.
    pub fn load(
        model: &Path,
        config: &ModelConfig,
        global_model: Option<(&Path, &ModelConfig)>,
    ) -> Result<Self, NetError> {
        let first = Model::load(model, config)?;
        if !first.layout().has_local() {
            return Err(NetError::Contract {
                path: model.to_path_buf(),
                message: "carries no local features (`keypoint_scores` + `local_descriptors`); \
                          pass the local model first and the global one with --global-model"
                    .into(),
            });
        }
        match global_model {
            None if first.layout().has_global() => Ok(Self::HfNet(first)),
            None => Ok(Self::LocalOnly(first)),
            Some((path, global_config)) => {
                if first.layout().has_global() {
                    return Err(NetError::Contract {
                        path: model.to_path_buf(),
                        message: format!(
                            "already carries `global_descriptor`, yet a global model {} was given too",
                            path.display()
                        ),
                    });
                }
                let global = Model::load(path, global_config)?;
                if !global.layout().has_global() || global.layout().has_local() {
                    return Err(NetError::Contract {
                        path: path.to_path_buf(),
                        message:
                            "a global model must carry `global_descriptor` and no local outputs"
                                .into(),
                    });
                }
                Ok(Self::TwoNetwork {
                    local: first,
                    global,
                })
            }
        }
    }

    fn local(&self) -> &Model {
        match self {
            Self::HfNet(m) | Self::LocalOnly(m) | Self::TwoNetwork { local: m, .. } => m,
        }
    }

    /// Identity of the model set, recorded in maps.
    pub fn identity(&self) -> String {
        match self {
            Self::HfNet(m) | Self::LocalOnly(m) => m.identity().to_owned(),
            Self::TwoNetwork { local, global } => {
                format!("{}+{}", local.identity(), global.identity())
            }
        }
    }
}

/// Per-stage wall time of one extraction, in milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ExtractTimings {
    pub preprocess_ms: f64,
    pub local_inference_ms: f64,
    pub global_inference_ms: f64,
    pub postprocess_ms: f64,
}

impl ExtractTimings {
    pub fn total_ms(&self) -> f64 {
        self.preprocess_ms
            + self.local_inference_ms
            + self.global_inference_ms
            + self.postprocess_ms
    }
}

/// Features of one image. Buffers keep their capacity between images.
#[derive(Debug, Clone, Default)]
pub struct Features {
    /// Keypoints in source-image pixels (x, y) in COLMAP's convention (upper-left image
    /// corner at (0, 0), so the first pixel's centre is (0.5, 0.5)), strongest first.
    pub keypoints: Vec<[f32; 2]>,
    pub scores: Vec<f32>,
    /// `keypoints.len() × dim`, each row L2-normalised.
    pub descriptors: Vec<f32>,
    pub dim: usize,
    /// The global descriptor as the model outputs it (before the map's PCA); empty for
    /// local-only model sets.
    pub global: Vec<f32>,
    /// Source image size (width, height).
    pub image_size: (usize, usize),
    pub timings: ExtractTimings,
}

impl Features {
    pub fn with_capacity(max_keypoints: usize, dim: usize, global_dim: usize) -> Self {
        Self {
            keypoints: Vec::with_capacity(max_keypoints),
            scores: Vec::with_capacity(max_keypoints),
            descriptors: Vec::with_capacity(max_keypoints * dim),
            dim,
            global: Vec::with_capacity(global_dim),
            image_size: (0, 0),
            timings: ExtractTimings::default(),
        }
    }

    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    pub fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * self.dim..(i + 1) * self.dim]
    }
}

/// Runs the model set on grayscale images and post-processes its outputs.
#[derive(Debug)]
pub struct FeatureExtractor {
    models: ModelSet,
    detector: KeypointDetector,
    local_resampler: Option<Resampler>,
    global_resampler: Option<Resampler>,
    /// The last [`FeatureExtractor::extract_local`] left its global descriptor to
    /// [`FeatureExtractor::extract_global`].
    global_pending: bool,
}

impl FeatureExtractor {
    pub fn new(models: ModelSet, detector: DetectorConfig) -> Result<Self, NetError> {
        let layout = models.local().layout();
        let Some((_, kind)) = layout.keypoints else {
            return Err(NetError::Contract {
                path: models.local().path().to_path_buf(),
                message: "carries no `keypoint_scores`".into(),
            });
        };
        let detector = KeypointDetector::new(kind, layout.height, layout.width, detector);
        Ok(Self {
            models,
            detector,
            local_resampler: None,
            global_resampler: None,
            global_pending: false,
        })
    }

    pub fn models(&self) -> &ModelSet {
        &self.models
    }

    /// The local-feature model, holding the input of the last extraction (for profiling).
    pub fn local_model_mut(&mut self) -> &mut Model {
        match &mut self.models {
            ModelSet::HfNet(m) | ModelSet::LocalOnly(m) | ModelSet::TwoNetwork { local: m, .. } => {
                m
            }
        }
    }

    pub fn local_layout(&self) -> &OutputLayout {
        self.models.local().layout()
    }

    /// Local descriptor dimension.
    pub fn dim(&self) -> usize {
        self.local_layout().local.map_or(0, |(_, d, _)| d)
    }

    /// Global descriptor dimension, 0 when the set has no global model.
    pub fn global_dim(&self) -> usize {
        match &self.models {
            ModelSet::HfNet(m) => m.layout().global.map_or(0, |g| g.1),
            ModelSet::TwoNetwork { global, .. } => global.layout().global.map_or(0, |g| g.1),
            ModelSet::LocalOnly(_) => 0,
        }
    }

    pub fn max_keypoints(&self) -> usize {
        self.detector.config().max_keypoints
    }

    /// Buffers big enough for any image this extractor produces.
    pub fn new_features(&self) -> Features {
        Features::with_capacity(self.max_keypoints(), self.dim(), self.global_dim())
    }

    /// Extracts features from an 8-bit grayscale image (`stride` bytes per row) into `out`:
    /// [`Self::extract_local`], then [`Self::extract_global`]. Allocates only when the source
    /// size differs from the previous image's.
    pub fn extract(
        &mut self,
        pixels: &[u8],
        width: usize,
        height: usize,
        stride: usize,
        out: &mut Features,
    ) -> Result<(), NetError> {
        self.extract_local(pixels, width, height, stride, out)?;
        self.extract_global(out)
    }

    /// Keypoints and local descriptors into `out`, leaving `out.global` empty when computing
    /// the global descriptor can wait for [`Self::extract_global`]: a global network of a
    /// two-network set, or HF-Net's global head where the model runs it on demand
    /// ([`Model::defers_global`]). A frame localized without retrieval then never pays for it.
    pub fn extract_local(
        &mut self,
        pixels: &[u8],
        width: usize,
        height: usize,
        stride: usize,
        out: &mut Features,
    ) -> Result<(), NetError> {
        let mut timings = ExtractTimings::default();
        self.global_pending = false;
        let t0 = Instant::now();
        let (local, global) = match &mut self.models {
            ModelSet::HfNet(m) | ModelSet::LocalOnly(m) => (m, None),
            ModelSet::TwoNetwork { local, global } => (local, Some(global)),
        };
        let local_resampler =
            resampler_for(&mut self.local_resampler, width, height, local.layout());
        local.with_input(|input| local_resampler.resample(pixels, stride, input))??;
        let exposure_target = self.detector.config().exposure_target;
        if exposure_target > 0.0 {
            local.with_input(|input| normalize_exposure(input, exposure_target))?;
        }
        let scale = local_resampler.scale_to_source();
        timings.preprocess_ms = ms_since(t0);

        let t1 = Instant::now();
        let outputs = local.run_deferring_global()?;
        timings.local_inference_ms = ms_since(t1);

        let t2 = Instant::now();
        let layout = local.layout();
        let missing = |name: &str| NetError::Inference {
            path: local.path().to_path_buf(),
            message: format!("no f32 output `{name}`"),
        };
        if let (Some((ki, _)), Some((li, dim, stride_px))) = (layout.keypoints, layout.local) {
            let scores = outputs
                .slice(ki)
                .ok_or_else(|| missing("keypoint_scores"))?;
            self.detector
                .detect(scores, &mut out.keypoints, &mut out.scores)?;
            let map = outputs
                .slice(li)
                .ok_or_else(|| missing("local_descriptors"))?;
            let (mh, mw) = (layout.height / stride_px, layout.width / stride_px);
            sample_descriptors(
                map,
                dim,
                mh,
                mw,
                stride_px,
                &out.keypoints,
                &mut out.descriptors,
            );
            out.dim = dim;
            for kp in &mut out.keypoints {
                // Pixel centre of network pixel (i, j) in source pixels, COLMAP's convention
                // (the image's upper-left corner is (0, 0)), so keypoints feed cameras directly.
                *kp = [(kp[0] + 0.5) * scale.0, (kp[1] + 0.5) * scale.1];
            }
        }
        out.global.clear();
        if let Some((gi, _)) = layout.global {
            if local.defers_global() {
                self.global_pending = true;
            } else {
                out.global.extend_from_slice(
                    outputs
                        .slice(gi)
                        .ok_or_else(|| missing("global_descriptor"))?,
                );
            }
        }
        drop(outputs);
        timings.postprocess_ms = ms_since(t2);

        if let Some(global) = global {
            // The pixels are the caller's only now: the global network's input is made here,
            // its run may wait.
            let t3 = Instant::now();
            let resampler =
                resampler_for(&mut self.global_resampler, width, height, global.layout());
            global.with_input(|input| resampler.resample(pixels, stride, input))??;
            if exposure_target > 0.0 {
                global.with_input(|input| normalize_exposure(input, exposure_target))?;
            }
            timings.preprocess_ms += ms_since(t3);
            self.global_pending = true;
        }
        out.image_size = (width, height);
        out.timings = timings;
        Ok(())
    }

    /// The global descriptor of the last [`Self::extract_local`] into `out.global` (the same
    /// `out`), if that left it to this call; otherwise nothing to do.
    pub fn extract_global(&mut self, out: &mut Features) -> Result<(), NetError> {
        if !std::mem::take(&mut self.global_pending) {
            return Ok(());
        }
        let t = Instant::now();
        match &mut self.models {
            ModelSet::HfNet(model) => {
                let global = model.run_deferred_global()?;
                let values = global
                    .as_ref()
                    .and_then(|g| g.as_plain_ram())
                    .and_then(|v| v.as_slice::<f32>().ok());
                let Some(values) = values else {
                    return Err(NetError::Inference {
                        path: model.path().to_path_buf(),
                        message: "the cut-off global head gave no f32 `global_descriptor`".into(),
                    });
                };
                out.global.extend_from_slice(values);
            }
            ModelSet::TwoNetwork { global, .. } => {
                let outputs = global.run()?;
                let gi = global.layout().global.map_or(0, |g| g.0);
                let g = outputs.slice(gi).ok_or_else(|| NetError::Inference {
                    path: global.path().to_path_buf(),
                    message: "no f32 output `global_descriptor`".into(),
                })?;
                out.global.extend_from_slice(g);
            }
            ModelSet::LocalOnly(_) => {}
        }
        out.timings.global_inference_ms += ms_since(t);
        Ok(())
    }
}

fn resampler_for<'a>(
    slot: &'a mut Option<Resampler>,
    width: usize,
    height: usize,
    layout: &OutputLayout,
) -> &'a mut Resampler {
    let fits = slot
        .as_ref()
        .is_some_and(|r| r.source_size() == (width, height));
    if !fits {
        *slot = Some(Resampler::new(width, height, layout.width, layout.height));
    }
    slot.get_or_insert_with(|| Resampler::new(width, height, layout.width, layout.height))
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
