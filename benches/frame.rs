//! The whole frame: `Localizer::localize` on the first Strecha fountain-P11 query (1024x683),
//! features included, with the HF-Net-architecture test models (fp32 and int8; 320x240, and
//! 640x480 when measuring), against two synthetic maps shaped for the model:
//!
//! - `coarse`: 12 references of 300 random observations (the zero-allocation test's shape).
//!   Nothing matches, so every place is tried and RANSAC runs to its iteration cap: the
//!   cost of a frame that fails.
//! - `localized`: the query's own features as one reference, its keypoints back-projected
//!   at 4-12 m from the ground-truth pose with 40% of the 3D points displaced (outliers),
//!   plus 11 distractor references. Retrieval ranks it first and RANSAC finds the pose: the
//!   cost of a frame that succeeds.
//!
//! Real maps (`build/maps/**/*.hfmap`, and `$HFLOC_BENCH_MAPS`) are benched too when the
//! model files they were built with are under `build/models/` (matched by the identity
//! recorded in the map), each with the first query of its own scene (the map's file stem:
//! `fountain-P11.hfmap` takes fountain-P11's query; a joint map such as `strecha.hfmap`
//! takes fountain-P11's). By default only Strecha maps run (their frames take seconds with
//! the DISK teacher at 640x480); `HFLOC_BENCH_LARGE=1` runs every map found.
//!
//! Criterion times the whole call; each case also prints the median per stage over 20
//! frames in the paper's columns (features, global, covis, local matching, PnP, total) and
//! writes them to `<criterion dir>/frame_stages.md`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use criterion::{Criterion, SamplingMode, criterion_group, criterion_main};
use hfloc_benches::{self as support, FixtureError, ImageObservations, MapShapeSpec, StrechaQuery};
use hfloc_core::retrieval::Pca;
use hfloc_core::rng::Rng;
use hfloc_map::map::{DescriptorEncoding, Map, MapData, OpenOptions, write_map};
use hfloc_net::{DetectorConfig, FeatureExtractor, ModelConfig, ModelSet};
use hfloc_runtime::localizer::{Localization, Localizer, LocalizerConfig};

const MODELS: &[(&str, &str, usize, usize)] = &[
    (
        "hfnet-test-fp32",
        "build/models/test/hfnet-test-fp32.onnx",
        320,
        240,
    ),
    (
        "hfnet-test-int8",
        "build/models/test/hfnet-test-int8.onnx",
        320,
        240,
    ),
    (
        "hfnet-test-fp32",
        "build/models/test-480x640/hfnet-test-fp32.onnx",
        640,
        480,
    ),
    (
        "hfnet-test-int8",
        "build/models/test-480x640/hfnet-test-int8.onnx",
        640,
        480,
    ),
];
const REDUCED_DIM: usize = 256;
const OUTLIER_RATIO: f64 = 0.4;
const STAGE_FRAMES: usize = 20;
/// Frames for the stage medians when one frame takes longer than a second.
const SLOW_STAGE_FRAMES: usize = 5;
const STRECHA_SCENES: &[&str] = &["fountain-P11", "Herz-Jesus-P8", "strecha"];

fn load_extractor(
    path: &Path,
    global: Option<&Path>,
    width: usize,
    height: usize,
) -> Result<FeatureExtractor, FixtureError> {
    let config = ModelConfig {
        height,
        width,
        threads: 1,
        ..ModelConfig::default()
    };
    let models = ModelSet::load(path, &config, global.map(|g| (g, &config)))?;
    Ok(FeatureExtractor::new(models, DetectorConfig::default())?)
}

fn spec(
    width: usize,
    height: usize,
    dim: usize,
    pca: (Vec<f32>, Vec<f32>),
    globals: Vec<f32>,
    points_xyz: Vec<[f32; 3]>,
) -> MapShapeSpec {
    MapShapeSpec {
        input_width: width as u32,
        input_height: height as u32,
        dim,
        camera: support::fountain_map_camera(),
        pca_mean: pca.0,
        pca_basis: pca.1,
        globals,
        points_xyz,
        encoding: DescriptorEncoding::F16,
    }
}

