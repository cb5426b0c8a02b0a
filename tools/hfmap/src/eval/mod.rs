//! `hfmap eval`: the paper's evaluation protocol on posed datasets.
//!
//! Per scene: build the map from `references.txt` (or take a given one), localize every image
//! of `queries.txt` with the device's [`Localizer`] (the same code `hfloc localize` runs),
//! optionally after a reproducible degradation (`night`, `dark`), and score the poses against
//! `images.txt`. The output folder receives `results.csv` (one row per query),
//! `report.md` (recall, median errors and per-stage timings per scene and method, like the
//! paper's Tables 4 and 5), `cumulative_errors.png` (its Figure 6) and one match figure per
//! query under `matches/`. Baselines' `results.csv` files merge into the tables and the plot.

pub mod cli;
pub mod conditions;
pub mod dark;
pub mod error;
pub mod figures;
pub mod night;
pub mod report;
pub mod results;
pub mod scoring;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use hfloc_core::camera::Camera;
use hfloc_core::pose::Pose;
use hfloc_map::map::{DescriptorEncoding, MapView};
use hfloc_map::{Map, read_model, read_name_list};
use hfloc_net::{FeatureExtractor, GrayImage, load_gray};
use hfloc_runtime::localizer::{Localization, LocalizeStatus, Localizer, LocalizerConfig};
use image::RgbImage;

use crate::assemble::{AssembleSettings, MAX_PCA_DIM};
use crate::input::SceneSource;
use crate::pairs::PairParams;
use crate::pipeline::{BuildConfig, build_map};
use crate::triangulation::TriangulationParams;
use crate::verify::MatchParams;
use hfloc_runtime::settings::ExtractorSettings;

pub use conditions::{Condition, Degradations};
pub use error::EvalError;
use figures::{ErrorCurve, MatchLine, draw_cumulative_errors, draw_matches};
use results::{QueryRecord, Timings, read_csv, write_csv};
use scoring::pose_errors;

/// The query list of a dataset folder.
pub const DATASET_QUERIES: &str = "queries.txt";

/// Everything `hfmap eval` needs.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalConfig {
    /// Scene folders (COLMAP model, images/, references.txt, queries.txt).
    pub scenes: Vec<PathBuf>,
    /// A prebuilt map, only with a single scene; otherwise one is built per scene.
    pub map: Option<PathBuf>,
    /// Models, input sizes and detector, shared by the map build and the localizer.
    pub extractor: ExtractorSettings,
    /// Inference threads of the localizer (the device's setting).
    pub inference_threads: usize,
    /// Worker threads of the map build.
    pub build_threads: usize,
    /// Stand-in cosine of the maps it builds ([`AssembleSettings::stand_in_cos`]).
    pub stand_in_cos: f32,
    /// Local descriptor storage of the maps it builds.
    pub descriptors: DescriptorEncoding,
    /// Pair matching of the maps it builds.
    pub matching: MatchParams,
    pub localizer: LocalizerConfig,
    pub conditions: Vec<Condition>,
    /// Parameters of the degraded conditions.
    pub degradations: Degradations,
    /// Other methods' `results.csv`, merged into the tables and the plot.
    pub baselines: Vec<PathBuf>,
    /// Method name of this run in the tables and `results.csv`.
    pub method: String,
    pub out: PathBuf,
    /// Draw one match figure per query.
    pub match_figures: bool,
}

/// What a run produced.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalOutcome {
    /// This run's rows (baselines excluded), as written to `results.csv`.
    pub records: Vec<QueryRecord>,
    pub report: PathBuf,
    pub results: PathBuf,
    pub plot: PathBuf,
    pub match_figures: Vec<PathBuf>,
}

/// True for a dataset folder: it has a COLMAP model and a query list.
fn is_scene(dir: &Path) -> bool {
    dir.join(DATASET_QUERIES).is_file()
        && (dir.join("images.txt").is_file() || dir.join("images.bin").is_file())
}

