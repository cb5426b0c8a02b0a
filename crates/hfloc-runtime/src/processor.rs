//! The localizer as the camera loop's frame processor.

use hfloc_camera::{FrameContext, FrameOutcome, FrameProcessor, GrayFrame, PoseStatus};
use hfloc_core::camera::Camera;

use crate::localizer::{LocalizeStatus, Localizer};

/// Localizes each frame the loop hands over; the loop's temporal prior switches the
/// localizer's own (its place is tried first, retrieval skipped) on and off, and the frame's
/// deadline stops the localizer from trying further places once it has passed.
#[derive(Debug)]
pub struct LocalizingProcessor<'m> {
    localizer: Localizer<'m>,
    camera: Camera,
    errors: u64,
    deadline_hits: u64,
}

impl<'m> LocalizingProcessor<'m> {
    /// `camera` must have the loop's frame size.
    pub fn new(localizer: Localizer<'m>, camera: Camera) -> Self {
        Self {
            localizer,
            camera,
            errors: 0,
            deadline_hits: 0,
        }
    }

    /// Frames whose localization failed with an error (logged), not just without a pose.
    pub fn errors(&self) -> u64 {
        self.errors
    }

    /// Frames whose deadline passed with places left untried.
    pub fn deadline_hits(&self) -> u64 {
        self.deadline_hits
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
        let result = self.localizer.localize_within(
            frame.pixels(),
            frame.width() as usize,
            frame.height() as usize,
            frame.stride(),
            &self.camera,
            Some(context.deadline),
        );
        match result {
            Ok(r) => {
                self.deadline_hits += u64::from(r.deadline_hit);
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
                    used_prior: r.used_temporal_prior,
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
