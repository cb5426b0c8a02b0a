//! The `hfmap eval` subcommand's arguments, kept here so `main.rs` only dispatches.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use hfloc_map::Map;
use hfloc_runtime::localizer::LocalizerConfig;
use hfloc_runtime::settings::{DetectorArgs, InputSizeArgs, LocalizerArgs, ModelArgs};

use super::dark::DarkParams;
use super::night::NightParams;
use super::{Condition, Degradations, EvalConfig, find_scenes, run_eval};
use crate::assemble::{DEFAULT_DESCRIPTORS, DEFAULT_STAND_IN_COS, DescriptorStorage};
use crate::verify::{MatchParams, PairMatching};

/// The parameters of the degraded conditions, shared by `hfmap eval` and `hfmap degrade`.
#[derive(Debug, Clone, Args)]
pub struct DegradationArgs {
    /// Night darkening exponent.
    #[arg(long, default_value_t = NightParams::default().gamma)]
    pub night_gamma: f64,
    /// Night sensor noise, 8-bit levels.
    #[arg(long, default_value_t = NightParams::default().noise_sigma)]
    pub night_noise: f64,
    /// Night blur, pixels.
    #[arg(long, default_value_t = NightParams::default().blur_sigma)]
    pub night_blur: f64,
    /// Dark: factor on the linear signal (the shorter exposure).
    #[arg(long, default_value_t = DarkParams::default().exposure)]
    pub dark_exposure: f64,
    /// Dark: electrons at linear 1 before the exposure factor (sets the shot noise).
    #[arg(long, default_value_t = DarkParams::default().full_well_e)]
    pub dark_full_well: f64,
    /// Dark: read noise, electrons.
    #[arg(long, default_value_t = DarkParams::default().read_noise_e)]
    pub dark_read_noise: f64,
    /// Dark: blur, pixels.
    #[arg(long, default_value_t = DarkParams::default().blur_sigma)]
    pub dark_blur: f64,
    /// Dark: JPEG quality, 1–100 (0: no JPEG).
    #[arg(long, default_value_t = DarkParams::default().jpeg_quality.unwrap_or(0))]
    pub dark_jpeg_quality: u8,
}

