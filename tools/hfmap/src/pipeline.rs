//! The whole build in one process: references → features → pairs → verified matches → tracks
//! → points → map file and build report, each step one of [`crate::stages`]' functions (the
//! sharded build in [`crate::run`] calls the same ones, with files in between).

use std::path::PathBuf;
use std::time::Instant;

use crate::assemble::AssembleSettings;
use crate::error::BuildError;
use crate::input::{ReferenceSet, SceneSource, load_references};
use crate::pairs::PairParams;
use crate::report::{BuildReport, StageSeconds};
use crate::stages::{
    ReduceSettings, StageProgress, bearings_stage, extract_stage, match_stage, pairs_stage,
    reduce_stage, thread_pool,
};
use crate::triangulation::TriangulationParams;
use crate::verify::MatchParams;
use hfloc_runtime::settings::ExtractorSettings;

/// Everything `hfmap build` needs.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildConfig {
    pub sources: Vec<SceneSource>,
    pub extractor: ExtractorSettings,
    /// Worker threads (extraction, matching, triangulation).
    pub threads: usize,
    pub pairs: PairParams,
    pub matching: MatchParams,
    pub triangulation: TriangulationParams,
    pub assemble: AssembleSettings,
    pub out: PathBuf,
    /// Draw a progress bar during extraction (indicatif hides it off a terminal anyway).
    pub progress: bool,
    /// Run every stage up to triangulation and report, but write nothing; a model set
    /// without a global descriptor is then accepted (to evaluate local features alone).
    pub dry_run: bool,
}

impl BuildConfig {
    /// Rejects parameter values that would make a stage meaningless.
    pub fn validate(&self) -> Result<(), BuildError> {
        let bad = |name: &'static str, value: String, why: &'static str| {
            Err(BuildError::InvalidParameter { name, value, why })
        };
        if self.sources.is_empty() {
            return bad(
                "sources",
                "none".into(),
                "give --colmap/--images or at least one --dataset",
            );
        }
        if self.threads == 0 {
            return bad(
                "threads",
                "0".into(),
                "at least one worker thread is needed",
            );
        }
        if !(self.matching.ratio > 0.0 && self.matching.ratio <= 1.0) {
            return bad(
                "ratio",
                self.matching.ratio.to_string(),
                "the ratio test needs a value in (0, 1]",
            );
        }
        if !(self.matching.max_distance > 0.0 && self.matching.max_distance.is_finite()) {
            return bad(
                "max-match-distance",
                self.matching.max_distance.to_string(),
                "must be positive and finite",
            );
        }
        if !positive(self.matching.max_sampson_px) {
            return bad(
                "max-sampson-px",
                self.matching.max_sampson_px.to_string(),
                "must be positive",
            );
        }
        if self.triangulation.min_views < 2 {
            return bad(
                "min-views",
                self.triangulation.min_views.to_string(),
                "a point needs at least two views",
            );
        }
        if !positive(self.triangulation.max_reprojection_px) {
            return bad(
                "max-reprojection-px",
                self.triangulation.max_reprojection_px.to_string(),
                "must be positive",
            );
        }
        if !non_negative(self.triangulation.min_angle_deg) {
            return bad(
                "min-angle-deg",
                self.triangulation.min_angle_deg.to_string(),
                "must be non-negative",
            );
        }
        if !non_negative(self.pairs.max_view_angle_deg)
            || !(0.0..=1.0).contains(&self.pairs.min_overlap)
        {
            return bad(
                "pair rule",
                format!(
                    "max view angle {}, min overlap {}",
                    self.pairs.max_view_angle_deg, self.pairs.min_overlap
                ),
                "the angle must be non-negative and the overlap in [0, 1]",
            );
        }
        let stand_in_cos = self.assemble.stand_in_cos;
        if !(0.0..=1.0).contains(&stand_in_cos) {
            return bad(
                "stand-in-cos",
                stand_in_cos.to_string(),
                "a cosine in [0, 1] (0: no stand-ins)",
            );
        }
        if self.assemble.max_pca_dim == 0 {
            return bad(
                "pca-dim",
                "0".into(),
                "retrieval needs at least one dimension",
            );
        }
        Ok(())
    }
}

/// `x > 0`, false for NaN.
fn positive(x: f64) -> bool {
    x > 0.0
}

/// `x >= 0`, false for NaN.
fn non_negative(x: f64) -> bool {
    x >= 0.0
}

impl BuildConfig {
    /// The reduce's settings; `out` is `None` for a dry run.
    pub fn reduce_settings(&self) -> ReduceSettings<'_> {
        ReduceSettings {
            extractor: &self.extractor,
            triangulation: &self.triangulation,
            pair_matching: self.matching.search,
            assemble: self.assemble,
            out: (!self.dry_run).then_some(self.out.as_path()),
            threads: self.threads,
        }
    }
}

/// Loads every scene's references and logs what they hold.
pub fn load_and_log_references(sources: &[SceneSource]) -> Result<ReferenceSet, BuildError> {
    let references = load_references(sources)?;
    log::info!(
        "{} reference images, {} cameras, {} scene(s): {}",
        references.images.len(),
        references.cameras.len(),
        references.scenes.len(),
        references.scenes.join(", ")
    );
    if references.model_points > 0 {
        log::info!(
            "the COLMAP model(s) carry {} 3D points; they are not used: points are triangulated from \
             this model's own keypoints so every observation has a descriptor the device can match",
            references.model_points
        );
    }
    Ok(references)
}

/// Runs every stage, writes the map atomically to `config.out` and the build report next to
/// it (neither with `dry_run`), and returns the report.
pub fn build_map(config: &BuildConfig) -> Result<BuildReport, BuildError> {
    config.validate()?;
    let start = Instant::now();
    let references = load_and_log_references(&config.sources)?;
    let pool = thread_pool(config.threads)?;

    let n_images = references.images.len();
    let progress = StageProgress::new("extracting", "images", n_images, config.progress);
    let extraction = extract_stage(
        &config.extractor,
        &references,
        0..n_images,
        &pool,
        &progress,
        !config.dry_run,
    )?;

    let t_match = Instant::now();
    let views = references.views();
    let pairs = pairs_stage(&views, &extraction.features, &config.pairs);
    let bearings = bearings_stage(&views, &extraction.features, &pool);
    let progress = StageProgress::new("matching", "pairs", pairs.len(), false);
    let matched = match_stage(
        &pairs,
        &references,
        &views,
        &extraction.features,
        &bearings,
        &config.matching,
        &pool,
        &progress,
    )?;
    drop(bearings);
    let seconds = StageSeconds {
        extraction: extraction.seconds,
        matching: t_match.elapsed().as_secs_f64(),
        ..StageSeconds::default()
    };
    reduce_stage(
        &config.reduce_settings(),
        &references,
        &extraction.features,
        &extraction.model_identity,
        &matched,
        seconds,
        &pool,
        start,
    )
}
