//! `hfloc`: the on-device binary. Extracts features, localizes images against a map image,
//! and runs the camera loop.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use hfloc_core::camera::Camera;
use hfloc_map::{Map, colmap};
use hfloc_net::{DetectorConfig, FeatureExtractor, ModelConfig, ModelSet, load_gray};
use hfloc_runtime::localizer::{LocalizeStatus, Localizer, LocalizerConfig, StageTimings};

#[derive(Debug, Parser)]
#[command(
    name = "hfloc",
    version,
    about = "Hierarchical 6-DoF localization against a prebuilt map, on the device"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Extract keypoints, local and global descriptors from images and print counts and timings.
    Features(FeaturesArgs),
    /// Localize images against a map image; writes `NAME QW QX QY QZ TX TY TZ` per image.
    Localize(LocalizeArgs),
    /// The device loop: capture (V4L2 or replay), localize within the frame budget, stream poses.
    Run(RunArgs),
}

#[derive(Debug, Args)]
struct RunArgs {
    /// Board configuration (firmware-config/*.toml).
    #[arg(long)]
    config: PathBuf,
    /// Frame source overriding the config: `camera`, `v4l2:/dev/videoN` or `replay:<dir|list>`.
    #[arg(long)]
    source: Option<hfloc_board::SourceSpec>,
    #[arg(long)]
    map: Option<PathBuf>,
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long)]
    global_model: Option<PathBuf>,
    /// Sink overriding the config: `stdout`, `file:PATH` or `udp:HOST:PORT`.
    #[arg(long)]
    sink: Option<hfloc_camera::SinkTarget>,
    /// Stop after this many frames.
    #[arg(long)]
    frames: Option<u64>,
    /// Frame arena reserved for inference, in MiB (keeps tract off the system allocator).
    #[arg(long, default_value_t = 512)]
    arena_mib: usize,
}

/// Model selection shared by every subcommand that runs a network.
#[derive(Debug, Args)]
struct ModelArgs {
    /// HF-Net ONNX model, or the local-feature model of the two-network configuration.
    #[arg(long)]
    model: PathBuf,
    /// Global-descriptor ONNX model (two-network configuration).
    #[arg(long)]
    global_model: Option<PathBuf>,
    /// Network input width and height in pixels (multiples of 8).
    #[arg(long, default_value_t = 640)]
    width: usize,
    #[arg(long, default_value_t = 480)]
    height: usize,
    /// Inference threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Keypoints kept per image after NMS.
    #[arg(long, default_value_t = 2000)]
    max_keypoints: usize,
    /// NMS radius in network pixels.
    #[arg(long, default_value_t = 4)]
    nms_radius: usize,
    /// Minimum keypoint score.
    #[arg(long, default_value_t = 0.005)]
    threshold: f32,
}

impl ModelArgs {
    fn extractor(&self) -> Result<FeatureExtractor> {
        self.extractor_at(self.width, self.height)
    }

    /// Both models of a set run at the same input size (the map records one).
    fn extractor_at(&self, width: usize, height: usize) -> Result<FeatureExtractor> {
        let config = ModelConfig {
            height,
            width,
            threads: self.threads,
        };
        let models = ModelSet::load(
            &self.model,
            &config,
            self.global_model.as_deref().map(|p| (p, &config)),
        )?;
        let detector = DetectorConfig {
            nms_radius: self.nms_radius,
            max_keypoints: self.max_keypoints,
            threshold: self.threshold,
            ..DetectorConfig::default()
        };
        Ok(FeatureExtractor::new(models, detector)?)
    }
}

#[derive(Debug, Args)]
struct FeaturesArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Images (JPEG or PNG).
    #[arg(long = "image", required = true, num_args = 1..)]
    images: Vec<PathBuf>,
    /// Runs per image; the table reports the median run (the first run warms up).
    #[arg(long, default_value_t = 1)]
    repeat: usize,
}

#[derive(Debug, Args)]
struct LocalizeArgs {
    /// Map image built by `hfmap build` with the same model(s).
    #[arg(long)]
    map: PathBuf,
    #[command(flatten)]
    model: ModelArgs,
    /// COLMAP `cameras.txt` with the query camera.
    #[arg(long)]
    camera: PathBuf,
    /// Camera id in `--camera` when it lists several.
    #[arg(long)]
    camera_id: Option<u32>,
    /// Folder of query images.
    #[arg(long)]
    images: PathBuf,
    /// Image names to localize (one per line); default: every image in `--images`.
    #[arg(long)]
    list: Option<PathBuf>,
    /// Output poses, `NAME QW QX QY QZ TX TY TZ` (world-to-camera), written atomically.
    #[arg(long)]
    out: PathBuf,
    /// Prior frames retrieved per query.
    #[arg(long, default_value_t = 10)]
    num_priors: usize,
    /// RANSAC reprojection threshold in pixels.
    #[arg(long, default_value_t = 12.0)]
    ransac_threshold: f64,
    /// Inliers needed to accept a pose.
    #[arg(long, default_value_t = 12)]
    min_inliers: usize,
}

