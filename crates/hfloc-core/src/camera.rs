//! COLMAP camera models: projection, unprojection to bearings, rescaling.
//!
//! Conventions follow COLMAP exactly so that maps built by COLMAP and queries calibrated
//! with it agree to the last bit of the formula:
//! - parameters are listed in COLMAP's order (see [`CameraModelKind::param_names`]);
//! - distortion is applied to normalised coordinates `(x/z, y/z)` before the focal lengths
//!   and principal point;
//! - pixel coordinates have their origin at the upper-left corner of the upper-left pixel,
//!   so the centre of that pixel is `(0.5, 0.5)`. Keypoints given as integer pixel indices
//!   must have 0.5 added before use.

use nalgebra::{Matrix2, Matrix2x3, Matrix3, Point2, Vector2, Vector3};
use thiserror::Error;

/// Newton iterations used to invert lens distortion. Convergence is quadratic, so this is
/// far more than needed for realistic distortion; the bound keeps the cost fixed.
const UNDISTORT_MAX_ITERATIONS: usize = 20;
/// Squared step size (normalised units) below which the Newton solve stops early.
const UNDISTORT_STEP_TOLERANCE_SQ: f64 = 1e-28;
/// Depth below which a point counts as behind the camera (COLMAP uses the same epsilon).
const MIN_DEPTH: f64 = f64::EPSILON;

/// Why a camera could not be built.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CameraError {
    #[error(
        "unknown camera model '{name}' (supported: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV)"
    )]
    UnknownModel { name: String },
    #[error("unknown COLMAP camera model id {id} (supported: 0..=4)")]
    UnknownModelId { id: i64 },
    #[error("camera model {model} takes {expected} parameters ({names}), got {got}")]
    WrongParamCount {
        model: &'static str,
        expected: usize,
        got: usize,
        names: &'static str,
    },
    #[error("camera model {model}: parameter {name} is not finite ({value})")]
    NonFiniteParam {
        model: &'static str,
        name: &'static str,
        value: f64,
    },
    #[error("camera model {model}: focal length {name} must be positive, got {value}")]
    NonPositiveFocal {
        model: &'static str,
        name: &'static str,
        value: f64,
    },
    #[error("camera image size must be non-zero, got {width}x{height}")]
    ZeroSize { width: u32, height: u32 },
    #[error("camera scale factors must be finite and positive, got sx={sx}, sy={sy}")]
    InvalidScale { sx: f64, sy: f64 },
}

/// The supported COLMAP models, without parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CameraModelKind {
    SimplePinhole,
    Pinhole,
    SimpleRadial,
    Radial,
    OpenCv,
}

impl CameraModelKind {
    /// All supported kinds, in COLMAP model-id order.
    pub const ALL: [CameraModelKind; 5] = [
        CameraModelKind::SimplePinhole,
        CameraModelKind::Pinhole,
        CameraModelKind::SimpleRadial,
        CameraModelKind::Radial,
        CameraModelKind::OpenCv,
    ];

    /// Parses a COLMAP model name such as `"PINHOLE"`.
    pub fn from_name(name: &str) -> Result<Self, CameraError> {
        match name {
            "SIMPLE_PINHOLE" => Ok(Self::SimplePinhole),
            "PINHOLE" => Ok(Self::Pinhole),
            "SIMPLE_RADIAL" => Ok(Self::SimpleRadial),
            "RADIAL" => Ok(Self::Radial),
            "OPENCV" => Ok(Self::OpenCv),
            other => Err(CameraError::UnknownModel {
                name: other.to_owned(),
            }),
        }
    }

    /// Maps a COLMAP binary model id (as in `cameras.bin`) to a kind.
    pub fn from_colmap_id(id: i64) -> Result<Self, CameraError> {
        match id {
            0 => Ok(Self::SimplePinhole),
            1 => Ok(Self::Pinhole),
            2 => Ok(Self::SimpleRadial),
            3 => Ok(Self::Radial),
            4 => Ok(Self::OpenCv),
            other => Err(CameraError::UnknownModelId { id: other }),
        }
    }

