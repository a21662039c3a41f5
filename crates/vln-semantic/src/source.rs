//! [`SemanticFeatures`]: the [`ObservationSource`] over a cache written by
//! [`crate::build_cache`]. The file is read and validated once at [`SemanticFeatures::open`]
//! (offsets, index ranges, finiteness); `observe` assembles the feature
//! layout of the crate docs from the stored records.

use crate::arrays::{
    check_version, lookup_row, parse_cache, read_cache_file, viewpoint_rows, CacheArrays, Reader,
    Rows,
};
use crate::build::{CacheIndex, CacheStats, INDEX_KEY};
use crate::{SemanticError, CACHE_VERSION, GRID_DIM, OBJ_DIM, SETTING, SIGMA_M, VIEW_DIM};
use std::path::{Path, PathBuf};
use vln_observe::{Objects, Observation, ObservationSource, ObserveError, Patches};
use vln_scans::NUM_VIEWS;
use vln_text::MINILM_DIM;

/// Semantic-perception observations read from a feature cache.
pub struct SemanticFeatures {
    path: PathBuf,
    index: CacheIndex,
    /// scan → (first viewpoint row, viewpoint id → row)
    rows: Rows,
    emb: Vec<f32>,
    arrays: CacheArrays,
}

impl SemanticFeatures {
    /// Opens and validates a cache file (or a directory holding [`crate::CACHE_FILE`]).
    pub fn open(path: &Path) -> Result<Self, SemanticError> {
        let (path, bytes) = read_cache_file(
            path,
            crate::CACHE_FILE,
            "semantic feature cache (build it with `dart-vln features build`)",
        )?;
        let (st, index): (_, CacheIndex) =
            parse_cache(&bytes, &path, INDEX_KEY, "semantic feature cache")?;
        check_version(&path, index.version, index.minilm_dim, CACHE_VERSION)?;
        let rows = viewpoint_rows(&path, &index.scans, &index.viewpoints)?;
        let nv = index.viewpoints.len();
        let r = Reader {
            st: &st,
            path: &path,
        };
        let nn = index.names.len();
        let emb = r.f32("names.emb", nn, MINILM_DIM)?;
        let arrays = CacheArrays::read(&r, nv, nn, index.obj_ids.len())?;
        Ok(SemanticFeatures {
            path,
            index,
            rows,
            emb,
            arrays,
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
            self.arrays.vp_pos[3 * r],
            self.arrays.vp_pos[3 * r + 1],
            self.arrays.vp_pos[3 * r + 2],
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
        lookup_row(&self.rows, &self.path, scan, vp)
    }

    fn assemble(&self, r: usize) -> Observation {
        let d = MINILM_DIM;
        let mut views = vec![0f32; NUM_VIEWS * VIEW_DIM];
        let mut nearest = [f32::INFINITY; NUM_VIEWS];
        let (l0, l1) = (
            self.arrays.los_off[r] as usize,
            self.arrays.los_off[r + 1] as usize,
        );
        let mut patches = Patches {
            feats: Vec::with_capacity((l1 - l0) * GRID_DIM),
            dim: GRID_DIM,
            xy: Vec::new(),
            valid: Vec::new(),
        };
        for j in l0..l1 {
            let e = self.name_embedding(self.arrays.los_name[j] as usize);
            let g = &self.arrays.los_geo[4 * j..4 * j + 4];
            let (dist, dz) = (g[2], g[3]);
            let w = (-dist / SIGMA_M).exp();
            let mut bits = self.arrays.los_views[j];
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
                .push([self.arrays.los_xyz[3 * j], self.arrays.los_xyz[3 * j + 1]]);
            patches.valid.push(true);
        }
        for ix in 0..NUM_VIEWS {
            let c = &mut views[ix * VIEW_DIM + 2 * d];
            *c = c.ln_1p();
        }
        for j in self.arrays.cand_off[r] as usize..self.arrays.cand_off[r + 1] as usize {
            let ix = self.arrays.cand_view[j] as usize;
            let g = &self.arrays.cand_geo[4 * j..4 * j + 4];
            let row = &mut views[ix * VIEW_DIM + 2 * d..(ix + 1) * VIEW_DIM];
            if row[3] == 0.0 || g[2] < row[4] {
                row[4] = g[2];
                row[5] = g[3];
            }
            row[3] = 1.0;
            row[6] += 1.0;
        }
        let (o0, o1) = (
            self.arrays.obj_off[r] as usize,
            self.arrays.obj_off[r + 1] as usize,
        );
        let mut objects = Objects {
            feats: Vec::with_capacity((o1 - o0) * OBJ_DIM),
            dim: OBJ_DIM,
            ..Default::default()
        };
        for j in o0..o1 {
            let g = &self.arrays.obj_geo[4 * j..4 * j + 4];
            objects
                .feats
                .extend_from_slice(self.name_embedding(self.arrays.obj_name[j] as usize));
            objects.feats.extend([g[2], g[3]]);
            objects.directions.push([g[0], g[1]]);
            objects
                .sizes
                .push([self.arrays.obj_size[2 * j], self.arrays.obj_size[2 * j + 1]]);
            objects.ids.push(self.index.obj_ids[j].clone());
        }
        Observation {
            views,
            view_dim: VIEW_DIM,
            patches,
            objects: Some(objects),
            // Object positions are in the connectivity frame: the grid centres on its pose.
            origin: None,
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
