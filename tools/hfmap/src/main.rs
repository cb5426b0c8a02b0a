//! `hfmap`: the host binary. `build` compiles a map from posed reference images, `stage` runs
//! the same build as separate sharded stages (a Slurm array job per stage), `info` prints a
//! map's statistics.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use hfloc_map::{Map, OpenOptions};
use hfloc_runtime::settings::{DetectorArgs, InputSizeArgs, ModelArgs};
use hfmap::assemble::{
    AssembleSettings, DEFAULT_DESCRIPTORS, DEFAULT_STAND_IN_COS, DescriptorStorage, MAX_PCA_DIM,
};
use hfmap::info::render_info;
use hfmap::input::SceneSource;
use hfmap::pairs::PairParams;
use hfmap::pipeline::{BuildConfig, build_map};
use hfmap::report::{read_report, report_path};
use hfmap::run::{Run, ShardSpec, plan};
use hfmap::triangulation::TriangulationParams;
use hfmap::verify::{MatchParams, PairMatching};

#[derive(Debug, Parser)]
#[command(
    name = "hfmap",
    version,
    about = "Map compiler and statistics for hfloc maps"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Build a map from reference images with known poses (a COLMAP model).
    Build(Box<BuildArgs>),
    /// Run the build as separate stages with files between them, each parallel stage in
    /// shards (`plan` once, then `extract`, `pairs`, `match`, `reduce`): see tools/cluster/.
    #[command(subcommand)]
    Stage(StageCommand),
    /// Print a map's statistics and its size per component.
    Info(InfoArgs),
    /// Build maps, localize the queries with the device's localizer and score them (report,
    /// results.csv, plots).
    Eval(Box<hfmap::eval::cli::EvalArgs>),
    /// Write one query image as `hfmap eval` degrades it (night, dark), for baselines.
    Degrade(Box<hfmap::eval::cli::DegradeArgs>),
}

#[derive(Debug, Args)]
struct BuildArgs {
    /// COLMAP model folder (cameras, images, points3D as .txt or .bin).
    #[arg(long, requires = "images", conflicts_with = "dataset")]
    colmap: Option<PathBuf>,
    /// Folder the model's image names are relative to.
    #[arg(long, requires = "colmap")]
    images: Option<PathBuf>,
    /// Reference image list (one name per line); default: every image of the model.
    #[arg(long, requires = "colmap")]
    references: Option<PathBuf>,
    /// Dataset folder (COLMAP model, images/, references.txt); repeat for a joint map, whose
    /// image names become `<scene>/<image>`.
    #[arg(long, required_unless_present = "colmap")]
    dataset: Vec<PathBuf>,

    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    sizes: InputSizeArgs,
    #[command(flatten)]
    detector: DetectorArgs,
    /// Worker threads; default: every core.
    #[arg(long)]
    threads: Option<usize>,

    /// Largest angle between viewing directions of a pose pair, degrees.
    #[arg(long, default_value_t = PairParams::default().max_view_angle_deg)]
    max_view_angle: f64,
    /// Smallest frustum overlap of a pose pair, in [0, 1].
    #[arg(long, default_value_t = PairParams::default().min_overlap)]
    min_overlap: f64,
    /// Most similar references per image by global descriptor (0: no retrieval pairs).
    #[arg(long, default_value_t = PairParams::default().retrieval_top_k)]
    retrieval_top_k: usize,
    /// How a pair of references is searched for matches: among the keypoints near each
    /// other's epipolar line, or over all keypoints.
    #[arg(long, value_enum, default_value_t = MatchParams::default().search)]
    pair_matching: PairMatching,
    /// Lowe ratio of the pair matcher.
    #[arg(long, default_value_t = MatchParams::default().ratio)]
    ratio: f32,
    /// Largest descriptor distance of an epipolar match (unit descriptors: 0 to 2).
    #[arg(long, default_value_t = MatchParams::default().max_distance)]
    max_match_distance: f32,
    /// Largest Sampson distance of a verified match, pixels.
    #[arg(long, default_value_t = MatchParams::default().max_sampson_px)]
    max_sampson_px: f64,
    /// Fewest views of a kept 3D point.
    #[arg(long, default_value_t = TriangulationParams::default().min_views)]
    min_views: usize,
    /// Largest reprojection error of a kept observation, pixels.
    #[arg(long, default_value_t = TriangulationParams::default().max_reprojection_px)]
    max_reprojection_px: f64,
    /// Smallest triangulation angle of a kept point, degrees.
    #[arg(long, default_value_t = TriangulationParams::default().min_angle_deg)]
    min_angle: f64,

