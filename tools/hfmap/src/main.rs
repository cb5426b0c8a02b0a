//! `hfmap`: the host binary. `build` compiles a map from posed reference images, `info` prints
//! a map's statistics.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use hfloc_map::map::DescriptorEncoding;
use hfloc_map::{Map, OpenOptions};
use hfloc_runtime::settings::{DetectorArgs, InputSizeArgs, ModelArgs};
use hfmap::assemble::MAX_PCA_DIM;
use hfmap::info::render_info;
use hfmap::input::SceneSource;
use hfmap::pairs::PairParams;
use hfmap::pipeline::{BuildConfig, build_map};
use hfmap::report::{read_report, report_path};
use hfmap::triangulation::TriangulationParams;
use hfmap::verify::MatchParams;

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
    /// Print a map's statistics and its size per component.
    Info(InfoArgs),
    /// Build maps, localize the queries with the device's localizer and score them (report,
    /// results.csv, plots).
    Eval(Box<hfmap::eval::cli::EvalArgs>),
    /// Write one query image as `hfmap eval` degrades it (night, dark), for baselines.
    Degrade(Box<hfmap::eval::cli::DegradeArgs>),
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Descriptors {
    F16,
    I8,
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
    /// Lowe ratio of the mutual-nearest-neighbour matcher.
    #[arg(long, default_value_t = MatchParams::default().ratio)]
    ratio: f32,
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
    #[arg(long, value_enum, default_value_t = Descriptors::F16)]
    descriptors: Descriptors,
    /// Largest PCA dimension of the global descriptor (also capped at references − 1).
    #[arg(long, default_value_t = MAX_PCA_DIM)]
    pca_dim: usize,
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
        Command::Info(args) => info(&args),
        Command::Eval(args) => hfmap::eval::cli::run(&args),
        Command::Degrade(args) => hfmap::eval::cli::degrade(&args),
    }
}

fn build(args: &BuildArgs) -> Result<()> {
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
    let config = BuildConfig {
        sources,
        extractor: args.model.settings(&args.sizes, &args.detector)?,
        threads,
        pairs: PairParams {
            max_view_angle_deg: args.max_view_angle,
            min_overlap: args.min_overlap,
            retrieval_top_k: args.retrieval_top_k,
        },
        matching: MatchParams {
            ratio: args.ratio,
            max_sampson_px: args.max_sampson_px,
        },
        triangulation: TriangulationParams {
            min_views: args.min_views,
            max_reprojection_px: args.max_reprojection_px,
            min_angle_deg: args.min_angle,
            ..TriangulationParams::default()
        },
        encoding: match args.descriptors {
            Descriptors::F16 => DescriptorEncoding::F16,
            Descriptors::I8 => DescriptorEncoding::I8,
        },
        max_pca_dim: args.pca_dim,
        out: args.out.clone(),
        progress: !args.no_progress,
        dry_run: args.dry_run,
    };
    build_map(&config).with_context(|| format!("building map {}", args.out.display()))?;
    Ok(())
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
