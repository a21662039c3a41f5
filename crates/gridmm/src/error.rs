//! Error type of the crate: every failure names what was being read and why.

use std::fmt::Write as _;
use std::path::PathBuf;

/// One weight that does not match what the config expects.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeMismatch {
    pub name: String,
    pub expected: Vec<usize>,
    pub got: Vec<usize>,
}

/// The full list of problems found when matching a state dict against a config.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WeightReport {
    /// Keys the model needs that the file lacks, with the expected shape.
    pub missing: Vec<(String, Vec<usize>)>,
    /// Keys in the file that the model does not use, with their shape.
    pub unexpected: Vec<(String, Vec<usize>)>,
    pub wrong_shape: Vec<ShapeMismatch>,
    /// Keys whose dtype is not a float type, with the dtype found.
    pub wrong_dtype: Vec<(String, String)>,
}

impl WeightReport {
    pub fn is_empty(&self) -> bool {
        self.missing.is_empty()
            && self.unexpected.is_empty()
            && self.wrong_shape.is_empty()
            && self.wrong_dtype.is_empty()
    }
}

impl std::fmt::Display for WeightReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut s = String::new();
        if !self.missing.is_empty() {
            let _ = write!(s, "{} missing key(s): ", self.missing.len());
            for (k, sh) in &self.missing {
                let _ = write!(s, "{k} (expected {sh:?}); ");
            }
        }
        if !self.unexpected.is_empty() {
            let _ = write!(s, "{} unexpected key(s): ", self.unexpected.len());
            for (k, sh) in &self.unexpected {
                let _ = write!(s, "{k} {sh:?}; ");
            }
        }
        if !self.wrong_shape.is_empty() {
            let _ = write!(s, "{} wrong shape(s): ", self.wrong_shape.len());
            for m in &self.wrong_shape {
                let _ = write!(s, "{} expected {:?} got {:?}; ", m.name, m.expected, m.got);
            }
        }
        if !self.wrong_dtype.is_empty() {
            let _ = write!(
                s,
                "{} wrong dtype(s) (need a float type): ",
                self.wrong_dtype.len()
            );
            for (k, d) in &self.wrong_dtype {
                let _ = write!(s, "{k} is {d}; ");
            }
        }
        f.write_str(s.trim_end_matches("; "))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum GridMMError {
    #[error("i/o error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{path}: legacy non-zip torch pickle is not supported; re-save with torch.save(..., _use_new_zipfile_serialization=True)"
    )]
    LegacyPickle { path: PathBuf },
    #[error("{path}: not a checkpoint this crate reads (expected a zip-format torch .pt or a .safetensors file)")]
    UnknownFormat { path: PathBuf },
    #[error("{path}: corrupt or truncated checkpoint: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error(
        "{path}: the pickle refers to the Python global `{module}.{name}`, which is not a torch tensor-rebuild or storage type; refusing to load it (nothing was executed)"
    )]
    ForbiddenGlobal {
        path: PathBuf,
        module: String,
        name: String,
    },
    #[error("{path}: no state dict found ({reason})")]
    NoStateDict { path: PathBuf, reason: String },
    #[error("weights do not match the model config: {0}")]
    WeightMismatch(WeightReport),
    #[error("non-finite values (NaN/Inf) in weight(s): {}", .0.join(", "))]
    NonFinite(Vec<String>),
    #[error("config error: {0}")]
    Config(String),
    #[error("invalid input: {0}")]
    Input(String),
    #[error("fixture error: {0}")]
    Fixture(String),
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, GridMMError>;

impl GridMMError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn corrupt(path: impl Into<PathBuf>, reason: impl ToString) -> Self {
        Self::Corrupt {
            path: path.into(),
            reason: reason.to_string(),
        }
    }
}