    /// Local descriptor storage.
    #[arg(long, value_enum, default_value_t = DEFAULT_DESCRIPTORS)]
    descriptors: DescriptorStorage,
    /// Largest PCA dimension of the global descriptor (also capped at references − 1).
    #[arg(long, default_value_t = MAX_PCA_DIM)]
    pca_dim: usize,
    /// Smallest descriptor cosine at which an observation of a point stands in for another
    /// of the same point in matching (the other row is skipped in places that hold both
    /// images); 0: every row is searched.
    #[arg(long, default_value_t = DEFAULT_STAND_IN_COS)]
    stand_in_cos: f32,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
    /// Run every stage and log the statistics, but write nothing (a global model is then
    /// optional, to evaluate local features alone).
    #[arg(long)]
    dry_run: bool,
    /// Output map file.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, Subcommand)]
enum StageCommand {
    /// Check the inputs and write the run manifest (`<run>/run.toml`): sources, settings,
    /// model hash, image list hash and the shard counts every later stage follows.
    Plan(Box<PlanArgs>),
    /// Extract the features of one shard of the references (all shards without --shard or a
    /// Slurm array); complete shards are skipped.
    Extract(ShardArgs),
    /// Select the pairs to match (needs every extraction shard: retrieval compares all
    /// global descriptors).
    Pairs(StageArgs),
    /// Match and verify one shard of the pairs (all shards without --shard or a Slurm
    /// array); complete shards are skipped.
    Match(ShardArgs),
    /// Build tracks, triangulate, and write the map and its build report to the plan's --out.
    Reduce(StageArgs),
}

#[derive(Debug, Args)]
struct PlanArgs {
    #[command(flatten)]
    build: BuildArgs,
    /// Run folder on storage every node of the cluster sees.
    #[arg(long)]
    run: PathBuf,
    /// Extraction shards (the extract array's size).
    #[arg(long, default_value_t = 1)]
    extract_shards: u32,
    /// Matching shards (the match array's size).
    #[arg(long, default_value_t = 1)]
    match_shards: u32,
}

#[derive(Debug, Args)]
struct StageArgs {
    /// Run folder written by `hfmap stage plan`.
    #[arg(long)]
    run: PathBuf,
    /// Worker threads; default: SLURM_CPUS_PER_TASK, else every core.
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Debug, Args)]
struct ShardArgs {
    #[command(flatten)]
    stage: StageArgs,
    /// This task's shard `I/N` (I from 0); default: the Slurm array task's position
    /// (SLURM_ARRAY_TASK_ID − SLURM_ARRAY_TASK_MIN over SLURM_ARRAY_TASK_COUNT), else every
    /// shard in turn.
    #[arg(long)]
    shard: Option<String>,
}

#[derive(Debug, Args)]
struct InfoArgs {
    /// Map file.
    map: PathBuf,
    /// Also list every reference image.
    #[arg(long)]
    images: bool,
    /// Skip hashing the payload (structure and indices are still validated).
    #[arg(long)]
    no_checksum: bool,
}

fn main() -> Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    match Cli::parse().command {
        Command::Build(args) => build(&args),
        Command::Stage(command) => stage(command),
        Command::Info(args) => info(&args),
        Command::Eval(args) => hfmap::eval::cli::run(&args),
        Command::Degrade(args) => hfmap::eval::cli::degrade(&args),
    }
}

fn build(args: &BuildArgs) -> Result<()> {
    build_map(&build_config(args)?)
        .with_context(|| format!("building map {}", args.out.display()))?;
    Ok(())
}

