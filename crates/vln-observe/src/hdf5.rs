//! The upstream GridMM/DUET feature files, read unchanged.
//!
//! [`UpstreamFeatures`] serves an [`Observation`] per viewpoint from the files in
//! `datasets/R2R/features/` (all keyed `'{scan}_{vp}'`):
//!
//! | file | shape | what is kept |
//! |---|---|---|
//! | `pth_vit_base_patch16_224_imagenet.hdf5` | (36, ≥768) f16/f32/f64 | the first `view_dim` columns |
//! | `clip_p32.hdf5` | (12, ≥50, ≥768) f16/f32/f64 | tokens 1..50 (CLS dropped), first `grid_dim` columns |
//! | `depth.hdf5` | (36 or 12, 128, 128[, 1]) or (36 or 12, 16384) uint16 | 7×7 samples per horizon view |
//! | `viewpoint_info.json` | `{"scan_vp": {"x","y","z"}}` | viewpoint positions (else the connectivity graph) |
//! | `obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5` (REVERIE, optional) | (n, ≥768) + attrs | up to `max_objects` objects |
//!
//! Grid patches come in view-major order: patch `v·49 + r·7 + c` is patch row `r`, column `c`
//! of horizon view `v` (absolute view index `12 + v`, heading `v·30°`). Each is placed on the
//! floor plane from the depth pixel at row `9 + 18r`, column `9 + 18c` (spec 2.3,
//! `EnvBatch.getGlobalMap`): with `d = depth / 4000` m and `a = v·30°`,
//! `lateral = d·((2c − 6)/7)·tan 30°`, `x = vp.x + lateral·cos a + d·sin a`,
//! `y = vp.y + d·cos a − lateral·sin a`. A patch whose depth is 0 is invalid.
//!
//! Files are opened once; each dataset's location is resolved on first use and memoised, and the
//! (contiguous, as h5py writes them) datasets are then read with one positioned read each.

mod reader;

use crate::{Objects, Observation, ObservationSource, ObserveError, Patches};
use reader::{decode_floats, u16_at, Elem, Entry, H5File};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use vln_scans::{ScanError, ScanSet};

pub const DEFAULT_VIEW_FILE: &str = "pth_vit_base_patch16_224_imagenet.hdf5";
pub const DEFAULT_GRID_FILE: &str = "clip_p32.hdf5";
pub const DEFAULT_DEPTH_FILE: &str = "depth.hdf5";
pub const DEFAULT_VIEWPOINT_INFO: &str = "viewpoint_info.json";
pub const DEFAULT_OBJECT_FILE: &str = "obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5";

pub use vln_scans::NUM_VIEWS;
/// Horizon (elevation 0) views with grid features: absolute view indices 12..24.
pub const GRID_VIEWS: usize = 12;
/// First absolute view index of the horizon row.
pub const FIRST_GRID_VIEW: usize = 12;
/// Patches per side of a view's grid (CLIP ViT-B/32 at 224 px).
pub const PATCH_SIDE: usize = 7;
pub const PATCHES_PER_VIEW: usize = PATCH_SIDE * PATCH_SIDE;
/// Patches per observation (12 × 49).
pub const PATCHES: usize = GRID_VIEWS * PATCHES_PER_VIEW;
/// Tokens per view in `clip_p32.hdf5`: CLS + 49 patches.
pub const GRID_TOKENS: usize = 1 + PATCHES_PER_VIEW;
/// Side of a depth image, pixels.
pub const DEPTH_SIDE: usize = 128;
/// Depth units per metre (0.25 mm units).
pub const DEPTH_PER_METRE: f64 = 4000.0;
/// Depth pixel row/column sampled for patch row/column k: `9 + 18k`.
pub const DEPTH_SAMPLES: [usize; PATCH_SIDE] = [9, 27, 45, 63, 81, 99, 117];

