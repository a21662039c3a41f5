//! Where the benchmark data and the text encoder live on disk.
//!
//! The Matterport3D-derived files are licensed for non-commercial research and are never
//! shipped with dart-vln: every command finds them at run time. The lookup order is the same
//! for the CLI, the tests and CI, so a clean clone with `../shared` beside it just works:
//!
//! 1. an explicit path (`--data DIR`),
//! 2. the `DART_VLN_DATA` environment variable,
//! 3. `../shared/data` relative to the working directory, then relative to the workspace
//!    this binary was built from.
//!
//! [`DataDir`] also owns the file layout inside that folder, so no other crate spells out
//! file names such as `R2R_val_unseen.json`; [`io`] owns how those files (and results) are read
//! and written: JSON errors with line and column, atomic writes, checksums.

use std::path::{Path, PathBuf};

pub mod io;

/// Environment variable that points at the data folder.
pub const DATA_ENV: &str = "DART_VLN_DATA";
/// Environment variable that points at the text-encoder folder.
pub const TEXT_ENCODER_ENV: &str = "DART_VLN_TEXT_ENCODER";

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("data folder {0} does not exist")]
    Missing(PathBuf),
    #[error(
        "no data folder found: pass --data DIR, set {DATA_ENV}, or place the benchmark files at ../shared/data \
         (see README: `dart-vln data fetch`)"
    )]
    NotFound,
    #[error("{what} not found: expected {path}")]
    MissingFile { what: String, path: PathBuf },
    #[error(
        "no text encoder found: run `dart-vln setup`, pass --text-encoder DIR, set {TEXT_ENCODER_ENV}, or place it at ../shared/models/minilm-l6"
    )]
    NoTextEncoder,
}

/// The two benchmarks dart-vln evaluates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Task {
    R2r,
    Reverie,
}

impl Task {
    pub fn name(self) -> &'static str {
        match self {
            Task::R2r => "r2r",
            Task::Reverie => "reverie",
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Task {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "r2r" => Ok(Task::R2r),
            "reverie" => Ok(Task::Reverie),
            other => Err(format!("unknown task {other:?}: expected r2r or reverie")),
        }
    }
}

/// Fallback locations, tried in order: beside the working directory, then beside the
/// workspace that built this crate (so `cargo test` works from any directory).
fn shared_candidates(sub: &str) -> Vec<PathBuf> {
    let mut out = vec![PathBuf::from("../shared").join(sub)];
    let ws = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared")
        .join(sub);
    out.push(ws);
    out
}

/// Finds the `shared/` folder itself (fixtures, models, data), with `DART_VLN_SHARED` first.
pub fn shared_dir() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("DART_VLN_SHARED") {
        return Some(PathBuf::from(p));
    }
    shared_candidates("")
        .into_iter()
        .find(|p| p.is_dir())
        .map(|p| clean(&p))
}

fn clean(p: &Path) -> PathBuf {
    std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf())
}

/// A located benchmark data folder (layout of `../shared/data`).
#[derive(Debug, Clone)]
pub struct DataDir {
    root: PathBuf,
}

impl DataDir {
    /// Locates the data folder: explicit path, then `DART_VLN_DATA`, then `../shared/data`.
    pub fn locate(explicit: Option<&Path>) -> Result<Self, DataError> {
        if let Some(p) = explicit {
            return Self::at(p);
        }
        if let Some(p) = std::env::var_os(DATA_ENV) {
            return Self::at(Path::new(&p));
        }
        shared_candidates("data")
            .into_iter()
            .find(|p| p.join("connectivity").is_dir())
            .map(|p| DataDir { root: clean(&p) })
            .ok_or(DataError::NotFound)
    }

