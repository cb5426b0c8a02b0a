//! The build's stages as functions of their inputs, shared by the one-process build
//! ([`crate::pipeline::build_map`]) and the sharded one ([`crate::run`]): extraction of a
//! range of the references, pair selection, matching of a range of the pairs, and the reduce
//! (tracks, triangulation, map and report). Each logs its progress with rates, so a stage
//! running without a terminal (a Slurm task) shows how far it is.

use std::ops::Range;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use hfloc_map::write_map;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use nalgebra::Vector3;
use rayon::prelude::*;

use crate::assemble::{AssembleSettings, assemble_map, tool_version};
use crate::error::BuildError;
use crate::extract::{Extraction, FeatureSet, extract_all};
use crate::geometry::{View, bearings};
use crate::input::ReferenceSet;
use crate::pairs::{ImagePair, PairParams, select_pairs};
use crate::report::{BuildReport, ImageReport, StageSeconds, report_path, write_report};
use crate::tracks::build_tracks;
use crate::triangulation::{TriangulationParams, triangulate_tracks};
use crate::verify::{MatchParams, PairMatches, PairMatching, match_pair};
use hfloc_runtime::settings::ExtractorSettings;

/// A rayon pool of `threads` workers named `hfmap-<i>`.
pub fn thread_pool(threads: usize) -> Result<rayon::ThreadPool, BuildError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("hfmap-{i}"))
        .build()
        .map_err(|e| BuildError::ThreadPool(e.to_string()))
}

/// Counts the items of a stage, drawing a bar when asked (indicatif hides it off a terminal)
/// and logging every tenth of the way with the rate, so a batch job's log shows progress too.
#[derive(Debug)]
pub struct StageProgress {
    label: String,
    unit: &'static str,
    total: usize,
    step: usize,
    done: AtomicUsize,
    start: Instant,
    bar: ProgressBar,
}

impl StageProgress {
    pub fn new(label: impl Into<String>, unit: &'static str, total: usize, bar: bool) -> Self {
        let label = label.into();
        let bar = if bar {
            let bar = ProgressBar::new(total as u64);
            if let Ok(style) = ProgressStyle::with_template(&format!(
                "{{spinner}} {label} {{pos}}/{{len}} [{{bar:40}}] {{elapsed_precise}} eta {{eta}}"
            )) {
                bar.set_style(style.progress_chars("=> "));
            }
            bar
        } else {
            ProgressBar::with_draw_target(Some(total as u64), ProgressDrawTarget::hidden())
        };
        StageProgress {
            label,
            unit,
            total,
            step: total.div_ceil(10).max(1),
            done: AtomicUsize::new(0),
            start: Instant::now(),
            bar,
        }
    }