/// File names (relative to the feature folder, or absolute) and widths.
#[derive(Clone)]
pub struct UpstreamOptions {
    pub view_file: PathBuf,
    pub grid_file: PathBuf,
    pub depth_file: PathBuf,
    /// Viewpoint positions; when the file is absent, positions come from [`Self::scans`].
    pub viewpoint_info: PathBuf,
    /// REVERIE object features; `None` (the default) serves no objects. The upstream file lives
    /// in `REVERIE/features/`, so give it relative to the feature folder or absolute.
    pub object_file: Option<PathBuf>,
    /// Leading columns of the view features kept (the file may hold 768 + 1000 logits).
    pub view_dim: usize,
    /// Leading columns of the grid tokens kept.
    pub grid_dim: usize,
    /// Leading columns of the object features kept.
    pub obj_dim: usize,
    /// Objects kept per viewpoint (upstream: 20).
    pub max_objects: usize,
    /// Connectivity graphs: the position source when `viewpoint_info` is absent, and the
    /// fallback for viewpoints it lacks.
    pub scans: Option<Arc<ScanSet>>,
    /// Resolve every key of every file at open ([`UpstreamFeatures::index_all`], default) rather
    /// than on first use of each key. Measured with 10k keys per file: ~0.3 s at open for four
    /// files, against ~1 ms per file at each key's first use when lazy.
    pub index_on_open: bool,
}

impl Default for UpstreamOptions {
    fn default() -> Self {
        UpstreamOptions {
            view_file: DEFAULT_VIEW_FILE.into(),
            grid_file: DEFAULT_GRID_FILE.into(),
            depth_file: DEFAULT_DEPTH_FILE.into(),
            viewpoint_info: DEFAULT_VIEWPOINT_INFO.into(),
            object_file: None,
            view_dim: 768,
            grid_dim: 768,
            obj_dim: 768,
            max_objects: 20,
            scans: None,
            index_on_open: true,
        }
    }
}

impl std::fmt::Debug for UpstreamOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UpstreamOptions")
            .field("view_file", &self.view_file)
            .field("grid_file", &self.grid_file)
            .field("depth_file", &self.depth_file)
            .field("viewpoint_info", &self.viewpoint_info)
            .field("object_file", &self.object_file)
            .field("view_dim", &self.view_dim)
            .field("grid_dim", &self.grid_dim)
            .field("obj_dim", &self.obj_dim)
            .field("max_objects", &self.max_objects)
            .field("scans", &self.scans.as_ref().map(|s| s.dir().to_path_buf()))
            .field("index_on_open", &self.index_on_open)
            .finish()
    }
}

#[derive(serde::Deserialize)]
struct InfoPos {
    x: f64,
    y: f64,
    z: f64,
}

/// Upstream GridMM/DUET feature files as an [`ObservationSource`].
pub struct UpstreamFeatures {
    views: H5File,
    grid: H5File,
    depth: H5File,
    objects: Option<H5File>,
    info: Option<HashMap<String, [f64; 3]>>,
    opts: UpstreamOptions,
}

impl std::fmt::Debug for UpstreamFeatures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UpstreamFeatures")
            .field("opts", &self.opts)
            .finish_non_exhaustive()
    }
}

fn shape_err(path: &Path, key: &str, expected: impl Into<String>, got: &[usize]) -> ObserveError {
    ObserveError::Shape {
        path: path.to_path_buf(),
        key: key.to_string(),
        expected: expected.into(),
        got: got.to_vec(),
    }
}

fn invalid(path: &Path, key: &str, msg: impl Into<String>) -> ObserveError {
    ObserveError::Invalid {
        path: path.to_path_buf(),
        key: key.to_string(),
        msg: msg.into(),
    }
}

fn need_float(file: &H5File, key: &str, e: &Entry) -> Result<(), ObserveError> {
    if e.ty.elem.is_float() {
        Ok(())
    } else {
        Err(invalid(
            &file.path,
            key,
            format!(
                "expected float16/float32/float64 features, got {}",
                e.ty.elem.name()
            ),
        ))
    }
}