    /// Uses `root` as the data folder; it must exist.
    pub fn at(root: &Path) -> Result<Self, DataError> {
        if root.is_dir() {
            Ok(DataDir {
                root: root.to_path_buf(),
            })
        } else {
            Err(DataError::Missing(root.to_path_buf()))
        }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn connectivity_dir(&self) -> PathBuf {
        self.root.join("connectivity")
    }

    pub fn connectivity_file(&self, scan: &str) -> PathBuf {
        self.connectivity_dir()
            .join(format!("{scan}_connectivity.json"))
    }

    /// Episode file of a split, e.g. `R2R/R2R_val_unseen.json`.
    pub fn split_file(&self, task: Task, split: &str) -> PathBuf {
        match task {
            Task::R2r => self.root.join("R2R").join(format!("R2R_{split}.json")),
            Task::Reverie => self
                .root
                .join("REVERIE")
                .join(format!("REVERIE_{split}.json")),
        }
    }

    /// REVERIE per-viewpoint object annotations keyed `<scan>_<viewpoint>`.
    pub fn reverie_bboxes(&self) -> PathBuf {
        self.root.join("REVERIE").join("BBoxes.json")
    }

    /// REVERIE object world positions `{scan: {objId: [x, y, z]}}`.
    pub fn reverie_objpos(&self) -> PathBuf {
        self.root.join("REVERIE").join("objpos.json")
    }

    /// GroundingDINO detections of one scan.
    pub fn detections_file(&self, scan: &str) -> PathBuf {
        self.root.join("objects").join(format!("{scan}.json"))
    }

    /// Per-view BLIP captions and DETR detections of one scan (`captions/<scan>.json`).
    pub fn captions_file(&self, scan: &str) -> PathBuf {
        self.root.join("captions").join(format!("{scan}.json"))
    }

    /// Matterport3D region label of every viewpoint (`rooms/vp2room_label.json`).
    pub fn rooms_file(&self) -> PathBuf {
        self.root.join("rooms").join("vp2room_label.json")
    }

    /// Returns `path` if it exists, else an error that names what was looked for.
    pub fn require(&self, path: PathBuf, what: &str) -> Result<PathBuf, DataError> {
        if path.exists() {
            Ok(path)
        } else {
            Err(DataError::MissingFile {
                what: what.to_string(),
                path,
            })
        }
    }
}

/// Environment variable for derived files (feature caches).
pub const CACHE_ENV: &str = "DART_VLN_CACHE";

/// Where derived, rebuildable files live: `$DART_VLN_CACHE`, else `$XDG_CACHE_HOME/dart-vln`,
/// else `~/.cache/dart-vln`, else `./.dart-vln-cache`.
pub fn cache_dir() -> PathBuf {
    if let Some(p) = std::env::var_os(CACHE_ENV) {
        return PathBuf::from(p);
    }
    if let Some(p) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(p).join("dart-vln");
    }
    if let Some(h) = std::env::var_os("HOME") {
        return PathBuf::from(h).join(".cache/dart-vln");
    }
    PathBuf::from(".dart-vln-cache")
}

/// Locates the MiniLM text-encoder folder (`tokenizer.json`, `config.json`, `model.safetensors`).
pub fn locate_text_encoder(explicit: Option<&Path>) -> Result<PathBuf, DataError> {
    if let Some(p) = explicit {
        return if p.is_dir() {
            Ok(p.to_path_buf())
        } else {
            Err(DataError::Missing(p.to_path_buf()))
        };
    }
    if let Some(p) = std::env::var_os(TEXT_ENCODER_ENV) {
        let p = PathBuf::from(p);
        return if p.is_dir() {
            Ok(p)
        } else {
            Err(DataError::Missing(p))
        };
    }
    // `dart-vln setup` installs into the cache folder; the shared copy comes first when present.
    shared_candidates("models/minilm-l6")
        .into_iter()
        .chain(std::iter::once(cache_dir().join("minilm-l6")))
        .find(|p| p.join("tokenizer.json").is_file())
        .map(|p| clean(&p))
        .ok_or(DataError::NoTextEncoder)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_parses_case_insensitively_and_rejects_others() {
        assert_eq!("R2R".parse::<Task>().unwrap(), Task::R2r);
        assert_eq!("reverie".parse::<Task>().unwrap(), Task::Reverie);
        assert!("soon".parse::<Task>().unwrap_err().contains("soon"));
    }

    #[test]
    fn explicit_missing_folder_is_named() {
        let err = DataDir::locate(Some(Path::new("/nonexistent/dart-vln-data"))).unwrap_err();
        assert!(
            err.to_string().contains("/nonexistent/dart-vln-data"),
            "{err}"
        );
    }

    #[test]
    fn layout_paths() {
        let d = DataDir {
            root: PathBuf::from("/d"),
        };
        assert_eq!(
            d.split_file(Task::R2r, "val_seen"),
            PathBuf::from("/d/R2R/R2R_val_seen.json")
        );
        assert_eq!(
            d.split_file(Task::Reverie, "train"),
            PathBuf::from("/d/REVERIE/REVERIE_train.json")
        );
        assert_eq!(
            d.connectivity_file("abc"),
            PathBuf::from("/d/connectivity/abc_connectivity.json")
        );
    }
}
