//! The `hfmap eval` subcommand's arguments, kept here so `main.rs` only dispatches.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use hfloc_core::ransac::PnpRansacConfig;
use hfloc_map::Map;
use hfloc_runtime::localizer::LocalizerConfig;
use hfloc_runtime::settings::{DetectorArgs, InputSizeArgs, ModelArgs};

use super::night::NightParams;
use super::{Condition, EvalConfig, find_scenes, run_eval};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ConditionArg {
    Day,
    Night,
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
    /// Query conditions, comma-separated: day (as recorded), night (degraded).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "day")]
    pub conditions: Vec<ConditionArg>,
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
    /// Prior frames retrieved per query.
    #[arg(long, default_value_t = LocalizerConfig::default().num_priors)]
    pub num_priors: usize,
    /// RANSAC reprojection threshold in pixels.
    #[arg(long, default_value_t = 12.0)]
    pub ransac_threshold: f64,
    /// Inliers needed to accept a pose.
    #[arg(long, default_value_t = 12)]
    pub min_inliers: usize,
    /// Night darkening exponent.
    #[arg(long, default_value_t = NightParams::default().gamma)]
    pub night_gamma: f64,
    /// Night sensor noise, 8-bit levels.
    #[arg(long, default_value_t = NightParams::default().noise_sigma)]
    pub night_noise: f64,
    /// Night blur, pixels.
    #[arg(long, default_value_t = NightParams::default().blur_sigma)]
    pub night_blur: f64,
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
    for c in &args.conditions {
        let c = match c {
            ConditionArg::Day => Condition::Day,
            ConditionArg::Night => Condition::Night,
        };
        if !conditions.contains(&c) {
            conditions.push(c);
        }
    }
    let defaults = LocalizerConfig::default();
    let config = EvalConfig {
        scenes,
        map: args.map.clone(),
        extractor,
        inference_threads: args.inference_threads,
        build_threads: args
            .threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
        localizer: LocalizerConfig {
            num_priors: args.num_priors,
            ransac: PnpRansacConfig {
                reprojection_threshold_px: args.ransac_threshold,
                min_inliers: args.min_inliers,
                ..defaults.ransac
            },
            temporal_prior: false,
            ..defaults
        },
        conditions,
        night: NightParams {
            gamma: args.night_gamma,
            noise_sigma: args.night_noise,
            blur_sigma: args.night_blur,
            ..NightParams::default()
        },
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
