//! From raw score maps to keypoints: cell softmax and depth-to-space, non-maximum
//! suppression, top-k, and bilinear descriptor sampling. Buffers are sized at construction.

use crate::NetError;
use crate::contract::KeypointLayout;

/// Detection parameters; the defaults are the paper's (NMS radius 4, 2,000 keypoints).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectorConfig {
    pub nms_radius: usize,
    pub max_keypoints: usize,
    /// Minimum score (probability) of a keypoint.
    pub threshold: f32,
    /// Keypoints closer than this to the image border are dropped (their descriptors
    /// would be sampled from padding).
    pub border: usize,
    /// Refine each keypoint to the probability-weighted centroid of its 3x3 neighbourhood:
    /// the score map is the network's input grid, so an integer position alone costs a
    /// source-pixel quantisation of half the resize factor (0.8 px for a 1024 px frame at
    /// 640x480). On by default: it lowers the median position errors of the shared scenes
    /// (BENCHMARKS.md, "Sub-pixel keypoints by default").
    pub subpixel: bool,
    /// Before inference, brighten the frame so that its 99th percentile reaches this level in
    /// [0, 1] ([`crate::preprocess::normalize_exposure`]; 0: off). Keypoints and descriptors
    /// both depend on it, so it is recorded with the detector.
    pub exposure_target: f32,
}

/// Default [`DetectorConfig::exposure_target`]: below every daytime frame of the evaluation
/// scenes (their 99th percentiles are 0.57 to 0.83), so a day frame is left as it is and a
/// dark one is lifted to where a dim day frame sits.
pub const DEFAULT_EXPOSURE_TARGET: f32 = 0.55;

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            nms_radius: 4,
            max_keypoints: 2000,
            threshold: 0.005,
            border: 4,
            subpixel: true,
            exposure_target: DEFAULT_EXPOSURE_TARGET,
        }
    }
}

/// Turns a score output into at most `max_keypoints` keypoints, allocation-free per call.
#[derive(Debug, Clone)]
pub struct KeypointDetector {
    layout: KeypointLayout,
    height: usize,
    width: usize,
    config: DetectorConfig,
    /// Full-resolution probabilities (only filled for cell layouts).
    probs: Vec<f32>,
    row_max: Vec<f32>,
    window_max: Vec<f32>,
    candidates: Vec<(f32, u32)>,
}

const CELL: usize = 8;

impl KeypointDetector {
    pub fn new(
        layout: KeypointLayout,
        height: usize,
        width: usize,
        config: DetectorConfig,
    ) -> Self {
        let n = height * width;
        let probs = if matches!(layout, KeypointLayout::Cells { .. }) {
            vec![0.0; n]
        } else {
            Vec::new()
        };
        Self {
            layout,
            height,
            width,
            config,
            probs,
            row_max: vec![0.0; n],
            window_max: vec![0.0; n],
            candidates: Vec::with_capacity(n),
        }
    }

    pub fn config(&self) -> &DetectorConfig {
        &self.config
    }