    /// One more item done.
    pub fn inc(&self) {
        self.bar.inc(1);
        let done = self.done.fetch_add(1, Ordering::Relaxed) + 1;
        if done.is_multiple_of(self.step) && done < self.total {
            let seconds = self.start.elapsed().as_secs_f64();
            log::info!(
                "{}: {done}/{} {} ({:.2} {}/s)",
                self.label,
                self.total,
                self.unit,
                done as f64 / seconds.max(1e-9),
                self.unit
            );
        }
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

/// Extracts the features of references `range` (all of them for the one-process build).
/// With `require_global`, a model set without a global descriptor is refused.
pub fn extract_stage(
    extractor: &ExtractorSettings,
    references: &ReferenceSet,
    range: Range<usize>,
    pool: &rayon::ThreadPool,
    progress: &StageProgress,
    require_global: bool,
) -> Result<Extraction, BuildError> {
    let images = references
        .images
        .get(range.clone())
        .ok_or(BuildError::TooMany {
            what: "images of an extraction range",
            count: range.end,
        })?;
    let extraction = extract_all(
        extractor,
        images,
        &references.cameras,
        pool,
        progress,
        require_global,
    )?;
    progress.finish();
    let features = &extraction.features;
    log::info!(
        "extracted {} images: {} keypoints ({:.0} per image) in {:.1} s ({:.2} images/s)",
        features.images.len(),
        features.total_keypoints(),
        features.total_keypoints() as f64 / features.images.len().max(1) as f64,
        extraction.seconds,
        features.images.len() as f64 / extraction.seconds.max(1e-9)
    );
    Ok(extraction)
}

/// The pairs to match: covisible by pose, plus retrieval by the global descriptors of every
/// reference (so this stage needs every image's features).
pub fn pairs_stage(views: &[View], features: &FeatureSet, params: &PairParams) -> Vec<ImagePair> {
    let globals = features.stacked_globals();
    let pairs = select_pairs(
        views,
        (features.global_dim > 0).then_some((globals.as_slice(), features.global_dim)),
        params,
    );
    log::info!(
        "{} pairs ({} covisible by pose, {} by retrieval)",
        pairs.len(),
        pairs.iter().filter(|p| p.by_pose).count(),
        pairs.iter().filter(|p| p.by_retrieval).count()
    );
    pairs
}

/// Undistorted bearings of every image's keypoints (empty for an image without features,
/// as a match shard holds only the images its pairs need).
pub fn bearings_stage(
    views: &[View],
    features: &FeatureSet,
    pool: &rayon::ThreadPool,
) -> Vec<Vec<Vector3<f64>>> {
    pool.install(|| {
        views
            .par_iter()
            .zip(&features.images)
            .map(|(view, f)| bearings(&view.camera, &f.keypoints))
            .collect()
    })
}

#[allow(clippy::too_many_arguments)]
/// Matches and verifies `pairs`, in their order. `features` and `bearings` must hold the
/// images the pairs name.
pub fn match_stage(
    pairs: &[ImagePair],
    references: &ReferenceSet,
    views: &[View],
    features: &FeatureSet,
    bearings: &[Vec<Vector3<f64>>],
    params: &MatchParams,
    pool: &rayon::ThreadPool,
    progress: &StageProgress,
) -> Result<Vec<PairMatches>, BuildError> {
    let start = Instant::now();
    let name = |i: u32| {
        references
            .images
            .get(i as usize)
            .map_or_else(|| format!("#{i}"), |r| r.name.clone())
    };
    let matched: Vec<Result<PairMatches, BuildError>> = pool.install(|| {
        pairs
            .par_iter()
            .map(|&pair| {
                let m = match_pair(pair, views, features, bearings, params).map_err(|source| {
                    BuildError::Matching {
                        a: name(pair.a),
                        b: name(pair.b),
                        source,
                    }
                });
                progress.inc();
                m
            })
            .collect()
    });
    progress.finish();
    let matched = matched.into_iter().collect::<Result<Vec<_>, _>>()?;
    for m in &matched {
        log::debug!(
            "pair {} - {}: {} putative, {} verified{}{}",
            name(m.pair.a),
            name(m.pair.b),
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
    let seconds = start.elapsed().as_secs_f64();
    log::info!(
        "{} pairs: {putative} putative matches, {verified} verified within {} px of the epipolar \
         geometry in {seconds:.1} s ({:.1} pairs/s)",
        pairs.len(),
        params.max_sampson_px,
        pairs.len() as f64 / seconds.max(1e-9)
    );
    Ok(matched)
}

/// What the reduce needs besides features and matches.
#[derive(Debug, Clone, Copy)]
pub struct ReduceSettings<'a> {
    pub extractor: &'a ExtractorSettings,
    pub triangulation: &'a TriangulationParams,
    /// How the pairs were matched, for the report.
    pub pair_matching: PairMatching,
    pub assemble: AssembleSettings,
    /// Where the map goes; `None` for a dry run (nothing written).
    pub out: Option<&'a Path>,
    /// Threads recorded in the report.
    pub threads: usize,
}

/// Tracks, triangulation, the map and its report, from every image's features and every
/// pair's verified matches (in pair order). `seconds` carries the earlier stages' times;
/// `start` is when the build began, for the report's total.
#[allow(clippy::too_many_arguments)]
pub fn reduce_stage(
    settings: &ReduceSettings<'_>,
    references: &ReferenceSet,
    features: &FeatureSet,
    model_identity: &str,
    matched: &[PairMatches],
    mut seconds: StageSeconds,
    pool: &rayon::ThreadPool,
    start: Instant,
) -> Result<BuildReport, BuildError> {
    let views = references.views();
    let bearings = bearings_stage(&views, features, pool);
    let t_tracks = Instant::now();
    let (tracks, track_stats) = build_tracks(&features.keypoint_counts(), matched);
    seconds.tracks = t_tracks.elapsed().as_secs_f64();
    log::info!(
        "{} tracks from {} verified matches ({} refused as conflicting, {} redundant) in {:.1} s \
         ({:.0} matches/s)",
        track_stats.tracks,
        track_stats.matches,
        track_stats.conflicting,
        track_stats.redundant,
        seconds.tracks,
        track_stats.matches as f64 / seconds.tracks.max(1e-9)
    );
    let t_tri = Instant::now();
    let (points, tri_stats) = pool.install(|| {
        triangulate_tracks(&views, features, &bearings, &tracks, settings.triangulation)
    });
    seconds.triangulation = t_tri.elapsed().as_secs_f64();
    log::info!(
        "{} points from {} tracks (rejected: {} too few views, {} degenerate, {} small angle; dropped \
         observations: {} behind a camera, {} reprojection) in {:.1} s ({:.0} tracks/s)",
        tri_stats.points,
        tri_stats.tracks,
        tri_stats.rejected_too_few_views,
        tri_stats.rejected_degenerate,
        tri_stats.rejected_small_angle,
        tri_stats.dropped_behind,
        tri_stats.dropped_reprojection,
        seconds.triangulation,
        tri_stats.tracks as f64 / seconds.triangulation.max(1e-9)
    );
    drop(tracks);
    drop(bearings);

    let mut observations_per_image = vec![0usize; references.images.len()];
    for point in &points {
        for &(image, _) in &point.observations {
            if let Some(count) = observations_per_image.get_mut(image as usize) {
                *count += 1;
            }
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

    let t_write = Instant::now();
    if let Some(out) = settings.out {
        let identity = settings
            .extractor
            .build_params(model_identity.to_owned(), tool_version())
            .map_err(|source| BuildError::WriteMap {
                path: out.to_path_buf(),
                source,
            })?;
        let data = assemble_map(references, features, &points, &identity, &settings.assemble)?;
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| BuildError::io(parent, e))?;
        }
        write_map(out, &data).map_err(|source| BuildError::WriteMap {
            path: out.to_path_buf(),
            source,
        })?;
    }
    seconds.writing = t_write.elapsed().as_secs_f64();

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
    seconds.total = start.elapsed().as_secs_f64();
    let report = BuildReport {
        tool_version: tool_version(),
        model: model_identity.to_owned(),
        threads: settings.threads,
        pair_matching: settings.pair_matching.name().to_owned(),
        pairs: matched.len(),
        pairs_by_pose: matched.iter().filter(|m| m.pair.by_pose).count(),
        pairs_by_retrieval: matched.iter().filter(|m| m.pair.by_retrieval).count(),
        putative_matches: matched.iter().map(|m| m.putative).sum(),
        verified_matches: matched.iter().map(|m| m.verified.len()).sum(),
        conflicting_matches: track_stats.conflicting,
        tracks: track_stats.tracks,
        points: tri_stats.points,
        rejected_too_few_views: tri_stats.rejected_too_few_views,
        rejected_degenerate: tri_stats.rejected_degenerate,
        rejected_small_angle: tri_stats.rejected_small_angle,
        dropped_behind: tri_stats.dropped_behind,
        dropped_reprojection: tri_stats.dropped_reprojection,
        seconds,
        images,
    };
    match settings.out {
        None => log::info!(
            "dry run: nothing written ({:.1} s total)",
            report.seconds.total
        ),
        Some(out) => {
            write_report(&report_path(out), &report)?;
            log::info!(
                "wrote {} ({} points, {n_obs} observations) in {:.1} s total",
                out.display(),
                points.len(),
                report.seconds.total
            );
        }
    }
    Ok(report)
}