/// Appends `rows` rows of the first `keep` of `row_elems` floats each (after skipping `skip`
/// leading elements of every row) from `buf` to `out`.
fn gather_floats(
    e: &Entry,
    buf: &[u8],
    rows: usize,
    row_elems: usize,
    skip: usize,
    keep: usize,
    out: &mut Vec<f32>,
) {
    let sz = e.ty.size;
    if keep == row_elems {
        decode_floats(&buf[skip * sz..(skip + rows * row_elems) * sz], e.ty, out);
        return;
    }
    out.reserve(rows * keep);
    for r in 0..rows {
        let start = (r * row_elems + skip) * sz;
        decode_floats(&buf[start..start + keep * sz], e.ty, out);
    }
}

/// Index of the first non-finite value, if any.
fn first_non_finite(v: &[f32]) -> Option<usize> {
    // Exponent all ones = Inf or NaN. Branch-free per block so the scan vectorises.
    let bad = |x: &f32| (x.to_bits() & 0x7f80_0000) == 0x7f80_0000;
    if v.chunks(256)
        .all(|c| !c.iter().fold(false, |acc, x| acc | bad(x)))
    {
        None
    } else {
        v.iter().position(bad)
    }
}

/// Places the 12 × 49 grid patches on the floor plane (spec 2.3).
///
/// `depth[v·49 + r·7 + c]` is the raw depth (0.25 mm units) sampled at pixel row `9 + 18r`,
/// column `9 + 18c` of horizon view `v` (absolute view `12 + v`, heading `v·30°`, clockwise from
/// +y). Returns world xy and validity (depth > 0) per patch.
pub fn project_patches(depth: &[u16], origin: [f64; 2]) -> (Vec<[f32; 2]>, Vec<bool>) {
    assert_eq!(
        depth.len(),
        PATCHES,
        "project_patches takes 12 × 49 depth samples"
    );
    let tan30 = (30f64).to_radians().tan();
    let mut xy = Vec::with_capacity(PATCHES);
    let mut valid = Vec::with_capacity(PATCHES);
    for v in 0..GRID_VIEWS {
        let a = (v as f64 * 30.0).to_radians();
        let (sin_a, cos_a) = a.sin_cos();
        for r in 0..PATCH_SIDE {
            for c in 0..PATCH_SIDE {
                let raw = depth[v * PATCHES_PER_VIEW + r * PATCH_SIDE + c];
                let d = raw as f64 / DEPTH_PER_METRE;
                let lateral = d * ((2.0 * c as f64 - 6.0) / 7.0) * tan30;
                let rel_x = lateral * cos_a + d * sin_a;
                let rel_y = d * cos_a - lateral * sin_a;
                xy.push([(origin[0] + rel_x) as f32, (origin[1] + rel_y) as f32]);
                valid.push(raw != 0);
            }
        }
    }
    (xy, valid)
}

impl UpstreamFeatures {
    /// Opens the feature files in `dir` (names and widths from `opts`).
    ///
    /// Fails, naming the file, if a feature file is missing or not HDF5, if
    /// `viewpoint_info.json` is malformed (line and column), or if there is neither a
    /// `viewpoint_info.json` nor a connectivity graph (`opts.scans`) to place viewpoints.
    pub fn open(dir: &Path, opts: UpstreamOptions) -> Result<UpstreamFeatures, ObserveError> {
        if opts.view_dim == 0 || opts.grid_dim == 0 || opts.obj_dim == 0 {
            return Err(ObserveError::Io {
                path: dir.to_path_buf(),
                msg: "feature widths must be positive".into(),
            });
        }
        let views = H5File::open(&dir.join(&opts.view_file), false)?;
        let grid = H5File::open(&dir.join(&opts.grid_file), false)?;
        let depth = H5File::open(&dir.join(&opts.depth_file), false)?;
        let objects = match &opts.object_file {
            Some(p) => Some(H5File::open(&dir.join(p), true)?),
            None => None,
        };
        let info_path = dir.join(&opts.viewpoint_info);
        let info = if info_path.is_file() {
            Some(Self::read_info(&info_path)?)
        } else if opts.scans.is_none() {
            return Err(ObserveError::Io {
                path: info_path,
                msg: "no such file, and no connectivity graph (UpstreamOptions::scans) to place viewpoints".into(),
            });
        } else {
            None
        };
        let src = UpstreamFeatures {
            views,
            grid,
            depth,
            objects,
            info,
            opts,
        };
        if src.opts.index_on_open {
            src.index_all()?;
        }
        Ok(src)
    }

