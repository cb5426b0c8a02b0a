//! The localizer as the camera loop's frame processor.

use hfloc_camera::{FrameContext, FrameOutcome, FrameProcessor, GrayFrame, PoseStatus};
use hfloc_core::camera::Camera;

use crate::localizer::{LocalizeStatus, Localizer};

/// Localizes each frame the loop hands over; the loop's temporal prior switches the
/// localizer's own (its place is tried first, retrieval skipped) on and off.
#[derive(Debug)]
pub struct LocalizingProcessor<'m> {
    localizer: Localizer<'m>,
    camera: Camera,
    errors: u64,
}

impl<'m> LocalizingProcessor<'m> {
    /// `camera` must have the loop's frame size.
    pub fn new(localizer: Localizer<'m>, camera: Camera) -> Self {
        Self {
            localizer,
            camera,
            errors: 0,
        }
    }

    /// Frames whose localization failed with an error (logged), not just without a pose.
    pub fn errors(&self) -> u64 {
        self.errors
    }

    pub fn localizer(&self) -> &Localizer<'m> {
        &self.localizer
    }
}

impl FrameProcessor for LocalizingProcessor<'_> {
    fn process(&mut self, frame: &GrayFrame, context: &FrameContext) -> FrameOutcome {
        if context.prior.is_none() {
            self.localizer.reset_temporal_prior();
        }
        let result = self.localizer.localize(
            frame.pixels(),
            frame.width() as usize,
            frame.height() as usize,
            frame.stride(),
            &self.camera,
        );
        match result {
            Ok(r) => {
                let (qvec, tvec) = r.pose.to_colmap();
                let status = match r.status {
                    LocalizeStatus::Localized => PoseStatus::Localized,
                    LocalizeStatus::CoarseOnly => PoseStatus::CoarseOnly,
                    LocalizeStatus::Failed => return FrameOutcome::failed(),
                };
                FrameOutcome {
                    status,
                    qvec,
                    tvec,
                    inliers: r.inliers as u32,
                    place: r.place as u32,
                    used_prior: r.used_temporal_prior && status == PoseStatus::Localized,
                }
            }
            Err(error) => {
                // Rare by construction (inference failures); logging allocates, which is fine here.
                self.errors += 1;
                log::warn!("frame {}: {error}", frame.sequence());
                FrameOutcome::failed()
            }
        }
    }
}
