//! Deterministic synthetic observations: random features at real viewpoints.
//!
//! For tests and benchmarks that need the real scan geometry but no feature files. Every value
//! is a pure function of `(seed, scan, viewpoint)`, so runs are reproducible and independent of
//! the order in which viewpoints are visited. Grid patches follow the upstream layout
//! (12 horizon views × 7×7 patches) at random depths around the viewpoint, with a few invalid
//! (zero-depth) patches.

use crate::{Objects, Observation, ObservationSource, ObserveError, Patches};
use std::sync::Arc;
use vln_rng::Rng;
use vln_scans::ScanSet;

fn hash(seed: u64, parts: &[&str]) -> u64 {
    // FNV-1a over the parts, mixed with the seed.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    for p in parts {
        for b in p.bytes().chain(std::iter::once(0xff)) {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// Random features of the given widths at the viewpoints of `scans`.
pub struct SyntheticObservations {
    pub scans: Arc<ScanSet>,
    pub view_dim: usize,
    pub grid_dim: usize,
    /// Object feature width; `Some` adds up to 3 objects per viewpoint.
    pub obj_dim: Option<usize>,
    pub seed: u64,
}

impl ObservationSource for SyntheticObservations {
    fn setting(&self) -> String {
        format!("synthetic random features (seed {})", self.seed)
    }

    fn view_dim(&self) -> usize {
        self.view_dim
    }

    fn grid_dim(&self) -> usize {
        self.grid_dim
    }

    fn obj_dim(&self) -> Option<usize> {
        self.obj_dim
    }

    fn observe(&self, scan: &str, vp: &str) -> Result<Observation, ObserveError> {
        let s = self.scans.get(scan)?;
        let pos = s.viewpoint(s.index_of(vp)?).pos;
        let mut rng = Rng::from_state(hash(self.seed, &[scan, vp]));
        let views: Vec<f32> = (0..36 * self.view_dim)
            .map(|_| rng.uniform_f32() * 2.0 - 1.0)
            .collect();
        let n = 12 * 49;
        let feats: Vec<f32> = (0..n * self.grid_dim)
            .map(|_| rng.uniform_f32() * 2.0 - 1.0)
            .collect();
        let mut xy = Vec::with_capacity(n);
        let mut valid = Vec::with_capacity(n);
        for v in 0..12 {
            for _r in 0..7 {
                for c in 0..7 {
                    let a = (v as f32 * 30.0 + (c as f32 - 3.0) * 30.0 / 7.0).to_radians();
                    let ok = rng.uniform_f32() > 0.05;
                    let d = if ok {
                        1.0 + 3.0 * rng.uniform_f32()
                    } else {
                        0.0
                    };
                    xy.push([pos.x as f32 + d * a.sin(), pos.y as f32 + d * a.cos()]);
                    valid.push(ok);
                }
            }
        }
        let objects = self.obj_dim.map(|dim| {
            let k = (rng.next_u64() % 4) as usize;
            Objects {
                feats: (0..k * dim)
                    .map(|_| rng.uniform_f32() * 2.0 - 1.0)
                    .collect(),
                dim,
                directions: (0..k)
                    .map(|_| {
                        [
                            rng.uniform_f32() * std::f32::consts::TAU,
                            rng.uniform_f32() - 0.5,
                        ]
                    })
                    .collect(),
                sizes: (0..k)
                    .map(|_| {
                        [
                            20.0 + 200.0 * rng.uniform_f32(),
                            20.0 + 200.0 * rng.uniform_f32(),
                        ]
                    })
                    .collect(),
                ids: (0..k)
                    .map(|i| format!("{}", (rng.next_u64() % 50) as usize * 4 + i))
                    .collect(),
            }
        });
        Ok(Observation {
            views,
            view_dim: self.view_dim,
            patches: Patches {
                feats,
                dim: self.grid_dim,
                xy,
                valid,
            },
            objects,
            origin: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_order_free() {
        let Some(data) = std::env::var_os("DART_VLN_DATA")
            .map(std::path::PathBuf::from)
            .or_else(|| {
                let p =
                    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
                p.is_dir().then_some(p)
            })
        else {
            panic!("benchmark data (../shared/data or DART_VLN_DATA) is required");
        };
        let scans = Arc::new(ScanSet::new(data.join("connectivity")));
        let s = scans.get("17DRP5sb8fy").unwrap();
        let (a, b) = (s.viewpoint(0).id.clone(), s.viewpoint(1).id.clone());
        let src = SyntheticObservations {
            scans: scans.clone(),
            view_dim: 8,
            grid_dim: 4,
            obj_dim: Some(6),
            seed: 7,
        };
        let oa = src.observe("17DRP5sb8fy", &a).unwrap();
        let _ = src.observe("17DRP5sb8fy", &b).unwrap();
        assert_eq!(oa, src.observe("17DRP5sb8fy", &a).unwrap());
        assert_eq!(oa.views.len(), 36 * 8);
        assert_eq!(oa.patches.len(), 588);
        assert!(oa.patches.valid.iter().any(|v| !v));
        assert_ne!(oa, src.observe("17DRP5sb8fy", &b).unwrap());
        let err = src.observe("17DRP5sb8fy", "nope").unwrap_err().to_string();
        assert!(err.contains("nope"), "{err}");
    }
}
