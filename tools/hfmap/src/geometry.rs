//! What the geometric stages know about a reference image: its calibrated camera, its known
//! pose and which scene (world frame) it belongs to.

use hfloc_core::camera::Camera;
use hfloc_core::pose::Pose;
use nalgebra::{Point2, Vector3};

/// A posed, calibrated reference image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub camera: Camera,
    /// World-to-camera pose.
    pub pose: Pose,
    /// Scene index. Scenes of a joint map have unrelated world frames, so images of
    /// different scenes are never paired or matched.
    pub scene: u32,
}

impl View {
    /// Mean focal length in pixels, for turning pixel thresholds into normalised ones.
    pub fn focal(&self) -> f64 {
        self.camera.mean_focal()
    }
}

/// Unit bearings (camera frame) of keypoints given in pixels, COLMAP's convention. Lens
/// distortion is undone here, once per keypoint, so every later stage works on rays.
pub fn bearings(camera: &Camera, keypoints: &[[f32; 2]]) -> Vec<Vector3<f64>> {
    keypoints
        .iter()
        .map(|kp| camera.pixel_to_bearing(&Point2::new(f64::from(kp[0]), f64::from(kp[1]))))
        .collect()
}
