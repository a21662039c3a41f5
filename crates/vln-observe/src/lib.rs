//! What the agent perceives at a viewpoint.
//!
//! One interface, [`ObservationSource`], serves every observation setting so the navigator
//! loop is one loop for all of them:
//!
//! * upstream image features — the GridMM/DUET HDF5 files read unchanged ([`hdf5`]):
//!   36 view features, `clip_p32` grid patches projected to the floor plane with depth,
//!   REVERIE object features;
//! * the project's "semantic perception" features built from object annotations,
//!   detections and geometry (added with the small backbone).
//!
//! Observations are plain `f32` arrays (no tensors): the model crate decides how to batch.

use std::path::PathBuf;

pub mod hdf5;
pub mod synthetic;

#[derive(Debug, thiserror::Error)]
pub enum ObserveError {
    #[error("cannot read {path}: {msg}")]
    Io { path: PathBuf, msg: String },
    #[error("{path}: no entry {key:?}")]
    MissingKey { path: PathBuf, key: String },
    #[error("{path}: {key}: expected shape {expected}, got {got:?}")]
    Shape {
        path: PathBuf,
        key: String,
        expected: String,
        got: Vec<usize>,
    },
    #[error("{path}: {key}: {msg}")]
    Invalid {
        path: PathBuf,
        key: String,
        msg: String,
    },
    #[error("{0}")]
    Scan(#[from] vln_scans::ScanError),
}

/// Grid-memory patches observed at one viewpoint, already placed in the world.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Patches {
    /// `len × dim`, row-major.
    pub feats: Vec<f32>,
    pub dim: usize,
    /// World x, y of each patch (scan frame, metres).
    pub xy: Vec<[f32; 2]>,
    /// False where the patch has no valid position (e.g. zero depth).
    pub valid: Vec<bool>,
}

impl Patches {
    pub fn len(&self) -> usize {
        self.xy.len()
    }

    pub fn is_empty(&self) -> bool {
        self.xy.is_empty()
    }
}

/// Object candidates (REVERIE grounding) seen at one viewpoint.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Objects {
    /// `len × dim`, row-major.
    pub feats: Vec<f32>,
    pub dim: usize,
    /// Absolute heading and elevation of each object, radians.
    pub directions: Vec<[f32; 2]>,
    /// Box width and height in pixels of a 640×480 view.
    pub sizes: Vec<[f32; 2]>,
    /// Object ids as the benchmark names them (REVERIE objId).
    pub ids: Vec<String>,
}

impl Objects {
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
}

/// Everything perceived at one viewpoint.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Observation {
    /// 36 views × `view_dim`, row-major, view index as in `vln_scans::geometry`.
    pub views: Vec<f32>,
    pub view_dim: usize,
    pub patches: Patches,
    pub objects: Option<Objects>,
    /// Where the patches were placed from, when that is not the connectivity pose (upstream
    /// features: the `viewpoint_info.json` position). The egocentric grid is centred here, as
    /// upstream centres it on the position it projects the patches from; `None` = the
    /// connectivity position.
    pub origin: Option<[f64; 3]>,
}

impl Observation {
    /// Widens every view row by `extra` columns, those `columns(row)` computes from the row as
    /// it was (the derived inputs a model appends: instruction or room matches). `columns` must
    /// give exactly `extra` values.
    pub fn append_view_columns<I: IntoIterator<Item = f32>>(
        &mut self,
        extra: usize,
        mut columns: impl FnMut(&[f32]) -> I,
    ) {
        let dv = self.view_dim;
        let mut views = Vec::with_capacity(self.views.len() / dv.max(1) * (dv + extra));
        for row in self.views.chunks(dv.max(1)) {
            views.extend_from_slice(row);
            let before = views.len();
            views.extend(columns(row));
            debug_assert_eq!(views.len() - before, extra, "appended columns");
        }
        self.views = views;
        self.view_dim = dv + extra;
    }
}

/// A source of observations (feature files, caches, synthetic generators).
pub trait ObservationSource: Send + Sync {
    /// Human-readable name of the observation setting, printed in every output.
    fn setting(&self) -> String;
    fn view_dim(&self) -> usize;
    fn grid_dim(&self) -> usize;
    /// Object feature width, if this source provides object candidates.
    fn obj_dim(&self) -> Option<usize>;
    /// What the agent perceives at `vp` of `scan`.
    fn observe(&self, scan: &str, vp: &str) -> Result<Observation, ObserveError>;
}

/// Another source's observations, each passed through `rewrite(scan, vp, &mut observation)`
/// (an episode's feature mask, a blanked feature group, a moved origin). The setting name and
/// the widths stay the inner source's, so a wrapper that only changes what is observed is this
/// plus a closure rather than another hand-forwarded implementation of the trait.
pub struct Rewrite<'a, F> {
    inner: &'a dyn ObservationSource,
    rewrite: F,
}

impl<'a, F> Rewrite<'a, F>
where
    F: Fn(&str, &str, &mut Observation) -> Result<(), ObserveError> + Send + Sync,
{
    pub fn new(inner: &'a dyn ObservationSource, rewrite: F) -> Self {
        Rewrite { inner, rewrite }
    }
}

impl<F> ObservationSource for Rewrite<'_, F>
where
    F: Fn(&str, &str, &mut Observation) -> Result<(), ObserveError> + Send + Sync,
{
    fn setting(&self) -> String {
        self.inner.setting()
    }
    fn view_dim(&self) -> usize {
        self.inner.view_dim()
    }
    fn grid_dim(&self) -> usize {
        self.inner.grid_dim()
    }
    fn obj_dim(&self) -> Option<usize> {
        self.inner.obj_dim()
    }
    fn observe(&self, scan: &str, vp: &str) -> Result<Observation, ObserveError> {
        let mut o = self.inner.observe(scan, vp)?;
        (self.rewrite)(scan, vp, &mut o)?;
        Ok(o)
    }
}
