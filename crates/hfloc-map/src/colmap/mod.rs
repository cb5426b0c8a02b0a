//! Readers (and a binary writer) for COLMAP sparse models.
//!
//! The map compiler starts from a COLMAP model: camera intrinsics, reference poses and, when a
//! reconstruction exists, 3D points with their tracks. Both of COLMAP's encodings are read:
//! text (`cameras.txt`, `images.txt`, `points3D.txt`) and binary (`cameras.bin`, `images.bin`,
//! `points3D.bin`, little-endian, exactly as COLMAP writes them). [`read_model`] picks whichever
//! complete set a folder holds and cross-checks the references between the three files, so a
//! model that reads without error is internally consistent.
//!
//! Every parse error names the file, the line (text) or byte offset (binary) and what is wrong,
//! because these files are hand-edited and exported by many tools.

mod binary;
mod text;

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt;
use std::path::{Path, PathBuf};

pub use binary::{read_cameras_bin, read_images_bin, read_points3d_bin, write_model_binary};
pub use text::{parse_camera_line, read_cameras_txt, read_images_txt, read_points3d_txt};

/// One COLMAP camera model: its numeric id in binary files, its name in text files, and how many
/// parameters follow it (the binary format does not store the count, so it must be known).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CameraModelInfo {
    /// COLMAP's `model_id` as written in `cameras.bin`.
    pub id: i32,
    /// COLMAP's model name as written in `cameras.txt`.
    pub name: &'static str,
    /// Number of intrinsic parameters.
    pub num_params: usize,
    /// Parameter order, as COLMAP documents it.
    pub param_names: &'static str,
}

impl CameraModelInfo {
    /// Whether the hfloc runtime projects with this model (ids 0..=4: pinhole with at most the
    /// OpenCV radial-tangential distortion). Other models are read and passed through so the
    /// compiler can report them, but a map built from them cannot be localized against.
    pub fn is_localizable(&self) -> bool {
        (0..=4).contains(&self.id)
    }
}

/// Every camera model COLMAP defines, indexed by id.
pub const CAMERA_MODELS: [CameraModelInfo; 12] = [
    CameraModelInfo {
        id: 0,
        name: "SIMPLE_PINHOLE",
        num_params: 3,
        param_names: "f, cx, cy",
    },
    CameraModelInfo {
        id: 1,
        name: "PINHOLE",
        num_params: 4,
        param_names: "fx, fy, cx, cy",
    },
    CameraModelInfo {
        id: 2,
        name: "SIMPLE_RADIAL",
        num_params: 4,
        param_names: "f, cx, cy, k",
    },
    CameraModelInfo {
        id: 3,
        name: "RADIAL",
        num_params: 5,
        param_names: "f, cx, cy, k1, k2",
    },
    CameraModelInfo {
        id: 4,
        name: "OPENCV",
        num_params: 8,
        param_names: "fx, fy, cx, cy, k1, k2, p1, p2",
    },
    CameraModelInfo {
        id: 5,
        name: "OPENCV_FISHEYE",
        num_params: 8,
        param_names: "fx, fy, cx, cy, k1, k2, k3, k4",
    },
    CameraModelInfo {
        id: 6,
        name: "FULL_OPENCV",
        num_params: 12,
        param_names: "fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6",
    },
    CameraModelInfo {
        id: 7,
        name: "FOV",
        num_params: 5,
        param_names: "fx, fy, cx, cy, omega",
    },
    CameraModelInfo {
        id: 8,
        name: "SIMPLE_RADIAL_FISHEYE",
        num_params: 4,
        param_names: "f, cx, cy, k",
    },
    CameraModelInfo {
        id: 9,
        name: "RADIAL_FISHEYE",
        num_params: 5,
        param_names: "f, cx, cy, k1, k2",
    },
    CameraModelInfo {
        id: 10,
        name: "THIN_PRISM_FISHEYE",
        num_params: 12,
        param_names: "fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1",
    },
    CameraModelInfo {
        id: 11,
        name: "RAD_TAN_THIN_PRISM_FISHEYE",
        num_params: 16,
        param_names: "fx, fy, cx, cy, k0, k1, k2, k3, k4, k5, p0, p1, s0, s1, s2, s3",
    },
];

/// Looks a camera model up by its binary id.
pub fn camera_model_by_id(id: i32) -> Option<&'static CameraModelInfo> {
    CAMERA_MODELS.iter().find(|m| m.id == id)
}