    /// Detects keypoints in `raw` (the model's `keypoint_scores` output) and writes their
    /// model-pixel coordinates and scores, strongest first, replacing the buffers' contents.
    pub fn detect(
        &mut self,
        raw: &[f32],
        keypoints: &mut Vec<[f32; 2]>,
        scores: &mut Vec<f32>,
    ) -> Result<(), NetError> {
        let (h, w) = (self.height, self.width);
        let expected = match self.layout {
            KeypointLayout::Cells { cells_h, cells_w } => 65 * cells_h * cells_w,
            KeypointLayout::Dense => h * w,
        };
        if raw.len() != expected {
            return Err(NetError::Config(format!(
                "keypoint_scores has {} values, expected {expected}",
                raw.len()
            )));
        }
        if let KeypointLayout::Cells { cells_h, cells_w } = self.layout {
            cells_to_probabilities(raw, cells_h, cells_w, &mut self.probs);
        }
        let probs: &[f32] = match self.layout {
            KeypointLayout::Cells { .. } => &self.probs,
            KeypointLayout::Dense => raw,
        };
        let r = self.config.nms_radius;
        // Separable max filter over a (2r+1)² window: rows, then columns. Each pass takes the
        // maximum with one shifted copy at a time, whole rows at once, so the compiler
        // vectorises it (a fold over each pixel's window did not, and cost 4 ms at 640x480).
        for y in 0..h {
            let row = &probs[y * w..(y + 1) * w];
            let out = &mut self.row_max[y * w..(y + 1) * w];
            out.copy_from_slice(row);
            for k in 1..=r.min(w.saturating_sub(1)) {
                let (left, right) = (&row[..w - k], &row[k..]);
                out[..w - k]
                    .iter_mut()
                    .zip(right)
                    .for_each(|(o, v)| *o = o.max(*v));
                out[k..]
                    .iter_mut()
                    .zip(left)
                    .for_each(|(o, v)| *o = o.max(*v));
            }
        }
        for y in 0..h {
            let (lo, hi) = (y.saturating_sub(r), (y + r + 1).min(h));
            let out = &mut self.window_max[y * w..(y + 1) * w];
            out.copy_from_slice(&self.row_max[lo * w..(lo + 1) * w]);
            for yy in lo + 1..hi {
                let row = &self.row_max[yy * w..(yy + 1) * w];
                out.iter_mut().zip(row).for_each(|(o, v)| *o = o.max(*v));
            }
        }
        self.candidates.clear();
        let b = self.config.border;
        for y in b..h.saturating_sub(b) {
            for x in b..w.saturating_sub(b) {
                let i = y * w + x;
                let s = probs[i];
                if s >= self.config.threshold && s >= self.window_max[i] {
                    self.candidates.push((s, i as u32));
                }
            }
        }
        // Strongest first, ties broken by position so results are deterministic.
        let by_score = |a: &(f32, u32), b: &(f32, u32)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
        let k = self.config.max_keypoints;
        if self.candidates.len() > k && k > 0 {
            self.candidates.select_nth_unstable_by(k - 1, by_score);
            self.candidates.truncate(k);
        }
        self.candidates.truncate(k);
        self.candidates.sort_unstable_by(by_score);
        keypoints.clear();
        scores.clear();
        for &(s, i) in &self.candidates {
            let (x, y) = (i as usize % w, i as usize / w);
            let (dx, dy) = if self.config.subpixel {
                centroid_offset(probs, w, h, x, y)
            } else {
                (0.0, 0.0)
            };
            keypoints.push([x as f32 + dx, y as f32 + dy]);
            scores.push(s);
        }
        Ok(())
    }
}

/// Offset of the probability-weighted centroid of the 3x3 window around `(x, y)` from its
/// centre, in pixels (each component within ±1); zero where the window holds no mass.
fn centroid_offset(probs: &[f32], w: usize, h: usize, x: usize, y: usize) -> (f32, f32) {
    let (mut sum, mut sx, mut sy) = (0.0f32, 0.0f32, 0.0f32);
    for yy in y.saturating_sub(1)..(y + 2).min(h) {
        for xx in x.saturating_sub(1)..(x + 2).min(w) {
            let p = probs[yy * w + xx];
            sum += p;
            sx += p * (xx as f32 - x as f32);
            sy += p * (yy as f32 - y as f32);
        }
    }
    if sum > 0.0 {
        (sx / sum, sy / sum)
    } else {
        (0.0, 0.0)
    }
}

/// Softmax over the 65 channels of every 8×8 cell, dustbin dropped, depth-to-space.
fn cells_to_probabilities(raw: &[f32], cells_h: usize, cells_w: usize, probs: &mut [f32]) {
    let plane = cells_h * cells_w;
    let width = cells_w * CELL;
    let mut e = [0.0f32; 65];
    for cy in 0..cells_h {
        for cx in 0..cells_w {
            let cell = cy * cells_w + cx;
            let mut max = f32::NEG_INFINITY;
            for (c, v) in e.iter_mut().enumerate() {
                *v = raw[c * plane + cell];
                max = max.max(*v);
            }
            let mut total = 0.0f32;
            for v in &mut e {
                *v = (*v - max).exp();
                total += *v;
            }
            let inv = 1.0 / total;
            for dy in 0..CELL {
                let row = &mut probs[(cy * CELL + dy) * width + cx * CELL..][..CELL];
                for (dx, p) in row.iter_mut().enumerate() {
                    *p = e[dy * CELL + dx] * inv;
                }
            }
        }
    }
}

