//! The extractor settings shared by the map compiler and the device: one struct
//! ([`ExtractorSettings`]) that `hfmap build` records in the map and `hfloc` reads back from
//! it, the check that the model files are the ones the map was built with, and (feature
//! `cli`) the one declaration of the model and localizer options both binaries flatten into
//! their commands.
//!
//! Why here: this crate is where a map meets an extractor (the localizer already refuses a
//! map whose descriptor sizes differ), and both binaries depend on it; the options are behind
//! an optional feature so the library itself never depends on clap.

use std::path::{Path, PathBuf};

use hfloc_map::MapError;
use hfloc_map::map::{ArchivedBuildParams, BuildParams, DetectorParams};
use hfloc_net::{DetectorConfig, FeatureExtractor, ModelConfig, ModelSet, NetError};

/// Input size a model runs at when neither the command nor the file says: 640x480.
pub const FALLBACK_INPUT_SIZE: (usize, usize) = (640, 480);

/// Why extractor settings could not be resolved.
#[derive(Debug, thiserror::Error)]
pub enum SettingsError {
    #[error(transparent)]
    Net(#[from] NetError),
    #[error(transparent)]
    Map(#[from] MapError),
    #[error(
        "{role} {} (xxh3 {file_xxh3:016x}) is not the model the map was built with ({map_model}, {role} xxh3 {map_xxh3:016x}): give that model, rebuild the map with this one, or pass --allow-model-mismatch",
        path.display()
    )]
    ModelMismatch {
        role: &'static str,
        path: PathBuf,
        file_xxh3: u64,
        map_model: String,
        map_xxh3: u64,
    },
    #[error("the map was built with {map_model}, {why}")]
    GlobalModel {
        map_model: String,
        why: &'static str,
    },
    #[error(
        "--{option} {given} differs from the map's {recorded}: the map's descriptors were extracted at that size, so the model must run at it"
    )]
    SizeDiffers {
        option: &'static str,
        given: usize,
        recorded: u32,
    },
}

/// Which networks run, at which input sizes, with which detector: everything the map's
/// descriptors depend on.
#[derive(Debug, Clone, PartialEq)]
pub struct ExtractorSettings {
    /// HF-Net model, or the local model of the two-network configuration.
    pub model: PathBuf,
    pub global_model: Option<PathBuf>,
    pub local: ModelConfig,
    /// Input size of the global model (for one network: equal to `local`).
    pub global: ModelConfig,
    pub detector: DetectorConfig,
}

impl ExtractorSettings {
    /// Each model at its `(width, height)`, one inference thread.
    pub fn new(
        model: PathBuf,
        global_model: Option<PathBuf>,
        local_size: (usize, usize),
        global_size: (usize, usize),
        detector: DetectorConfig,
    ) -> Self {
        let config = |(width, height): (usize, usize)| ModelConfig {
            width,
            height,
            threads: 1,
            ..ModelConfig::default()
        };
        Self {
            model,
            global_model,
            local: config(local_size),
            global: config(global_size),
            detector,
        }
    }

    /// The settings `params` records, for these model files; the caller checks the files
    /// with [`check_model_files`].
    pub fn from_map(
        params: &ArchivedBuildParams,
        model: PathBuf,
        global_model: Option<PathBuf>,
    ) -> Self {
        let d = params.detector();
        let local = (
            params.input_width() as usize,
            params.input_height() as usize,
        );
        let global = (
            params.global_input_width() as usize,
            params.global_input_height() as usize,
        );
        let detector = DetectorConfig {
            nms_radius: d.nms_radius as usize,
            max_keypoints: d.max_keypoints as usize,
            threshold: d.threshold,
            border: d.border as usize,
            subpixel: d.subpixel,
            exposure_target: d.exposure_target,
        };
        Self::new(model, global_model, local, global, detector)
    }

