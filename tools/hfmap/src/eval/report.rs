//! `report.md`: the paper's Tables 4 (recall per scene and method) and 5 (median per-stage
//! timings), median errors, and how everything was measured.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::EvalConfig;
use super::results::QueryRecord;
use super::scoring::{
    OBJECT_SCALE_DIVISOR, OUTDOOR_THRESHOLDS, Summary, Threshold, object_thresholds, summarize,
};

/// What the report describes.
#[derive(Debug)]
pub struct ReportContext<'a> {
    pub config: &'a EvalConfig,
    /// Scene name and the map it was localized against.
    pub maps: &'a [(String, PathBuf)],
    /// This run's rows and the merged baselines'.
    pub records: &'a [QueryRecord],
    pub figures: &'a [PathBuf],
}

/// Distinct values in first-seen order.
fn distinct<'r>(
    records: &'r [QueryRecord],
    key: impl Fn(&'r QueryRecord) -> &'r str,
) -> Vec<&'r str> {
    let mut seen: Vec<&str> = Vec::new();
    for r in records {
        let k = key(r);
        if !seen.contains(&k) {
            seen.push(k);
        }
    }
    seen
}

fn thresholds_text(t: &[Threshold; 4], in_mm: bool) -> String {
    t.iter()
        .map(|t| {
            if in_mm {
                format!("({} mm, {}°)", t.position_m * 1e3, t.rotation_deg)
            } else {
                format!("({} m, {}°)", t.position_m, t.rotation_deg)
            }
        })
        .collect::<Vec<_>>()
        .join(" / ")
}

fn recall_cell(r: &[f64; 4]) -> String {
    r.iter()
        .map(|x| format!("{:.1}", 100.0 * x))
        .collect::<Vec<_>>()
        .join(" / ")
}

fn optional(value: Option<f64>, scale: f64, digits: usize) -> String {
    value.map_or("–".into(), |v| format!("{:.*}", digits, v * scale))
}

/// A relative link from the report to `path` when it lies in the output folder.
fn link(out: &Path, path: &Path) -> String {
    path.strip_prefix(out).unwrap_or(path).display().to_string()
}

