//! The flat record arrays of a feature cache, shared by the writer ([`crate::build`]) and the
//! reader ([`crate::source`]), so that each tensor's name, dtype and shape is written down once;
//! and the file handling both caches (semantic, caption) share: the safetensors file with a
//! JSON index in its metadata, its version check and its scan → viewpoint → row map.
//!
//! Records are CSR-style: `*.off` holds `nv + 1` offsets into the per-record arrays of one kind
//! (`los` line-of-sight objects, `cand` navigable candidates, `obj` REVERIE object candidates).

use crate::SemanticError;
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use vln_scans::NUM_VIEWS;
use vln_text::MINILM_DIM;

/// One tensor of a cache file: name, dtype, shape, little-endian bytes.
pub(crate) type Entry<'n> = (&'n str, Dtype, Vec<usize>, Vec<u8>);

/// The bytes of a cache file holding `tensors` and `index` (JSON) under metadata `key`.
pub(crate) fn serialize_cache(
    tensors: &[Entry<'_>],
    key: &str,
    index: &impl serde::Serialize,
) -> Result<Vec<u8>, String> {
    let views = tensors
        .iter()
        .map(|(n, dt, shape, data)| {
            TensorView::new(*dt, shape.clone(), data)
                .map(|v| (*n, v))
                .map_err(|e| format!("{n}: {e}"))
        })
        .collect::<Result<Vec<_>, String>>()?;
    let meta = serde_json::to_string(index).map_err(|e| e.to_string())?;
    let info = HashMap::from([(key.to_string(), meta)]);
    safetensors::serialize(views, Some(info)).map_err(|e| e.to_string())
}

/// The file at `path` (or `path/file` for a directory) and its bytes; `what` names the cache
/// and how to build it when the file is missing.
pub(crate) fn read_cache_file(
    path: &Path,
    file: &str,
    what: &str,
) -> Result<(PathBuf, Vec<u8>), SemanticError> {
    let path = if path.is_dir() {
        path.join(file)
    } else {
        path.to_path_buf()
    };
    if !path.is_file() {
        return Err(SemanticError::Missing {
            what: what.into(),
            path,
        });
    }
    let bytes = std::fs::read(&path).map_err(|e| SemanticError::io(&path, e))?;
    Ok((path, bytes))
}

/// The tensors of a cache's `bytes` and its JSON index under metadata `key` (`kind` names the
/// cache in the error when the key is absent).
pub(crate) fn parse_cache<'b, T: serde::de::DeserializeOwned>(
    bytes: &'b [u8],
    path: &Path,
    key: &str,
    kind: &str,
) -> Result<(SafeTensors<'b>, T), SemanticError> {
    let not_st =
        |e: safetensors::SafeTensorError| bad(path, format!("not a safetensors file: {e}"));
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(not_st)?;
    let st = SafeTensors::deserialize(bytes).map_err(not_st)?;
    let text = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(key))
        .ok_or_else(|| bad(path, format!("no {key:?} metadata: not a {kind}")))?;
    let index = serde_json::from_str(text).map_err(|e| bad(path, format!("index: {e}")))?;
    Ok((st, index))
}

/// Refuses a cache of another format version or embedding width.
pub(crate) fn check_version(
    path: &Path,
    version: u32,
    dim: usize,
    want: u32,
) -> Result<(), SemanticError> {
    if version != want || dim != MINILM_DIM {
        return Err(bad(
            path,
            format!("cache version {version} / dim {dim} (this build reads version {want} / dim {MINILM_DIM}): rebuild it"),
        ));
    }
    Ok(())
}

/// scan → viewpoint id → row of a cache.
pub(crate) type Rows = HashMap<String, HashMap<String, usize>>;

/// The row of `vp` of `scan` in `rows` (of the cache at `path`), or an error naming the unknown
/// scan or viewpoint.
pub(crate) fn lookup_row(
    rows: &Rows,
    path: &Path,
    scan: &str,
    vp: &str,
) -> Result<usize, vln_observe::ObserveError> {
    let m = rows
        .get(scan)
        .ok_or_else(|| vln_scans::ScanError::UnknownScan {
            scan: scan.to_string(),
            path: path.to_path_buf(),
        })?;
    Ok(*m
        .get(vp)
        .ok_or_else(|| vln_scans::ScanError::UnknownViewpoint {
            scan: scan.to_string(),
            viewpoint: vp.to_string(),
        })?)
}

