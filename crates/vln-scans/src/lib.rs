//! Matterport3D viewpoint graphs: the world an agent moves in.
//!
//! A [`Scan`] holds the *included* viewpoints of one `<scan>_connectivity.json`, their 3-D
//! positions (pose indices 3, 7, 11), the `unobstructed` edges between included viewpoints
//! weighted by Euclidean distance, all-pairs shortest distances (Dijkstra, the evaluation
//! standard), and the 36-view geometry from which candidates are derived ([`geometry`]).
//! [`ScanSet`] loads scans lazily from a connectivity folder, since one split touches only a
//! few of the 90 buildings.

pub mod geometry;

use nalgebra::Point3;
use petgraph::graph::{NodeIndex, UnGraph};
use serde::Deserialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

pub use geometry::{sort_by_discovery, Candidate, NUM_VIEWS};

#[derive(Debug, thiserror::Error)]
pub enum ScanError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    File(#[from] vln_data::io::FileError),
    #[error("{path}: viewpoint entry {index}: {msg}")]
    Malformed {
        path: PathBuf,
        index: usize,
        msg: String,
    },
    #[error("unknown scan {scan:?} (no {path})")]
    UnknownScan { scan: String, path: PathBuf },
    #[error("unknown viewpoint {viewpoint:?} in scan {scan}")]
    UnknownViewpoint { scan: String, viewpoint: String },
}

/// One raw entry of a connectivity file.
#[derive(Deserialize)]
struct RawViewpoint {
    image_id: String,
    pose: Vec<f64>,
    included: bool,
    #[serde(default)]
    visible: Vec<bool>,
    unobstructed: Vec<bool>,
    #[serde(default)]
    height: Option<f64>,
}

/// An included viewpoint of a scan.
#[derive(Debug, Clone)]
pub struct Viewpoint {
    pub id: String,
    /// Camera position in the scan frame (z up), metres.
    pub pos: Point3<f64>,
    /// Camera height above the floor, metres (when the file gives it).
    pub height: Option<f64>,
    /// Indices of included viewpoints in line of sight (the file's `visible` list).
    pub visible: Vec<usize>,
}

/// One Matterport3D building: included viewpoints, navigation graph and shortest distances.
#[derive(Debug)]
pub struct Scan {
    id: String,
    viewpoints: Vec<Viewpoint>,
    index: HashMap<String, usize>,
    graph: UnGraph<(), f64>,
    /// Row-major n×n shortest-path distances (f64::INFINITY when unreachable).
    dist: Vec<f64>,
}

