//! Rigid camera poses in COLMAP's world-to-camera convention.
//!
//! A [`Pose`] maps world points into the camera frame: `x_cam = R * x_world + t`, exactly
//! like the `QW QX QY QZ TX TY TZ` columns of COLMAP's `images.txt`. The camera centre in
//! world coordinates is therefore `-R^T t`, not `t`.

use nalgebra::{Point3, Quaternion, Rotation3, UnitQuaternion, Vector3};
use thiserror::Error;

/// Why a pose could not be built from raw numbers.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PoseError {
    #[error("pose quaternion [{0}, {1}, {2}, {3}] (qw, qx, qy, qz) is not finite")]
    NonFiniteQuaternion(f64, f64, f64, f64),
    #[error(
        "pose quaternion [{0}, {1}, {2}, {3}] (qw, qx, qy, qz) has near-zero norm and defines no rotation"
    )]
    ZeroQuaternion(f64, f64, f64, f64),
    #[error("pose translation [{0}, {1}, {2}] is not finite")]
    NonFiniteTranslation(f64, f64, f64),
}

/// World-to-camera rigid transform: `x_cam = rotation * x_world + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

impl Default for Pose {
    fn default() -> Self {
        Self::identity()
    }
}

impl Pose {
    /// Builds a pose from a rotation and translation (world-to-camera).
    pub fn new(rotation: UnitQuaternion<f64>, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// The identity transform (camera at the world origin, looking along +z).
    pub fn identity() -> Self {
        Self {
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// Builds a pose from the camera orientation and its centre in world coordinates
    /// (`t = -R c`), which is how synthetic scenes and trajectories are usually described.
    pub fn from_rotation_and_center(rotation: UnitQuaternion<f64>, center: &Point3<f64>) -> Self {
        Self {
            rotation,
            translation: -(rotation * center.coords),
        }
    }

    /// Builds a pose from COLMAP's `images.txt` columns: quaternion `[qw, qx, qy, qz]` and
    /// translation `[tx, ty, tz]`. The quaternion is normalised (COLMAP writes it with
    /// limited precision).
    pub fn from_colmap(q: [f64; 4], t: [f64; 3]) -> Result<Pose, PoseError> {
        let [qw, qx, qy, qz] = q;
        if q.iter().any(|v| !v.is_finite()) {
            return Err(PoseError::NonFiniteQuaternion(qw, qx, qy, qz));
        }
        if t.iter().any(|v| !v.is_finite()) {
            return Err(PoseError::NonFiniteTranslation(t[0], t[1], t[2]));
        }
        let quaternion = Quaternion::new(qw, qx, qy, qz);
        if quaternion.norm() < 1e-12 {
            return Err(PoseError::ZeroQuaternion(qw, qx, qy, qz));
        }
        Ok(Pose {
            rotation: UnitQuaternion::from_quaternion(quaternion),
            translation: Vector3::new(t[0], t[1], t[2]),
        })
    }

    /// COLMAP's `([qw, qx, qy, qz], [tx, ty, tz])`, with `qw >= 0` (the quaternion's sign
    /// is arbitrary; COLMAP does not normalise it, but a canonical sign makes files diffable).
    pub fn to_colmap(&self) -> ([f64; 4], [f64; 3]) {
        let q = self.rotation.quaternion();
        let sign = if q.w < 0.0 { -1.0 } else { 1.0 };
        (
            [sign * q.w, sign * q.i, sign * q.j, sign * q.k],
            [self.translation.x, self.translation.y, self.translation.z],
        )
    }

    /// Rotation as a 3x3 rotation matrix.
    pub fn rotation_matrix(&self) -> Rotation3<f64> {
        self.rotation.to_rotation_matrix()
    }

    /// Camera centre in world coordinates, `-R^T t`.
    pub fn center(&self) -> Point3<f64> {
        Point3::from(-(self.rotation.inverse_transform_vector(&self.translation)))
    }

    /// Viewing direction (camera +z axis) in world coordinates.
    pub fn viewing_direction(&self) -> Vector3<f64> {
        self.rotation.inverse_transform_vector(&Vector3::z())
    }

    /// Maps a world point into the camera frame.
    pub fn transform(&self, p_world: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.rotation * p_world.coords + self.translation)
    }

    /// Same as [`Pose::transform`] on a plain vector (the point's coordinates).
    pub fn transform_vector(&self, p_world: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p_world + self.translation
    }

    /// The inverse transform (camera-to-world expressed with the same conventions).
    pub fn inverse(&self) -> Pose {
        let rotation = self.rotation.inverse();
        Pose {
            rotation,
            translation: -(rotation * self.translation),
        }
    }

    /// `self ∘ other`: first apply `other`, then `self`.
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose {
            rotation: self.rotation * other.rotation,
            translation: self.rotation * other.translation + self.translation,
        }
    }

    /// Distance between the camera centres of `self` and `gt` (world units); the position
    /// error the HF-Net paper reports.
    pub fn position_error(&self, gt: &Pose) -> f64 {
        (self.center() - gt.center()).norm()
    }

    /// Angle in degrees of the rotation taking `gt`'s orientation to `self`'s, in [0, 180].
    pub fn rotation_error_deg(&self, gt: &Pose) -> f64 {
        let delta = self.rotation * gt.rotation.inverse();
        let q = delta.quaternion();
        // atan2 form stays accurate for tiny angles, where acos(w) loses half the digits.
        let angle = 2.0 * q.imag().norm().atan2(q.w.abs());
        angle.to_degrees()
    }

    /// Whether every component is finite (guards against NaN from degenerate solvers).
    pub fn is_finite(&self) -> bool {
        let q = self.rotation.quaternion();
        q.coords.iter().all(|v| v.is_finite()) && self.translation.iter().all(|v| v.is_finite())
    }
}

impl core::ops::Mul for Pose {
    type Output = Pose;

