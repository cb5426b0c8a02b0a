//! The whole build: references → features → pairs → verified matches → tracks → points →
//! map file and build report.

use std::path::PathBuf;
use std::time::Instant;

use hfloc_map::map::DescriptorEncoding;
use hfloc_map::write_map;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use nalgebra::Vector3;
use rayon::prelude::*;

use crate::assemble::{assemble_map, tool_version};
use crate::error::BuildError;
use crate::extract::extract_all;
use crate::geometry::bearings;
use crate::input::{SceneSource, load_references};
use crate::pairs::{PairParams, select_pairs};
use crate::report::{BuildReport, ImageReport, StageSeconds, report_path, write_report};
use crate::tracks::build_tracks;
use crate::triangulation::{TriangulationParams, triangulate_tracks};
use crate::verify::{MatchParams, PairMatches, match_pair};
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
    pub encoding: DescriptorEncoding,
    pub max_pca_dim: usize,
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
        if self.max_pca_dim == 0 {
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

/// Runs every stage, writes the map atomically to `config.out` and the build report next to
/// it (neither with `dry_run`), and returns the report.
pub fn build_map(config: &BuildConfig) -> Result<BuildReport, BuildError> {
    config.validate()?;
    let start = Instant::now();
    let references = load_references(&config.sources)?;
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
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(config.threads)
        .thread_name(|i| format!("hfmap-{i}"))
        .build()
        .map_err(|e| BuildError::ThreadPool(e.to_string()))?;

    // 1. Features.
    let progress = if config.progress {
        let bar = ProgressBar::new(references.images.len() as u64);
        if let Ok(style) = ProgressStyle::with_template(
            "{spinner} extracting {pos}/{len} [{bar:40}] {elapsed_precise} eta {eta}",
        ) {
            bar.set_style(style.progress_chars("=> "));
        }
        bar
    } else {
        ProgressBar::with_draw_target(
            Some(references.images.len() as u64),
            ProgressDrawTarget::hidden(),
        )
    };
    let extraction = extract_all(
        &config.extractor,
        &references.images,
        &references.cameras,
        &pool,
        &progress,
        !config.dry_run,
    )?;
    progress.finish_and_clear();
    let features = extraction.features;
    log::info!(
        "extracted {} images: {} keypoints ({:.0} per image) in {:.1} s",
        features.images.len(),
        features.total_keypoints(),
        features.total_keypoints() as f64 / features.images.len().max(1) as f64,
        extraction.seconds
    );

    // 2. Pairs.
    let t_match = Instant::now();
    let views = references.views();
    let globals = features.stacked_globals();
    let pairs = select_pairs(
        &views,
        (features.global_dim > 0).then_some((globals.as_slice(), features.global_dim)),
        &config.pairs,
    );
    let by_pose = pairs.iter().filter(|p| p.by_pose).count();
    let by_retrieval = pairs.iter().filter(|p| p.by_retrieval).count();
    log::info!(
        "{} pairs ({by_pose} covisible by pose, {by_retrieval} by retrieval)",
        pairs.len()
    );

    // 3. Matches, verified against the poses.
    let all_bearings: Vec<Vec<Vector3<f64>>> = pool.install(|| {
        views
            .par_iter()
            .zip(&features.images)
            .map(|(view, f)| bearings(&view.camera, &f.keypoints))
            .collect()
    });
    let matched: Vec<Result<PairMatches, BuildError>> = pool.install(|| {
        pairs
            .par_iter()
            .map(|&pair| {
                match_pair(pair, &views, &features, &all_bearings, &config.matching).map_err(
                    |source| BuildError::Matching {
                        a: references.images[pair.a as usize].name.clone(),
                        b: references.images[pair.b as usize].name.clone(),
                        source,
                    },
                )
            })
            .collect()
    });
    let matched = matched.into_iter().collect::<Result<Vec<_>, _>>()?;
    for m in &matched {
        log::debug!(
            "pair {} - {}: {} putative, {} verified{}{}",
            references.images[m.pair.a as usize].name,
            references.images[m.pair.b as usize].name,
            m.putative,
            m.verified.len(),
            if m.pair.by_pose { ", by pose" } else { "" },
            if m.pair.by_retrieval {
                ", by retrieval"
            } else {
                ""
            },
        );
    }
    let putative: usize = matched.iter().map(|m| m.putative).sum();
    let verified: usize = matched.iter().map(|m| m.verified.len()).sum();
    let matching_seconds = t_match.elapsed().as_secs_f64();
    log::info!(
        "{putative} putative matches, {verified} verified within {} px of the epipolar geometry ({:.1} s)",
        config.matching.max_sampson_px,
        matching_seconds
    );

    // 4. Tracks and points.
    let t_tracks = Instant::now();
    let (tracks, track_stats) = build_tracks(&features.keypoint_counts(), &matched);
    let tracks_seconds = t_tracks.elapsed().as_secs_f64();
    log::info!(
        "{} tracks ({} matches refused as conflicting, {} redundant)",
        track_stats.tracks,
        track_stats.conflicting,
        track_stats.redundant
    );
    let t_tri = Instant::now();
    let (points, tri_stats) = pool.install(|| {
        triangulate_tracks(
            &views,
            &features,
            &all_bearings,
            &tracks,
            &config.triangulation,
        )
    });
    let triangulation_seconds = t_tri.elapsed().as_secs_f64();
    log::info!(
        "{} points from {} tracks (rejected: {} too few views, {} degenerate, {} small angle; dropped \
         observations: {} behind a camera, {} reprojection) in {:.1} s",
        tri_stats.points,
        tri_stats.tracks,
        tri_stats.rejected_too_few_views,
        tri_stats.rejected_degenerate,
        tri_stats.rejected_small_angle,
        tri_stats.dropped_behind,
        tri_stats.dropped_reprojection,
        triangulation_seconds
    );

    let mut observations_per_image = vec![0usize; references.images.len()];
    for point in &points {
        for &(image, _) in &point.observations {
            observations_per_image[image as usize] += 1;
        }
    }
    let n_obs: usize = observations_per_image.iter().sum();
    let median_of = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    log::info!(
        "median per-point reprojection error {:.2} px, median triangulation angle {:.1} deg",
        median_of(points.iter().map(|p| p.mean_reprojection_px).collect()),
        median_of(points.iter().map(|p| p.angle_deg).collect())
    );
    log::info!(
        "{} observations: {:.1} per image, mean track length {:.2}, ratio of matched keypoints {:.3}",
        n_obs,
        n_obs as f64 / references.images.len().max(1) as f64,
        n_obs as f64 / points.len().max(1) as f64,
        n_obs as f64 / features.total_keypoints().max(1) as f64
    );

    // 5. Map.
    let t_write = Instant::now();
    if !config.dry_run {
        let identity = config
            .extractor
            .build_params(extraction.model_identity.clone(), tool_version())
            .map_err(|source| BuildError::WriteMap {
                path: config.out.clone(),
                source,
            })?;
        let data = assemble_map(
            &references,
            &features,
            &points,
            &identity,
            config.encoding,
            config.max_pca_dim,
        )?;
        if let Some(parent) = config.out.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| BuildError::io(parent, e))?;
        }
        write_map(&config.out, &data).map_err(|source| BuildError::WriteMap {
            path: config.out.clone(),
            source,
        })?;
    }
    let writing_seconds = t_write.elapsed().as_secs_f64();

    let images = references
        .images
        .iter()
        .zip(&features.images)
        .zip(&observations_per_image)
        .map(|((reference, f), &observations)| ImageReport {
            name: reference.name.clone(),
            keypoints: f.keypoints.len(),
            observations,
        })
        .collect();
    let report = BuildReport {
        tool_version: tool_version(),
        model: extraction.model_identity,
        threads: config.threads,
        pairs: pairs.len(),
        pairs_by_pose: by_pose,
        pairs_by_retrieval: by_retrieval,
        putative_matches: putative,
        verified_matches: verified,
        conflicting_matches: track_stats.conflicting,
        tracks: track_stats.tracks,
        points: tri_stats.points,
        rejected_too_few_views: tri_stats.rejected_too_few_views,
        rejected_degenerate: tri_stats.rejected_degenerate,
        rejected_small_angle: tri_stats.rejected_small_angle,
        dropped_behind: tri_stats.dropped_behind,
        dropped_reprojection: tri_stats.dropped_reprojection,
        seconds: StageSeconds {
            extraction: extraction.seconds,
            matching: matching_seconds,
            tracks: tracks_seconds,
            triangulation: triangulation_seconds,
            writing: writing_seconds,
            total: start.elapsed().as_secs_f64(),
        },
        images,
    };
    if config.dry_run {
        log::info!(
            "dry run: nothing written ({:.1} s total)",
            report.seconds.total
        );
    } else {
        write_report(&report_path(&config.out), &report)?;
        log::info!(
            "wrote {} ({} points, {n_obs} observations) in {:.1} s total",
            config.out.display(),
            points.len(),
            report.seconds.total
        );
    }
    Ok(report)
}
