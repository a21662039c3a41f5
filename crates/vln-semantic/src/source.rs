//! [`SemanticFeatures`]: the [`ObservationSource`] over a cache written by
//! [`crate::build_cache`]. The file is read and validated once at [`SemanticFeatures::open`]
//! (offsets, index ranges, finiteness); `observe` assembles the feature
//! layout of the crate docs from the stored records.

use crate::build::{CacheIndex, CacheStats, INDEX_KEY};
use crate::minilm::MINILM_DIM;
use crate::{SemanticError, CACHE_VERSION, GRID_DIM, OBJ_DIM, SETTING, SIGMA_M, VIEW_DIM};
use safetensors::tensor::Dtype;
use safetensors::SafeTensors;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use vln_observe::{Objects, Observation, ObservationSource, ObserveError, Patches};
use vln_scans::{ScanError, NUM_VIEWS};

/// Semantic-perception observations read from a feature cache.
pub struct SemanticFeatures {
    path: PathBuf,
    index: CacheIndex,
    /// scan → (first viewpoint row, viewpoint id → row)
    rows: HashMap<String, HashMap<String, usize>>,
    emb: Vec<f32>,
    vp_pos: Vec<f32>,
    los_off: Vec<u32>,
    los_name: Vec<u32>,
    los_xyz: Vec<f32>,
    los_geo: Vec<f32>,
    los_views: Vec<u64>,
    cand_off: Vec<u32>,
    cand_view: Vec<u8>,
    cand_geo: Vec<f32>,
    obj_off: Vec<u32>,
    obj_name: Vec<u32>,
    obj_geo: Vec<f32>,
    obj_size: Vec<f32>,
}