    /// The same settings with `threads` inference threads per model.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.local.threads = threads.max(1);
        self.global.threads = threads.max(1);
        self
    }

    /// Loads the models and builds the extractor.
    pub fn load(&self) -> Result<FeatureExtractor, NetError> {
        let models = ModelSet::load(
            &self.model,
            &self.local,
            self.global_model.as_deref().map(|p| (p, &self.global)),
        )?;
        FeatureExtractor::new(models, self.detector)
    }

    /// A map's [`BuildParams`] for these settings, model files hashed; the descriptor
    /// dimensions are 0 for the map compiler to set.
    pub fn build_params(
        &self,
        model_name: String,
        tool_version: String,
    ) -> Result<BuildParams, MapError> {
        let size = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
        let global = if self.global_model.is_some() {
            self.global
        } else {
            self.local
        };
        Ok(BuildParams {
            model_name,
            model_xxh3: hfloc_map::model_file_xxh3(&self.model)?,
            global_model_xxh3: match &self.global_model {
                Some(path) => hfloc_map::model_file_xxh3(path)?,
                None => 0,
            },
            input_width: size(self.local.width),
            input_height: size(self.local.height),
            global_input_width: size(global.width),
            global_input_height: size(global.height),
            detector: DetectorParams {
                nms_radius: size(self.detector.nms_radius),
                max_keypoints: size(self.detector.max_keypoints),
                threshold: self.detector.threshold,
                border: size(self.detector.border),
                subpixel: self.detector.subpixel,
                exposure_target: self.detector.exposure_target,
            },
            local_desc_dim: 0,
            global_desc_dim: 0,
            reduced_global_dim: 0,
            tool_version,
        })
    }
}

/// `width`/`height` if given, else the size the ONNX file declares, else `fallback`;
/// `(width, height)`.
pub fn input_size(
    model: &Path,
    width: Option<usize>,
    height: Option<usize>,
    fallback: (usize, usize),
) -> Result<(usize, usize), NetError> {
    if let (Some(w), Some(h)) = (width, height) {
        return Ok((w, h));
    }
    let (w, h) = hfloc_net::declared_input_size(model)?
        .map(|(h, w)| (w, h))
        .unwrap_or(fallback);
    Ok((width.unwrap_or(w), height.unwrap_or(h)))
}

/// Refuses model files other than the ones the map was built with (by [`hfloc_map::model_file_xxh3`]),
/// and a model set of another shape (one network against a two-network map, or the reverse).
/// A recorded hash of 0 means "not recorded" (synthetic maps) and is not compared.
pub fn check_model_files(
    params: &ArchivedBuildParams,
    model: &Path,
    global_model: Option<&Path>,
) -> Result<(), SettingsError> {
    let map_model = params.model_name().to_owned();
    let compare = |role: &'static str, path: &Path, map_xxh3: u64| {
        if map_xxh3 == 0 {
            return Ok(());
        }
        let file_xxh3 = hfloc_map::model_file_xxh3(path)?;
        if file_xxh3 == map_xxh3 {
            Ok(())
        } else {
            Err(SettingsError::ModelMismatch {
                role,
                path: path.to_path_buf(),
                file_xxh3,
                map_model: map_model.clone(),
                map_xxh3,
            })
        }
    };
    compare("model", model, params.model_xxh3())?;
    match (global_model, params.global_model_xxh3()) {
        (Some(_), 0) if params.model_xxh3() != 0 => Err(SettingsError::GlobalModel {
            map_model: map_model.clone(),
            why: "one network for both descriptors, but a separate global model was given",
        }),
        (Some(path), recorded) => compare("global model", path, recorded),
        (None, 0) => Ok(()),
        (None, _) => Err(SettingsError::GlobalModel {
            map_model: map_model.clone(),
            why: "a separate global model, but none was given (--global-model)",
        }),
    }
}

#[cfg(feature = "cli")]
pub use cli::{DetectorArgs, InputSizeArgs, LocalizerArgs, ModelArgs};

/// The model and localizer options, declared once for `hfloc` and `hfmap`.
#[cfg(feature = "cli")]
mod cli {
    use std::path::PathBuf;

    use hfloc_map::map::ArchivedBuildParams;
    use hfloc_net::{DetectorConfig, NetError};

    use super::{ExtractorSettings, FALLBACK_INPUT_SIZE, SettingsError, input_size};
    use crate::localizer::{DEFAULT_PROJECTION_SEARCH, LocalizerConfig};