    /// `a * b` = `a.compose(&b)`.
    fn mul(self, rhs: Pose) -> Pose {
        self.compose(&rhs)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use core::f64::consts::FRAC_PI_2;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn colmap_round_trip_preserves_the_pose() {
        let pose = Pose::from_colmap([0.9, 0.1, -0.3, 0.2], [1.0, -2.0, 3.5]).unwrap();
        let (q, t) = pose.to_colmap();
        let again = Pose::from_colmap(q, t).unwrap();
        assert!(again.rotation_error_deg(&pose) < 1e-9);
        assert_eq!(t, [1.0, -2.0, 3.5]);
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(close(norm, 1.0, 1e-12));
    }

    #[test]
    fn to_colmap_returns_canonical_positive_qw() {
        let pose = Pose::from_colmap([-0.5, 0.5, 0.5, 0.5], [0.0, 0.0, 0.0]).unwrap();
        let (q, _) = pose.to_colmap();
        assert!(q[0] > 0.0);
        assert!(close(q[1], -0.5, 1e-12));
    }

    #[test]
    fn bad_colmap_numbers_are_rejected() {
        assert!(matches!(
            Pose::from_colmap([0.0; 4], [0.0; 3]),
            Err(PoseError::ZeroQuaternion(..))
        ));
        assert!(matches!(
            Pose::from_colmap([f64::NAN, 0.0, 0.0, 1.0], [0.0; 3]),
            Err(PoseError::NonFiniteQuaternion(..))
        ));
        assert!(matches!(
            Pose::from_colmap([1.0, 0.0, 0.0, 0.0], [0.0, f64::INFINITY, 0.0]),
            Err(PoseError::NonFiniteTranslation(..))
        ));
    }

    #[test]
    fn center_is_minus_rotation_transpose_times_translation() {
        // Camera rotated 90 degrees about world y, placed at world (1, 2, 3).
        let rotation = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2);
        let center = Point3::new(1.0, 2.0, 3.0);
        let pose = Pose::from_rotation_and_center(rotation, &center);
        assert!((pose.center() - center).norm() < 1e-12);
        // The centre maps to the camera origin.
        assert!(pose.transform(&center).coords.norm() < 1e-12);
    }

    #[test]
    fn transform_applies_rotation_then_translation() {
        let rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2);
        let pose = Pose::new(rotation, Vector3::new(0.0, 0.0, 5.0));
        let p = pose.transform(&Point3::new(1.0, 0.0, 0.0));
        assert!((p - Point3::new(0.0, 1.0, 5.0)).norm() < 1e-12);
    }

    #[test]
    fn inverse_and_compose_give_identity() {
        let pose = Pose::from_colmap([0.7, 0.2, 0.3, -0.1], [0.5, 1.5, -2.0]).unwrap();
        let id = pose.compose(&pose.inverse());
        assert!(id.rotation_error_deg(&Pose::identity()) < 1e-9);
        assert!(id.translation.norm() < 1e-12);
        let p = Point3::new(3.0, -1.0, 2.0);
        let back = pose.inverse().transform(&pose.transform(&p));
        assert!((back - p).norm() < 1e-12);
        assert!(((pose * pose.inverse()).translation).norm() < 1e-12);
        // The inverse's translation is the camera centre.
        assert!((pose.inverse().translation - pose.center().coords).norm() < 1e-12);
    }

    #[test]
    fn position_error_is_distance_between_centres_not_translations() {
        let rotation = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.7);
        let gt = Pose::from_rotation_and_center(rotation, &Point3::new(1.0, 1.0, 1.0));
        // Same centre, different orientation: translations differ but position error is 0.
        let turned =
            Pose::from_rotation_and_center(UnitQuaternion::identity(), &Point3::new(1.0, 1.0, 1.0));
        assert!(turned.position_error(&gt) < 1e-12);
        assert!((turned.translation - gt.translation).norm() > 0.1);
        // Centre moved by (0.3, 0.4, 0): error 0.5.
        let moved = Pose::from_rotation_and_center(rotation, &Point3::new(1.3, 1.4, 1.0));
        assert!(close(moved.position_error(&gt), 0.5, 1e-12));
    }

    #[test]
    fn rotation_error_reports_the_offset_angle() {
        let gt = Pose::from_colmap([0.8, -0.2, 0.4, 0.1], [1.0, 2.0, 3.0]).unwrap();
        for &deg in &[0.001_f64, 0.5, 10.0, 90.0, 179.0] {
            let offset = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), deg.to_radians());
            let estimate = Pose::new(offset * gt.rotation, gt.translation);
            assert!(close(estimate.rotation_error_deg(&gt), deg, 1e-9), "{deg}");
            // Symmetric, and independent of the quaternion's sign.
            assert!(close(gt.rotation_error_deg(&estimate), deg, 1e-9));
            let flipped = Pose::new(
                UnitQuaternion::new_unchecked(-estimate.rotation.into_inner()),
                gt.translation,
            );
            assert!(close(flipped.rotation_error_deg(&gt), deg, 1e-9));
        }
        assert!(gt.rotation_error_deg(&gt) < 1e-12);
    }

    #[test]
    fn viewing_direction_is_camera_z_in_world() {
        let rotation = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2);
        let pose = Pose::from_rotation_and_center(rotation, &Point3::origin());
        // R^T z for a +90 deg rotation about y is -x.
        assert!((pose.viewing_direction() - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-12);
    }
}