fn bad(path: &Path, msg: impl Into<String>) -> SemanticError {
    SemanticError::Malformed {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

struct Reader<'a> {
    st: &'a SafeTensors<'a>,
    path: &'a Path,
}

impl Reader<'_> {
    fn raw(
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

    fn f32(&self, name: &str, rows: usize, cols: usize) -> Result<Vec<f32>, SemanticError> {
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

    fn u32(&self, name: &str) -> Result<Vec<u32>, SemanticError> {
        let (b, _) = self.raw(name, Dtype::U32, None)?;
        Ok(b.chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }

    fn u64(&self, name: &str) -> Result<Vec<u64>, SemanticError> {
        let (b, _) = self.raw(name, Dtype::U64, None)?;
        Ok(b.chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect())
    }

    fn u8(&self, name: &str) -> Result<Vec<u8>, SemanticError> {
        Ok(self.raw(name, Dtype::U8, None)?.0)
    }

    /// CSR offsets: `nv + 1` entries, starting at 0, non-decreasing, ending at `len`.
    fn offsets(&self, name: &str, nv: usize) -> Result<Vec<u32>, SemanticError> {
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

impl SemanticFeatures {
    /// Opens and validates a cache file (or a directory holding [`crate::CACHE_FILE`]).
    pub fn open(path: &Path) -> Result<Self, SemanticError> {
        let path = if path.is_dir() {
            path.join(crate::CACHE_FILE)
        } else {
            path.to_path_buf()
        };
        if !path.is_file() {
            return Err(SemanticError::Missing {
                what: "semantic feature cache (build it with `dart-vln features build`)".into(),
                path,
            });
        }
        let bytes = std::fs::read(&path).map_err(|e| SemanticError::io(&path, e))?;
        let (_, meta) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| bad(&path, format!("not a safetensors file: {e}")))?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| bad(&path, format!("not a safetensors file: {e}")))?;
        let text = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(INDEX_KEY))
            .ok_or_else(|| {
                bad(
                    &path,
                    format!("no {INDEX_KEY:?} metadata: not a semantic feature cache"),
                )
            })?;
        let index: CacheIndex =
            serde_json::from_str(text).map_err(|e| bad(&path, format!("index: {e}")))?;
        if index.version != CACHE_VERSION || index.minilm_dim != MINILM_DIM {
            return Err(bad(
                &path,
                format!("cache version {} / dim {} (this build reads version {CACHE_VERSION} / dim {MINILM_DIM}): rebuild it", index.version, index.minilm_dim),
            ));
        }
        let nv = index.viewpoints.len();
        if index.scans.iter().map(|s| s.1).sum::<usize>() != nv {
            return Err(bad(
                &path,
                "index: scan viewpoint counts do not add up to the viewpoint list",
            ));
        }
        let r = Reader {
            st: &st,
            path: &path,
        };
        let nn = index.names.len();
        let emb = r.f32("names.emb", nn, MINILM_DIM)?;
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
            || index.obj_ids.len() != k
        {
            return Err(bad(&path, "record arrays disagree with their offsets"));
        }
        if los_name.iter().chain(&obj_name).any(|&i| i as usize >= nn) {
            return Err(bad(&path, format!("name index out of range (names: {nn})")));
        }
        if cand_view.iter().any(|&v| v as usize >= NUM_VIEWS)
            || los_views.iter().any(|&b| b >> NUM_VIEWS != 0)
        {
            return Err(bad(&path, "view index out of range"));
        }
        let mut rows: HashMap<String, HashMap<String, usize>> = HashMap::new();
        let mut at = 0;
        for (scan, n) in &index.scans {
            let mut m = HashMap::with_capacity(*n);
            for vp in &index.viewpoints[at..at + n] {
                if m.insert(vp.clone(), m.len() + at).is_some() {
                    return Err(bad(&path, format!("scan {scan}: duplicate viewpoint {vp}")));
                }
            }
            at += n;
            if rows.insert(scan.clone(), m).is_some() {
                return Err(bad(&path, format!("duplicate scan {scan}")));
            }
        }
        Ok(SemanticFeatures {
            path,
            index,
            rows,
            emb,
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

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Scan ids in the cache.
    pub fn scans(&self) -> impl Iterator<Item = &str> {
        self.index.scans.iter().map(|s| s.0.as_str())
    }

    /// Viewpoint ids of a scan, in connectivity order.
    pub fn viewpoints(&self, scan: &str) -> Option<&[String]> {
        let mut at = 0;
        for (s, n) in &self.index.scans {
            if s == scan {
                return Some(&self.index.viewpoints[at..at + n]);
            }
            at += n;
        }
        None
    }

    /// Camera position (scan frame, metres) of a viewpoint.
    pub fn camera_position(&self, scan: &str, vp: &str) -> Result<[f32; 3], ObserveError> {
        let r = self.row(scan, vp)?;
        Ok([
            self.vp_pos[3 * r],
            self.vp_pos[3 * r + 1],
            self.vp_pos[3 * r + 2],
        ])
    }

    /// Statistics recorded at build time.
    pub fn stats(&self) -> &CacheStats {
        &self.index.stats
    }

    /// The distinct object names, in name-index order.
    pub fn names(&self) -> &[String] {
        &self.index.names
    }

    /// The stored MiniLM embedding of name `k`.
    pub fn name_embedding(&self, k: usize) -> &[f32] {
        &self.emb[k * MINILM_DIM..(k + 1) * MINILM_DIM]
    }

    fn row(&self, scan: &str, vp: &str) -> Result<usize, ObserveError> {
        let m = self.rows.get(scan).ok_or_else(|| ScanError::UnknownScan {
            scan: scan.to_string(),
            path: self.path.clone(),
        })?;
        Ok(*m.get(vp).ok_or_else(|| ScanError::UnknownViewpoint {
            scan: scan.to_string(),
            viewpoint: vp.to_string(),
        })?)
    }

    fn assemble(&self, r: usize) -> Observation {
        let d = MINILM_DIM;
        let mut views = vec![0f32; NUM_VIEWS * VIEW_DIM];
        let mut nearest = [f32::INFINITY; NUM_VIEWS];
        let (l0, l1) = (self.los_off[r] as usize, self.los_off[r + 1] as usize);
        let mut patches = Patches {
            feats: Vec::with_capacity((l1 - l0) * GRID_DIM),
            dim: GRID_DIM,
            xy: Vec::new(),
            valid: Vec::new(),
        };
        for j in l0..l1 {
            let e = self.name_embedding(self.los_name[j] as usize);
            let g = &self.los_geo[4 * j..4 * j + 4];
            let (dist, dz) = (g[2], g[3]);
            let w = (-dist / SIGMA_M).exp();
            let mut bits = self.los_views[j];
            while bits != 0 {
                let ix = bits.trailing_zeros() as usize;
                bits &= bits - 1;
                let row = &mut views[ix * VIEW_DIM..(ix + 1) * VIEW_DIM];
                for (o, &x) in row[..d].iter_mut().zip(e) {
                    *o += w * x;
                }
                // Records are sorted by distance, so the first object of a view is its nearest.
                if dist < nearest[ix] {
                    nearest[ix] = dist;
                    row[d..2 * d].copy_from_slice(e);
                    row[2 * d + 1] = w;
                    row[2 * d + 2] = dz;
                }
                row[2 * d] += 1.0; // count, turned into ln(1 + n) below
                row[2 * d + 7] += w;
            }
            patches.feats.extend_from_slice(e);
            patches.feats.extend([dz, dist]);
            patches
                .xy
                .push([self.los_xyz[3 * j], self.los_xyz[3 * j + 1]]);
            patches.valid.push(true);
        }
        for ix in 0..NUM_VIEWS {
            let c = &mut views[ix * VIEW_DIM + 2 * d];
            *c = c.ln_1p();
        }
        for j in self.cand_off[r] as usize..self.cand_off[r + 1] as usize {
            let ix = self.cand_view[j] as usize;
            let g = &self.cand_geo[4 * j..4 * j + 4];
            let row = &mut views[ix * VIEW_DIM + 2 * d..(ix + 1) * VIEW_DIM];
            if row[3] == 0.0 || g[2] < row[4] {
                row[4] = g[2];
                row[5] = g[3];
            }
            row[3] = 1.0;
            row[6] += 1.0;
        }
        let (o0, o1) = (self.obj_off[r] as usize, self.obj_off[r + 1] as usize);
        let mut objects = Objects {
            feats: Vec::with_capacity((o1 - o0) * OBJ_DIM),
            dim: OBJ_DIM,
            ..Default::default()
        };
        for j in o0..o1 {
            let g = &self.obj_geo[4 * j..4 * j + 4];
            objects
                .feats
                .extend_from_slice(self.name_embedding(self.obj_name[j] as usize));
            objects.feats.extend([g[2], g[3]]);
            objects.directions.push([g[0], g[1]]);
            objects
                .sizes
                .push([self.obj_size[2 * j], self.obj_size[2 * j + 1]]);
            objects.ids.push(self.index.obj_ids[j].clone());
        }
        Observation {
            views,
            view_dim: VIEW_DIM,
            patches,
            objects: Some(objects),
        }
    }
}

impl ObservationSource for SemanticFeatures {
    fn setting(&self) -> String {
        SETTING.to_string()
    }

    fn view_dim(&self) -> usize {
        VIEW_DIM
    }

    fn grid_dim(&self) -> usize {
        GRID_DIM
    }

    fn obj_dim(&self) -> Option<usize> {
        Some(OBJ_DIM)
    }

    fn observe(&self, scan: &str, vp: &str) -> Result<Observation, ObserveError> {
        Ok(self.assemble(self.row(scan, vp)?))
    }
}