/// Bilinearly samples a `[dim, map_h, map_w]` descriptor map at model-pixel keypoints
/// (pixel centres aligned across the stride) and L2-normalises each descriptor.
/// Replaces the contents of `out` with `keypoints.len() × dim` values.
pub fn sample_descriptors(
    map: &[f32],
    dim: usize,
    map_h: usize,
    map_w: usize,
    stride: usize,
    keypoints: &[[f32; 2]],
    out: &mut Vec<f32>,
) {
    out.clear();
    let plane = map_h * map_w;
    let s = stride as f32;
    for kp in keypoints {
        let fx = ((kp[0] + 0.5) / s - 0.5).clamp(0.0, (map_w - 1) as f32);
        let fy = ((kp[1] + 0.5) / s - 0.5).clamp(0.0, (map_h - 1) as f32);
        let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(map_w - 1), (y0 + 1).min(map_h - 1));
        let (ax, ay) = (fx - x0 as f32, fy - y0 as f32);
        let w00 = (1.0 - ax) * (1.0 - ay);
        let w01 = ax * (1.0 - ay);
        let w10 = (1.0 - ax) * ay;
        let w11 = ax * ay;
        let (i00, i01, i10, i11) = (
            y0 * map_w + x0,
            y0 * map_w + x1,
            y1 * map_w + x0,
            y1 * map_w + x1,
        );
        let start = out.len();
        for c in 0..dim {
            let p = &map[c * plane..(c + 1) * plane];
            out.push(w00 * p[i00] + w01 * p[i01] + w10 * p[i10] + w11 * p[i11]);
        }
        let d = &mut out[start..];
        let norm = d.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm > 0.0 {
            d.iter_mut().for_each(|v| *v /= norm);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dense(h: usize, w: usize, peaks: &[(usize, usize, f32)]) -> Vec<f32> {
        let mut m = vec![0.0; h * w];
        for &(y, x, s) in peaks {
            m[y * w + x] = s;
        }
        m
    }

    #[test]
    fn nms_keeps_only_the_strongest_peak_within_the_radius() {
        let cfg = DetectorConfig {
            nms_radius: 4,
            max_keypoints: 10,
            threshold: 0.01,
            border: 0,
            subpixel: false,
            exposure_target: 0.0,
        };
        let mut d = KeypointDetector::new(KeypointLayout::Dense, 32, 32, cfg);
        let m = dense(32, 32, &[(10, 10, 0.9), (12, 13, 0.5), (10, 20, 0.7)]);
        let (mut k, mut s) = (Vec::new(), Vec::new());
        d.detect(&m, &mut k, &mut s).unwrap();
        assert_eq!(k, vec![[10.0, 10.0], [20.0, 10.0]]);
        assert_eq!(s, vec![0.9, 0.7]);
    }

    /// The keypoints of `detect` are those a window maximum written from its definition
    /// keeps, in the same order, at every radius, including windows wider than the image.
    #[test]
    fn nms_matches_the_window_maximum_from_its_definition() {
        let mut seed = 7u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 40) as f32 / (1u64 << 24) as f32
        };
        for (h, w) in [(1, 1), (3, 2), (9, 17), (24, 31)] {
            // Few distinct values, so that ties between neighbours occur.
            let m: Vec<f32> = (0..h * w).map(|_| (next() * 6.0).floor() / 6.0).collect();
            for r in 0..6 {
                let cfg = DetectorConfig {
                    nms_radius: r,
                    max_keypoints: h * w,
                    threshold: 0.1,
                    border: 0,
                    subpixel: false,
                    exposure_target: 0.0,
                };
                let mut want: Vec<(f32, usize)> = Vec::new();
                for y in 0..h {
                    for x in 0..w {
                        let mut max = f32::NEG_INFINITY;
                        for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                            for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                                max = max.max(m[yy * w + xx]);
                            }
                        }
                        let v = m[y * w + x];
                        if v >= cfg.threshold && v >= max {
                            want.push((v, y * w + x));
                        }
                    }
                }
                want.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
                let want: Vec<[f32; 2]> = want
                    .iter()
                    .map(|&(_, i)| [(i % w) as f32, (i / w) as f32])
                    .collect();
                let mut d = KeypointDetector::new(KeypointLayout::Dense, h, w, cfg);
                let (mut k, mut s) = (Vec::new(), Vec::new());
                d.detect(&m, &mut k, &mut s).unwrap();
                assert_eq!(k, want, "{w}x{h}, radius {r}");
            }
        }
    }

    #[test]
    fn top_k_keeps_the_strongest_in_descending_order() {
        let cfg = DetectorConfig {
            nms_radius: 1,
            max_keypoints: 3,
            threshold: 0.0,
            border: 0,
            subpixel: false,
            exposure_target: 0.0,
        };
        let mut d = KeypointDetector::new(KeypointLayout::Dense, 16, 16, cfg);
        let peaks: Vec<_> = (0..5)
            .map(|i| (3 * i, 3 * i, 0.1 * (i + 1) as f32))
            .collect();
        let (mut k, mut s) = (Vec::new(), Vec::new());
        d.detect(&dense(16, 16, &peaks), &mut k, &mut s).unwrap();
        assert_eq!(k.len(), 3);
        assert!(s.windows(2).all(|p| p[0] >= p[1]));
        assert_eq!(k[0], [12.0, 12.0]);
    }

    #[test]
    fn cell_logits_map_to_their_pixel_by_depth_to_space() {
        let (ch, cw) = (2, 3);
        let plane = ch * cw;
        let mut raw = vec![0.0; 65 * plane];
        // Cell (1, 2), channel 8*3+5 → pixel (y = 8+3, x = 16+5); make it dominant.
        raw[(8 * 3 + 5) * plane + (cw + 2)] = 20.0;
        let cfg = DetectorConfig {
            nms_radius: 4,
            max_keypoints: 5,
            threshold: 0.5,
            border: 0,
            subpixel: false,
            exposure_target: 0.0,
        };
        let mut d = KeypointDetector::new(
            KeypointLayout::Cells {
                cells_h: ch,
                cells_w: cw,
            },
            16,
            24,
            cfg,
        );
        let (mut k, mut s) = (Vec::new(), Vec::new());
        d.detect(&raw, &mut k, &mut s).unwrap();
        assert_eq!(k, vec![[21.0, 11.0]]);
        assert!(s[0] > 0.99);
    }

    #[test]
    fn dustbin_only_cells_yield_no_keypoints() {
        let plane = 4;
        let mut raw = vec![0.0; 65 * plane];
        raw[64 * plane..].fill(30.0);
        let mut d = KeypointDetector::new(
            KeypointLayout::Cells {
                cells_h: 2,
                cells_w: 2,
            },
            16,
            16,
            DetectorConfig {
                border: 0,
                subpixel: false,
                ..DetectorConfig::default()
            },
        );
        let (mut k, mut s) = (Vec::new(), Vec::new());
        d.detect(&raw, &mut k, &mut s).unwrap();
        assert!(k.is_empty());
    }

    #[test]
    fn border_keypoints_are_dropped() {
        let cfg = DetectorConfig {
            nms_radius: 1,
            max_keypoints: 10,
            threshold: 0.1,
            border: 4,
            subpixel: false,
            exposure_target: 0.0,
        };
        let mut d = KeypointDetector::new(KeypointLayout::Dense, 16, 16, cfg);
        let (mut k, mut s) = (Vec::new(), Vec::new());
        d.detect(&dense(16, 16, &[(1, 1, 0.9), (8, 8, 0.8)]), &mut k, &mut s)
            .unwrap();
        assert_eq!(k, vec![[8.0, 8.0]]);
    }

    #[test]
    fn subpixel_refinement_moves_a_keypoint_towards_the_mass_of_its_neighbours() {
        let cfg = DetectorConfig {
            nms_radius: 2,
            max_keypoints: 10,
            threshold: 0.01,
            border: 0,
            subpixel: true,
            exposure_target: 0.0,
        };
        let mut d = KeypointDetector::new(KeypointLayout::Dense, 16, 16, cfg);
        // Peak at (5, 7), a third of its mass again to the right and none elsewhere.
        let m = dense(16, 16, &[(7, 5, 0.6), (7, 6, 0.3)]);
        let (mut k, mut s) = (Vec::new(), Vec::new());
        d.detect(&m, &mut k, &mut s).unwrap();
        assert_eq!(k.len(), 1);
        assert!((k[0][0] - (5.0 + 0.3 / 0.9)).abs() < 1e-6, "{k:?}");
        assert_eq!(k[0][1], 7.0);
        // A symmetric neighbourhood leaves the integer position.
        let m = dense(16, 16, &[(7, 5, 0.6), (7, 4, 0.2), (7, 6, 0.2)]);
        d.detect(&m, &mut k, &mut s).unwrap();
        assert_eq!(k, vec![[5.0, 7.0]]);
    }

    #[test]
    fn sampling_interpolates_between_cells_and_normalises() {
        // 2-d descriptors on a 2×2 map with stride 8: left column (1,0), right column (0,1).
        let map = vec![1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0];
        let mut out = Vec::new();
        // Model x = 7.5 sits half-way between the centres of map columns 0 and 1.
        sample_descriptors(&map, 2, 2, 2, 8, &[[7.5, 4.0], [3.5, 3.5]], &mut out);
        let h = std::f32::consts::FRAC_1_SQRT_2;
        assert!(
            (out[0] - h).abs() < 1e-6 && (out[1] - h).abs() < 1e-6,
            "{out:?}"
        );
        assert!((out[2] - 1.0).abs() < 1e-6 && out[3].abs() < 1e-6);
    }
}