    /// Resolves every key of every file now (one walk per file) instead of on first use.
    /// hdf5-pure finds a dataset by name by walking the whole root group, so with ~10k keys
    /// a first lookup costs about a millisecond per file; this pays that walk once. Returns
    /// the number of datasets indexed per file (views, grid, depth, objects).
    pub fn index_all(&self) -> Result<[usize; 4], ObserveError> {
        Ok([
            self.views.index_all()?,
            self.grid.index_all()?,
            self.depth.index_all()?,
            match &self.objects {
                Some(f) => f.index_all()?,
                None => 0,
            },
        ])
    }

    fn read_info(path: &Path) -> Result<HashMap<String, [f64; 3]>, ObserveError> {
        let text = std::fs::read_to_string(path).map_err(|e| ObserveError::Io {
            path: path.to_path_buf(),
            msg: e.to_string(),
        })?;
        let raw: HashMap<String, InfoPos> = vln_data::io::parse_json(text.as_bytes(), path)
            .map_err(|e| ObserveError::Scan(ScanError::File(e)))?;
        Ok(raw.into_iter().map(|(k, p)| (k, [p.x, p.y, p.z])).collect())
    }

    pub fn options(&self) -> &UpstreamOptions {
        &self.opts
    }

    /// Position (x, y, z) of a viewpoint: `viewpoint_info.json` first, then the connectivity
    /// graph. An unknown viewpoint is `ObserveError::Scan(ScanError::UnknownViewpoint)` (or
    /// `UnknownScan` when the graph has no such scan).
    pub fn position(&self, scan: &str, vp: &str) -> Result<[f64; 3], ObserveError> {
        if let Some(info) = &self.info {
            if let Some(p) = info.get(&format!("{scan}_{vp}")) {
                return Ok(*p);
            }
        }
        match &self.opts.scans {
            Some(scans) => {
                let s = scans.get(scan)?;
                let p = s.viewpoint(s.index_of(vp)?).pos;
                Ok([p.x, p.y, p.z])
            }
            None => Err(ObserveError::Scan(ScanError::UnknownViewpoint {
                scan: scan.to_string(),
                viewpoint: vp.to_string(),
            })),
        }
    }

    /// The 36 × `view_dim` view features.
    pub fn view_features(&self, key: &str) -> Result<Vec<f32>, ObserveError> {
        let f = &self.views;
        let e = f.entry(key)?;
        let dim = self.opts.view_dim;
        if e.shape.len() != 2 || e.shape[0] != NUM_VIEWS || e.shape[1] < dim {
            return Err(shape_err(&f.path, key, format!("(36, >={dim})"), &e.shape));
        }
        need_float(f, key, &e)?;
        let mut out = Vec::with_capacity(NUM_VIEWS * dim);
        f.with_rows(key, &e, 0..NUM_VIEWS, |buf| {
            gather_floats(&e, buf, NUM_VIEWS, e.shape[1], 0, dim, &mut out)
        })?;
        if let Some(i) = first_non_finite(&out) {
            return Err(invalid(
                &f.path,
                key,
                format!(
                    "non-finite feature value {} at view {}, column {}",
                    out[i],
                    i / dim,
                    i % dim
                ),
            ));
        }
        Ok(out)
    }