impl Scan {
    /// Loads `<scan>_connectivity.json`.
    pub fn load(path: &Path, id: &str) -> Result<Scan, ScanError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScanError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json(&text, path, id)
    }

    /// Parses connectivity JSON; `path` is only used in error messages.
    pub fn from_json(text: &str, path: &Path, id: &str) -> Result<Scan, ScanError> {
        let raw: Vec<RawViewpoint> = vln_data::io::parse_json(text.as_bytes(), path)?;
        let n_all = raw.len();
        let bad = |index: usize, msg: String| ScanError::Malformed {
            path: path.to_path_buf(),
            index,
            msg,
        };
        // Map from file index to included index.
        let mut inc_of = vec![usize::MAX; n_all];
        let mut viewpoints = Vec::new();
        let mut index = HashMap::new();
        for (i, r) in raw.iter().enumerate() {
            if r.pose.len() != 16 {
                return Err(bad(
                    i,
                    format!("pose has {} values, expected 16", r.pose.len()),
                ));
            }
            if r.unobstructed.len() != n_all {
                return Err(bad(
                    i,
                    format!(
                        "unobstructed has {} flags, expected {n_all}",
                        r.unobstructed.len()
                    ),
                ));
            }
            if !r.visible.is_empty() && r.visible.len() != n_all {
                return Err(bad(
                    i,
                    format!("visible has {} flags, expected {n_all}", r.visible.len()),
                ));
            }
            if !r.included {
                continue;
            }
            let pos = Point3::new(r.pose[3], r.pose[7], r.pose[11]);
            if !(pos.x.is_finite() && pos.y.is_finite() && pos.z.is_finite()) {
                return Err(bad(
                    i,
                    format!("viewpoint {} has a non-finite position", r.image_id),
                ));
            }
            if index.insert(r.image_id.clone(), viewpoints.len()).is_some() {
                return Err(bad(i, format!("duplicate viewpoint id {}", r.image_id)));
            }
            inc_of[i] = viewpoints.len();
            viewpoints.push(Viewpoint {
                id: r.image_id.clone(),
                pos,
                height: r.height,
                visible: Vec::new(),
            });
        }
        let n = viewpoints.len();
        let mut graph = UnGraph::<(), f64>::with_capacity(n, n * 4);
        for _ in 0..n {
            graph.add_node(());
        }
        let mut seen = std::collections::HashSet::new();
        for (i, r) in raw.iter().enumerate() {
            let a = inc_of[i];
            if a == usize::MAX {
                continue;
            }
            for (j, &conn) in r.unobstructed.iter().enumerate() {
                let b = inc_of[j];
                if !conn || b == usize::MAX || a == b {
                    continue;
                }
                let key = (a.min(b), a.max(b));
                if seen.insert(key) {
                    let w = nalgebra::distance(&viewpoints[a].pos, &viewpoints[b].pos);
                    graph.add_edge(NodeIndex::new(a), NodeIndex::new(b), w);
                }
            }
            viewpoints[a].visible = r
                .visible
                .iter()
                .enumerate()
                .filter(|&(j, &v)| v && inc_of[j] != usize::MAX && inc_of[j] != a)
                .map(|(j, _)| inc_of[j])
                .collect();
        }
        let mut dist = vec![f64::INFINITY; n * n];
        for s in 0..n {
            let d = petgraph::algo::dijkstra(&graph, NodeIndex::new(s), None, |e| *e.weight());
            for (node, v) in d {
                dist[s * n + node.index()] = v;
            }
        }
        Ok(Scan {
            id: id.to_string(),
            viewpoints,
            index,
            graph,
            dist,
        })
    }

    pub fn id(&self) -> &str {
        &self.id
    }

    pub fn len(&self) -> usize {
        self.viewpoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.viewpoints.is_empty()
    }

    pub fn viewpoints(&self) -> &[Viewpoint] {
        &self.viewpoints
    }

    pub fn viewpoint(&self, i: usize) -> &Viewpoint {
        &self.viewpoints[i]
    }

    /// Index of a viewpoint id, or an error naming the scan and the id.
    pub fn index_of(&self, vp: &str) -> Result<usize, ScanError> {
        self.index
            .get(vp)
            .copied()
            .ok_or_else(|| ScanError::UnknownViewpoint {
                scan: self.id.clone(),
                viewpoint: vp.to_string(),
            })
    }

    pub fn contains(&self, vp: &str) -> bool {
        self.index.contains_key(vp)
    }

    /// Shortest-path distance between two viewpoint indices (∞ when disconnected).
    pub fn distance(&self, a: usize, b: usize) -> f64 {
        self.dist[a * self.len() + b]
    }

    /// Shortest-path distance from `a` to the nearest of `targets` (∞ when none is reachable):
    /// the distance to a goal set, as the expert, the trainer's path cost and `show` read it.
    pub fn distance_to_nearest(&self, a: usize, targets: &[usize]) -> f64 {
        targets
            .iter()
            .map(|&t| self.distance(a, t))
            .fold(f64::INFINITY, f64::min)
    }

    /// Euclidean distance between two viewpoints.
    pub fn euclidean(&self, a: usize, b: usize) -> f64 {
        nalgebra::distance(&self.viewpoints[a].pos, &self.viewpoints[b].pos)
    }

    /// Whether `a` and `b` are joined by an unobstructed edge.
    pub fn connected(&self, a: usize, b: usize) -> bool {
        self.graph
            .find_edge(NodeIndex::new(a), NodeIndex::new(b))
            .is_some()
    }

    /// Navigable neighbours of a viewpoint, in ascending index order.
    pub fn neighbours(&self, a: usize) -> Vec<usize> {
        let mut n: Vec<usize> = self
            .graph
            .neighbors(NodeIndex::new(a))
            .map(|x| x.index())
            .collect();
        n.sort_unstable();
        n
    }

    /// Shortest path `a → b` inclusive of both ends (Dijkstra with a zero heuristic).
    pub fn shortest_path(&self, a: usize, b: usize) -> Option<Vec<usize>> {
        petgraph::algo::astar(
            &self.graph,
            NodeIndex::new(a),
            |n| n.index() == b,
            |e| *e.weight(),
            |_| 0.0,
        )
        .map(|(_, p)| p.into_iter().map(|n| n.index()).collect())
    }

    /// Every navigable neighbour of `vp` as seen from it (see [`geometry::candidates`]).
    pub fn candidates(&self, vp: usize) -> Vec<Candidate> {
        geometry::candidates(self, vp)
    }
}

