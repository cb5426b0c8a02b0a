//! `hfloc`: the on-device binary. Extracts features, localizes images against a map image,
//! and runs the camera loop.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use hfloc_board::CameraIntrinsics;
use hfloc_core::camera::Camera;
use hfloc_map::atomic::write_atomically;
use hfloc_map::{Map, colmap};
use hfloc_net::load_gray;
use hfloc_runtime::localizer::{LocalizeStatus, Localizer, LocalizerConfig, StageTimings};
use hfloc_runtime::settings::{DetectorArgs, InputSizeArgs, LocalizerArgs, ModelArgs};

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
    /// Exit status: 0 every image was read and processed (the summary counts those not
    /// localized); 3 some images failed (unreadable, or a size the camera does not fit; each
    /// named on stderr), the others' poses are written; 1 nothing could run (map, model,
    /// camera or output; no poses file is written).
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
    #[command(flatten)]
    arena: ArenaArgs,
    /// Run even if the model files are not the ones the map was built with.
    #[arg(long)]
    allow_model_mismatch: bool,
}

/// The frame arena every inferring command reserves, so `localize` and `features` measure
/// the memory and allocation behaviour `run` has on the device.
#[derive(Debug, Args)]
struct ArenaArgs {
    /// Frame arena reserved for inference, in MiB: address space only, its pages become
    /// resident as a frame first needs them (about 40 MiB at 640x480).
    #[arg(long, default_value_t = 512)]
    arena_mib: usize,
}

impl ArenaArgs {
    fn reserve(&self) -> Result<()> {
        if !hfloc_net::arena::reserve(self.arena_mib << 20) {
            bail!(
                "cannot reserve a {} MiB frame arena (--arena-mib)",
                self.arena_mib
            );
        }
        Ok(())
    }
}

/// One line on what the frame arena held, for sizing `--arena-mib` on a board.
fn log_arena() {
    let stats = hfloc_net::arena::region_stats();
    let mib = |bytes: usize| bytes as f64 / f64::from(1u32 << 20);
    log::info!(
        "frame arena: peak {:.1} MiB live, {:.1} MiB touched of {:.0} MiB reserved",
        mib(stats.peak_live),
        mib(stats.touched),
        mib(stats.reserved)
    );
}

#[derive(Debug, Args)]
struct FeaturesArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    sizes: InputSizeArgs,
    #[command(flatten)]
    detector: DetectorArgs,
    /// Inference threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Images (JPEG or PNG).
    #[arg(long = "image", required = true, num_args = 1..)]
    images: Vec<PathBuf>,
    /// Runs per image; the table reports the median run (the first run warms up).
    #[arg(long, default_value_t = 1)]
    repeat: usize,
    /// After the first image, time every operator of the local model over this many runs
    /// and print the per-operator profile (fastest run of each node).
    #[arg(long)]
    profile_ops: Option<usize>,
    #[command(flatten)]
    arena: ArenaArgs,
}

#[derive(Debug, Args)]
struct LocalizeArgs {
    /// Map image built by `hfmap build` with the same model(s); the input sizes and the
    /// detector settings are the map's.
    #[arg(long)]
    map: PathBuf,
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    detector: DetectorArgs,
    /// Run even if the model files are not the ones the map was built with.
    #[arg(long)]
    allow_model_mismatch: bool,
    /// Inference threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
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
    #[command(flatten)]
    localizer: LocalizerArgs,
    #[command(flatten)]
    arena: ArenaArgs,
}

/// `hfloc localize`'s exit status when some images could not be read or processed (1 is
/// any error that stops the command, 2 a usage error).
const EXIT_SOME_IMAGES_FAILED: u8 = 3;

fn main() -> ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    let result = match Cli::parse().command {
        Command::Features(args) => features(&args).map(|()| ExitCode::SUCCESS),
        Command::Localize(args) => localize(&args),
        Command::Run(args) => run(&args).map(|()| ExitCode::SUCCESS),
    };
    result.unwrap_or_else(|error| {
        eprintln!("Error: {error:?}");
        ExitCode::FAILURE
    })
}

/// The frame arena: inference scopes allocate from the region `ArenaArgs::reserve` reserves.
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
    args.arena.reserve()?;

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
    let files = ModelArgs {
        model: model.path.clone(),
        global_model: model.global_path.clone(),
    };
    let extractor = files
        .settings_for_map(
            params,
            &InputSizeArgs::default(),
            &DetectorArgs::default(),
            args.allow_model_mismatch,
        )
        .with_context(|| format!("map {}", map_path.display()))?
        .with_threads(plan.config.runtime.threads)
        .load()?;
    let localizer_config = LocalizerConfig {
        temporal_prior: true,
        ..LocalizerConfig::default()
    };
    let localizer = Localizer::new(map, extractor, localizer_config)
        .with_context(|| format!("map {}", map_path.display()))?;
    hfloc_net::arena::trim_system_heap();

    let camera = camera_for(
        &plan.intrinsics,
        plan.frame_format.width as usize,
        plan.frame_format.height as usize,
    )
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
        "{:?} after {} frames in {:.1} s: {:.1} Hz achieved, {} localized ({} via the temporal prior), {} dropped, {} skipped, {} corrupt, latency p50 {} us p99 {} us",
        report.end,
        report.frames_captured,
        report.elapsed.as_secs_f64(),
        report.achieved_rate_hz,
        report.frames_localized,
        report.prior_hits,
        report.frames_dropped,
        report.frames_skipped,
        report.corrupt_frames,
        report.latency.p50_us,
        report.latency.p99_us
    );
    log::info!(
        "processing p50 with the temporal prior {} us, without {} us",
        report.processing_with_prior.p50_us,
        report.processing_without_prior.p50_us
    );
    log_arena();
    Ok(())
}