    /// The localizer's parameters; the defaults are [`LocalizerConfig::default`]'s.
    #[derive(Debug, Clone, clap::Args)]
    pub struct LocalizerArgs {
        /// Prior frames retrieved per query.
        #[arg(long, default_value_t = LocalizerConfig::default().num_priors)]
        pub num_priors: usize,
        /// RANSAC reprojection threshold in pixels.
        #[arg(long, default_value_t = LocalizerConfig::default().ransac.reprojection_threshold_px)]
        pub ransac_threshold: f64,
        /// Inliers needed to accept a pose.
        #[arg(long, default_value_t = LocalizerConfig::default().ransac.min_inliers)]
        pub min_inliers: usize,
        /// Radius (px) of the second matching, by projection from the first pose; 0: off.
        #[arg(long, default_value_t = DEFAULT_PROJECTION_SEARCH.radius_px)]
        pub projection_radius: f32,
        /// Ratio test of the matching by projection.
        #[arg(long, default_value_t = DEFAULT_PROJECTION_SEARCH.ratio)]
        pub projection_ratio: f32,
        /// Largest descriptor distance the matching by projection accepts.
        #[arg(long, default_value_t = DEFAULT_PROJECTION_SEARCH.max_distance)]
        pub projection_max_distance: f32,
        /// Threads that search a place's rows: 2 puts half of each frame's keypoints on a
        /// second thread, 1 keeps matching on the calling thread.
        #[arg(long, default_value_t = LocalizerConfig::default().matching_threads)]
        pub matching_threads: usize,
    }

    impl LocalizerArgs {
        /// `base` with these parameters.
        pub fn apply(&self, base: LocalizerConfig) -> LocalizerConfig {
            LocalizerConfig {
                num_priors: self.num_priors,
                ransac: hfloc_core::ransac::PnpRansacConfig {
                    reprojection_threshold_px: self.ransac_threshold,
                    min_inliers: self.min_inliers,
                    ..base.ransac
                },
                projection_search: (self.projection_radius > 0.0).then_some(
                    hfloc_core::matching::ProjectionSearch {
                        radius_px: self.projection_radius,
                        ratio: self.projection_ratio,
                        max_distance: self.projection_max_distance,
                    },
                ),
                matching_threads: self.matching_threads,
                ..base
            }
        }
    }

    /// Which model files run.
    #[derive(Debug, Clone, clap::Args)]
    pub struct ModelArgs {
        /// HF-Net ONNX model, or the local-feature model of the two-network configuration.
        #[arg(long)]
        pub model: PathBuf,
        /// Global-descriptor ONNX model (two-network configuration).
        #[arg(long)]
        pub global_model: Option<PathBuf>,
    }

    /// Network input sizes, for commands that extract without a map (a map records its own).
    #[derive(Debug, Clone, Default, clap::Args)]
    pub struct InputSizeArgs {
        /// Network input width (multiple of 8); default: the model's declared size, else 640.
        #[arg(long)]
        pub width: Option<usize>,
        /// Network input height (multiple of 8); default: the model's declared size, else 480.
        #[arg(long)]
        pub height: Option<usize>,
        /// Input width of the global model; default: its declared size, else --width.
        #[arg(long)]
        pub global_width: Option<usize>,
        /// Input height of the global model; default: its declared size, else --height.
        #[arg(long)]
        pub global_height: Option<usize>,
    }

    /// Keypoint detection; with a map, the map's settings unless given here.
    #[derive(Debug, Clone, Default, clap::Args)]
    pub struct DetectorArgs {
        /// Keypoints kept per image after NMS [default: the map's, else 2000].
        #[arg(long)]
        pub max_keypoints: Option<usize>,
        /// NMS radius in network pixels [default: the map's, else 4].
        #[arg(long)]
        pub nms_radius: Option<usize>,
        /// Minimum keypoint score [default: the map's, else 0.005].
        #[arg(long)]
        pub keypoint_threshold: Option<f32>,
        /// Refine keypoints to their 3x3 probability centroid: `--subpixel` or
        /// `--subpixel=true`, `--subpixel=false` to keep them on the network's grid
        /// [default: the map's, else on].
        #[arg(long, num_args = 0..=1, require_equals = true, default_missing_value = "true", value_name = "BOOL")]
        pub subpixel: Option<bool>,
        /// Brighten each frame before inference so its 99th percentile reaches this level in
        /// [0, 1], by a gain of 1 to 8; 0: off [default: the map's, else 0.55].
        #[arg(long)]
        pub exposure_target: Option<f32>,
    }