/// Looks a camera model up by its text name (exact, upper case as COLMAP writes it).
pub fn camera_model_by_name(name: &str) -> Option<&'static CameraModelInfo> {
    CAMERA_MODELS.iter().find(|m| m.name == name)
}

/// A camera (intrinsics) of a COLMAP model.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapCamera {
    pub id: u32,
    /// COLMAP model name, e.g. `PINHOLE`; always one of [`CAMERA_MODELS`].
    pub model: String,
    pub width: u32,
    pub height: u32,
    /// Intrinsics in COLMAP's order for `model`; exactly `num_params` of them.
    pub params: Vec<f64>,
}

impl ColmapCamera {
    /// The model's description (id, parameter count); `None` only for hand-built cameras.
    pub fn model_info(&self) -> Option<&'static CameraModelInfo> {
        camera_model_by_name(&self.model)
    }
}

/// A keypoint in pixels and the id of the 3D point it observes, if any.
pub type Keypoint = ([f64; 2], Option<u64>);

/// A registered image: a world-to-camera pose (`x_cam = R(qvec) * x_world + tvec`) and its
/// keypoints, each optionally tied to a 3D point.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapImage {
    pub id: u32,
    /// Rotation quaternion, `w x y z` (COLMAP's order), not necessarily normalised.
    pub qvec: [f64; 4],
    pub tvec: [f64; 3],
    pub camera_id: u32,
    pub name: String,
    /// Keypoints in pixels (COLMAP convention: the centre of the top-left pixel is (0.5, 0.5))
    /// with the id of the 3D point they observe, if any.
    pub points2d: Vec<Keypoint>,
}

/// A triangulated 3D point and the keypoints that observe it.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapPoint3D {
    pub id: u64,
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    /// Mean reprojection error in pixels.
    pub error: f64,
    /// `(image_id, point2d_index)` pairs.
    pub track: Vec<(u32, u32)>,
}

/// A whole COLMAP model. Images and points keep the order of the file they came from.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ColmapModel {
    pub cameras: BTreeMap<u32, ColmapCamera>,
    pub images: Vec<ColmapImage>,
    pub points3d: Vec<ColmapPoint3D>,
}

impl ColmapModel {
    /// The image with this exact name (linear scan; use [`Self::image_name_index`] for many).
    pub fn image_by_name(&self, name: &str) -> Option<&ColmapImage> {
        self.images.iter().find(|image| image.name == name)
    }

    /// The image with this COLMAP id (linear scan).
    pub fn image_by_id(&self, id: u32) -> Option<&ColmapImage> {
        self.images.iter().find(|image| image.id == id)
    }

    /// The camera an image refers to; always `Some` for a model returned by [`read_model`].
    pub fn camera_of(&self, image: &ColmapImage) -> Option<&ColmapCamera> {
        self.cameras.get(&image.camera_id)
    }

    /// Image name → position in [`Self::images`], for resolving reference/query lists.
    pub fn image_name_index(&self) -> HashMap<&str, usize> {
        self.images
            .iter()
            .enumerate()
            .map(|(i, image)| (image.name.as_str(), i))
            .collect()
    }

    /// Point id → position in [`Self::points3d`].
    pub fn point_id_index(&self) -> HashMap<u64, usize> {
        self.points3d
            .iter()
            .enumerate()
            .map(|(i, point)| (point.id, i))
            .collect()
    }
}

/// Where in a file a problem is: a 1-based line for text files, a byte offset for binary ones.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Location {
    Line(usize),
    Byte(u64),
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Line(line) => write!(f, "line {line}"),
            Location::Byte(offset) => write!(f, "byte {offset}"),
        }
    }
}