    /// COLMAP model name.
    pub fn name(self) -> &'static str {
        match self {
            Self::SimplePinhole => "SIMPLE_PINHOLE",
            Self::Pinhole => "PINHOLE",
            Self::SimpleRadial => "SIMPLE_RADIAL",
            Self::Radial => "RADIAL",
            Self::OpenCv => "OPENCV",
        }
    }

    /// COLMAP binary model id.
    pub fn colmap_id(self) -> i64 {
        match self {
            Self::SimplePinhole => 0,
            Self::Pinhole => 1,
            Self::SimpleRadial => 2,
            Self::Radial => 3,
            Self::OpenCv => 4,
        }
    }

    /// Parameter names in COLMAP order, comma separated (for error messages and docs).
    pub fn param_names(self) -> &'static str {
        match self {
            Self::SimplePinhole => "f, cx, cy",
            Self::Pinhole => "fx, fy, cx, cy",
            Self::SimpleRadial => "f, cx, cy, k",
            Self::Radial => "f, cx, cy, k1, k2",
            Self::OpenCv => "fx, fy, cx, cy, k1, k2, p1, p2",
        }
    }

    /// Number of parameters COLMAP stores for this model.
    pub fn num_params(self) -> usize {
        match self {
            Self::SimplePinhole => 3,
            Self::Pinhole => 4,
            Self::SimpleRadial => 4,
            Self::Radial => 5,
            Self::OpenCv => 8,
        }
    }
}

/// A camera model with its parameters, field names as in COLMAP.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CameraModel {
    SimplePinhole {
        f: f64,
        cx: f64,
        cy: f64,
    },
    Pinhole {
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
    },
    SimpleRadial {
        f: f64,
        cx: f64,
        cy: f64,
        k: f64,
    },
    Radial {
        f: f64,
        cx: f64,
        cy: f64,
        k1: f64,
        k2: f64,
    },
    OpenCv {
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        k1: f64,
        k2: f64,
        p1: f64,
        p2: f64,
    },
}

/// Every supported model is a special case of OPENCV, so one code path evaluates them all;
/// the zero coefficients make the results identical to COLMAP's per-model formulas.
#[derive(Debug, Clone, Copy)]
struct Intrinsics {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    k1: f64,
    k2: f64,
    p1: f64,
    p2: f64,
}

impl Intrinsics {
    fn has_distortion(&self) -> bool {
        self.k1 != 0.0 || self.k2 != 0.0 || self.p1 != 0.0 || self.p2 != 0.0
    }

    /// Distorted normalised coordinates and their Jacobian with respect to `(u, v)`.
    fn distort(&self, u: f64, v: f64) -> (Vector2<f64>, Matrix2<f64>) {
        let (k1, k2, p1, p2) = (self.k1, self.k2, self.p1, self.p2);
        let u2 = u * u;
        let v2 = v * v;
        let uv = u * v;
        let r2 = u2 + v2;
        let radial = k1 * r2 + k2 * r2 * r2;
        // d(radial)/d(r2); d(r2)/du = 2u.
        let radial_slope = k1 + 2.0 * k2 * r2;
        let ud = u + u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2);
        let vd = v + v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2);
        let dud_du = 1.0 + radial + 2.0 * u2 * radial_slope + 2.0 * p1 * v + 6.0 * p2 * u;
        let dud_dv = 2.0 * uv * radial_slope + 2.0 * p1 * u + 2.0 * p2 * v;
        let dvd_du = 2.0 * uv * radial_slope + 2.0 * p2 * v + 2.0 * p1 * u;
        let dvd_dv = 1.0 + radial + 2.0 * v2 * radial_slope + 2.0 * p2 * u + 6.0 * p1 * v;
        (
            Vector2::new(ud, vd),
            Matrix2::new(dud_du, dud_dv, dvd_du, dvd_dv),
        )
    }

    /// Inverts [`Self::distort`] by Newton's method started at the distorted point.
    fn undistort(&self, ud: f64, vd: f64) -> Vector2<f64> {
        let target = Vector2::new(ud, vd);
        if !self.has_distortion() {
            return target;
        }
        let mut x = target;
        for _ in 0..UNDISTORT_MAX_ITERATIONS {
            let (value, jacobian) = self.distort(x.x, x.y);
            let Some(inverse) = jacobian.try_inverse() else {
                break;
            };
            let step = inverse * (value - target);
            if !step.x.is_finite() || !step.y.is_finite() {
                break;
            }
            x -= step;
            if step.norm_squared() < UNDISTORT_STEP_TOLERANCE_SQ {
                break;
            }
        }
        x
    }
}