pub fn render_report(ctx: &ReportContext<'_>) -> String {
    let config = ctx.config;
    let records = ctx.records;
    let methods = distinct(records, |r| r.method.as_str());
    let conditions = distinct(records, |r| r.condition.as_str());
    let scenes = distinct(records, |r| r.scene.as_str());
    let select = |method: &str, condition: &str, scene: Option<&str>| -> Vec<&QueryRecord> {
        records
            .iter()
            .filter(|r| {
                r.method == method && r.condition == condition && scene.is_none_or(|s| r.scene == s)
            })
            .collect()
    };
    let mut rows: Vec<(&str, &str)> = Vec::new();
    for m in &methods {
        for c in &conditions {
            if !select(m, c, None).is_empty() {
                rows.push((m, c));
            }
        }
    }

    let mut out = String::new();
    let _ = writeln!(out, "# Localization evaluation\n");
    let _ = writeln!(
        out,
        "{} queries over {} scene(s), {} method/condition run(s). Per-query rows: [results.csv](results.csv).\n",
        records.len(),
        scenes.len(),
        rows.len()
    );

    let recall_table =
        |out: &mut String, title: &str, pick: fn(&Summary) -> [f64; 4], thresholds: String| {
            let _ = writeln!(out, "## {title}\n");
            let _ = writeln!(
                out,
                "Percentage of queries localized within {thresholds}.\n"
            );
            let _ = write!(out, "| method | condition |");
            for s in &scenes {
                let _ = write!(out, " {s} |");
            }
            let _ = writeln!(out, " all |");
            let _ = writeln!(out, "|---|---|{}---|", "---|".repeat(scenes.len()));
            for (m, c) in &rows {
                let _ = write!(out, "| {m} | {c} |");
                for s in &scenes {
                    let group = select(m, c, Some(s));
                    let cell = if group.is_empty() {
                        "–".to_owned()
                    } else {
                        recall_cell(&pick(&summarize(&group)))
                    };
                    let _ = write!(out, " {cell} |");
                }
                let _ = writeln!(
                    out,
                    " {} |",
                    recall_cell(&pick(&summarize(&select(m, c, None))))
                );
            }
            out.push('\n');
        };
    recall_table(
        &mut out,
        "Recall, building-scale thresholds (Table 4)",
        |s| s.recall_outdoor,
        thresholds_text(&OUTDOOR_THRESHOLDS, false),
    );
    recall_table(
        &mut out,
        "Recall, object-scale thresholds",
        |s| s.recall_object,
        format!(
            "{} — the building-scale positions divided by {OBJECT_SCALE_DIVISOR}, for Middlebury's 10–20 cm objects",
            thresholds_text(&object_thresholds(), true)
        ),
    );

    let _ = writeln!(out, "## Median errors and failures\n");
    let _ = writeln!(
        out,
        "Medians over localized queries; failures are queries without an accepted pose.\n"
    );
    let _ = writeln!(
        out,
        "| method | condition | scene | localized | failures | median position error (m) | (mm) | median rotation error (°) |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---|---|---|");
    for (m, c) in &rows {
        for s in scenes.iter().map(|s| Some(*s)).chain([None]) {
            let group = select(m, c, s);
            if group.is_empty() {
                continue;
            }
            let sum = summarize(&group);
            let _ = writeln!(
                out,
                "| {m} | {c} | {} | {}/{} | {} | {} | {} | {} |",
                s.unwrap_or("**all**"),
                sum.localized,
                sum.queries,
                sum.failures,
                optional(sum.median_position_m, 1.0, 4),
                optional(sum.median_position_m, 1e3, 1),
                optional(sum.median_rotation_deg, 1.0, 3)
            );
        }
    }
    out.push('\n');

    let _ = writeln!(out, "## Timings (Table 5)\n");
    let _ = writeln!(
        out,
        "Median milliseconds per stage over all queries of all scenes (this host, not the board).\n"
    );
    let _ = writeln!(
        out,
        "| method | condition | features | global | covis | local | PnP | total |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---|---|---|");
    for (m, c) in &rows {
        let t = summarize(&select(m, c, None)).median_timings;
        let _ = writeln!(
            out,
            "| {m} | {c} | {:.1} | {:.2} | {:.2} | {:.2} | {:.2} | {:.1} |",
            t.features_ms, t.global_ms, t.covis_ms, t.local_ms, t.pnp_ms, t.total_ms
        );
    }
    out.push('\n');

    let _ = writeln!(out, "## Cumulative position errors (Figure 6)\n");
    let _ = writeln!(
        out,
        "![cumulative position errors](cumulative_errors.png)\n"
    );

    let _ = writeln!(out, "## Setup\n");
    let spec = &config.extractor;
    let _ = writeln!(
        out,
        "- method `{}`: the device's `Localizer` (same code as `hfloc localize`)",
        config.method
    );
    let _ = writeln!(
        out,
        "- model `{}` at {}x{}",
        spec.model.display(),
        spec.local.width,
        spec.local.height
    );
    if let Some(g) = &spec.global_model {
        let _ = writeln!(
            out,
            "- global model `{}` at {}x{}",
            g.display(),
            spec.global.width,
            spec.global.height
        );
    }
    let d = &spec.detector;
    let _ = writeln!(
        out,
        "- detector: {} keypoints, NMS radius {}, threshold {}, sub-pixel {}, exposure target {} (each frame's 99th \
         percentile brightened to it, gain 1 to 8; 0: off); inference threads {}",
        d.max_keypoints,
        d.nms_radius,
        d.threshold,
        if d.subpixel { "on" } else { "off" },
        d.exposure_target,
        config.inference_threads
    );
    let l = &config.localizer;
    let projection = l.projection_search.map_or("off".to_string(), |p| {
        format!(
            "{} px, ratio {}, distance at most {}",
            p.radius_px, p.ratio, p.max_distance
        )
    });
    let _ = writeln!(
        out,
        "- localizer: {} priors, ratio {}, RANSAC {} px, {} inliers, matching by projection {projection}, temporal prior off (queries are independent)",
        l.num_priors, l.ratio, l.ransac.reprojection_threshold_px, l.ransac.min_inliers
    );
    if config.map.is_none() {
        let _ = writeln!(
            out,
            "- maps built with the default parameters, pairs matched by the {} search, {} descriptors, stand-in cosine {}",
            config.matching.search.name(),
            config.descriptors.name(),
            config.stand_in_cos
        );
    }
    for (scene, map) in ctx.maps {
        let _ = writeln!(out, "- map of {scene}: `{}`", link(&config.out, map));
    }
    if config.conditions.contains(&super::Condition::Night) {
        let n = &config.degradations.night;
        let _ = writeln!(
            out,
            "- night: intensities v in [0, 1] become v^{} (darker), then a Gaussian blur of σ = {} px, then \
             Gaussian noise of σ = {}/255, rounded and clamped; the noise is seeded by {:#x} and the query's name, so \
             every run degrades every query identically",
            n.gamma, n.blur_sigma, n.noise_sigma, n.seed
        );
    }
    if config.conditions.contains(&super::Condition::Dark) {
        let d = &config.degradations.dark;
        let jpeg = d.jpeg_quality.map_or("no JPEG".to_owned(), |q| {
            format!("JPEG-encoded at quality {q} and decoded")
        });
        let _ = writeln!(
            out,
            "- dark: intensities v in [0, 1] linearised (v^{}), a Gaussian blur of σ = {} px, the exposure scaled \
             by {}, then in electrons (full well {} e⁻ at linear 1, so {:.0} e⁻ at white) Gaussian shot noise of \
             variance equal to the signal and read noise of σ = {} e⁻, back to display gamma (v^(1/{})), rounded and \
             clamped to 8 bits, {jpeg}; seeded by {:#x} and the query's name",
            d.gamma,
            d.blur_sigma,
            d.exposure,
            d.full_well_e,
            d.exposure * d.full_well_e,
            d.read_noise_e,
            d.gamma,
            d.seed
        );
    }
    for b in &config.baselines {
        let _ = writeln!(out, "- merged baseline `{}`", b.display());
    }
    let _ = writeln!(
        out,
        "- scoring: position error = distance between the estimated and true camera centres (−Rᵀt), \
         rotation error = angle of R_est·R_gtᵀ; a query counts at a threshold when it was localized (an accepted \
         PnP pose, not a coarse retrieval pose) and both errors are at most the threshold (inclusive); recall is \
         over all queries, failures included"
    );
    out.push('\n');

    if !ctx.figures.is_empty() {
        let _ = writeln!(out, "## Matches\n");
        let _ = writeln!(
            out,
            "Query (left) and the reference with the most inliers (right); inliers green, outliers red.\n"
        );
        for f in ctx.figures {
            let _ = writeln!(
                out,
                "- [{}]({})",
                link(&config.out, f),
                link(&config.out, f)
            );
        }
        out.push('\n');
    }
    out
}