/// Lazily loaded scans of one connectivity folder, shared across threads.
pub struct ScanSet {
    dir: PathBuf,
    cache: Mutex<HashMap<String, Arc<Scan>>>,
}

impl ScanSet {
    pub fn new(connectivity_dir: impl Into<PathBuf>) -> Self {
        ScanSet {
            dir: connectivity_dir.into(),
            cache: Mutex::new(HashMap::new()),
        }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Path of a scan's connectivity file.
    pub fn file(&self, scan: &str) -> PathBuf {
        self.dir.join(format!("{scan}_connectivity.json"))
    }

    /// The scan, loading it on first use.
    pub fn get(&self, scan: &str) -> Result<Arc<Scan>, ScanError> {
        if let Some(s) = self.cache.lock().expect("scan cache poisoned").get(scan) {
            return Ok(s.clone());
        }
        let path = self.file(scan);
        if !path.is_file() || scan.contains('/') || scan.is_empty() {
            return Err(ScanError::UnknownScan {
                scan: scan.to_string(),
                path,
            });
        }
        let s = Arc::new(Scan::load(&path, scan)?);
        self.cache
            .lock()
            .expect("scan cache poisoned")
            .insert(scan.to_string(), s.clone());
        Ok(s)
    }

    /// Scan ids listed in `scans.txt`, else every `*_connectivity.json` in the folder.
    pub fn list(&self) -> Result<Vec<String>, ScanError> {
        let list = self.dir.join("scans.txt");
        if let Ok(t) = std::fs::read_to_string(&list) {
            return Ok(t
                .lines()
                .map(str::trim)
                .filter(|l| !l.is_empty())
                .map(String::from)
                .collect());
        }
        let rd = std::fs::read_dir(&self.dir).map_err(|source| ScanError::Io {
            path: self.dir.clone(),
            source,
        })?;
        let mut out: Vec<String> = rd
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                e.file_name()
                    .to_str()
                    .and_then(|n| n.strip_suffix("_connectivity.json"))
                    .map(String::from)
            })
            .collect();
        out.sort();
        Ok(out)
    }
}