    impl DetectorArgs {
        /// `base` with the given options applied; each one that differs from `base` is logged
        /// when `base` is a map's.
        pub fn apply(&self, base: DetectorConfig, from_map: bool) -> DetectorConfig {
            let mut d = base;
            let warn = |name: &str, given: String, recorded: String| {
                if from_map && given != recorded {
                    log::warn!(
                        "--{name} {given} overrides the map's {recorded}: queries are detected otherwise than the map's references"
                    );
                }
            };
            if let Some(v) = self.max_keypoints {
                warn("max-keypoints", v.to_string(), d.max_keypoints.to_string());
                d.max_keypoints = v;
            }
            if let Some(v) = self.nms_radius {
                warn("nms-radius", v.to_string(), d.nms_radius.to_string());
                d.nms_radius = v;
            }
            if let Some(v) = self.keypoint_threshold {
                warn("keypoint-threshold", v.to_string(), d.threshold.to_string());
                d.threshold = v;
            }
            if let Some(v) = self.subpixel {
                warn("subpixel", v.to_string(), d.subpixel.to_string());
                d.subpixel = v;
            }
            if let Some(v) = self.exposure_target {
                warn(
                    "exposure-target",
                    v.to_string(),
                    d.exposure_target.to_string(),
                );
                d.exposure_target = v;
            }
            d
        }
    }

    impl ModelArgs {
        /// Settings for extracting without a map (`hfmap build`, `hfloc features`): the given
        /// sizes, else the files' declared sizes, else 640x480 (the global model defaults to
        /// the local size); the given detector options, else the defaults.
        pub fn settings(
            &self,
            sizes: &InputSizeArgs,
            detector: &DetectorArgs,
        ) -> Result<ExtractorSettings, NetError> {
            let local = input_size(&self.model, sizes.width, sizes.height, FALLBACK_INPUT_SIZE)?;
            let global = match &self.global_model {
                Some(path) => input_size(path, sizes.global_width, sizes.global_height, local)?,
                None => local,
            };
            Ok(ExtractorSettings::new(
                self.model.clone(),
                self.global_model.clone(),
                local,
                global,
                detector.apply(DetectorConfig::default(), false),
            ))
        }

