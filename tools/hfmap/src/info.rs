//! `hfmap info`: the paper's model statistics and the file's size per component.

use std::fmt::Write as _;

use hfloc_map::MapView;
use hfloc_map::map::NO_STAND_IN;

use crate::report::BuildReport;

/// `1536` → `1.50 KiB`.
pub fn human_bytes(bytes: u64) -> String {
    const UNITS: [&str; 4] = ["KiB", "MiB", "GiB", "TiB"];
    if bytes < 1024 {
        return format!("{bytes} B");
    }
    let mut value = bytes as f64 / 1024.0;
    let mut unit = 0;
    while value >= 1024.0 && unit + 1 < UNITS.len() {
        value /= 1024.0;
        unit += 1;
    }
    format!("{value:.2} {}", UNITS[unit])
}

/// The paper's statistics for an open map. `report` is the build report when one was found
/// (`report_note` says where it was looked for otherwise); only it knows how many keypoints
/// were extracted. With `per_image`, one line per reference image follows.
pub fn render_info(
    title: &str,
    map: &MapView<'_>,
    report: Option<&BuildReport>,
    report_note: &str,
    per_image: bool,
) -> String {
    let mut out = String::new();
    let stats = map.stats();
    let params = map.params();
    let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    // Writing to a String cannot fail; the results are ignored on purpose.
    let _ = writeln!(
        out,
        "map                      {title} ({})",
        human_bytes(stats.file_len)
    );
    let _ = writeln!(
        out,
        "model                    {} (xxh3 {:016x}), input {}x{}",
        params.model_name(),
        params.model_xxh3(),
        params.input_width(),
        params.input_height()
    );
    if params.global_model_xxh3() != 0 {
        let _ = writeln!(
            out,
            "global model             xxh3 {:016x}, input {}x{}",
            params.global_model_xxh3(),
            params.global_input_width(),
            params.global_input_height()
        );
    }
    let d = params.detector();
    let _ = writeln!(
        out,
        "detector                 max {} keypoints, NMS radius {}, threshold {}, border {}, sub-pixel {}, exposure target {}",
        d.max_keypoints, d.nms_radius, d.threshold, d.border, d.subpixel, d.exposure_target
    );
    let _ = writeln!(
        out,
        "descriptors              local D = {} ({}), global G = {} -> k = {} after PCA",
        params.local_desc_dim(),
        map.descriptor_encoding().name(),
        params.global_desc_dim(),
        params.reduced_global_dim()
    );
    let _ = writeln!(out, "built by                 {}", params.tool_version());
    let _ = writeln!(out, "cameras                  {}", stats.n_cameras);
    let _ = writeln!(out, "reference images         {}", stats.n_images);
    let _ = writeln!(out, "3D points                {}", stats.n_points);
    let _ = writeln!(out, "observations             {}", stats.n_observations);
    let _ = writeln!(
        out,
        "keypoints per image      {:.1} (observations per image; min {}, max {})",
        stats.mean_obs_per_image, stats.min_obs_per_image, stats.max_obs_per_image
    );
    let _ = writeln!(
        out,
        "mean track length        {:.2}",
        stats.mean_track_length
    );
    let stand_ins = map.obs_stand_ins();
    let with_stand_in = stand_ins.iter().filter(|&&s| s != NO_STAND_IN).count();
    let _ = writeln!(
        out,
        "stand-ins                {} ({with_stand_in} observations have a near-duplicate in another image; a place of every image searches {} rows)",
        if stand_ins.is_empty() { "none" } else { "yes" },
        stats.n_observations - with_stand_in
    );
    let extracted: Option<usize> = report
        .filter(|r| r.images.len() == stats.n_images)
        .map(|r| r.images.iter().map(|i| i.keypoints).sum());
    match extracted {
        Some(total) => {
            let _ = writeln!(
                out,
                "ratio of matched kpts    {:.3} ({} observations of {} extracted keypoints, {:.1} per image)",
                ratio(stats.n_observations, total),
                stats.n_observations,
                total,
                ratio(total, stats.n_images)
            );
        }
        None => {
            let _ = writeln!(
                out,
                "ratio of matched kpts    n/a: the map format has no extracted-keypoint counts, and {report_note}"
            );
        }
    }
    if let Some(r) = report {
        let s = &r.seconds;
        let _ = writeln!(
            out,
            "build                    {} pairs ({} by pose, {} by retrieval), {} putative / {} verified matches \
             ({} search), {} tracks; {:.1} s (extraction {:.1}, matching {:.1}, triangulation {:.1}, writing {:.1}) on {} threads",
            r.pairs,
            r.pairs_by_pose,
            r.pairs_by_retrieval,
            r.putative_matches,
            r.verified_matches,
            if r.pair_matching.is_empty() {
                "descriptors"
            } else {
                &r.pair_matching
            },
            r.tracks,
            s.total,
            s.extraction,
            s.matching,
            s.triangulation,
            s.writing,
            r.threads
        );
    }
    let _ = writeln!(out, "\nsize per component");
    let sizes = map.component_sizes();
    let total: u64 = sizes.iter().map(|(_, size)| size).sum();
    for (name, size) in &sizes {
        let _ = writeln!(
            out,
            "  {name:<22} {:>12} {:>6.1}%",
            human_bytes(*size),
            100.0 * ratio(*size as usize, total as usize)
        );
    }
    let _ = writeln!(out, "  {:<22} {:>12}", "total", human_bytes(total));
    if per_image {
        let _ = writeln!(
            out,
            "\n{:<40} {:>6} {:>12} {:>10} {:>7}",
            "image", "camera", "observations", "keypoints", "ratio"
        );
        for (index, image) in map.images().iter().enumerate() {
            let obs = image.obs_range().len();
            let kps = report
                .and_then(|r| r.images.get(index))
                .filter(|i| i.name == image.name())
                .map(|i| i.keypoints);
            let (kps_text, ratio_text) = match kps {
                Some(k) => (k.to_string(), format!("{:.3}", ratio(obs, k))),
                None => ("n/a".into(), "n/a".into()),
            };
            let _ = writeln!(
                out,
                "{:<40} {:>6} {:>12} {:>10} {:>7}",
                image.name(),
                image.camera(),
                obs,
                kps_text,
                ratio_text
            );
        }
    }
    out
}