/// scan → viewpoint id → row, from the index's `(scan, count)` list and viewpoint list.
pub(crate) fn viewpoint_rows(
    path: &Path,
    scans: &[(String, usize)],
    viewpoints: &[String],
) -> Result<Rows, SemanticError> {
    if scans.iter().map(|s| s.1).sum::<usize>() != viewpoints.len() {
        return Err(bad(
            path,
            "index: scan viewpoint counts do not add up to the viewpoint list",
        ));
    }
    let mut rows = Rows::new();
    let mut at = 0;
    for (scan, n) in scans {
        let mut m = HashMap::with_capacity(*n);
        for vp in &viewpoints[at..at + n] {
            if m.insert(vp.clone(), m.len() + at).is_some() {
                return Err(bad(path, format!("scan {scan}: duplicate viewpoint {vp}")));
            }
        }
        at += n;
        if rows.insert(scan.clone(), m).is_some() {
            return Err(bad(path, format!("duplicate scan {scan}")));
        }
    }
    Ok(rows)
}

/// The cache's record arrays (the name embeddings and the JSON index travel beside them).
#[derive(Default)]
pub(crate) struct CacheArrays {
    /// `[nv, 3]` viewpoint positions.
    pub vp_pos: Vec<f32>,
    pub los_off: Vec<u32>,
    /// Name index of each line-of-sight object.
    pub los_name: Vec<u32>,
    /// `[m, 3]` world positions.
    pub los_xyz: Vec<f32>,
    /// `[m, 4]` geometry (see the crate docs).
    pub los_geo: Vec<f32>,
    /// View bitmask (bit `ix` set when the object is binned into view `ix`).
    pub los_views: Vec<u64>,
    pub cand_off: Vec<u32>,
    pub cand_view: Vec<u8>,
    /// `[c, 4]`
    pub cand_geo: Vec<f32>,
    pub obj_off: Vec<u32>,
    pub obj_name: Vec<u32>,
    /// `[k, 4]`
    pub obj_geo: Vec<f32>,
    /// `[k, 2]` largest 2-D box (w, h).
    pub obj_size: Vec<f32>,
}

fn le_bytes<T: Copy, const N: usize>(v: &[T], f: impl Fn(T) -> [u8; N]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * N);
    for &x in v {
        out.extend_from_slice(&f(x));
    }
    out
}

impl CacheArrays {
    /// The arrays as safetensors entries (name, dtype, shape, little-endian bytes) for `nv`
    /// viewpoints.
    pub fn to_tensors(&self, nv: usize) -> Vec<Entry<'static>> {
        let f32b = |v: &[f32]| le_bytes(v, f32::to_le_bytes);
        let u32b = |v: &[u32]| le_bytes(v, u32::to_le_bytes);
        let (m, c, k) = (
            self.los_name.len(),
            self.cand_view.len(),
            self.obj_name.len(),
        );
        vec![
            ("vp.pos", Dtype::F32, vec![nv, 3], f32b(&self.vp_pos)),
            ("los.off", Dtype::U32, vec![nv + 1], u32b(&self.los_off)),
            ("los.name", Dtype::U32, vec![m], u32b(&self.los_name)),
            ("los.xyz", Dtype::F32, vec![m, 3], f32b(&self.los_xyz)),
            ("los.geo", Dtype::F32, vec![m, 4], f32b(&self.los_geo)),
            (
                "los.views",
                Dtype::U64,
                vec![self.los_views.len()],
                le_bytes(&self.los_views, u64::to_le_bytes),
            ),
            ("cand.off", Dtype::U32, vec![nv + 1], u32b(&self.cand_off)),
            ("cand.view", Dtype::U8, vec![c], self.cand_view.clone()),
            ("cand.geo", Dtype::F32, vec![c, 4], f32b(&self.cand_geo)),
            ("obj.off", Dtype::U32, vec![nv + 1], u32b(&self.obj_off)),
            ("obj.name", Dtype::U32, vec![k], u32b(&self.obj_name)),
            ("obj.geo", Dtype::F32, vec![k, 4], f32b(&self.obj_geo)),
            ("obj.size", Dtype::F32, vec![k, 2], f32b(&self.obj_size)),
        ]
    }

    /// Reads and validates the arrays of a cache with `nv` viewpoints, `nn` names and
    /// `n_obj_ids` REVERIE objIds in its index.
    pub fn read(
        r: &Reader<'_>,
        nv: usize,
        nn: usize,
        n_obj_ids: usize,
    ) -> Result<Self, SemanticError> {
        let vp_pos = r.f32("vp.pos", nv, 3)?;
        let los_off = r.offsets("los.off", nv)?;
        let m = *los_off.last().expect("nv + 1 offsets") as usize;
        let los_name = r.u32("los.name")?;
        let los_xyz = r.f32("los.xyz", m, 3)?;
        let los_geo = r.f32("los.geo", m, 4)?;
        let los_views = r.u64("los.views")?;
        let cand_off = r.offsets("cand.off", nv)?;
        let c = *cand_off.last().expect("nv + 1 offsets") as usize;
        let cand_view = r.u8("cand.view")?;
        let cand_geo = r.f32("cand.geo", c, 4)?;
        let obj_off = r.offsets("obj.off", nv)?;
        let k = *obj_off.last().expect("nv + 1 offsets") as usize;
        let obj_name = r.u32("obj.name")?;
        let obj_geo = r.f32("obj.geo", k, 4)?;
        let obj_size = r.f32("obj.size", k, 2)?;
        if los_name.len() != m
            || los_views.len() != m
            || cand_view.len() != c
            || obj_name.len() != k
            || n_obj_ids != k
        {
            return Err(bad(r.path, "record arrays disagree with their offsets"));
        }
        if los_name.iter().chain(&obj_name).any(|&i| i as usize >= nn) {
            return Err(bad(
                r.path,
                format!("name index out of range (names: {nn})"),
            ));
        }
        if cand_view.iter().any(|&v| v as usize >= NUM_VIEWS)
            || los_views.iter().any(|&b| b >> NUM_VIEWS != 0)
        {
            return Err(bad(r.path, "view index out of range"));
        }
        Ok(CacheArrays {
            vp_pos,
            los_off,
            los_name,
            los_xyz,
            los_geo,
            los_views,
            cand_off,
            cand_view,
            cand_geo,
            obj_off,
            obj_name,
            obj_geo,
            obj_size,
        })
    }
}

