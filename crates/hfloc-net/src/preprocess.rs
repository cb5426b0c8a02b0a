//! Image decoding and resizing into the model's input tensor.

use std::path::Path;

use crate::NetError;

/// An 8-bit grayscale image, row-major, no padding.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GrayImage {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

/// Decodes a JPEG or PNG file to grayscale (Rec. 709 luma, as `image` computes it).
pub fn load_gray(path: &Path) -> Result<GrayImage, NetError> {
    let img = image::open(path)
        .map_err(|e| NetError::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?
        .into_luma8();
    let (width, height) = (img.width() as usize, img.height() as usize);
    Ok(GrayImage {
        width,
        height,
        pixels: img.into_raw(),
    })
}

/// Separable resampler from a fixed source size to a fixed destination size.
///
/// Downscaling uses a triangle filter widened by the scale factor (antialiased bilinear, as
/// PIL's `BILINEAR` does) so a 1024-px photo shrunk for the network does not alias; weights
/// are computed once, so resizing a frame allocates nothing.
#[derive(Debug, Clone)]
pub struct Resampler {
    src: (usize, usize),
    dst: (usize, usize),
    cols: Taps,
    rows: Taps,
    /// Horizontally resampled rows, `src_h × dst_w`.
    scratch: Vec<f32>,
}

#[derive(Debug, Clone)]
struct Taps {
    /// First source index and number of taps for each destination index.
    spans: Vec<(usize, usize)>,
    /// Weights, `max_taps` per destination index.
    weights: Vec<f32>,
    max_taps: usize,
}

impl Taps {
    fn new(src: usize, dst: usize) -> Self {
        let scale = src as f64 / dst as f64;
        let support = scale.max(1.0);
        let max_taps = (2.0 * support).ceil() as usize + 2;
        let mut spans = Vec::with_capacity(dst);
        let mut weights = vec![0.0f32; dst * max_taps];
        for d in 0..dst {
            let centre = (d as f64 + 0.5) * scale;
            let lo = ((centre - support).floor().max(0.0)) as usize;
            let hi = ((centre + support).ceil() as usize).min(src);
            let w = &mut weights[d * max_taps..(d + 1) * max_taps];
            let mut total = 0.0f64;
            let mut n = 0;
            for s in lo..hi {
                if n == max_taps {
                    break;
                }
                let x = ((s as f64 + 0.5 - centre) / support).abs();
                let weight = (1.0 - x).max(0.0);
                w[n] = weight as f32;
                total += weight;
                n += 1;
            }
            if total > 0.0 {
                w[..n]
                    .iter_mut()
                    .for_each(|v| *v = (f64::from(*v) / total) as f32);
            }
            spans.push((lo, n));
        }
        Self {
            spans,
            weights,
            max_taps,
        }
    }
}

impl Resampler {
    pub fn new(src_width: usize, src_height: usize, dst_width: usize, dst_height: usize) -> Self {
        Self {
            src: (src_width, src_height),
            dst: (dst_width, dst_height),
            cols: Taps::new(src_width, dst_width),
            rows: Taps::new(src_height, dst_height),
            scratch: vec![0.0; src_height * dst_width],
        }
    }

    pub fn source_size(&self) -> (usize, usize) {
        self.src
    }

    /// Scale from destination pixel units back to source pixel units, `(sx, sy)`.
    pub fn scale_to_source(&self) -> (f32, f32) {
        (
            self.src.0 as f32 / self.dst.0 as f32,
            self.src.1 as f32 / self.dst.1 as f32,
        )
    }

    /// Resizes 8-bit `src` (row stride `stride` bytes) into `dst` as f32 in `[0, 1]`.
    pub fn resample(&mut self, src: &[u8], stride: usize, dst: &mut [f32]) -> Result<(), NetError> {
        let (sw, sh) = self.src;
        let (dw, dh) = self.dst;
        if stride < sw || src.len() < stride * (sh - 1) + sw || dst.len() != dw * dh {
            return Err(NetError::Config(format!(
                "resample: source {sw}x{sh} (stride {stride}, {} bytes) or destination {} floats \
                 does not match {dw}x{dh}",
                src.len(),
                dst.len()
            )));
        }
        for y in 0..sh {
            let row = &src[y * stride..y * stride + sw];
            let out = &mut self.scratch[y * dw..(y + 1) * dw];
            for (x, o) in out.iter_mut().enumerate() {
                let (lo, n) = self.cols.spans[x];
                let w = &self.cols.weights[x * self.cols.max_taps..x * self.cols.max_taps + n];
                *o = row[lo..lo + n]
                    .iter()
                    .zip(w)
                    .map(|(p, w)| f32::from(*p) * w)
                    .sum::<f32>()
                    * (1.0 / 255.0);
            }
        }
        for y in 0..dh {
            let (lo, n) = self.rows.spans[y];
            let w = &self.rows.weights[y * self.rows.max_taps..y * self.rows.max_taps + n];
            let out = &mut dst[y * dw..(y + 1) * dw];
            out.fill(0.0);
            for (k, weight) in w.iter().enumerate() {
                let row = &self.scratch[(lo + k) * dw..(lo + k + 1) * dw];
                out.iter_mut().zip(row).for_each(|(o, r)| *o += weight * r);
            }
        }
        Ok(())
    }
}

/// Bins of the exposure histogram: one per 8-bit level.
const EXPOSURE_BINS: usize = 256;
/// The level [`normalize_exposure`] brings to its target: the 99th percentile, so a few
/// specular or saturated pixels do not hold a dark frame down.
pub const EXPOSURE_PERCENTILE: f32 = 0.99;
/// The largest gain [`normalize_exposure`] applies (3 stops): a black frame stays black
/// instead of becoming amplified noise.
pub const EXPOSURE_MAX_GAIN: f32 = 8.0;

/// Brightens a network input (intensities in `[0, 1]`) so that its 99th percentile reaches
/// `target`, by a gain in `[1, 8]` (a frame is never darkened), clipping at 1; returns the gain.
///
/// A dark frame then has the contrast the network was trained on (its augmentation varies
/// brightness by ±50/255 and contrast 0.5–1.5, not a 4-stop underexposure); signal and shot
/// noise scale alike, so the frame loses nothing it had. A 256-bin histogram on the stack, then
/// one multiply per pixel: O(pixels), no allocation.
pub fn normalize_exposure(input: &mut [f32], target: f32) -> f32 {
    if input.is_empty() || target.is_nan() || target <= 0.0 {
        return 1.0;
    }
    let mut histogram = [0u32; EXPOSURE_BINS];
    let top = (EXPOSURE_BINS - 1) as f32;
    for &v in input.iter() {
        // `as usize` saturates (NaN to 0), so the index is always in range.
        let bin = ((v * top).round() as usize).min(EXPOSURE_BINS - 1);
        histogram[bin] += 1;
    }
    let rank = (EXPOSURE_PERCENTILE * (input.len() - 1) as f32).round() as u64;
    let mut seen = 0u64;
    let mut level = EXPOSURE_BINS - 1;
    for (bin, &count) in histogram.iter().enumerate() {
        seen += u64::from(count);
        if seen > rank {
            level = bin;
            break;
        }
    }
    let value = (level as f32).max(1.0) / top;
    let gain = (target / value).clamp(1.0, EXPOSURE_MAX_GAIN);
    if gain > 1.0 {
        input.iter_mut().for_each(|v| *v = (*v * gain).min(1.0));
    }
    gain
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_resample_preserves_pixels() {
        let src: Vec<u8> = (0..12 * 8).map(|i| (i * 7 % 256) as u8).collect();
        let mut r = Resampler::new(12, 8, 12, 8);
        let mut dst = vec![0.0; 96];
        r.resample(&src, 12, &mut dst).unwrap();
        for (s, d) in src.iter().zip(&dst) {
            assert!((f32::from(*s) / 255.0 - d).abs() < 1e-5);
        }
    }

    #[test]
    fn downscaling_a_constant_image_keeps_it_constant() {
        let src = vec![200u8; 1024 * 683];
        let mut r = Resampler::new(1024, 683, 320, 240);
        let mut dst = vec![0.0; 320 * 240];
        r.resample(&src, 1024, &mut dst).unwrap();
        assert!(dst.iter().all(|v| (v - 200.0 / 255.0).abs() < 1e-4));
    }

    #[test]
    fn downscaling_averages_a_fine_checkerboard_instead_of_aliasing() {
        let src: Vec<u8> = (0..64 * 64)
            .map(|i| if (i % 64 + i / 64) % 2 == 0 { 255 } else { 0 })
            .collect();
        let mut r = Resampler::new(64, 64, 16, 16);
        let mut dst = vec![0.0; 256];
        r.resample(&src, 64, &mut dst).unwrap();
        assert!(dst.iter().all(|v| (v - 0.5).abs() < 0.1), "{dst:?}");
    }

    #[test]
    fn a_dark_frame_is_brightened_until_its_99th_percentile_reaches_the_target() {
        // 1,000 pixels from 0 to 0.2: the 99th percentile is about 0.198.
        let mut frame: Vec<f32> = (0..1000).map(|i| 0.2 * i as f32 / 999.0).collect();
        let before = frame.clone();
        let gain = normalize_exposure(&mut frame, 0.55);
        assert!((gain - 0.55 / 0.2).abs() < 0.1, "gain {gain}");
        for (a, b) in frame.iter().zip(&before) {
            assert!((a - (b * gain).min(1.0)).abs() < 1e-6);
        }
        let p99 = frame[990];
        assert!((p99 - 0.55).abs() < 0.02, "99th percentile {p99}");
    }

    #[test]
    fn a_bright_frame_is_left_as_it_is_and_a_black_one_gains_at_most_eight() {
        let mut bright: Vec<f32> = (0..1000).map(|i| i as f32 / 999.0).collect();
        let before = bright.clone();
        assert_eq!(normalize_exposure(&mut bright, 0.55), 1.0);
        assert_eq!(bright, before, "never darkened, bit for bit");
        let mut black = vec![0.0f32; 100];
        black[0] = 0.01;
        assert_eq!(normalize_exposure(&mut black, 0.55), EXPOSURE_MAX_GAIN);
        assert!((black[0] - 0.08).abs() < 1e-6);
        let mut off = before.clone();
        assert_eq!(normalize_exposure(&mut off, 0.0), 1.0);
        assert_eq!(normalize_exposure(&mut [], 0.55), 1.0);
    }

    #[test]
    fn mismatched_buffers_are_an_error() {
        let mut r = Resampler::new(10, 10, 5, 5);
        assert!(r.resample(&[0; 50], 10, &mut [0.0; 25]).is_err());
    }
}