/// Scene folders of `roots`: each root is a scene itself or a folder holding scenes up to two
/// levels below (`datasets/strecha/fountain-P11`), found in name order.
pub fn find_scenes(roots: &[PathBuf]) -> Result<Vec<PathBuf>, EvalError> {
    fn sorted_subdirs(dir: &Path) -> Result<Vec<PathBuf>, EvalError> {
        let mut dirs = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(|e| EvalError::io(dir, e))? {
            let path = entry.map_err(|e| EvalError::io(dir, e))?.path();
            if path.is_dir() {
                dirs.push(path);
            }
        }
        dirs.sort();
        Ok(dirs)
    }
    let mut scenes = Vec::new();
    for root in roots {
        if !root.is_dir() {
            return Err(EvalError::Dataset {
                dir: root.clone(),
                message: "is not a folder".into(),
            });
        }
        if is_scene(root) {
            scenes.push(root.clone());
            continue;
        }
        let before = scenes.len();
        for child in sorted_subdirs(root)? {
            if is_scene(&child) {
                scenes.push(child);
            } else {
                scenes.extend(sorted_subdirs(&child)?.into_iter().filter(|d| is_scene(d)));
            }
        }
        if scenes.len() == before {
            return Err(EvalError::Dataset {
                dir: root.clone(),
                message: format!(
                    "holds no scene (a folder with images.txt and {DATASET_QUERIES}) up to two levels down"
                ),
            });
        }
    }
    Ok(scenes)
}

/// The scene's name: its folder's name.
fn scene_name(dir: &Path) -> Result<String, EvalError> {
    dir.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .ok_or_else(|| EvalError::Dataset {
            dir: dir.to_path_buf(),
            message: "has no folder name".into(),
        })
}

impl EvalConfig {
    fn validate(&self) -> Result<(), EvalError> {
        if self.scenes.is_empty() {
            return Err(EvalError::InvalidParameter {
                name: "dataset",
                value: String::new(),
                why: "give at least one scene",
            });
        }
        if self.map.is_some() && self.scenes.len() != 1 {
            return Err(EvalError::InvalidParameter {
                name: "map",
                value: format!("{} scenes", self.scenes.len()),
                why: "a given map serves exactly one scene; leave --map out to build one per scene",
            });
        }
        if self.conditions.is_empty() {
            return Err(EvalError::InvalidParameter {
                name: "conditions",
                value: String::new(),
                why: "give at least one of day, night, dark",
            });
        }
        if let Some((name, value, why)) = self.degradations.invalid() {
            return Err(EvalError::InvalidParameter { name, value, why });
        }
        if self.method.is_empty() || self.method.contains([',', '\n']) {
            return Err(EvalError::InvalidParameter {
                name: "method",
                value: self.method.clone(),
                why: "must be a non-empty name without commas",
            });
        }
        Ok(())
    }

    fn extractor(&self) -> Result<FeatureExtractor, EvalError> {
        let spec = &self.extractor;
        spec.clone()
            .with_threads(self.inference_threads.max(1))
            .load()
            .map_err(|source| EvalError::Net {
                context: format!("loading {}", spec.model.display()),
                source,
            })
    }

    /// Builds the scene's map into `<out>/maps/<scene>.hfmap` with the default parameters.
    fn build_scene_map(&self, dir: &Path, scene: &str) -> Result<PathBuf, EvalError> {
        let out = self.out.join("maps").join(format!("{scene}.hfmap"));
        let source = SceneSource::dataset(dir).map_err(|e| EvalError::Build {
            scene: scene.into(),
            source: Box::new(e),
        })?;
        let config = BuildConfig {
            sources: vec![source],
            extractor: self.extractor.clone(),
            threads: self.build_threads.max(1),
            pairs: PairParams::default(),
            matching: self.matching,
            triangulation: TriangulationParams::default(),
            assemble: AssembleSettings {
                encoding: self.descriptors,
                max_pca_dim: MAX_PCA_DIM,
                stand_in_cos: self.stand_in_cos,
            },
            out: out.clone(),
            progress: false,
            dry_run: false,
        };
        build_map(&config).map_err(|e| EvalError::Build {
            scene: scene.into(),
            source: Box::new(e),
        })?;
        Ok(out)
    }
}

/// Ground truth and camera of one query.
struct QueryTruth {
    pose: Pose,
    camera: Camera,
}

fn query_truths(dir: &Path, scene: &str, names: &[String]) -> Result<Vec<QueryTruth>, EvalError> {
    let model = read_model(dir)?;
    let index = model.image_name_index();
    names
        .iter()
        .map(|name| {
            let bad = |message: String| EvalError::Query {
                scene: scene.into(),
                query: name.clone(),
                message,
            };
            let image = index
                .get(name.as_str())
                .map(|&i| &model.images[i])
                .ok_or_else(|| bad(format!("not in the COLMAP model of {}", dir.display())))?;
            let pose = Pose::from_colmap(image.qvec, image.tvec)
                .map_err(|e| bad(format!("ground-truth pose: {e}")))?;
            let c = model
                .camera_of(image)
                .ok_or_else(|| bad(format!("camera {} is missing", image.camera_id)))?;
            let camera = Camera::from_colmap(&c.model, c.width, c.height, &c.params)
                .map_err(|e| bad(format!("camera {}: {e}", c.id)))?;
            Ok(QueryTruth { pose, camera })
        })
        .collect()
}