/// What is wrong at a [`Location`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Problem {
    #[error("field {field}: {text:?} is not a valid {expected}")]
    BadNumber {
        field: &'static str,
        text: String,
        expected: &'static str,
    },
    #[error("{what}: expected {expected} fields, found {found}")]
    WrongFieldCount {
        what: &'static str,
        expected: String,
        found: usize,
    },
    #[error("unknown camera model {model}")]
    UnknownModel { model: String },
    #[error("image refers to camera id {camera_id}, which cameras file does not define")]
    UnknownCamera { camera_id: u32 },
    #[error("track refers to image id {image_id}, which the images file does not define")]
    UnknownImage { image_id: u32 },
    #[error("keypoint refers to 3D point id {point3d_id}, which the points file does not define")]
    UnknownPoint { point3d_id: u64 },
    #[error(
        "track refers to keypoint {point2d_index} of image {image_id}, which has only {num_points2d}"
    )]
    UnknownKeypoint {
        image_id: u32,
        point2d_index: u32,
        num_points2d: usize,
    },
    #[error("{what} id {id} appears twice")]
    DuplicateId { what: &'static str, id: u64 },
    #[error("truncated {what}: needs {needed} bytes, only {available} left")]
    Truncated {
        what: &'static str,
        needed: u64,
        available: u64,
    },
    #[error("{count} bytes after the last record")]
    TrailingBytes { count: u64 },
    #[error("image name {0}")]
    BadName(&'static str),
}

/// Errors from reading or writing a COLMAP model.
#[derive(Debug, thiserror::Error)]
pub enum ColmapError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{}: not a COLMAP model folder: needs cameras, images and points3D as all .bin or all .txt (missing: {missing})",
        dir.display()
    )]
    MissingModel { dir: PathBuf, missing: String },
    #[error("{}, {at}: {problem}", file.display())]
    Invalid {
        file: PathBuf,
        at: Location,
        problem: Problem,
    },
    #[error("{}: {problem}", file.display())]
    CameraChoice { file: PathBuf, problem: String },
}

/// The camera of a `cameras.txt` a query or a board uses: the one `id` names, or the file's
/// only camera.
pub fn read_camera(path: impl AsRef<Path>, id: Option<u32>) -> Result<ColmapCamera, ColmapError> {
    let path = path.as_ref();
    let mut cameras = read_cameras_txt(path)?;
    let choice = |problem: String| ColmapError::CameraChoice {
        file: path.to_path_buf(),
        problem,
    };
    match id {
        Some(id) => cameras
            .remove(&id)
            .ok_or_else(|| choice(format!("has no camera with id {id}"))),
        None if cameras.len() == 1 => cameras
            .pop_first()
            .map(|(_, camera)| camera)
            .ok_or_else(|| choice("lists no camera".into())),
        None if cameras.is_empty() => Err(choice("lists no camera".into())),
        None => Err(choice(format!(
            "lists {} cameras; choose one by its id",
            cameras.len()
        ))),
    }
}

impl ColmapError {
    /// The problem, for errors about the content of a file.
    pub fn problem(&self) -> Option<&Problem> {
        match self {
            ColmapError::Invalid { problem, .. } => Some(problem),
            _ => None,
        }
    }

    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        ColmapError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn invalid(file: &Path, at: Location, problem: Problem) -> Self {
        ColmapError::Invalid {
            file: file.to_path_buf(),
            at,
            problem,
        }
    }
}

/// Which files a model folder provides.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelEncoding {
    Text,
    Binary,
}

const MODEL_STEMS: [&str; 3] = ["cameras", "images", "points3D"];

/// Which complete encoding `dir` holds; binary wins when both are complete, as COLMAP's own
/// loader does, because it is lossless.
pub fn detect_encoding(dir: &Path) -> Result<ModelEncoding, ColmapError> {
    let missing_for = |ext: &str| -> Vec<String> {
        MODEL_STEMS
            .iter()
            .map(|stem| format!("{stem}.{ext}"))
            .filter(|name| !dir.join(name).is_file())
            .collect()
    };
    let missing_bin = missing_for("bin");
    if missing_bin.is_empty() {
        return Ok(ModelEncoding::Binary);
    }
    let missing_txt = missing_for("txt");
    if missing_txt.is_empty() {
        return Ok(ModelEncoding::Text);
    }
    let mut missing = missing_txt;
    missing.extend(missing_bin);
    Err(ColmapError::MissingModel {
        dir: dir.to_path_buf(),
        missing: missing.join(", "),
    })
}

