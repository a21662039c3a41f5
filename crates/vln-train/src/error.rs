//! The crate's error type.

use std::path::{Path, PathBuf};
use vln_nav::NavError;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{0}")]
    Tensor(#[from] candle_core::Error),
    #[error("{0}")]
    Model(#[from] gridmm::GridMMError),
    /// Boxed (with `Package`): the two are 128 bytes each, and every `Result` of the crate
    /// would carry that size on its happy path too.
    #[error("{0}")]
    Nav(Box<NavError>),
    #[error("{0}")]
    Data(#[from] vln_data::DataError),
    #[error("{0}")]
    Task(#[from] vln_tasks::TaskError),
    #[error("{0}")]
    Semantic(#[from] vln_semantic::SemanticError),
    #[error("{0}")]
    Metrics(#[from] vln_metrics::MetricsError),
    #[error("{0}")]
    Scan(#[from] vln_scans::ScanError),
    #[error("{path}: {msg}")]
    Io { path: PathBuf, msg: String },
    #[error("{0}")]
    Text(#[from] vln_text::TextError),
    #[error(transparent)]
    File(#[from] vln_data::io::FileError),
    #[error(transparent)]
    Package(Box<vln_nav::PackageError>),
    #[error("{0}")]
    Other(String),
}

pub type Result<T> = std::result::Result<T, TrainError>;

impl From<NavError> for TrainError {
    fn from(e: NavError) -> Self {
        TrainError::Nav(Box::new(e))
    }
}

impl From<vln_nav::PackageError> for TrainError {
    fn from(e: vln_nav::PackageError) -> Self {
        TrainError::Package(Box::new(e))
    }
}

/// A filesystem error at `path`.
pub(crate) fn io_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Io {
        path: path.to_path_buf(),
        msg: e.to_string(),
    }
}