/// Names to localize: the `--list` file's, or every image in `--images`, sorted.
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

/// The query camera for an image of `width x height`: the calibration as is, or scaled to
/// that size when the aspect ratio is the same; another aspect ratio is refused.
fn camera_for(intrinsics: &CameraIntrinsics, width: usize, height: usize) -> Result<Camera> {
    let (w, h) = (u32::try_from(width)?, u32::try_from(height)?);
    intrinsics.check_fits(w, h).map_err(anyhow::Error::msg)?;
    Ok(Camera::from_colmap(
        &intrinsics.model,
        intrinsics.width,
        intrinsics.height,
        &intrinsics.params,
    )
    .and_then(|c| c.resized_to(w, h))?)
}

fn localize(args: &LocalizeArgs) -> Result<ExitCode> {
    args.arena.reserve()?;
    let map_file =
        Map::open(&args.map).with_context(|| format!("opening map {}", args.map.display()))?;
    let map = map_file.view();
    let extractor = args
        .model
        .settings_for_map(
            map.params(),
            &InputSizeArgs::default(),
            &args.detector,
            args.allow_model_mismatch,
        )
        .with_context(|| format!("map {}", args.map.display()))?
        .with_threads(args.threads)
        .load()?;
    let config = args.localizer.apply(LocalizerConfig::default());
    let mut localizer = Localizer::new(map, extractor, config)
        .with_context(|| format!("map {}", args.map.display()))?;
    hfloc_net::arena::trim_system_heap();
    let intrinsics = CameraIntrinsics::from_cameras_file(&args.camera, args.camera_id)
        .map_err(anyhow::Error::msg)
        .context("query camera (--camera, --camera-id)")?;
    let names = image_names(args)?;
    let mut lines = String::new();
    let mut timings = Vec::with_capacity(names.len());
    let (mut localized, mut failed) = (0, Vec::new());
    for name in &names {
        let path = args.images.join(name);
        // One unreadable image costs its own line, not the batch's.
        let result = load_gray(&path)
            .map_err(anyhow::Error::from)
            .and_then(|image| {
                let camera = camera_for(&intrinsics, image.width, image.height)?;
                Ok(localizer.localize(
                    &image.pixels,
                    image.width,
                    image.height,
                    image.width,
                    &camera,
                )?)
            });
        let result = match result {
            Ok(result) => result,
            Err(error) => {
                log::error!("{name}: not localized: {error:#}");
                failed.push(name.as_str());
                continue;
            }
        };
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
    write_atomically(&args.out, lines.as_bytes())
        .with_context(|| format!("writing the poses to {}", args.out.display()))?;
    eprint!("{}", timing_table(&timings));
    log_arena();
    eprintln!(
        "{localized} of {} images localized, {} failed (unreadable or unusable); poses in {}",
        names.len(),
        failed.len(),
        args.out.display()
    );
    if failed.is_empty() {
        return Ok(ExitCode::SUCCESS);
    }
    eprintln!("failed: {}", failed.join(", "));
    Ok(ExitCode::from(EXIT_SOME_IMAGES_FAILED))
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

#[allow(clippy::print_stdout)] // the report is the command's output
fn features(args: &FeaturesArgs) -> Result<()> {
    args.arena.reserve()?;
    let mut extractor = args
        .model
        .settings(&args.sizes, &args.detector)?
        .with_threads(args.threads)
        .load()?;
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
    if let Some(runs) = args.profile_ops {
        print_operator_profile(extractor.local_model_mut().profile(runs)?);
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

/// The per-operator table of `features --profile-ops`: totals per operator kind, then the
/// slowest nodes, with tract's multiply-add counts as GMAC/s.
#[allow(clippy::print_stdout)] // the report is the command's output
fn print_operator_profile(profile: Vec<hfloc_net::NodeProfile>) {
    let total: f64 = profile.iter().map(|n| n.best_ms).sum();
    let mut kinds: Vec<(String, f64, u64, usize)> = Vec::new();
    for node in &profile {
        match kinds.iter_mut().find(|k| k.0 == node.op) {
            Some(kind) => {
                kind.1 += node.best_ms;
                kind.2 += node.macs;
                kind.3 += 1;
            }
            None => kinds.push((node.op.clone(), node.best_ms, node.macs, 1)),
        }
    }
    kinds.sort_by(|a, b| b.1.total_cmp(&a.1));
    let gmacs = |macs: u64, ms: f64| {
        if ms > 0.0 {
            macs as f64 / ms / 1e6
        } else {
            0.0
        }
    };
    println!("operator profile: {total:.1} ms per run (sum of per-node minima)");
    println!(
        "{:<28} {:>6} {:>9} {:>6} {:>9} {:>7}",
        "op", "nodes", "ms", "%", "MMAC", "GMAC/s"
    );
    for (op, ms, macs, count) in &kinds {
        println!(
            "{op:<28} {count:>6} {ms:>9.2} {:>6.1} {:>9.1} {:>7.1}",
            100.0 * ms / total,
            *macs as f64 / 1e6,
            gmacs(*macs, *ms)
        );
    }
    let mut slowest: Vec<&hfloc_net::NodeProfile> = profile.iter().collect();
    slowest.sort_by(|a, b| b.best_ms.total_cmp(&a.best_ms));
    println!(
        "{:<60} {:<20} {:>8} {:>9} {:>7}",
        "slowest nodes", "op", "ms", "MMAC", "GMAC/s"
    );
    for node in slowest.iter().take(25) {
        println!(
            "{:<60} {:<20} {:>8.2} {:>9.1} {:>7.1}",
            node.name,
            node.op,
            node.best_ms,
            node.macs as f64 / 1e6,
            gmacs(node.macs, node.best_ms)
        );
    }
}