fn main() -> Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    match Cli::parse().command {
        Command::Features(args) => features(&args),
        Command::Localize(args) => localize(&args),
        Command::Run(args) => run(&args),
    }
}

/// The frame arena: inference scopes allocate from a region reserved in `hfloc run`.
#[global_allocator]
static ALLOCATOR: hfloc_net::arena::FrameArena = hfloc_net::arena::FrameArena::new();

fn run(args: &RunArgs) -> Result<()> {
    use std::sync::Arc;
    use std::sync::atomic::AtomicBool;

    let config = hfloc_board::BoardConfig::load(&args.config)?;
    let overrides = hfloc_board::RunOverrides {
        source: args.source.clone(),
        map: args.map.clone(),
        model: args.model.clone(),
        global_model: args.global_model.clone(),
        sink: args.sink.clone(),
        frames: args.frames,
    };
    let mut plan = hfloc_board::RunPlan::prepare(config, overrides)?;
    plan.pin_cores()?;
    if !hfloc_net::arena::reserve(args.arena_mib << 20) {
        bail!("cannot reserve a {} MiB frame arena", args.arena_mib);
    }

    let map_path = plan.config.map.path.clone();
    let map_file =
        Map::open(&map_path).with_context(|| format!("opening map {}", map_path.display()))?;
    let map = map_file.view();
    let params = map.params();
    let (width, height) = (params.input_width(), params.input_height());
    let model = &plan.config.model;
    if (model.input_width, model.input_height) != (width, height) {
        bail!(
            "{}: `model.input_width`/`model.input_height` are {}x{} but the map {} was built at {width}x{height}",
            args.config.display(),
            model.input_width,
            model.input_height,
            map_path.display()
        );
    }
    let net_config = ModelConfig {
        height: height as usize,
        width: width as usize,
        threads: plan.config.runtime.threads,
    };
    let models = ModelSet::load(
        &model.path,
        &net_config,
        model.global_path.as_deref().map(|p| (p, &net_config)),
    )?;
    let extractor = FeatureExtractor::new(models, DetectorConfig::default())?;
    let localizer_config = LocalizerConfig {
        temporal_prior: true,
        ..LocalizerConfig::default()
    };
    let localizer = Localizer::new(map, extractor, localizer_config)
        .with_context(|| format!("map {}", map_path.display()))?;

    let i = &plan.intrinsics;
    let camera = Camera::from_colmap(&i.model, i.width, i.height, &i.params)
        .and_then(|c| c.resized_to(plan.frame_format.width, plan.frame_format.height))
        .context("camera intrinsics")?;
    let mut processor = hfloc_runtime::processor::LocalizingProcessor::new(localizer, camera);

    let stop = Arc::new(AtomicBool::new(false));
    hfloc_camera::install_stop_signals(&stop)?;
    let report = hfloc_camera::run_loop(
        &plan.loop_config,
        &mut plan.source,
        &mut processor,
        &mut plan.sink,
        &stop,
        plan.max_frames,
    )?;
    log::info!(
        "{:?} after {} frames in {:.1} s: {:.1} Hz achieved, {} localized ({} via the temporal prior), {} dropped, {} skipped, latency p50 {} us p99 {} us",
        report.end,
        report.frames_captured,
        report.elapsed.as_secs_f64(),
        report.achieved_rate_hz,
        report.frames_localized,
        report.prior_hits,
        report.frames_dropped,
        report.frames_skipped,
        report.latency.p50_us,
        report.latency.p99_us
    );
    log::info!(
        "processing p50 with the temporal prior {} us, without {} us",
        report.processing_with_prior.p50_us,
        report.processing_without_prior.p50_us
    );
    Ok(())
}

fn query_camera(path: &std::path::Path, id: Option<u32>) -> Result<Camera> {
    let cameras = colmap::read_cameras_txt(path)?;
    let camera = match (id, cameras.len()) {
        (Some(id), _) => cameras
            .get(&id)
            .with_context(|| format!("{}: no camera with id {id}", path.display()))?,
        (None, 1) => cameras
            .values()
            .next()
            .with_context(|| format!("{}: no camera", path.display()))?,
        (None, 0) => bail!("{}: lists no camera", path.display()),
        (None, n) => bail!(
            "{}: lists {n} cameras; choose one with --camera-id",
            path.display()
        ),
    };
    Camera::from_colmap(&camera.model, camera.width, camera.height, &camera.params)
        .with_context(|| format!("{}: camera {}", path.display(), camera.id))
}