/// Runs the whole evaluation and writes every output into `config.out`.
pub fn run_eval(config: &EvalConfig) -> Result<EvalOutcome, EvalError> {
    config.validate()?;
    std::fs::create_dir_all(&config.out).map_err(|e| EvalError::io(&config.out, e))?;
    let matches_dir = config.out.join("matches");
    if config.match_figures {
        std::fs::create_dir_all(&matches_dir).map_err(|e| EvalError::io(&matches_dir, e))?;
    }
    let mut records = Vec::new();
    let mut figures = Vec::new();
    let mut maps = Vec::new();
    for dir in &config.scenes {
        let scene = scene_name(dir)?;
        let map_path = match &config.map {
            Some(path) => path.clone(),
            None => {
                let t = Instant::now();
                let path = config.build_scene_map(dir, &scene)?;
                log::info!("{scene}: map built in {:.1} s", t.elapsed().as_secs_f64());
                path
            }
        };
        let scene_run = evaluate_scene(config, dir, &scene, &map_path, &matches_dir)?;
        records.extend(scene_run.0);
        figures.extend(scene_run.1);
        maps.push((scene, map_path));
    }

    let results = config.out.join("results.csv");
    write_csv(&results, &records)?;
    let mut all = records.clone();
    for baseline in &config.baselines {
        let rows = read_csv(baseline)?;
        log::info!("merged {} rows of {}", rows.len(), baseline.display());
        all.extend(rows);
    }

    let plot = config.out.join("cumulative_errors.png");
    draw_cumulative_errors(
        &plot,
        &error_curves(&all),
        "Cumulative distribution of position errors",
    )?;
    let report = config.out.join("report.md");
    let text = report::render_report(&report::ReportContext {
        config,
        maps: &maps,
        records: &all,
        figures: &figures,
    });
    hfloc_map::atomic::write_atomically(&report, text.as_bytes())
        .map_err(|e| EvalError::io(e.path, e.source))?;
    Ok(EvalOutcome {
        records,
        report,
        results,
        plot,
        match_figures: figures,
    })
}

/// One curve per (method, condition), in first-seen order.
pub fn error_curves(records: &[QueryRecord]) -> Vec<ErrorCurve> {
    let mut order: Vec<(String, String)> = Vec::new();
    let mut curves: HashMap<(String, String), ErrorCurve> = HashMap::new();
    for r in records {
        let key = (r.method.clone(), r.condition.clone());
        let curve = curves.entry(key.clone()).or_insert_with(|| {
            order.push(key.clone());
            ErrorCurve {
                label: format!("{} ({})", key.0, key.1),
                errors_m: Vec::new(),
                queries: 0,
            }
        });
        curve.queries += 1;
        if let (true, Some(e)) = (r.is_localized(), r.position_error_m) {
            curve.errors_m.push(e);
        }
    }
    order
        .into_iter()
        .filter_map(|k| curves.remove(&k))
        .collect()
}