/// 12 references of 300 random observations over 1,200 points.
fn coarse_map(
    width: usize,
    height: usize,
    dim: usize,
    global_dim: usize,
) -> Result<MapData, FixtureError> {
    let mut rng = Rng::new(51);
    let images = support::distractor_images(12, 300, 0, 1200, dim, &mut rng);
    let pca = support::random_pca(global_dim, REDUCED_DIM.min(global_dim), &mut rng);
    let globals = support::unit_rows(&mut rng, images.len(), REDUCED_DIM.min(global_dim));
    let points = (0..1200)
        .map(|p| [p as f32 * 0.01, (p % 7) as f32, 10.0])
        .collect();
    support::assemble_map(spec(width, height, dim, pca, globals, points), &images)
}

/// The query's own features as reference 0 (see the module docs) plus 11 distractors.
fn localized_map(
    extractor: &mut FeatureExtractor,
    query: &StrechaQuery,
    width: usize,
    height: usize,
) -> Result<MapData, FixtureError> {
    let mut features = extractor.new_features();
    let image = &query.image;
    extractor.extract(
        &image.pixels,
        image.width,
        image.height,
        image.width,
        &mut features,
    )?;
    let (dim, global_dim) = (extractor.dim(), extractor.global_dim());
    let reduced = REDUCED_DIM.min(global_dim);
    let mut rng = Rng::new(52);
    let pca = support::random_pca(global_dim, reduced, &mut rng);
    let mut query_reduced = vec![0.0f32; reduced];
    Pca::new(&pca.0, &pca.1)
        .and_then(|p| p.project(&features.global, &mut query_reduced))
        .map_err(|e| FixtureError::Invalid(e.to_string()))?;

    let n = features.len();
    let mut points_xyz = Vec::with_capacity(n + 1200);
    for kp in &features.keypoints {
        let true_point =
            support::back_project(&query.camera, &query.pose, *kp, rng.uniform(4.0, 12.0));
        let displaced = [
            true_point[0] + rng.uniform(-3.0, 3.0) as f32,
            true_point[1] + rng.uniform(-3.0, 3.0) as f32,
            true_point[2],
        ];
        points_xyz.push(if rng.next_f64() < OUTLIER_RATIO {
            displaced
        } else {
            true_point
        });
    }
    points_xyz.extend((0..1200).map(|p| [p as f32 * 0.01, (p % 7) as f32, 10.0]));
    let (qvec, tvec) = query.pose.to_colmap();
    let mut images = vec![ImageObservations {
        name: query.name.clone(),
        qvec,
        tvec,
        points: (0..n as u32).collect(),
        xy: features.keypoints.clone(),
        descriptors: features.descriptors.clone(),
    }];
    images.extend(support::distractor_images(
        11, 300, n as u32, 1200, dim, &mut rng,
    ));
    let mut globals = query_reduced;
    globals.extend(support::unit_rows(&mut rng, 11, reduced));
    support::assemble_map(spec(width, height, dim, pca, globals, points_xyz), &images)
}

/// Median stage times of one case, for the paper-format table.
struct StageRow {
    case: String,
    last: Localization,
    features: f64,
    global: f64,
    covis: f64,
    matching: f64,
    pnp: f64,
    total: f64,
}

impl StageRow {
    fn markdown(&self) -> String {
        format!(
            "| {} | {:.1} | {:.2} | {:.3} | {:.2} | {:.2} | {:.1} | {} | {} | {} |",
            self.case,
            self.features,
            self.global,
            self.covis,
            self.matching,
            self.pnp,
            self.total,
            self.last.status.name(),
            self.last.matches,
            self.last.inliers,
        )
    }
}

fn stage_medians(
    case: &str,
    localizer: &mut Localizer<'_>,
    query: &StrechaQuery,
    frames: usize,
) -> Result<StageRow, FixtureError> {
    let image = &query.image;
    let mut columns: [Vec<f64>; 6] = Default::default();
    let mut last = None;
    for _ in 0..frames {
        let result = localizer
            .localize(
                &image.pixels,
                image.width,
                image.height,
                image.width,
                &query.camera,
            )
            .map_err(|e| FixtureError::Invalid(e.to_string()))?;
        let t = result.timings;
        for (column, value) in columns.iter_mut().zip([
            t.features_ms,
            t.global_ms,
            t.covis_ms,
            t.matching_ms,
            t.pnp_ms,
            t.total_ms(),
        ]) {
            column.push(value);
        }
        last = Some(result);
    }
    let last = last.ok_or_else(|| FixtureError::Invalid("no frame localized".into()))?;
    let [f, g, c, m, p, t] = columns.map(|mut v| support::median(&mut v));
    Ok(StageRow {
        case: case.to_owned(),
        last,
        features: f,
        global: g,
        covis: c,
        matching: m,
        pnp: p,
        total: t,
    })
}