fn image_names(args: &LocalizeArgs) -> Result<Vec<String>> {
    if let Some(list) = &args.list {
        return Ok(colmap::read_name_list(list)?);
    }
    let mut names = Vec::new();
    for entry in std::fs::read_dir(&args.images)
        .with_context(|| format!("reading {}", args.images.display()))?
    {
        let entry = entry?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let lower = name.to_ascii_lowercase();
        if [".jpg", ".jpeg", ".png"].iter().any(|e| lower.ends_with(e)) {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

fn localize(args: &LocalizeArgs) -> Result<()> {
    let map_file =
        Map::open(&args.map).with_context(|| format!("opening map {}", args.map.display()))?;
    let map = map_file.view();
    let params = map.params();
    let extractor = args.model.extractor_at(
        params.input_width() as usize,
        params.input_height() as usize,
    )?;
    let config = LocalizerConfig {
        num_priors: args.num_priors,
        ransac: hfloc_core::ransac::PnpRansacConfig {
            reprojection_threshold_px: args.ransac_threshold,
            min_inliers: args.min_inliers,
            ..LocalizerConfig::default().ransac
        },
        ..LocalizerConfig::default()
    };
    let mut localizer = Localizer::new(map, extractor, config)
        .with_context(|| format!("map {}", args.map.display()))?;
    let camera = query_camera(&args.camera, args.camera_id)?;
    let names = image_names(args)?;
    let mut lines = String::new();
    let mut timings = Vec::with_capacity(names.len());
    let mut localized = 0;
    for name in &names {
        let path = args.images.join(name);
        if !path.is_file() {
            bail!("query image {} does not exist", path.display());
        }
        let image = load_gray(&path)?;
        let result = localizer
            .localize(
                &image.pixels,
                image.width,
                image.height,
                image.width,
                &camera,
            )
            .with_context(|| format!("localizing {}", path.display()))?;
        log::info!(
            "{name}: {} with {} inliers of {} matches (place {}, {} tried), {:.0} ms",
            result.status.name(),
            result.inliers,
            result.matches,
            result.place,
            result.places_tried,
            result.timings.total_ms()
        );
        if result.status != LocalizeStatus::Failed {
            let (q, t) = result.pose.to_colmap();
            lines.push_str(&format!(
                "{name} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}\n",
                q[0], q[1], q[2], q[3], t[0], t[1], t[2]
            ));
        }
        localized += usize::from(result.status == LocalizeStatus::Localized);
        timings.push(result.timings);
    }
    write_atomically(&args.out, lines.as_bytes())?;
    eprint!("{}", timing_table(&timings));
    eprintln!(
        "{localized} of {} images localized; poses in {}",
        names.len(),
        args.out.display()
    );
    Ok(())
}

/// The paper's timing table: median milliseconds per stage.
fn timing_table(timings: &[StageTimings]) -> String {
    let median = |f: &dyn Fn(&StageTimings) -> f64| {
        let mut v: Vec<f64> = timings.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    format!(
        "median ms  features {:.1}  global {:.2}  covis {:.2}  local {:.2}  pnp {:.2}  total {:.1}\n",
        median(&|t| t.features_ms),
        median(&|t| t.global_ms),
        median(&|t| t.covis_ms),
        median(&|t| t.matching_ms),
        median(&|t| t.pnp_ms),
        median(&|t| t.total_ms())
    )
}

/// Temporary file beside the target, fsync, rename: a crash never leaves a partial file.
fn write_atomically(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    let file_name = path
        .file_name()
        .with_context(|| format!("{} has no file name", path.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp.{}",
        file_name.to_string_lossy(),
        std::process::id()
    ));
    let mut file =
        std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    file.write_all(bytes)?;
    file.sync_all()?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

#[allow(clippy::print_stdout)] // the report is the command's output
fn features(args: &FeaturesArgs) -> Result<()> {
    let mut extractor = args.model.extractor()?;
    let mut features = extractor.new_features();
    println!(
        "{:<28} {:>9} {:>5} {:>6} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "image",
        "keypoints",
        "dim",
        "global",
        "prep_ms",
        "local_ms",
        "global_ms",
        "post_ms",
        "total_ms"
    );
    let mut totals = Vec::with_capacity(args.images.len());
    for path in &args.images {
        let image = load_gray(path)?;
        let mut runs = Vec::with_capacity(args.repeat.max(1));
        for _ in 0..args.repeat.max(1) {
            extractor
                .extract(
                    &image.pixels,
                    image.width,
                    image.height,
                    image.width,
                    &mut features,
                )
                .with_context(|| format!("extracting features from {}", path.display()))?;
            runs.push(features.timings);
        }
        runs.sort_by(|a, b| a.total_ms().total_cmp(&b.total_ms()));
        let t = runs[runs.len() / 2];
        totals.push(t.total_ms());
        println!(
            "{:<28} {:>9} {:>5} {:>6} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
            path.file_name()
                .map(|n| n.to_string_lossy())
                .unwrap_or_default(),
            features.len(),
            features.dim,
            features.global.len(),
            t.preprocess_ms,
            t.local_inference_ms,
            t.global_inference_ms,
            t.postprocess_ms,
            t.total_ms()
        );
    }
    totals.sort_by(f64::total_cmp);
    if let Some(median) = totals.get(totals.len() / 2) {
        println!(
            "{} images, median {:.1} ms per image (first run includes warm-up)",
            totals.len(),
            median
        );
    }
    Ok(())
}