#[cfg(test)]
pub(crate) mod toy {
    /// A hand-made 5-viewpoint connectivity file (plus one excluded viewpoint).
    ///
    /// Layout (x, y), z = 0 unless noted:
    /// a(0,0) — b(3,0) — c(3,4) — d(0,4)   and   b — e(6,0);  x(9,9) excluded.
    /// Edges: a-b 3, b-c 4, c-d 3, b-e 3. a-d is obstructed.
    pub fn json() -> String {
        let vps = [
            ("a", 0.0, 0.0, 0.0),
            ("b", 3.0, 0.0, 0.0),
            ("c", 3.0, 4.0, 0.0),
            ("d", 0.0, 4.0, 0.0),
            ("e", 6.0, 0.0, 0.0),
            ("x", 9.0, 9.0, 0.0),
        ];
        let edges = [(0, 1), (1, 2), (2, 3), (1, 4), (4, 5)];
        let n = vps.len();
        let mut items = Vec::new();
        for (i, (id, x, y, z)) in vps.iter().enumerate() {
            let unob: Vec<bool> = (0..n)
                .map(|j| {
                    edges
                        .iter()
                        .any(|&(p, q)| (p == i && q == j) || (q == i && p == j))
                })
                .collect();
            let vis: Vec<bool> = (0..n).map(|j| j != i).collect();
            let pose = [
                1.0, 0.0, 0.0, *x, 0.0, 1.0, 0.0, *y, 0.0, 0.0, 1.0, *z, 0.0, 0.0, 0.0, 1.0,
            ];
            items.push(serde_json::json!({
                "image_id": id, "pose": pose, "included": *id != "x",
                "visible": vis, "unobstructed": unob, "height": 1.5
            }));
        }
        serde_json::to_string(&items).unwrap()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toy() -> Scan {
        Scan::from_json(&toy::json(), Path::new("toy.json"), "toy").unwrap()
    }

    #[test]
    fn excluded_viewpoints_and_their_edges_are_dropped() {
        let s = toy();
        assert_eq!(s.len(), 5);
        assert!(!s.contains("x"));
        let e = s.index_of("e").unwrap();
        assert_eq!(s.neighbours(e), vec![s.index_of("b").unwrap()]);
    }

    #[test]
    fn shortest_distances_follow_the_edges() {
        let s = toy();
        let i = |v: &str| s.index_of(v).unwrap();
        assert!(
            (s.distance(i("a"), i("d")) - 10.0).abs() < 1e-12,
            "a-b-c-d = 3+4+3"
        );
        assert!((s.euclidean(i("a"), i("d")) - 4.0).abs() < 1e-12);
        assert!((s.distance(i("d"), i("e")) - 10.0).abs() < 1e-12);
        assert!((s.distance_to_nearest(i("a"), &[i("d"), i("c")]) - 7.0).abs() < 1e-12);
        assert_eq!(s.distance_to_nearest(i("a"), &[]), f64::INFINITY);
        assert_eq!(
            s.shortest_path(i("a"), i("d")).unwrap(),
            vec![i("a"), i("b"), i("c"), i("d")]
        );
        assert!(s.connected(i("a"), i("b")) && !s.connected(i("a"), i("d")));
    }

    #[test]
    fn unknown_viewpoint_is_named() {
        let err = toy().index_of("zzz").unwrap_err().to_string();
        assert!(err.contains("zzz") && err.contains("toy"), "{err}");
    }

    #[test]
    fn malformed_json_reports_line_and_column() {
        let err = Scan::from_json("[\n {\"image_id\": ", Path::new("bad.json"), "bad")
            .unwrap_err()
            .to_string();
        assert!(err.contains("bad.json") && err.contains("line 2"), "{err}");
    }

    #[test]
    fn short_pose_is_rejected_with_its_index() {
        let text = r#"[{"image_id":"a","pose":[1,2,3],"included":true,"unobstructed":[false]}]"#;
        let err = Scan::from_json(text, Path::new("p.json"), "p")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("entry 0") && err.contains("pose has 3"),
            "{err}"
        );
    }

    #[test]
    fn unknown_scan_is_named() {
        let set = ScanSet::new("/nonexistent-dir");
        let err = set.get("NOPE").err().unwrap().to_string();
        assert!(err.contains("NOPE"), "{err}");
    }
}