/// A calibrated camera: image size plus a COLMAP model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub model: CameraModel,
}

fn check_finite(kind: CameraModelKind, params: &[f64]) -> Result<(), CameraError> {
    for (value, name) in params.iter().zip(kind.param_names().split(", ")) {
        if !value.is_finite() {
            return Err(CameraError::NonFiniteParam {
                model: kind.name(),
                name,
                value: *value,
            });
        }
    }
    Ok(())
}

fn check_focal(kind: CameraModelKind, name: &'static str, value: f64) -> Result<(), CameraError> {
    if value > 0.0 {
        Ok(())
    } else {
        Err(CameraError::NonPositiveFocal {
            model: kind.name(),
            name,
            value,
        })
    }
}

impl Camera {
    /// Builds a camera from a COLMAP model name and its parameter list (in COLMAP order).
    pub fn from_colmap(
        model_name: &str,
        width: u32,
        height: u32,
        params: &[f64],
    ) -> Result<Camera, CameraError> {
        Self::from_kind(
            CameraModelKind::from_name(model_name)?,
            width,
            height,
            params,
        )
    }

    /// Same as [`Camera::from_colmap`] with the model already parsed (e.g. from a binary id).
    pub fn from_kind(
        kind: CameraModelKind,
        width: u32,
        height: u32,
        params: &[f64],
    ) -> Result<Camera, CameraError> {
        if width == 0 || height == 0 {
            return Err(CameraError::ZeroSize { width, height });
        }
        if params.len() != kind.num_params() {
            return Err(CameraError::WrongParamCount {
                model: kind.name(),
                expected: kind.num_params(),
                got: params.len(),
                names: kind.param_names(),
            });
        }
        check_finite(kind, params)?;
        let p = params;
        let model = match kind {
            CameraModelKind::SimplePinhole => {
                check_focal(kind, "f", p[0])?;
                CameraModel::SimplePinhole {
                    f: p[0],
                    cx: p[1],
                    cy: p[2],
                }
            }
            CameraModelKind::Pinhole => {
                check_focal(kind, "fx", p[0])?;
                check_focal(kind, "fy", p[1])?;
                CameraModel::Pinhole {
                    fx: p[0],
                    fy: p[1],
                    cx: p[2],
                    cy: p[3],
                }
            }
            CameraModelKind::SimpleRadial => {
                check_focal(kind, "f", p[0])?;
                CameraModel::SimpleRadial {
                    f: p[0],
                    cx: p[1],
                    cy: p[2],
                    k: p[3],
                }
            }
            CameraModelKind::Radial => {
                check_focal(kind, "f", p[0])?;
                CameraModel::Radial {
                    f: p[0],
                    cx: p[1],
                    cy: p[2],
                    k1: p[3],
                    k2: p[4],
                }
            }
            CameraModelKind::OpenCv => {
                check_focal(kind, "fx", p[0])?;
                check_focal(kind, "fy", p[1])?;
                CameraModel::OpenCv {
                    fx: p[0],
                    fy: p[1],
                    cx: p[2],
                    cy: p[3],
                    k1: p[4],
                    k2: p[5],
                    p1: p[6],
                    p2: p[7],
                }
            }
        };
        Ok(Camera {
            width,
            height,
            model,
        })
    }