/// Reads the COLMAP model in `dir` (binary if complete, else text) and checks that every image
/// names a defined camera, every track a defined image and keypoint, and every keypoint's 3D
/// point exists.
pub fn read_model(dir: impl AsRef<Path>) -> Result<ColmapModel, ColmapError> {
    let dir = dir.as_ref();
    let encoding = detect_encoding(dir)?;
    let (cameras, images, points3d, image_lines, point_lines) = match encoding {
        ModelEncoding::Binary => (
            read_cameras_bin(dir.join("cameras.bin"))?,
            binary::read_images_bin_located(&dir.join("images.bin"))?,
            binary::read_points3d_bin_located(&dir.join("points3D.bin"))?,
            "images.bin",
            "points3D.bin",
        ),
        ModelEncoding::Text => (
            read_cameras_txt(dir.join("cameras.txt"))?,
            text::read_images_txt_located(&dir.join("images.txt"))?,
            text::read_points3d_txt_located(&dir.join("points3D.txt"))?,
            "images.txt",
            "points3D.txt",
        ),
    };
    let images_file = dir.join(image_lines);
    let points_file = dir.join(point_lines);
    cross_check(&cameras, &images, &points3d, &images_file, &points_file)?;
    Ok(ColmapModel {
        cameras,
        images: images.into_iter().map(|(image, _)| image).collect(),
        points3d: points3d.into_iter().map(|(point, _)| point).collect(),
    })
}

/// Checks the references between the three files; records carry the location they were read
/// from so an error points at the referencing record.
fn cross_check(
    cameras: &BTreeMap<u32, ColmapCamera>,
    images: &[(ColmapImage, Location)],
    points3d: &[(ColmapPoint3D, Location)],
    images_file: &Path,
    points_file: &Path,
) -> Result<(), ColmapError> {
    let mut image_points: HashMap<u32, usize> = HashMap::with_capacity(images.len());
    for (image, at) in images {
        if !cameras.contains_key(&image.camera_id) {
            return Err(ColmapError::invalid(
                images_file,
                *at,
                Problem::UnknownCamera {
                    camera_id: image.camera_id,
                },
            ));
        }
        if image_points
            .insert(image.id, image.points2d.len())
            .is_some()
        {
            return Err(ColmapError::invalid(
                images_file,
                *at,
                Problem::DuplicateId {
                    what: "image",
                    id: u64::from(image.id),
                },
            ));
        }
    }
    let mut point_ids: HashSet<u64> = HashSet::with_capacity(points3d.len());
    for (point, at) in points3d {
        if !point_ids.insert(point.id) {
            return Err(ColmapError::invalid(
                points_file,
                *at,
                Problem::DuplicateId {
                    what: "3D point",
                    id: point.id,
                },
            ));
        }
        for &(image_id, point2d_index) in &point.track {
            let Some(&num_points2d) = image_points.get(&image_id) else {
                return Err(ColmapError::invalid(
                    points_file,
                    *at,
                    Problem::UnknownImage { image_id },
                ));
            };
            if point2d_index as usize >= num_points2d {
                return Err(ColmapError::invalid(
                    points_file,
                    *at,
                    Problem::UnknownKeypoint {
                        image_id,
                        point2d_index,
                        num_points2d,
                    },
                ));
            }
        }
    }
    for (image, at) in images {
        for (_, point3d_id) in &image.points2d {
            if let Some(id) = point3d_id
                && !point_ids.contains(id)
            {
                return Err(ColmapError::invalid(
                    images_file,
                    *at,
                    Problem::UnknownPoint { point3d_id: *id },
                ));
            }
        }
    }
    Ok(())
}

/// Reads an image list such as `references.txt` or `queries.txt`: one name per line, surrounding
/// whitespace trimmed, empty lines and `#` comments skipped, order kept.
pub fn read_name_list(path: impl AsRef<Path>) -> Result<Vec<String>, ColmapError> {
    let path = path.as_ref();
    let content = std::fs::read_to_string(path).map_err(|e| ColmapError::io(path, e))?;
    Ok(content
        .lines()
        .map(str::trim)
        .filter(|line| !line.is_empty() && !line.starts_with('#'))
        .map(str::to_owned)
        .collect())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn camera_model_table_is_indexed_by_id() {
        for (index, model) in CAMERA_MODELS.iter().enumerate() {
            assert_eq!(model.id as usize, index);
            assert_eq!(
                model.param_names.split(", ").count(),
                model.num_params,
                "{}",
                model.name
            );
            assert_eq!(camera_model_by_name(model.name), Some(model));
        }
        assert!(camera_model_by_id(12).is_none());
        assert!(camera_model_by_name("pinhole").is_none());
    }

    #[test]
    fn only_pinhole_family_is_localizable() {
        let localizable: Vec<_> = CAMERA_MODELS
            .iter()
            .filter(|m| m.is_localizable())
            .map(|m| m.name)
            .collect();
        assert_eq!(
            localizable,
            [
                "SIMPLE_PINHOLE",
                "PINHOLE",
                "SIMPLE_RADIAL",
                "RADIAL",
                "OPENCV"
            ]
        );
    }
}