        /// Settings for localizing against a map: its recorded sizes and detector (options in
        /// `detector` override it), after checking that these model files are the map's
        /// unless `allow_mismatch`. `sizes`, when given, must agree with the map.
        pub fn settings_for_map(
            &self,
            params: &ArchivedBuildParams,
            sizes: &InputSizeArgs,
            detector: &DetectorArgs,
            allow_mismatch: bool,
        ) -> Result<ExtractorSettings, SettingsError> {
            let checks = [
                ("width", sizes.width, params.input_width()),
                ("height", sizes.height, params.input_height()),
                (
                    "global-width",
                    sizes.global_width,
                    params.global_input_width(),
                ),
                (
                    "global-height",
                    sizes.global_height,
                    params.global_input_height(),
                ),
            ];
            for (option, given, recorded) in checks {
                if let Some(given) = given
                    && given != recorded as usize
                {
                    return Err(SettingsError::SizeDiffers {
                        option,
                        given,
                        recorded,
                    });
                }
            }
            match super::check_model_files(params, &self.model, self.global_model.as_deref()) {
                Err(error @ SettingsError::ModelMismatch { .. }) if allow_mismatch => {
                    log::warn!("{error} (allowed by --allow-model-mismatch)");
                }
                other => other?,
            }
            let mut settings =
                ExtractorSettings::from_map(params, self.model.clone(), self.global_model.clone());
            settings.detector = detector.apply(settings.detector, true);
            Ok(settings)
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use hfloc_map::synthetic::{SyntheticSpec, synthetic_map};
    use hfloc_map::{Map, write_map};

    use super::*;

    /// A synthetic map whose recorded model hashes are those of `local` and `global`.
    fn map_for(dir: &Path, local: &Path, global: Option<&Path>) -> Map {
        let mut data = synthetic_map(&SyntheticSpec::small());
        let settings = ExtractorSettings::new(
            local.to_path_buf(),
            global.map(Path::to_path_buf),
            (320, 240),
            (160, 120),
            DetectorConfig {
                max_keypoints: 123,
                subpixel: true,
                exposure_target: 0.3,
                ..DetectorConfig::default()
            },
        );
        let dims = data.params.clone();
        data.params = BuildParams {
            local_desc_dim: dims.local_desc_dim,
            global_desc_dim: dims.global_desc_dim,
            reduced_global_dim: dims.reduced_global_dim,
            ..settings
                .build_params(dims.model_name, dims.tool_version)
                .unwrap()
        };
        let path = dir.join("m.hfmap");
        write_map(&path, &data).unwrap();
        Map::open(&path).unwrap()
    }

    #[test]
    fn map_records_and_returns_every_extractor_setting() {
        let dir = tempfile::tempdir().unwrap();
        let (local, global) = (dir.path().join("l.onnx"), dir.path().join("g.onnx"));
        std::fs::write(&local, b"local").unwrap();
        std::fs::write(&global, b"global").unwrap();
        let map = map_for(dir.path(), &local, Some(&global));
        let params = map.view().params();
        check_model_files(params, &local, Some(&global)).unwrap();
        let settings = ExtractorSettings::from_map(params, local, Some(global));
        assert_eq!((settings.local.width, settings.local.height), (320, 240));
        assert_eq!((settings.global.width, settings.global.height), (160, 120));
        assert_eq!(settings.detector.max_keypoints, 123);
        assert!(settings.detector.subpixel);
        assert_eq!(settings.detector.exposure_target, 0.3);
        assert_eq!(
            settings.detector.nms_radius,
            DetectorConfig::default().nms_radius
        );
    }

    #[test]
    fn other_model_file_is_refused_naming_both() {
        let dir = tempfile::tempdir().unwrap();
        let (local, other) = (dir.path().join("l.onnx"), dir.path().join("other.onnx"));
        std::fs::write(&local, b"local").unwrap();
        std::fs::write(&other, b"other").unwrap();
        let map = map_for(dir.path(), &local, None);
        let error = check_model_files(map.view().params(), &other, None).unwrap_err();
        let message = error.to_string();
        assert!(
            matches!(error, SettingsError::ModelMismatch { .. }),
            "{message}"
        );
        assert!(
            message.contains("other.onnx") && message.contains("synthetic-hfnet.onnx"),
            "{message}"
        );
    }

    #[test]
    fn model_set_of_another_shape_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let (local, global) = (dir.path().join("l.onnx"), dir.path().join("g.onnx"));
        std::fs::write(&local, b"local").unwrap();
        std::fs::write(&global, b"global").unwrap();
        let two = map_for(dir.path(), &local, Some(&global));
        let error = check_model_files(two.view().params(), &local, None).unwrap_err();
        assert!(error.to_string().contains("--global-model"), "{error}");
        let dir = tempfile::tempdir().unwrap();
        let one = map_for(dir.path(), &local, None);
        let error = check_model_files(one.view().params(), &local, Some(&global)).unwrap_err();
        assert!(
            matches!(error, SettingsError::GlobalModel { .. }),
            "{error}"
        );
    }
}

#[cfg(all(test, feature = "cli"))]
mod cli_tests {
    #![allow(clippy::unwrap_used)]

    use clap::Parser;

    use super::*;

    #[derive(Debug, Parser)]
    struct Args {
        #[command(flatten)]
        detector: DetectorArgs,
    }

    fn subpixel_after(args: &[&str], base: bool) -> bool {
        let parsed =
            Args::try_parse_from(std::iter::once("test").chain(args.iter().copied())).unwrap();
        let base = DetectorConfig {
            subpixel: base,
            ..DetectorConfig::default()
        };
        parsed.detector.apply(base, true).subpixel
    }

    #[test]
    fn subpixel_is_on_by_default_and_the_flag_turns_it_either_way() {
        assert!(DetectorConfig::default().subpixel);
        // Without the flag the base (a map's, or the default) is kept.
        assert!(subpixel_after(&[], true));
        assert!(!subpixel_after(&[], false));
        assert!(subpixel_after(&["--subpixel"], false));
        assert!(subpixel_after(&["--subpixel=true"], false));
        assert!(!subpixel_after(&["--subpixel=false"], true));
        assert!(Args::try_parse_from(["test", "--subpixel=maybe"]).is_err());
    }
}
