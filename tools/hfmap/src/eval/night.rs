//! The `night` condition: a reproducible low-light degradation of the query images.
//!
//! Real night queries are darker (the sensor's response to a dim scene, after the camera's
//! tone curve, compresses the shadows), noisier and slightly blurred (longer exposures, wide
//! apertures). Each query is degraded the same way on every run: the noise generator is seeded
//! from [`NightParams::seed`] and the query's name, so the order of evaluation does not matter.
//!
//! Per pixel, on intensities in [0, 1]: `v ← v^gamma`, then a separable Gaussian blur, then
//! additive Gaussian noise, then rounding and clamping to 8 bits.

use hfloc_core::rng::Rng;

/// Parameters of the degradation (recorded in the report).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NightParams {
    /// Darkening exponent on normalised intensities (> 1 darkens).
    pub gamma: f64,
    /// Standard deviation of the additive sensor noise, in 8-bit levels (4 = 4/255).
    pub noise_sigma: f64,
    /// Standard deviation of the Gaussian blur, pixels (0: none).
    pub blur_sigma: f64,
    pub seed: u64,
}

impl Default for NightParams {
    fn default() -> Self {
        Self {
            gamma: 2.5,
            noise_sigma: 4.0,
            blur_sigma: 1.0,
            seed: 0x006e_6967_6874,
        }
    }
}

/// FNV-1a of the query name: a stable per-image seed component.
pub(super) fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// A standard normal sample (Box-Muller; the second value is discarded for simplicity).
pub(super) fn standard_normal(rng: &mut Rng) -> f64 {
    let u1 = 1.0 - rng.next_f64(); // (0, 1]: ln is finite
    let u2 = rng.next_f64();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Normalised Gaussian taps of radius `ceil(3σ)`.
fn gaussian_kernel(sigma: f64) -> Vec<f64> {
    let radius = (3.0 * sigma).ceil() as i64;
    let taps: Vec<f64> = (-radius..=radius)
        .map(|x| (-(x * x) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f64 = taps.iter().sum();
    taps.into_iter().map(|t| t / sum).collect()
}

/// One separable pass along rows (`step = 1`) or columns (`step = width`), edges clamped.
fn convolve(
    src: &[f64],
    dst: &mut [f64],
    width: usize,
    height: usize,
    kernel: &[f64],
    along_rows: bool,
) {
    let radius = (kernel.len() / 2) as i64;
    for y in 0..height {
        for x in 0..width {
            let mut acc = 0.0;
            for (k, tap) in kernel.iter().enumerate() {
                let offset = k as i64 - radius;
                let (sx, sy) = if along_rows {
                    ((x as i64 + offset).clamp(0, width as i64 - 1) as usize, y)
                } else {
                    (x, (y as i64 + offset).clamp(0, height as i64 - 1) as usize)
                };
                acc += tap * src[sy * width + sx];
            }
            dst[y * width + x] = acc;
        }
    }
}

/// Separable Gaussian blur of σ = `sigma` pixels in place, edges clamped; none for `sigma` 0
/// or values that do not fill `width × height`.
pub(super) fn blur(values: &mut [f64], width: usize, height: usize, sigma: f64) {
    let n = width * height;
    if sigma > 0.0 && values.len() == n && n > 0 {
        let kernel = gaussian_kernel(sigma);
        let mut tmp = vec![0.0; n];
        convolve(values, &mut tmp, width, height, &kernel, true);
        convolve(&tmp, values, width, height, &kernel, false);
    }
}

/// The night version of an 8-bit grayscale image (`width × height`, tightly packed), named
/// `name` for the noise seed.
pub fn degrade_night(
    pixels: &[u8],
    width: usize,
    height: usize,
    name: &str,
    params: &NightParams,
) -> Vec<u8> {
    let n = (width * height).min(pixels.len());
    let mut values: Vec<f64> = pixels[..n]
        .iter()
        .map(|&p| (f64::from(p) / 255.0).powf(params.gamma))
        .collect();
    blur(&mut values, width, height, params.blur_sigma);
    let mut rng = Rng::new(params.seed ^ name_hash(name));
    values
        .into_iter()
        .map(|v| {
            let noisy = v * 255.0 + params.noise_sigma * standard_normal(&mut rng);
            noisy.round().clamp(0.0, 255.0) as u8
        })
        .collect()
}
