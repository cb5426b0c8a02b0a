//! The report's figures, drawn with plotters' bitmap backend: the cumulative distribution of
//! position errors (the paper's Figure 6) and per-query match figures.

use std::path::Path;

use image::RgbImage;
use plotters::prelude::*;

use super::error::EvalError;

/// Position errors of one method under one condition: the localized queries' errors out of
/// `queries` in total (failures never reach the curve's top).
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorCurve {
    pub label: String,
    pub errors_m: Vec<f64>,
    pub queries: usize,
}

/// Smallest error on the logarithmic axis (0.1 mm); smaller errors are drawn there.
const MIN_ERROR_M: f64 = 1e-4;

/// The step function "percentage of queries with an error at most x", as polyline vertices.
pub fn cumulative_steps(curve: &ErrorCurve, x_max: f64) -> Vec<(f64, f64)> {
    let mut errors: Vec<f64> = curve
        .errors_m
        .iter()
        .copied()
        .filter(|e| e.is_finite())
        .collect();
    errors.sort_by(f64::total_cmp);
    let total = curve.queries.max(1) as f64;
    let mut points = vec![(MIN_ERROR_M, 0.0)];
    for (i, e) in errors.iter().enumerate() {
        let x = e.clamp(MIN_ERROR_M, x_max);
        points.push((x, 100.0 * i as f64 / total));
        points.push((x, 100.0 * (i + 1) as f64 / total));
    }
    points.push((x_max, 100.0 * errors.len() as f64 / total));
    points
}

/// Cumulative position-error curves of several methods on a logarithmic error axis.
pub fn draw_cumulative_errors(
    path: &Path,
    curves: &[ErrorCurve],
    title: &str,
) -> Result<(), EvalError> {
    let fail = |e: &dyn std::fmt::Display| EvalError::plot(path, e);
    let largest = curves
        .iter()
        .flat_map(|c| c.errors_m.iter().copied())
        .filter(|e| e.is_finite())
        .fold(0.0, f64::max);
    let x_max = largest.max(10.0) * 1.2;
    let root = BitMapBackend::new(path, (960, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(60)
        .build_cartesian_2d((MIN_ERROR_M..x_max).log_scale(), 0.0..100.0)
        .map_err(|e| fail(&e))?;
    chart
        .configure_mesh()
        .x_desc("position error (m, log scale)")
        .y_desc("queries within the error (%)")
        .x_label_formatter(&|x| format!("{x}"))
        .draw()
        .map_err(|e| fail(&e))?;
    for (i, curve) in curves.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        chart
            .draw_series(LineSeries::new(
                cumulative_steps(curve, x_max),
                color.stroke_width(2),
            ))
            .map_err(|e| fail(&e))?
            .label(format!(
                "{} ({}/{} localized)",
                curve.label,
                curve.errors_m.len(),
                curve.queries
            ))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(2))
            });
    }
    if !curves.is_empty() {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|e| fail(&e))?;
    }
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}

/// One 2D-2D line of a match figure: a query keypoint and the reference keypoint whose 3D
/// point it matched, both in their image's pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchLine {
    pub query: [f32; 2],
    pub reference: [f32; 2],
    pub inlier: bool,
}

/// Height of the caption band above the two images.
const CAPTION_PX: u32 = 28;

/// The query (left) beside a reference (right), correspondences as lines: inliers green,
/// outliers red (drawn first, so inliers stay visible).
pub fn draw_matches(
    path: &Path,
    query: &RgbImage,
    reference: &RgbImage,
    lines: &[MatchLine],
    caption: &str,
) -> Result<(), EvalError> {
    let fail = |e: &dyn std::fmt::Display| EvalError::plot(path, e);
    let width = query.width() + reference.width();
    let height = query.height().max(reference.height()) + CAPTION_PX;
    let mut canvas = RgbImage::from_pixel(width, height, image::Rgb([255, 255, 255]));
    image::imageops::replace(&mut canvas, query, 0, i64::from(CAPTION_PX));
    image::imageops::replace(
        &mut canvas,
        reference,
        i64::from(query.width()),
        i64::from(CAPTION_PX),
    );
    {
        let root = BitMapBackend::with_buffer(canvas.as_mut(), (width, height)).into_drawing_area();
        let offset_x = query.width() as f32;
        let top = CAPTION_PX as f32;
        let px = |p: [f32; 2], dx: f32| ((p[0] + dx).round() as i32, (p[1] + top).round() as i32);
        for inliers in [false, true] {
            let color = if inliers {
                RGBColor(0, 200, 0)
            } else {
                RGBColor(230, 0, 0)
            };
            for line in lines.iter().filter(|l| l.inlier == inliers) {
                let (a, b) = (px(line.query, 0.0), px(line.reference, offset_x));
                root.draw(&PathElement::new(vec![a, b], color.stroke_width(1)))
                    .map_err(|e| fail(&e))?;
                root.draw(&Circle::new(a, 2, color.filled()))
                    .map_err(|e| fail(&e))?;
                root.draw(&Circle::new(b, 2, color.filled()))
                    .map_err(|e| fail(&e))?;
            }
        }
        root.draw(&Text::new(
            caption.to_owned(),
            (6, 5),
            ("sans-serif", 18).into_font().color(&BLACK),
        ))
        .map_err(|e| fail(&e))?;
        root.present().map_err(|e| fail(&e))?;
    }
    canvas.save(path).map_err(|e| fail(&e))
}