/// Builds the localizer for `data`, prints its stage medians and benches `localize`.
fn run_case(
    c: &mut Criterion,
    case: &str,
    data: Option<&MapData>,
    map_file: Option<&Path>,
    extractor: FeatureExtractor,
    query: &StrechaQuery,
    rows: &mut Vec<StageRow>,
) -> Result<(), FixtureError> {
    let dir = tempfile::tempdir().map_err(|source| FixtureError::Io {
        path: std::env::temp_dir(),
        source,
    })?;
    let path = match (data, map_file) {
        (Some(data), _) => {
            let path = dir.path().join("frame.hfmap");
            write_map(&path, data)?;
            path
        }
        (None, Some(file)) => file.to_path_buf(),
        (None, None) => return Err(FixtureError::Invalid("no map".into())),
    };
    let map = Map::open_with(
        &path,
        OpenOptions {
            verify_checksum: false,
        },
    )?;
    let mut localizer = Localizer::new(map.view(), extractor, LocalizerConfig::default())
        .map_err(|e| FixtureError::Invalid(e.to_string()))?;
    // Warm-up frames (one when a frame takes seconds), then the medians.
    let warm = stage_medians(case, &mut localizer, query, 1)?;
    let slow = warm.total > 1000.0;
    if !slow {
        stage_medians(case, &mut localizer, query, 1)?;
    }
    let frames = match (support::measuring(), slow) {
        (false, _) => 1,
        (true, false) => STAGE_FRAMES,
        (true, true) => SLOW_STAGE_FRAMES,
    };
    let row = stage_medians(case, &mut localizer, query, frames)?;
    if support::measuring() {
        eprintln!(
            "frame/{case}: stages (ms) over {frames} frames {}",
            row.markdown()
        );
    }
    rows.push(row);
    let image = &query.image;
    let mut group = c.benchmark_group("frame");
    group
        .sampling_mode(SamplingMode::Flat)
        .measurement_time(Duration::from_secs(5));
    group.bench_function(case, |b| {
        b.iter(|| {
            localizer.localize(
                &image.pixels,
                image.width,
                image.height,
                image.width,
                &query.camera,
            )
        });
    });
    group.finish();
    Ok(())
}

/// Map files to try: `build/maps/**/*.hfmap` and `$HFLOC_BENCH_MAPS/**/*.hfmap`.
fn real_maps() -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for entry in entries.filter_map(Result::ok) {
            let path = entry.path();
            if path.is_dir() {
                walk(&path, out);
            } else if path.extension().is_some_and(|e| e == "hfmap") {
                out.push(path);
            }
        }
    }
    let mut found = Vec::new();
    walk(&support::root().join("build/maps"), &mut found);
    if let Some(extra) = std::env::var_os("HFLOC_BENCH_MAPS") {
        walk(Path::new(&extra), &mut found);
    }
    found.sort();
    found
}

/// The model files named by a map's recorded identity (`file:hash[+file:hash]`), found by
/// file name under `build/models/` or `models/` (the committed student).
fn models_for(identity: &str) -> Option<(PathBuf, Option<PathBuf>)> {
    fn find(dir: &Path, name: &str) -> Option<PathBuf> {
        for entry in std::fs::read_dir(dir).ok()?.filter_map(Result::ok) {
            let path = entry.path();
            if path.is_dir() {
                if let Some(found) = find(&path, name) {
                    return Some(found);
                }
            } else if path.file_name().is_some_and(|n| n == name) {
                return Some(path);
            }
        }
        None
    }
    let roots = [
        support::root().join("build/models"),
        support::root().join("models"),
    ];
    let find_any = |name: &str| roots.iter().find_map(|dir| find(dir, name));
    let mut parts = identity
        .split('+')
        .map(|part| part.split(':').next().unwrap_or(part));
    let local = find_any(parts.next()?)?;
    let global = match parts.next() {
        Some(name) => Some(find_any(name)?),
        None => None,
    };
    Some((local, global))
}