pub(crate) fn bad(path: &Path, msg: impl Into<String>) -> SemanticError {
    SemanticError::Malformed {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

pub(crate) struct Reader<'a> {
    pub st: &'a SafeTensors<'a>,
    pub path: &'a Path,
}

impl Reader<'_> {
    pub(crate) fn raw(
        &self,
        name: &str,
        dt: Dtype,
        cols: Option<usize>,
    ) -> Result<(Vec<u8>, usize), SemanticError> {
        let t = self
            .st
            .tensor(name)
            .map_err(|_| bad(self.path, format!("missing tensor {name:?}")))?;
        if t.dtype() != dt {
            return Err(bad(
                self.path,
                format!("tensor {name:?}: dtype {:?}, expected {dt:?}", t.dtype()),
            ));
        }
        let shape = t.shape();
        let ok = match cols {
            None => shape.len() == 1,
            Some(c) => shape.len() == 2 && shape[1] == c,
        };
        if !ok {
            return Err(bad(
                self.path,
                format!(
                    "tensor {name:?}: shape {shape:?}, expected [n{}]",
                    cols.map_or(String::new(), |c| format!(", {c}"))
                ),
            ));
        }
        Ok((t.data().to_vec(), shape[0]))
    }

    pub(crate) fn f32(
        &self,
        name: &str,
        rows: usize,
        cols: usize,
    ) -> Result<Vec<f32>, SemanticError> {
        let (b, n) = self.raw(name, Dtype::F32, Some(cols))?;
        if n != rows {
            return Err(bad(
                self.path,
                format!("tensor {name:?}: {n} rows, expected {rows}"),
            ));
        }
        let v: Vec<f32> = b
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(bad(
                self.path,
                format!("tensor {name:?}: non-finite value at row {}", i / cols),
            ));
        }
        Ok(v)
    }

    pub(crate) fn u32(&self, name: &str) -> Result<Vec<u32>, SemanticError> {
        let (b, _) = self.raw(name, Dtype::U32, None)?;
        Ok(b.chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }

    pub(crate) fn u64(&self, name: &str) -> Result<Vec<u64>, SemanticError> {
        let (b, _) = self.raw(name, Dtype::U64, None)?;
        Ok(b.chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect())
    }

    pub(crate) fn u8(&self, name: &str) -> Result<Vec<u8>, SemanticError> {
        Ok(self.raw(name, Dtype::U8, None)?.0)
    }

    /// CSR offsets: `nv + 1` entries, starting at 0, non-decreasing, ending at `len`.
    pub(crate) fn offsets(&self, name: &str, nv: usize) -> Result<Vec<u32>, SemanticError> {
        let off = self.u32(name)?;
        if off.len() != nv + 1 || off[0] != 0 || off.windows(2).any(|w| w[1] < w[0]) {
            return Err(bad(
                self.path,
                format!(
                    "tensor {name:?}: not {} non-decreasing offsets from 0",
                    nv + 1
                ),
            ));
        }
        Ok(off)
    }
}