    /// The model kind (without parameters).
    pub fn kind(&self) -> CameraModelKind {
        match self.model {
            CameraModel::SimplePinhole { .. } => CameraModelKind::SimplePinhole,
            CameraModel::Pinhole { .. } => CameraModelKind::Pinhole,
            CameraModel::SimpleRadial { .. } => CameraModelKind::SimpleRadial,
            CameraModel::Radial { .. } => CameraModelKind::Radial,
            CameraModel::OpenCv { .. } => CameraModelKind::OpenCv,
        }
    }

    /// COLMAP model name, e.g. `"PINHOLE"`.
    pub fn model_name(&self) -> &'static str {
        self.kind().name()
    }

    /// Parameters in COLMAP order; `Camera::from_colmap(c.model_name(), w, h, &c.params())`
    /// reproduces `c`.
    pub fn params(&self) -> heapless::Vec<f64, 12> {
        let values: &[f64] = match self.model {
            CameraModel::SimplePinhole { f, cx, cy } => &[f, cx, cy],
            CameraModel::Pinhole { fx, fy, cx, cy } => &[fx, fy, cx, cy],
            CameraModel::SimpleRadial { f, cx, cy, k } => &[f, cx, cy, k],
            CameraModel::Radial { f, cx, cy, k1, k2 } => &[f, cx, cy, k1, k2],
            CameraModel::OpenCv {
                fx,
                fy,
                cx,
                cy,
                k1,
                k2,
                p1,
                p2,
            } => &[fx, fy, cx, cy, k1, k2, p1, p2],
        };
        let mut out = heapless::Vec::new();
        for &v in values {
            // At most 8 values go into a capacity of 12, so this never drops anything.
            let _ = out.push(v);
        }
        out
    }

    fn intrinsics(&self) -> Intrinsics {
        let zero = Intrinsics {
            fx: 0.0,
            fy: 0.0,
            cx: 0.0,
            cy: 0.0,
            k1: 0.0,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
        };
        match self.model {
            CameraModel::SimplePinhole { f, cx, cy } => Intrinsics {
                fx: f,
                fy: f,
                cx,
                cy,
                ..zero
            },
            CameraModel::Pinhole { fx, fy, cx, cy } => Intrinsics {
                fx,
                fy,
                cx,
                cy,
                ..zero
            },
            CameraModel::SimpleRadial { f, cx, cy, k } => Intrinsics {
                fx: f,
                fy: f,
                cx,
                cy,
                k1: k,
                ..zero
            },
            CameraModel::Radial { f, cx, cy, k1, k2 } => Intrinsics {
                fx: f,
                fy: f,
                cx,
                cy,
                k1,
                k2,
                ..zero
            },
            CameraModel::OpenCv {
                fx,
                fy,
                cx,
                cy,
                k1,
                k2,
                p1,
                p2,
            } => Intrinsics {
                fx,
                fy,
                cx,
                cy,
                k1,
                k2,
                p1,
                p2,
            },
        }
    }

    /// Whether the model has (possibly zero-valued) distortion terms.
    pub fn has_distortion_terms(&self) -> bool {
        !matches!(
            self.model,
            CameraModel::SimplePinhole { .. } | CameraModel::Pinhole { .. }
        )
    }

    /// Mean of the focal lengths in pixels; converts pixel thresholds to angles.
    pub fn mean_focal(&self) -> f64 {
        let k = self.intrinsics();
        0.5 * (k.fx + k.fy)
    }

    /// Principal point `(cx, cy)` in pixels.
    pub fn principal_point(&self) -> Point2<f64> {
        let k = self.intrinsics();
        Point2::new(k.cx, k.cy)
    }

    /// Pinhole calibration matrix `K` (distortion ignored).
    pub fn calibration_matrix(&self) -> Matrix3<f64> {
        let k = self.intrinsics();
        Matrix3::new(k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0)
    }

    /// Whether a pixel lies inside the image rectangle `[0, width) x [0, height)`.
    pub fn contains_pixel(&self, px: &Point2<f64>) -> bool {
        px.x >= 0.0 && px.y >= 0.0 && px.x < f64::from(self.width) && px.y < f64::from(self.height)
    }

    /// Maps undistorted normalised coordinates `(x/z, y/z)` to pixels (applies distortion).
    pub fn normalized_to_pixel(&self, normalized: &Point2<f64>) -> Point2<f64> {
        let k = self.intrinsics();
        let (d, _) = k.distort(normalized.x, normalized.y);
        Point2::new(k.fx * d.x + k.cx, k.fy * d.y + k.cy)
    }

    /// Projects a point in camera coordinates to pixels; `None` if it is not in front of
    /// the camera (depth below machine epsilon).
    pub fn project(&self, p_cam: &Vector3<f64>) -> Option<Point2<f64>> {
        if p_cam.z < MIN_DEPTH {
            return None;
        }
        let inv_z = 1.0 / p_cam.z;
        Some(self.normalized_to_pixel(&Point2::new(p_cam.x * inv_z, p_cam.y * inv_z)))
    }

    /// Projection plus its Jacobian d(pixel)/d(p_cam), for Gauss-Newton style solvers.
    pub fn project_with_jacobian(
        &self,
        p_cam: &Vector3<f64>,
    ) -> Option<(Point2<f64>, Matrix2x3<f64>)> {
        if p_cam.z < MIN_DEPTH {
            return None;
        }
        let k = self.intrinsics();
        let inv_z = 1.0 / p_cam.z;
        let u = p_cam.x * inv_z;
        let v = p_cam.y * inv_z;
        let (d, d_distort) = k.distort(u, v);
        let pixel = Point2::new(k.fx * d.x + k.cx, k.fy * d.y + k.cy);
        let d_normalized = Matrix2x3::new(inv_z, 0.0, -u * inv_z, 0.0, inv_z, -v * inv_z);
        let focal = Matrix2::new(k.fx, 0.0, 0.0, k.fy);
        Some((pixel, focal * d_distort * d_normalized))
    }

    /// Undistorted normalised coordinates (on the `z = 1` plane) of a pixel. Newton's method
    /// (at most 20 steps, no allocation) inverts the distortion; it converges wherever the
    /// distortion is invertible, which holds inside the image for any sane calibration.
    pub fn pixel_to_normalized(&self, px: &Point2<f64>) -> Point2<f64> {
        let k = self.intrinsics();
        let ud = (px.x - k.cx) / k.fx;
        let vd = (px.y - k.cy) / k.fy;
        let n = k.undistort(ud, vd);
        Point2::new(n.x, n.y)
    }

    /// Unit-length viewing ray (camera frame) through a pixel.
    pub fn pixel_to_bearing(&self, px: &Point2<f64>) -> Vector3<f64> {
        let n = self.pixel_to_normalized(px);
        Vector3::new(n.x, n.y, 1.0).normalize()
    }

    /// The same camera for an image resized by `(sx, sy)` (new size = old size x scale,
    /// rounded). Focal lengths and principal point scale with the image because pixel
    /// coordinates are measured from the image corner; distortion acts on normalised
    /// coordinates and is unchanged. Single-focal models cannot represent `sx != sy`, so
    /// they are promoted to the smallest exact model: SIMPLE_PINHOLE to PINHOLE,
    /// SIMPLE_RADIAL and RADIAL to OPENCV (COLMAP instead averages the scales, which is
    /// inexact).
    pub fn scaled(&self, sx: f64, sy: f64) -> Result<Camera, CameraError> {
        if !(sx.is_finite() && sy.is_finite() && sx > 0.0 && sy > 0.0) {
            return Err(CameraError::InvalidScale { sx, sy });
        }
        let scale_dim = |d: u32, s: f64| -> u32 {
            (f64::from(d) * s).round().clamp(1.0, f64::from(u32::MAX)) as u32
        };
        let width = scale_dim(self.width, sx);
        let height = scale_dim(self.height, sy);
        let isotropic = (sx - sy).abs() <= 1e-12 * sx.max(sy);
        let model = match self.model {
            CameraModel::SimplePinhole { f, cx, cy } if isotropic => CameraModel::SimplePinhole {
                f: f * sx,
                cx: cx * sx,
                cy: cy * sy,
            },
            CameraModel::SimplePinhole { f, cx, cy } => CameraModel::Pinhole {
                fx: f * sx,
                fy: f * sy,
                cx: cx * sx,
                cy: cy * sy,
            },
            CameraModel::Pinhole { fx, fy, cx, cy } => CameraModel::Pinhole {
                fx: fx * sx,
                fy: fy * sy,
                cx: cx * sx,
                cy: cy * sy,
            },
            CameraModel::SimpleRadial { f, cx, cy, k } if isotropic => CameraModel::SimpleRadial {
                f: f * sx,
                cx: cx * sx,
                cy: cy * sy,
                k,
            },
            CameraModel::SimpleRadial { f, cx, cy, k } => CameraModel::OpenCv {
                fx: f * sx,
                fy: f * sy,
                cx: cx * sx,
                cy: cy * sy,
                k1: k,
                k2: 0.0,
                p1: 0.0,
                p2: 0.0,
            },
            CameraModel::Radial { f, cx, cy, k1, k2 } if isotropic => CameraModel::Radial {
                f: f * sx,
                cx: cx * sx,
                cy: cy * sy,
                k1,
                k2,
            },
            CameraModel::Radial { f, cx, cy, k1, k2 } => CameraModel::OpenCv {
                fx: f * sx,
                fy: f * sy,
                cx: cx * sx,
                cy: cy * sy,
                k1,
                k2,
                p1: 0.0,
                p2: 0.0,
            },
            CameraModel::OpenCv {
                fx,
                fy,
                cx,
                cy,
                k1,
                k2,
                p1,
                p2,
            } => CameraModel::OpenCv {
                fx: fx * sx,
                fy: fy * sy,
                cx: cx * sx,
                cy: cy * sy,
                k1,
                k2,
                p1,
                p2,
            },
        };
        Ok(Camera {
            width,
            height,
            model,
        })
    }

    /// The same camera for an image resized to `width x height` pixels.
    pub fn resized_to(&self, width: u32, height: u32) -> Result<Camera, CameraError> {
        if width == 0 || height == 0 {
            return Err(CameraError::ZeroSize { width, height });
        }
        let sx = f64::from(width) / f64::from(self.width);
        let sy = f64::from(height) / f64::from(self.height);
        let mut camera = self.scaled(sx, sy)?;
        camera.width = width;
        camera.height = height;
        Ok(camera)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::rng::Rng;

    fn test_cameras() -> Vec<Camera> {
        let specs: [(&str, &[f64]); 5] = [
            ("SIMPLE_PINHOLE", &[800.0, 512.0, 341.5]),
            ("PINHOLE", &[810.0, 790.0, 515.0, 338.0]),
            ("SIMPLE_RADIAL", &[805.0, 512.0, 341.5, -0.08]),
            ("RADIAL", &[805.0, 512.0, 341.5, -0.1, 0.03]),
            (
                "OPENCV",
                &[812.0, 798.0, 510.0, 345.0, -0.12, 0.04, 0.001, -0.0015],
            ),
        ];
        specs
            .iter()
            .map(|(name, params)| Camera::from_colmap(name, 1024, 683, params).unwrap())
            .collect()
    }

    #[test]
    fn every_model_name_and_param_list_round_trips() {
        for camera in test_cameras() {
            let params = camera.params();
            let rebuilt =
                Camera::from_colmap(camera.model_name(), camera.width, camera.height, &params)
                    .unwrap();
            assert_eq!(rebuilt, camera);
            assert_eq!(params.len(), camera.kind().num_params());
            let by_id = CameraModelKind::from_colmap_id(camera.kind().colmap_id()).unwrap();
            assert_eq!(by_id, camera.kind());
        }
    }

    #[test]
    fn unknown_model_error_names_the_model() {
        let err = Camera::from_colmap("FISHEYE_X", 10, 10, &[1.0]).unwrap_err();
        assert!(err.to_string().contains("FISHEYE_X"), "{err}");
    }

    #[test]
    fn wrong_param_count_error_names_model_and_counts() {
        let err = Camera::from_colmap("PINHOLE", 10, 10, &[1.0, 2.0, 3.0]).unwrap_err();
        assert_eq!(
            err,
            CameraError::WrongParamCount {
                model: "PINHOLE",
                expected: 4,
                got: 3,
                names: "fx, fy, cx, cy"
            }
        );
        assert!(err.to_string().contains("PINHOLE") && err.to_string().contains('4'));
    }

    #[test]
    fn invalid_values_are_rejected_with_the_parameter_name() {
        let err = Camera::from_colmap(
            "OPENCV",
            10,
            10,
            &[1.0, 1.0, 5.0, 5.0, f64::NAN, 0.0, 0.0, 0.0],
        )
        .unwrap_err();
        assert!(
            matches!(err, CameraError::NonFiniteParam { name: "k1", .. }),
            "{err}"
        );
        let err = Camera::from_colmap("PINHOLE", 10, 10, &[1.0, -1.0, 5.0, 5.0]).unwrap_err();
        assert!(
            matches!(err, CameraError::NonPositiveFocal { name: "fy", .. }),
            "{err}"
        );
        let err = Camera::from_colmap("PINHOLE", 0, 10, &[1.0, 1.0, 5.0, 5.0]).unwrap_err();
        assert!(matches!(err, CameraError::ZeroSize { .. }), "{err}");
    }

    #[test]
    fn pinhole_projection_matches_colmap_formula() {
        let camera =
            Camera::from_colmap("PINHOLE", 640, 480, &[500.0, 510.0, 320.0, 240.0]).unwrap();
        let px = camera.project(&Vector3::new(0.2, -0.1, 2.0)).unwrap();
        assert!((px.x - (500.0 * 0.1 + 320.0)).abs() < 1e-12);
        assert!((px.y - (510.0 * -0.05 + 240.0)).abs() < 1e-12);
    }

    #[test]
    fn opencv_distortion_matches_colmap_formula() {
        let (k1, k2, p1, p2) = (-0.2, 0.05, 0.002, -0.003);
        let camera = Camera::from_colmap(
            "OPENCV",
            640,
            480,
            &[500.0, 510.0, 320.0, 240.0, k1, k2, p1, p2],
        )
        .unwrap();
        let (u, v) = (0.3, -0.2);
        let r2 = u * u + v * v;
        let radial = k1 * r2 + k2 * r2 * r2;
        let du = u * radial + 2.0 * p1 * u * v + p2 * (r2 + 2.0 * u * u);
        let dv = v * radial + 2.0 * p2 * u * v + p1 * (r2 + 2.0 * v * v);
        let px = camera
            .project(&Vector3::new(u * 3.0, v * 3.0, 3.0))
            .unwrap();
        assert!((px.x - (500.0 * (u + du) + 320.0)).abs() < 1e-10);
        assert!((px.y - (510.0 * (v + dv) + 240.0)).abs() < 1e-10);
    }

    #[test]
    fn points_behind_the_camera_do_not_project() {
        for camera in test_cameras() {
            assert!(camera.project(&Vector3::new(0.1, 0.1, -1.0)).is_none());
            assert!(camera.project(&Vector3::new(0.1, 0.1, 0.0)).is_none());
        }
    }

    #[test]
    fn project_then_unproject_recovers_the_ray_for_every_model() {
        let mut rng = Rng::new(17);
        for camera in test_cameras() {
            for _ in 0..2000 {
                // Points spread over the whole image (normalised radius up to about 0.75).
                let p = Vector3::new(rng.uniform(-0.6, 0.6), rng.uniform(-0.42, 0.42), 1.0)
                    * rng.uniform(0.5, 50.0);
                let px = camera.project(&p).unwrap();
                let bearing = camera.pixel_to_bearing(&px);
                let expected = p.normalize();
                assert!(
                    (bearing - expected).norm() < 1e-10,
                    "{} {p:?}: {bearing:?}",
                    camera.model_name()
                );
                assert!((bearing.norm() - 1.0).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn unproject_then_project_recovers_the_pixel_for_every_model() {
        let mut rng = Rng::new(19);
        for camera in test_cameras() {
            for _ in 0..2000 {
                let px = Point2::new(rng.uniform(0.0, 1024.0), rng.uniform(0.0, 683.0));
                let bearing = camera.pixel_to_bearing(&px);
                let back = camera.project(&(bearing * 7.0)).unwrap();
                assert!(
                    (back - px).norm() < 1e-7,
                    "{} {px:?} -> {back:?}",
                    camera.model_name()
                );
            }
        }
    }

    #[test]
    fn projection_jacobian_matches_finite_differences() {
        let mut rng = Rng::new(23);
        for camera in test_cameras() {
            for _ in 0..50 {
                let p = Vector3::new(
                    rng.uniform(-1.0, 1.0),
                    rng.uniform(-0.7, 0.7),
                    rng.uniform(1.5, 4.0),
                );
                let (px, jac) = camera.project_with_jacobian(&p).unwrap();
                assert!((px - camera.project(&p).unwrap()).norm() < 1e-12);
                let h = 1e-6;
                for axis in 0..3 {
                    let mut plus = p;
                    let mut minus = p;
                    plus[axis] += h;
                    minus[axis] -= h;
                    let numeric = (camera.project(&plus).unwrap()
                        - camera.project(&minus).unwrap())
                        / (2.0 * h);
                    let analytic = jac.column(axis);
                    assert!(
                        (numeric - analytic).norm() < 1e-4 * (1.0 + analytic.norm()),
                        "{}",
                        camera.model_name()
                    );
                }
            }
        }
    }

    #[test]
    fn scaled_camera_projects_to_scaled_pixels() {
        let mut rng = Rng::new(29);
        for camera in test_cameras() {
            for &(sx, sy) in &[(0.5, 0.5), (0.625, 0.7027), (2.0, 1.5)] {
                let scaled = camera.scaled(sx, sy).unwrap();
                for _ in 0..100 {
                    let p = Vector3::new(
                        rng.uniform(-0.5, 0.5),
                        rng.uniform(-0.4, 0.4),
                        rng.uniform(1.0, 3.0),
                    );
                    let a = camera.project(&p).unwrap();
                    let b = scaled.project(&p).unwrap();
                    assert!(
                        (b.x - a.x * sx).abs() < 1e-9 && (b.y - a.y * sy).abs() < 1e-9,
                        "{}",
                        camera.model_name()
                    );
                }
            }
        }
    }

    #[test]
    fn isotropic_scaling_keeps_the_model_and_anisotropic_promotes_it() {
        let cameras = test_cameras();
        assert_eq!(
            cameras[0].scaled(0.5, 0.5).unwrap().model_name(),
            "SIMPLE_PINHOLE"
        );
        assert_eq!(cameras[0].scaled(0.5, 0.6).unwrap().model_name(), "PINHOLE");
        assert_eq!(cameras[2].scaled(0.5, 0.6).unwrap().model_name(), "OPENCV");
        let half = cameras[1].scaled(0.5, 0.5).unwrap();
        assert_eq!((half.width, half.height), (512, 342));
        let resized = cameras[1].resized_to(640, 427).unwrap();
        assert_eq!((resized.width, resized.height), (640, 427));
        assert!(cameras[1].scaled(0.0, 1.0).is_err());
        assert!(cameras[1].scaled(f64::NAN, 1.0).is_err());
    }

    #[test]
    fn mean_focal_averages_the_focal_lengths() {
        let cameras = test_cameras();
        assert_eq!(cameras[0].mean_focal(), 800.0);
        assert_eq!(cameras[1].mean_focal(), 800.0);
    }
}