    /// The 588 × `grid_dim` patch features (CLS dropped), view-major.
    pub fn grid_features(&self, key: &str) -> Result<Vec<f32>, ObserveError> {
        let f = &self.grid;
        let e = f.entry(key)?;
        let dim = self.opts.grid_dim;
        if e.shape.len() != 3
            || e.shape[0] != GRID_VIEWS
            || e.shape[1] < GRID_TOKENS
            || e.shape[2] < dim
        {
            return Err(shape_err(
                &f.path,
                key,
                format!("(12, >=50, >={dim})"),
                &e.shape,
            ));
        }
        need_float(f, key, &e)?;
        let (tokens, width) = (e.shape[1], e.shape[2]);
        let mut out = Vec::with_capacity(PATCHES * dim);
        f.with_rows(key, &e, 0..GRID_VIEWS, |buf| {
            for v in 0..GRID_VIEWS {
                // Tokens 1..50 of view v: 49 rows of `width`, after the CLS token.
                let view = &buf[v * tokens * width * e.ty.size..];
                gather_floats(&e, view, PATCHES_PER_VIEW, width, width, dim, &mut out);
            }
        })?;
        if let Some(i) = first_non_finite(&out) {
            let (p, j) = (i / dim, i % dim);
            return Err(invalid(
                &f.path,
                key,
                format!(
                    "non-finite feature value {} at view {}, patch {}, column {j}",
                    out[i],
                    p / PATCHES_PER_VIEW,
                    p % PATCHES_PER_VIEW
                ),
            ));
        }
        Ok(out)
    }

    /// The 12 × 49 raw depth samples, view-major (see [`project_patches`]).
    pub fn depth_samples(&self, key: &str) -> Result<Vec<u16>, ObserveError> {
        let f = &self.depth;
        let e = f.entry(key)?;
        let s = &e.shape;
        let px = DEPTH_SIDE * DEPTH_SIDE;
        let layout_ok = match s.as_slice() {
            [n, p] => *p == px && (*n == NUM_VIEWS || *n == GRID_VIEWS),
            [n, h, w] => {
                *h == DEPTH_SIDE && *w == DEPTH_SIDE && (*n == NUM_VIEWS || *n == GRID_VIEWS)
            }
            [n, h, w, 1] => {
                *h == DEPTH_SIDE && *w == DEPTH_SIDE && (*n == NUM_VIEWS || *n == GRID_VIEWS)
            }
            _ => false,
        };
        if !layout_ok {
            return Err(shape_err(
                &f.path,
                key,
                "(36 or 12, 128, 128[, 1]) or (36 or 12, 16384)",
                s,
            ));
        }
        if e.ty.elem != Elem::U16 {
            return Err(invalid(
                &f.path,
                key,
                format!("expected uint16 depth, got {}", e.ty.elem.name()),
            ));
        }
        // 36 views: the horizon row is views 12..24; 12 views: the file holds only that row.
        let first = if s[0] == NUM_VIEWS {
            FIRST_GRID_VIEW
        } else {
            0
        };
        let mut out = Vec::with_capacity(PATCHES);
        f.with_rows(key, &e, first..first + GRID_VIEWS, |buf| {
            for v in 0..GRID_VIEWS {
                for &row in &DEPTH_SAMPLES {
                    for &col in &DEPTH_SAMPLES {
                        out.push(u16_at(buf, e.ty, v * px + row * DEPTH_SIDE + col));
                    }
                }
            }
        })?;
        Ok(out)
    }

