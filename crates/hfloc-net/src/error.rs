use std::path::PathBuf;

/// Errors of the model runtime. Each names the model or image it concerns.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("model {path}: cannot be loaded: {message}")]
    Load { path: PathBuf, message: String },
    #[error("model {path}: {message}")]
    Contract { path: PathBuf, message: String },
    #[error("model {path}: inference failed: {message}")]
    Inference { path: PathBuf, message: String },
    #[error("image {path}: {message}")]
    Image { path: PathBuf, message: String },
    #[error("invalid configuration: {0}")]
    Config(String),
}
