//! The query conditions of `hfmap eval`, by name, and the one place that applies them (the
//! `hfmap degrade` subcommand calls it too, so a baseline in another language sees the very
//! same pixels).

use super::dark::{DarkParams, degrade_dark};
use super::night::{NightParams, degrade_night};

/// Lighting condition of the queries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum Condition {
    /// The images as recorded.
    Day,
    /// A darker tone curve with mild constant noise and blur.
    Night,
    /// A short exposure on a real sensor: shot and read noise, blur, JPEG.
    Dark,
}

impl Condition {
    pub fn name(self) -> &'static str {
        match self {
            Self::Day => "day",
            Self::Night => "night",
            Self::Dark => "dark",
        }
    }
}

/// The parameters of every degraded condition.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Degradations {
    pub night: NightParams,
    pub dark: DarkParams,
}

impl Degradations {
    /// Why the parameters are unusable, naming the condition, if they are.
    pub fn invalid(&self) -> Option<(&'static str, String, &'static str)> {
        let n = &self.night;
        if !(n.gamma > 0.0 && n.noise_sigma >= 0.0 && n.blur_sigma >= 0.0) {
            return Some((
                "night parameters",
                format!(
                    "gamma {}, noise {}, blur {}",
                    n.gamma, n.noise_sigma, n.blur_sigma
                ),
                "gamma must be positive and the sigmas non-negative",
            ));
        }
        let d = &self.dark;
        d.invalid()
            .map(|why| ("dark parameters", format!("{d:?}"), why))
    }

    /// The 8-bit grayscale `pixels` (`width × height`) of the query `name` as seen under
    /// `condition`; the name seeds the noise.
    pub fn apply(
        &self,
        condition: Condition,
        pixels: &[u8],
        width: usize,
        height: usize,
        name: &str,
    ) -> Result<Vec<u8>, image::ImageError> {
        Ok(match condition {
            Condition::Day => pixels.to_vec(),
            Condition::Night => degrade_night(pixels, width, height, name, &self.night),
            Condition::Dark => degrade_dark(pixels, width, height, name, &self.dark)?,
        })
    }
}