    /// REVERIE object candidates, `None` when no object file is configured. A viewpoint the
    /// file has no entry for has no objects (as upstream's `ObjectFeatureDB`).
    pub fn objects(&self, key: &str) -> Result<Option<Objects>, ObserveError> {
        let Some(f) = &self.objects else {
            return Ok(None);
        };
        let dim = self.opts.obj_dim;
        let Some(e) = f.find(key)? else {
            return Ok(Some(Objects {
                dim,
                ..Objects::default()
            }));
        };
        if e.shape.len() != 2 || e.shape[1] < dim {
            return Err(shape_err(
                &f.path,
                key,
                format!("(n_obj, >={dim})"),
                &e.shape,
            ));
        }
        need_float(f, key, &e)?;
        let n_all = e.shape[0];
        let n = n_all.min(self.opts.max_objects);
        let mut feats = Vec::new();
        if n > 0 {
            f.with_rows(key, &e, 0..n, |buf| {
                gather_floats(&e, buf, n, e.shape[1], 0, dim, &mut feats)
            })?;
            if let Some(i) = first_non_finite(&feats) {
                return Err(invalid(
                    &f.path,
                    key,
                    format!(
                        "non-finite feature value {} at object {}, column {}",
                        feats[i],
                        i / dim,
                        i % dim
                    ),
                ));
            }
        }
        let attrs = f.attrs(key, &e)?;
        let pairs = |name: &str| -> Result<Vec<[f32; 2]>, ObserveError> {
            let a = attrs
                .get(name)
                .ok_or_else(|| invalid(&f.path, key, format!("missing attribute {name:?}")))?;
            let v = a.to_f64s().ok_or_else(|| {
                invalid(
                    &f.path,
                    key,
                    format!("attribute {name:?} is {}, expected numbers", a.type_name()),
                )
            })?;
            if v.len() != 2 * n_all {
                return Err(invalid(
                    &f.path,
                    key,
                    format!(
                        "attribute {name:?} holds {} numbers, expected {n_all} × 2",
                        v.len()
                    ),
                ));
            }
            if let Some(x) = v.iter().find(|x| !x.is_finite()) {
                return Err(invalid(
                    &f.path,
                    key,
                    format!("attribute {name:?} holds a non-finite value {x}"),
                ));
            }
            Ok(v.chunks_exact(2)
                .take(n)
                .map(|p| [p[0] as f32, p[1] as f32])
                .collect())
        };
        let directions = pairs("directions")?;
        let sizes = pairs("sizes")?;
        let ids_attr = attrs
            .get("obj_ids")
            .ok_or_else(|| invalid(&f.path, key, "missing attribute \"obj_ids\""))?;
        let ids: Vec<String> = if let Some(s) = ids_attr.as_strings() {
            s.to_vec()
        } else if let Some(v) = ids_attr.to_i64s() {
            v.iter().map(|x| x.to_string()).collect()
        } else {
            return Err(invalid(
                &f.path,
                key,
                format!(
                    "attribute \"obj_ids\" is {}, expected strings or integers",
                    ids_attr.type_name()
                ),
            ));
        };
        if ids.len() != n_all {
            return Err(invalid(
                &f.path,
                key,
                format!(
                    "attribute \"obj_ids\" holds {} ids, expected {n_all}",
                    ids.len()
                ),
            ));
        }
        let ids = ids.into_iter().take(n).collect();
        Ok(Some(Objects {
            feats,
            dim,
            directions,
            sizes,
            ids,
        }))
    }
}

impl ObservationSource for UpstreamFeatures {
    fn setting(&self) -> String {
        let obj = if self.objects.is_some() {
            ", REVERIE objects"
        } else {
            ""
        };
        format!(
            "image features (upstream GridMM HDF5: ViT-B/16 views, CLIP ViT-B/32 grid, depth{obj})"
        )
    }

    fn view_dim(&self) -> usize {
        self.opts.view_dim
    }

    fn grid_dim(&self) -> usize {
        self.opts.grid_dim
    }

    fn obj_dim(&self) -> Option<usize> {
        self.objects.as_ref().map(|_| self.opts.obj_dim)
    }

    fn observe(&self, scan: &str, vp: &str) -> Result<Observation, ObserveError> {
        let pos = self.position(scan, vp)?;
        let key = format!("{scan}_{vp}");
        let views = self.view_features(&key)?;
        let feats = self.grid_features(&key)?;
        let depth = self.depth_samples(&key)?;
        let (xy, valid) = project_patches(&depth, [pos[0], pos[1]]);
        let objects = self.objects(&key)?;
        Ok(Observation {
            views,
            view_dim: self.opts.view_dim,
            patches: Patches {
                feats,
                dim: self.opts.grid_dim,
                xy,
                valid,
            },
            objects,
            origin: Some(pos),
        })
    }
}