/// Localizes one scene's queries under every condition.
fn evaluate_scene(
    config: &EvalConfig,
    dir: &Path,
    scene: &str,
    map_path: &Path,
    matches_dir: &Path,
) -> Result<(Vec<QueryRecord>, Vec<PathBuf>), EvalError> {
    let names = read_name_list(dir.join(DATASET_QUERIES))?;
    let truths = query_truths(dir, scene, &names)?;
    let map_file = Map::open(map_path).map_err(|source| EvalError::Map {
        path: map_path.to_path_buf(),
        source,
    })?;
    let map = map_file.view();
    let mut localizer =
        Localizer::new(map, config.extractor()?, config.localizer).map_err(|source| {
            EvalError::Localizer {
                map: map_path.to_path_buf(),
                source,
            }
        })?;
    let mut records = Vec::new();
    let mut figures = Vec::new();
    for &condition in &config.conditions {
        for (name, truth) in names.iter().zip(&truths) {
            let bad = |message: String| EvalError::Query {
                scene: scene.into(),
                query: name.clone(),
                message,
            };
            let path = dir.join("images").join(name);
            let mut image = load_gray(&path).map_err(|source| EvalError::Net {
                context: format!("{scene}/{name}"),
                source,
            })?;
            if condition != Condition::Day {
                image.pixels = config
                    .degradations
                    .apply(condition, &image.pixels, image.width, image.height, name)
                    .map_err(|e| bad(format!("{} degradation: {e}", condition.name())))?;
            }
            let camera = if (truth.camera.width as usize, truth.camera.height as usize)
                == (image.width, image.height)
            {
                truth.camera
            } else {
                truth
                    .camera
                    .resized_to(image.width as u32, image.height as u32)
                    .map_err(|e| bad(format!("camera resized to the image: {e}")))?
            };
            localizer.reset_temporal_prior();
            let result = localizer
                .localize(
                    &image.pixels,
                    image.width,
                    image.height,
                    image.width,
                    &camera,
                )
                .map_err(|source| EvalError::Localize {
                    scene: scene.into(),
                    query: name.clone(),
                    source,
                })?;
            let record = score(config, scene, condition, name, &result, &truth.pose);
            log::info!(
                "{scene}/{name} ({}): {} with {} inliers of {} matches of {} keypoints, error {} m / {} deg, {:.0} ms",
                condition.name(),
                record.status,
                record.inliers,
                result.matches,
                result.keypoints,
                record
                    .position_error_m
                    .map_or("-".into(), |e| format!("{e:.4}")),
                record
                    .rotation_error_deg
                    .map_or("-".into(), |e| format!("{e:.2}")),
                record.timings.total_ms
            );
            if config.match_figures {
                let suffix = if condition == Condition::Day {
                    String::new()
                } else {
                    format!("_{}", condition.name())
                };
                let stem = Path::new(name)
                    .file_stem()
                    .map_or(name.clone(), |s| s.to_string_lossy().into_owned());
                let figure = matches_dir.join(format!("{scene}_{stem}{suffix}.png"));
                if match_figure(&localizer, &map, dir, &image, &result, &record, &figure)? {
                    figures.push(figure);
                }
            }
            records.push(record);
        }
    }
    Ok((records, figures))
}

/// Scores one localization: errors for any returned pose, status as the localizer said.
fn score(
    config: &EvalConfig,
    scene: &str,
    condition: Condition,
    name: &str,
    result: &Localization,
    truth: &Pose,
) -> QueryRecord {
    let errors =
        (result.status != LocalizeStatus::Failed).then(|| pose_errors(&result.pose, truth));
    QueryRecord {
        method: config.method.clone(),
        scene: scene.to_owned(),
        condition: condition.name().to_owned(),
        query: name.to_owned(),
        status: result.status.name().to_owned(),
        inliers: if result.status == LocalizeStatus::Localized {
            result.inliers
        } else {
            0
        },
        position_error_m: errors.map(|e| e.0),
        rotation_error_deg: errors.map(|e| e.1),
        timings: Timings::from(result.timings),
    }
}

/// Draws the query beside the reference with the most inliers (else the best prior), with the
/// last place's correspondences that fall in that reference. False when there is no
/// reference to show (nothing was retrieved).
fn match_figure(
    localizer: &Localizer<'_>,
    map: &MapView<'_>,
    dir: &Path,
    query: &GrayImage,
    result: &Localization,
    record: &QueryRecord,
    figure: &Path,
) -> Result<bool, EvalError> {
    let Some(reference) = result.best_reference.or(result.best_prior) else {
        return Ok(false);
    };
    let Some(reference_image) = map.image(reference as usize) else {
        return Ok(false);
    };
    let rows = reference_image.obs_range();
    let xy = map.obs_xy();
    let lines: Vec<MatchLine> = localizer
        .correspondences()
        .filter(|c| rows.contains(&(c.observation as usize)))
        .filter_map(|c| {
            xy.get(c.observation as usize).map(|&r| MatchLine {
                query: c.keypoint,
                reference: r,
                inlier: c.inlier,
            })
        })
        .collect();
    let reference_path = dir.join("images").join(reference_image.name());
    let reference_rgb = image::open(&reference_path)
        .map_err(|e| EvalError::plot(&reference_path, e))?
        .to_rgb8();
    let query_rgb = gray_to_rgb(query)
        .ok_or_else(|| EvalError::plot(figure, "query pixels do not fill its size"))?;
    let inliers = lines.iter().filter(|l| l.inlier).count();
    let caption = format!(
        "{} ({}): {}, {} inliers / {} matches shown; reference {}",
        record.query,
        record.condition,
        record.status,
        inliers,
        lines.len(),
        reference_image.name()
    );
    draw_matches(figure, &query_rgb, &reference_rgb, &lines, &caption)?;
    Ok(true)
}

fn gray_to_rgb(gray: &GrayImage) -> Option<RgbImage> {
    let luma =
        image::GrayImage::from_raw(gray.width as u32, gray.height as u32, gray.pixels.clone())?;
    Some(image::DynamicImage::ImageLuma8(luma).to_rgb8())
}
