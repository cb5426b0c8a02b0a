//! The `dark` condition: what a camera without a long exposure records at night.
//!
//! `night` only darkens the tone curve and adds a little noise of constant size; a real sensor
//! at night collects few photons, so its noise is dominated by photon shot noise (Poisson,
//! variance equal to the signal in electrons) on top of the read noise of the electronics, and
//! the camera then compresses the result to JPEG. Each query is degraded the same way on every
//! run: the noise generator is seeded from [`DarkParams::seed`] and the query's name.
//!
//! Per pixel: the 8-bit value v in [0, 1] is linearised (`v^gamma`), blurred (a separable
//! Gaussian, in linear light as the optics blur), scaled by the exposure, converted to
//! electrons (`full_well_e` at linear 1 of the unscaled exposure), given shot noise
//! (Gaussian with variance equal to the electrons: the Poisson law's large-count limit) and
//! read noise (Gaussian, `read_noise_e`), converted back, encoded with the display gamma
//! (`v^(1/gamma)`), rounded and clamped to 8 bits, then JPEG-encoded and decoded.

use hfloc_core::rng::Rng;
use image::codecs::jpeg::JpegEncoder;

use super::night::{blur, name_hash, standard_normal};

/// Parameters of the degradation (recorded in the report).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DarkParams {
    /// Display gamma the images are encoded with (linearised with it, re-encoded after).
    pub gamma: f64,
    /// Factor on the linear signal: the shorter exposure (0.06: about 4 stops darker).
    pub exposure: f64,
    /// Electrons a pixel collects at linear 1 before the exposure factor.
    pub full_well_e: f64,
    /// Standard deviation of the read noise, electrons.
    pub read_noise_e: f64,
    /// Standard deviation of the Gaussian blur, pixels (0: none).
    pub blur_sigma: f64,
    /// JPEG quality of the camera's encoder, 1–100 (`None`: the 8-bit frame as it is).
    pub jpeg_quality: Option<u8>,
    pub seed: u64,
}

impl Default for DarkParams {
    fn default() -> Self {
        Self {
            gamma: 2.2,
            exposure: 0.06,
            full_well_e: 6000.0,
            read_noise_e: 3.0,
            blur_sigma: 0.7,
            jpeg_quality: Some(85),
            seed: 0x6461_726b,
        }
    }
}

impl DarkParams {
    /// Why these parameters cannot describe a sensor, if they cannot.
    pub fn invalid(&self) -> Option<&'static str> {
        let positive = |v: f64| v > 0.0 && v.is_finite();
        if !(positive(self.gamma) && positive(self.exposure) && positive(self.full_well_e)) {
            Some("gamma, exposure and full well must be positive")
        } else if !(self.read_noise_e >= 0.0 && self.blur_sigma >= 0.0) {
            Some("read noise and blur must be non-negative")
        } else if self.jpeg_quality.is_some_and(|q| !(1..=100).contains(&q)) {
            Some("JPEG quality must be 1 to 100")
        } else {
            None
        }
    }
}

/// The dark version of an 8-bit grayscale image (`width × height`, tightly packed), named
/// `name` for the noise seed. Fails only if the JPEG codec does.
pub fn degrade_dark(
    pixels: &[u8],
    width: usize,
    height: usize,
    name: &str,
    params: &DarkParams,
) -> Result<Vec<u8>, image::ImageError> {
    let n = (width * height).min(pixels.len());
    let mut linear: Vec<f64> = pixels[..n]
        .iter()
        .map(|&p| (f64::from(p) / 255.0).powf(params.gamma))
        .collect();
    blur(&mut linear, width, height, params.blur_sigma);
    let electrons_per_unit = params.exposure * params.full_well_e;
    let mut rng = Rng::new(params.seed ^ name_hash(name));
    let frame: Vec<u8> = linear
        .into_iter()
        .map(|v| {
            let signal = v * electrons_per_unit;
            let shot = signal.max(0.0).sqrt() * standard_normal(&mut rng);
            let read = params.read_noise_e * standard_normal(&mut rng);
            let recorded = ((signal + shot + read) / params.full_well_e).clamp(0.0, 1.0);
            (255.0 * recorded.powf(1.0 / params.gamma))
                .round()
                .clamp(0.0, 255.0) as u8
        })
        .collect();
    let Some(quality) = params.jpeg_quality else {
        return Ok(frame);
    };
    if frame.len() != width * height || frame.is_empty() {
        return Ok(frame);
    }
    let mut jpeg = Vec::new();
    let size = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
    JpegEncoder::new_with_quality(&mut jpeg, quality).encode(
        &frame,
        size(width),
        size(height),
        image::ExtendedColorType::L8,
    )?;
    Ok(
        image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg)?
            .into_luma8()
            .into_raw(),
    )
}