fn real_map_case(
    c: &mut Criterion,
    path: &Path,
    rows: &mut Vec<StageRow>,
) -> Result<(), FixtureError> {
    let name = path.file_stem().and_then(|n| n.to_str()).unwrap_or("map");
    if !support::large() && !STRECHA_SCENES.contains(&name) {
        return Err(FixtureError::Invalid(
            "not a Strecha map (HFLOC_BENCH_LARGE=1 runs every map)".into(),
        ));
    }
    // A joint map (no dataset of that name) takes the first Strecha query.
    let query = match support::scene_dir(name) {
        Some(_) => support::scene_query(name)?,
        None => support::strecha_query()?,
    };
    let map = Map::open_with(
        path,
        OpenOptions {
            verify_checksum: false,
        },
    )?;
    let params = map.view().params();
    let identity = params.model_name().to_owned();
    let (width, height) = (
        params.input_width() as usize,
        params.input_height() as usize,
    );
    drop(map);
    let (local, global) = models_for(&identity).ok_or_else(|| {
        FixtureError::Invalid(format!(
            "built with {identity}, whose files are not under build/models/"
        ))
    })?;
    let extractor = load_extractor(&local, global.as_deref(), width, height)?;
    if extractor.models().identity() != identity {
        return Err(FixtureError::Invalid(format!(
            "built with {identity}, but the files found are {}",
            extractor.models().identity()
        )));
    }
    run_case(
        c,
        &format!(
            "real_{name}_{}/{width}x{height}",
            query.name.trim_end_matches(".jpg").trim_end_matches(".png")
        ),
        None,
        Some(path),
        extractor,
        &query,
        rows,
    )
}

fn frame(c: &mut Criterion) {
    let query = match support::strecha_query() {
        Ok(q) => q,
        Err(e) => return support::skip("frame", e),
    };
    let mut rows = Vec::new();
    let models = if support::measuring() {
        MODELS
    } else {
        &MODELS[..1]
    };
    for &(name, relative, width, height) in models {
        let path = match support::existing(relative) {
            Ok(p) => p,
            Err(e) => {
                support::skip(&format!("frame/{name}/{width}x{height}"), e);
                continue;
            }
        };
        for kind in ["coarse", "localized"] {
            let case = format!("{name}_{kind}/{width}x{height}");
            let result = load_extractor(&path, None, width, height).and_then(|mut extractor| {
                let data = match kind {
                    "coarse" => coarse_map(width, height, extractor.dim(), extractor.global_dim())?,
                    _ => localized_map(&mut extractor, &query, width, height)?,
                };
                run_case(c, &case, Some(&data), None, extractor, &query, &mut rows)
            });
            if let Err(e) = result {
                support::skip(&format!("frame/{case}"), e);
            }
        }
    }
    let maps = if support::measuring() {
        real_maps()
    } else {
        Vec::new()
    };
    if !support::measuring() {
        support::skip(
            "frame/real_*",
            "real maps are benched only when measuring (--bench)",
        );
    } else if maps.is_empty() {
        support::skip(
            "frame/real_*",
            "no build/maps/**/*.hfmap (nor $HFLOC_BENCH_MAPS)",
        );
    }
    for path in maps {
        if let Err(e) = real_map_case(c, &path, &mut rows) {
            support::skip(&format!("frame/real {}", path.display()), e);
        }
    }
    write_stage_table(&rows);
}

fn write_stage_table(rows: &[StageRow]) {
    if rows.is_empty() || !support::measuring() {
        return;
    }
    let mut table = String::from(
        "| case | features | global | covis | local | PnP | total | status | matches | inliers |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for row in rows {
        table.push_str(&row.markdown());
        table.push('\n');
    }
    eprintln!(
        "median ms per stage ({STAGE_FRAMES} frames; {SLOW_STAGE_FRAMES} for frames over a second):\n{table}"
    );
    let dir = support::report_dir();
    let path = dir.join("frame_stages.md");
    if let Err(e) = std::fs::create_dir_all(&dir).and_then(|()| std::fs::write(&path, table)) {
        eprintln!("could not write {}: {e}", path.display());
    }
}

criterion_group! {
    name = benches;
    config = support::criterion();
    targets = frame
}
criterion_main!(benches);
