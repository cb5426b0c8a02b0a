//! Errors of `hfmap eval`: each names the file, scene or query it is about.

use std::path::PathBuf;

use crate::error::BuildError;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: line {line}: {message}")]
    Csv {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("dataset {dir}: {message}")]
    Dataset { dir: PathBuf, message: String },
    #[error("{0}")]
    Colmap(#[from] hfloc_map::colmap::ColmapError),
    #[error("building the map of {scene}: {source}")]
    Build {
        scene: String,
        source: Box<BuildError>,
    },
    #[error("map {path}: {source}")]
    Map {
        path: PathBuf,
        source: hfloc_map::MapError,
    },
    #[error("{context}: {source}")]
    Net {
        context: String,
        source: hfloc_net::NetError,
    },
    #[error("localizer for map {map}: {source}")]
    Localizer {
        map: PathBuf,
        source: hfloc_runtime::localizer::LocalizeError,
    },
    #[error("localizing {scene}/{query}: {source}")]
    Localize {
        scene: String,
        query: String,
        source: hfloc_runtime::localizer::LocalizeError,
    },
    #[error("{scene}/{query}: {message}")]
    Query {
        scene: String,
        query: String,
        message: String,
    },
    #[error("drawing {path}: {message}")]
    Plot { path: PathBuf, message: String },
    #[error("invalid {name} {value:?}: {why}")]
    InvalidParameter {
        name: &'static str,
        value: String,
        why: &'static str,
    },
}

impl EvalError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub fn plot(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Self {
        Self::Plot {
            path: path.into(),
            message: message.to_string(),
        }
    }
}