/// Worker threads of a stage: as given, else the CPUs Slurm allotted, else every core.
fn stage_threads(given: Option<usize>) -> usize {
    given
        .or_else(|| {
            std::env::var("SLURM_CPUS_PER_TASK")
                .ok()
                .and_then(|v| v.trim().parse().ok())
        })
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// The shard given on the command line, else the Slurm array task's, else none (every shard).
fn shard_of(args: &ShardArgs) -> Result<Option<ShardSpec>> {
    match &args.shard {
        Some(spec) => Ok(Some(spec.parse()?)),
        None => Ok(ShardSpec::from_slurm(|name| std::env::var(name).ok())?),
    }
}

fn open_run(args: &StageArgs) -> Result<Run> {
    Run::open(&args.run, stage_threads(args.threads))
        .with_context(|| format!("opening run {}", args.run.display()))
}

fn stage(command: StageCommand) -> Result<()> {
    match command {
        StageCommand::Plan(args) => {
            plan(
                &build_config(&args.build)?,
                &args.run,
                args.extract_shards,
                args.match_shards,
            )
            .with_context(|| format!("planning run {}", args.run.display()))?;
        }
        StageCommand::Extract(args) => {
            let shard = shard_of(&args)?;
            open_run(&args.stage)?
                .extract(shard)
                .with_context(|| format!("run {}: extraction", args.stage.run.display()))?;
        }
        StageCommand::Pairs(args) => {
            open_run(&args)?
                .pairs()
                .with_context(|| format!("run {}: pair selection", args.run.display()))?;
        }
        StageCommand::Match(args) => {
            let shard = shard_of(&args)?;
            open_run(&args.stage)?
                .match_pairs(shard)
                .with_context(|| format!("run {}: matching", args.stage.run.display()))?;
        }
        StageCommand::Reduce(args) => {
            open_run(&args)?
                .reduce()
                .with_context(|| format!("run {}: reduce", args.run.display()))?;
        }
    }
    Ok(())
}

fn build_config(args: &BuildArgs) -> Result<BuildConfig> {
    let sources = match (&args.colmap, &args.images) {
        (Some(colmap), Some(images)) => {
            let name = colmap
                .canonicalize()
                .ok()
                .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
                .unwrap_or_else(|| "scene".into());
            vec![SceneSource {
                name,
                colmap_dir: colmap.clone(),
                images_dir: images.clone(),
                references: args.references.clone(),
            }]
        }
        _ if !args.dataset.is_empty() => args
            .dataset
            .iter()
            .map(|dir| SceneSource::dataset(dir))
            .collect::<Result<Vec<_>, _>>()?,
        _ => bail!("give either --colmap <dir> --images <dir>, or one or more --dataset <dir>"),
    };
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    Ok(BuildConfig {
        sources,
        extractor: args.model.settings(&args.sizes, &args.detector)?,
        threads,
        pairs: PairParams {
            max_view_angle_deg: args.max_view_angle,
            min_overlap: args.min_overlap,
            retrieval_top_k: args.retrieval_top_k,
        },
        matching: MatchParams {
            search: args.pair_matching,
            ratio: args.ratio,
            max_sampson_px: args.max_sampson_px,
            max_distance: args.max_match_distance,
        },
        triangulation: TriangulationParams {
            min_views: args.min_views,
            max_reprojection_px: args.max_reprojection_px,
            min_angle_deg: args.min_angle,
            ..TriangulationParams::default()
        },
        assemble: AssembleSettings {
            encoding: args.descriptors.encoding(),
            max_pca_dim: args.pca_dim,
            stand_in_cos: args.stand_in_cos,
        },
        out: args.out.clone(),
        progress: !args.no_progress,
        dry_run: args.dry_run,
    })
}

#[allow(clippy::print_stdout)] // the statistics are the command's output
fn info(args: &InfoArgs) -> Result<()> {
    let map = Map::open_with(
        &args.map,
        OpenOptions {
            verify_checksum: !args.no_checksum,
        },
    )
    .with_context(|| format!("opening map {}", args.map.display()))?;
    let report_file = report_path(&args.map);
    let (report, note) = if report_file.is_file() {
        match read_report(&report_file) {
            Ok(report) => (Some(report), String::new()),
            Err(e) => (None, format!("its build report is unreadable ({e})")),
        }
    } else {
        (
            None,
            format!("no build report {} was found", report_file.display()),
        )
    };
    print!(
        "{}",
        render_info(
            &args.map.display().to_string(),
            &map.view(),
            report.as_ref(),
            &note,
            args.images
        )
    );
    Ok(())
}