impl DegradationArgs {
    pub fn degradations(&self) -> Degradations {
        Degradations {
            night: NightParams {
                gamma: self.night_gamma,
                noise_sigma: self.night_noise,
                blur_sigma: self.night_blur,
                ..NightParams::default()
            },
            dark: DarkParams {
                exposure: self.dark_exposure,
                full_well_e: self.dark_full_well,
                read_noise_e: self.dark_read_noise,
                blur_sigma: self.dark_blur,
                jpeg_quality: (self.dark_jpeg_quality > 0).then_some(self.dark_jpeg_quality),
                ..DarkParams::default()
            },
        }
    }
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Scene folder (COLMAP model, images/, references.txt, queries.txt) or a folder holding
    /// scenes up to two levels down; repeatable.
    #[arg(long, required = true)]
    pub dataset: Vec<PathBuf>,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Prebuilt map (one scene only), whose extractor settings are then used; default: build
    /// one per scene into <out>/maps/.
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// With --map: run even if the model files are not the ones the map was built with.
    #[arg(long, requires = "map")]
    pub allow_model_mismatch: bool,
    #[command(flatten)]
    pub sizes: InputSizeArgs,
    #[command(flatten)]
    pub detector: DetectorArgs,
    /// Query conditions, comma-separated: day (as recorded), night (darker tone curve, mild
    /// noise), dark (short exposure: shot and read noise, blur, JPEG).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "day")]
    pub conditions: Vec<Condition>,
    /// Another method's results.csv to merge into the tables and the plot; repeatable.
    #[arg(long)]
    pub baseline: Vec<PathBuf>,
    /// Name of this method in the tables.
    #[arg(long, default_value = "hfloc")]
    pub method: String,
    /// Inference threads of the localizer.
    #[arg(long, default_value_t = 1)]
    pub inference_threads: usize,
    /// Worker threads of the map build; default: every core.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Stand-in cosine of the maps it builds (`hfmap build --stand-in-cos`; 0: none).
    #[arg(long, default_value_t = DEFAULT_STAND_IN_COS)]
    pub stand_in_cos: f32,
    /// Local descriptor storage of the maps it builds (`hfmap build --descriptors`).
    #[arg(long, value_enum, default_value_t = DEFAULT_DESCRIPTORS)]
    pub descriptors: DescriptorStorage,
    /// Pair search of the maps it builds (`hfmap build --pair-matching`).
    #[arg(long, value_enum, default_value_t = MatchParams::default().search)]
    pub pair_matching: PairMatching,
    #[command(flatten)]
    pub localizer: LocalizerArgs,
    #[command(flatten)]
    pub degradations: DegradationArgs,
    /// Skip the per-query match figures.
    #[arg(long)]
    pub no_match_figures: bool,
    /// Report folder.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `hfmap eval` and logs where the outputs are.
pub fn run(args: &EvalArgs) -> Result<()> {
    let scenes = find_scenes(&args.dataset)?;
    let extractor = match &args.map {
        Some(map) => {
            let file = Map::open(map).with_context(|| format!("opening map {}", map.display()))?;
            args.model
                .settings_for_map(
                    file.view().params(),
                    &args.sizes,
                    &args.detector,
                    args.allow_model_mismatch,
                )
                .with_context(|| format!("map {}", map.display()))?
        }
        None => args.model.settings(&args.sizes, &args.detector)?,
    };
    let mut conditions = Vec::new();
    for &c in &args.conditions {
        if !conditions.contains(&c) {
            conditions.push(c);
        }
    }
    let config = EvalConfig {
        scenes,
        map: args.map.clone(),
        extractor,
        inference_threads: args.inference_threads,
        build_threads: args
            .threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
        stand_in_cos: args.stand_in_cos,
        descriptors: args.descriptors.encoding(),
        matching: MatchParams {
            search: args.pair_matching,
            ..MatchParams::default()
        },
        localizer: args.localizer.apply(LocalizerConfig {
            temporal_prior: false,
            ..LocalizerConfig::default()
        }),
        conditions,
        degradations: args.degradations.degradations(),
        baselines: args.baseline.clone(),
        method: args.method.clone(),
        out: args.out.clone(),
        match_figures: !args.no_match_figures,
    };
    let outcome =
        run_eval(&config).with_context(|| format!("evaluating into {}", args.out.display()))?;
    let localized = outcome.records.iter().filter(|r| r.is_localized()).count();
    log::info!(
        "{localized} of {} queries localized; report {}, results {}, plot {}, {} match figures",
        outcome.records.len(),
        outcome.report.display(),
        outcome.results.display(),
        outcome.plot.display(),
        outcome.match_figures.len()
    );
    Ok(())
}

#[derive(Debug, Args)]
pub struct DegradeArgs {
    /// The condition to apply.
    #[arg(long, value_enum)]
    pub condition: Condition,
    /// Image to degrade (decoded to grayscale as `hfmap eval` decodes queries).
    #[arg(long = "in")]
    pub input: PathBuf,
    /// Query name that seeds the noise, as in queries.txt; default: the file name of --in.
    #[arg(long)]
    pub name: Option<String>,
    /// Grayscale PNG to write (lossless, so the degraded pixels come back exactly).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub degradations: DegradationArgs,
}

/// Runs `hfmap degrade`: one query image as `hfmap eval` sees it under a condition.
pub fn degrade(args: &DegradeArgs) -> Result<()> {
    let degradations = args.degradations.degradations();
    if let Some((name, value, why)) = degradations.invalid() {
        anyhow::bail!("invalid {name} {value}: {why}");
    }
    let name = match &args.name {
        Some(name) => name.clone(),
        None => args
            .input
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .with_context(|| format!("{} has no file name", args.input.display()))?,
    };
    let image = hfloc_net::load_gray(&args.input)?;
    let pixels = degradations
        .apply(
            args.condition,
            &image.pixels,
            image.width,
            image.height,
            &name,
        )
        .with_context(|| format!("degrading {}", args.input.display()))?;
    let size = |v: usize| u32::try_from(v).context("image too large");
    let gray = image::GrayImage::from_raw(size(image.width)?, size(image.height)?, pixels)
        .context("degraded pixels do not fill the image")?;
    let mut png = std::io::Cursor::new(Vec::new());
    gray.write_to(&mut png, image::ImageFormat::Png)
        .context("encoding PNG")?;
    hfloc_map::atomic::write_atomically(&args.out, png.get_ref())
        .with_context(|| format!("writing {}", args.out.display()))?;
    Ok(())
}
