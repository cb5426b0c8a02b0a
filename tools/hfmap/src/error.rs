//! Errors of the map compiler's stages. Each names the file, image or camera it concerns.

use std::path::PathBuf;

use hfloc_core::camera::CameraError;
use hfloc_core::matching::MatchError;
use hfloc_core::pose::PoseError;
use hfloc_core::retrieval::RetrievalError;
use hfloc_map::{ColmapError, MapError};
use hfloc_net::NetError;

/// Everything that can stop a map build.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error(transparent)]
    Colmap(#[from] ColmapError),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("reference list {}: image {name:?} is not in the COLMAP model {}", list.display(), model.display())]
    UnknownReference {
        list: PathBuf,
        name: String,
        model: PathBuf,
    },
    #[error("reference list {}: image {name:?} is listed twice", list.display())]
    DuplicateReference { list: PathBuf, name: String },
    #[error("{}: no reference images (the model or the reference list is empty)", source_dir.display())]
    NoReferences { source_dir: PathBuf },
    #[error("image {name:?}: file {} does not exist", path.display())]
    MissingImage { name: String, path: PathBuf },
    #[error(
        "image {name:?} ({}) is {actual_width}x{actual_height} pixels, but its camera {camera_id} is {camera_width}x{camera_height}",
        path.display()
    )]
    ImageSizeMismatch {
        name: String,
        path: PathBuf,
        actual_width: usize,
        actual_height: usize,
        camera_id: u32,
        camera_width: u32,
        camera_height: u32,
    },
    #[error("{}: camera {camera_id} cannot be used: {source}", model.display())]
    Camera {
        model: PathBuf,
        camera_id: u32,
        #[source]
        source: CameraError,
    },
    #[error("{}: image {name:?} refers to camera {camera_id}, which the model does not define", model.display())]
    MissingCamera {
        model: PathBuf,
        name: String,
        camera_id: u32,
    },
    #[error("{}: image {name:?} has an invalid pose: {source}", model.display())]
    Pose {
        model: PathBuf,
        name: String,
        #[source]
        source: PoseError,
    },
    #[error("two datasets are both named {name:?} ({} and {}); image names in a joint map would collide", first.display(), second.display())]
    DuplicateSceneName {
        name: String,
        first: PathBuf,
        second: PathBuf,
    },
    #[error("dataset {}: cannot name it (the path has no final component)", dir.display())]
    UnnamedScene { dir: PathBuf },
    #[error(transparent)]
    Net(#[from] NetError),
    #[error("image {name:?}: feature extraction failed: {source}")]
    Extraction {
        name: String,
        #[source]
        source: NetError,
    },
    #[error(
        "the model set {identity} has no global descriptor, but a map needs one for retrieval; \
         pass an HF-Net model or add --global-model"
    )]
    NoGlobalDescriptor { identity: String },
    #[error("image {name:?}: {what} has {got} values, expected {expected}")]
    FeatureShape {
        name: String,
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("matching images {a:?} and {b:?}: {source}")]
    Matching {
        a: String,
        b: String,
        #[source]
        source: MatchError,
    },
    #[error("global descriptor PCA over {images} reference images: {source}")]
    Pca {
        images: usize,
        #[source]
        source: RetrievalError,
    },
    #[error("{what} does not fit the map format's u32 indices ({count})")]
    TooMany { what: &'static str, count: usize },
    #[error("invalid parameter {name} = {value}: {why}")]
    InvalidParameter {
        name: &'static str,
        value: String,
        why: &'static str,
    },
    #[error("writing map {}: {source}", path.display())]
    WriteMap {
        path: PathBuf,
        #[source]
        source: MapError,
    },
    #[error("build report {}: {message}", path.display())]
    Report { path: PathBuf, message: String },
    #[error("worker pool: {0}")]
    ThreadPool(String),
    #[error("shard file {}: {problem}", path.display())]
    ShardFile { path: PathBuf, problem: String },
    #[error(
        "shard file {} was made from {what} {found}, but this run's is {expected}: it belongs to \
         another run (remove it, or give the run its own folder)",
        path.display()
    )]
    ShardMismatch {
        path: PathBuf,
        what: &'static str,
        found: String,
        expected: String,
    },
    #[error("shard file {} is missing: run `hfmap stage {stage}` for shard {index}/{count} first", path.display())]
    ShardMissing {
        path: PathBuf,
        stage: &'static str,
        index: u32,
        count: u32,
    },
    #[error("run manifest {}: {message}", path.display())]
    Manifest { path: PathBuf, message: String },
    #[error("shard {spec}: {why}")]
    ShardSpec { spec: String, why: String },
    #[error("{stage} shard {index}/{count}: {source}")]
    InShard {
        stage: &'static str,
        index: u32,
        count: u32,
        #[source]
        source: Box<BuildError>,
    },
}

impl BuildError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        BuildError::Io {
            path: path.into(),
            source,
        }
    }
}
