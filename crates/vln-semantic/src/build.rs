//! Building the feature cache: one safetensors file for all scans, byte-for-byte deterministic.
//!
//! The cache stores *perception records* (which object, where, in which views; navigable
//! neighbours per view; REVERIE candidates) plus the MiniLM embedding of every distinct name;
//! [`crate::SemanticFeatures`] turns them into fixed-width features with a fixed function
//! (see the crate docs). This keeps the file a few MB instead of ~300 MB of dense view
//! features, and a change of pooling needs no rebuild of the text embeddings.
//!
//! ## File layout
//!
//! Tensors (CSR: `*.off` has one entry per viewpoint plus one, rows `off[i]..off[i+1]`
//! belong to viewpoint `i` in the order of the index's `viewpoints`):
//!
//! | name | dtype, shape | meaning |
//! |---|---|---|
//! | `names.emb` | F32 `[N, 384]` | MiniLM sentence embedding of `names[k]` |
//! | `vp.pos` | F32 `[V, 3]` | camera position |
//! | `los.off` / `cand.off` / `obj.off` | U32 `[V+1]` | row ranges |
//! | `los.name` | U32 `[M]` | name index |
//! | `los.xyz` | F32 `[M, 3]` | object world position |
//! | `los.geo` | F32 `[M, 4]` | heading, elevation (rad), distance, height above camera (m) |
//! | `los.views` | U64 `[M]` | bit `ix` set when the object lies in view `ix` |
//! | `cand.view` | U8 `[C]` | view of a navigable neighbour |
//! | `cand.geo` | F32 `[C, 4]` | heading, elevation, distance, height change |
//! | `obj.name` | U32 `[K]` | name index of a REVERIE candidate |
//! | `obj.geo` | F32 `[K, 4]` | heading, elevation, distance, height above camera |
//! | `obj.size` | F32 `[K, 2]` | largest bbox `[w, h]` |
//!
//! Metadata key `dart_vln.semantic` holds the JSON [`CacheIndex`]: version, setting, scans,
//! viewpoint ids, names, REVERIE objIds (one per `obj` row) and build statistics (no timings
//! or paths, so the bytes depend on the data only).
//!
//! ## GroundingDINO detections
//!
//! `objects/<scan>.json` is not used. Checked on 30 scans (11,795 detections whose name
//! matches a line-of-sight REVERIE object): the detection heading's median error to the
//! nearest same-name object is 57–59° under every tested convention (`h`, `−h`, `90−h`,
//! `h±90`, `h+180`, `180−h`) against 59.6° for a random heading, i.e. no usable direction
//! signal. [`BuildOptions::detections`] is kept so the cache records the choice; setting it
//! is rejected.

use crate::arrays::{serialize_cache, CacheArrays};
use crate::{SemanticError, CACHE_FILE, CACHE_VERSION, SETTING};
use nalgebra::Point3;
use safetensors::tensor::Dtype;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use vln_data::DataDir;
use vln_scans::geometry::{closest_view, heading_elevation, view_elevation, view_heading};
use vln_scans::{Scan, ScanSet};
use vln_tasks::objects::ObjectView;
use vln_tasks::ObjectAnnotations;
use vln_text::{MiniLm, MINILM_DIM};

/// Metadata key of the JSON index inside the safetensors header.
pub const INDEX_KEY: &str = "dart_vln.semantic";

/// What to build.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    /// Only these scans (sorted on use); `None` = every scan of `connectivity/scans.txt`.
    pub scans: Option<Vec<String>>,
    /// Line-of-sight objects kept per viewpoint (nearest first).
    pub los_cap: usize,
    /// REVERIE object candidates kept per viewpoint (nearest first).
    pub obj_cap: usize,
    /// Use GroundingDINO detections. Not supported: their headings carry no direction signal
    /// (see the module docs); `true` is an error.
    pub detections: bool,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions {
            scans: None,
            los_cap: 40,
            obj_cap: 20,
            detections: false,
        }
    }
}

/// What a build produced.
#[derive(Debug, Clone, Serialize)]
pub struct CacheReport {
    pub path: PathBuf,
    pub bytes: u64,
    pub setting: String,
    pub stats: CacheStats,
    /// Wall time of the whole build, of which embedding the names.
    pub build_secs: f64,
    pub embed_secs: f64,
}

/// Data statistics of a cache (stored in the cache index too).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CacheStats {
    pub scans: usize,
    pub viewpoints: usize,
    pub names: usize,
    /// Line-of-sight objects per viewpoint after / before the cap.
    pub los_mean: f64,
    pub los_uncapped_mean: f64,
    pub los_max_uncapped: usize,
    /// Viewpoints with no line-of-sight object (no grid slot).
    pub vps_without_slots: usize,
    /// Objects annotated at the viewpoint itself (BBoxes), per viewpoint, before the cap.
    pub own_mean: f64,
    /// REVERIE candidates per viewpoint after the cap.
    pub obj_mean: f64,
    /// Navigable neighbours per viewpoint.
    pub cand_mean: f64,
    /// Annotated objects with no objpos entry (skipped as LOS objects; bbox direction used as
    /// candidates).
    pub missing_objpos: usize,
    /// Objects annotated at a visible viewpoint but more than 12 m away (kept; informative).
    pub los_beyond_12m: usize,
}

/// The JSON index stored in the safetensors metadata.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CacheIndex {
    pub format: String,
    pub version: u32,
    pub setting: String,
    pub minilm_dim: usize,
    pub los_cap: usize,
    pub obj_cap: usize,
    pub detections: bool,
    /// `(scan id, number of viewpoints)`, in cache order.
    pub scans: Vec<(String, usize)>,
    /// All viewpoint ids, scan by scan.
    pub viewpoints: Vec<String>,
    pub names: Vec<String>,
    /// REVERIE objId of each `obj` row.
    pub obj_ids: Vec<String>,
    pub stats: CacheStats,
}

/// An object in line of sight of a viewpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct LosObject {
    pub obj_id: String,
    /// Cleaned name (`#` → space).
    pub name: String,
    pub xyz: [f64; 3],
    pub heading: f64,
    pub elevation: f64,
    pub distance: f64,
    /// Object z − camera z.
    pub dz: f64,
    /// Bit `ix` set when the object lies in view `ix`.
    pub views: u64,
    /// Annotated at the viewpoint itself (not only at a visible one).
    pub own: bool,
}

/// A REVERIE object candidate at a viewpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjCandidate {
    pub obj_id: String,
    pub name: String,
    pub heading: f64,
    pub elevation: f64,
    pub distance: f64,
    pub dz: f64,
    /// Largest bbox `[w, h]`.
    pub size: [f64; 2],
}

/// `bath#cabinet` → `bath cabinet`.
pub fn clean_name(raw: &str) -> String {
    raw.split(['#', ' '])
        .filter(|w| !w.is_empty())
        .collect::<Vec<_>>()
        .join(" ")
}

/// Matterport views are 640×480 with a 60° vertical field of view.
const FOCAL_PX: f64 = 240.0 / 0.577_350_269_189_625_8; // 240 / tan(30°)

/// Approximate absolute direction of a bbox centre seen in view `ix`.
pub fn bbox_direction(ix: usize, bbox: &[f64]) -> (f64, f64) {
    let (cx, cy) = (bbox[0] + bbox[2] / 2.0, bbox[1] + bbox[3] / 2.0);
    let h = view_heading(ix) + ((cx - 320.0) / FOCAL_PX).atan();
    let e = view_elevation(ix) + ((240.0 - cy) / FOCAL_PX).atan();
    (h.rem_euclid(2.0 * std::f64::consts::PI), e)
}

/// Index of the largest box (by area, first on ties).
fn largest_box(o: &ObjectView) -> Option<usize> {
    let mut best: Option<(f64, usize)> = None;
    for (i, b) in o.bbox2d.iter().enumerate() {
        if b.len() < 4 {
            continue;
        }
        let a = b[2] * b[3];
        if best.is_none_or(|(ba, _)| a > ba) {
            best = Some((a, i));
        }
    }
    best.map(|(_, i)| i)
}

/// The line-of-sight objects of viewpoint `vp`: objects annotated at `vp` and at every viewpoint
/// in its `visible` list, deduplicated by objId, placed by `objpos`, nearest `cap` kept (ties by
/// objId). `annotated(viewpoint id)` gives a viewpoint's BBoxes entry. Returns the kept objects
/// and the count before the cap; objects without a position are counted in `missing`.
pub fn line_of_sight_objects<'a>(
    scan: &Scan,
    vp: usize,
    annotated: &dyn Fn(&str) -> Option<&'a BTreeMap<String, ObjectView>>,
    objpos: Option<&BTreeMap<String, [f64; 3]>>,
    cap: usize,
    missing: &mut usize,
) -> (Vec<LosObject>, usize) {
    let v = scan.viewpoint(vp);
    let here = v.pos;
    // objId → (raw name, own views if annotated at vp)
    let mut union: BTreeMap<&str, (&str, Option<&[usize]>)> = BTreeMap::new();
    if let Some(own) = annotated(&v.id) {
        for (id, o) in own {
            union.insert(id, (&o.name, Some(&o.visible_pos)));
        }
    }
    for &u in &v.visible {
        if let Some(objs) = annotated(&scan.viewpoint(u).id) {
            for (id, o) in objs {
                union.entry(id).or_insert((&o.name, None));
            }
        }
    }
    let mut out = Vec::with_capacity(union.len());
    for (id, (name, own_views)) in union {
        let Some(p) = objpos.and_then(|m| m.get(id)) else {
            *missing += 1;
            continue;
        };
        let there = Point3::new(p[0], p[1], p[2]);
        let (heading, elevation) = heading_elevation(&here, &there);
        let mut views = 1u64 << closest_view(heading, elevation);
        if let Some(vs) = own_views {
            for &ix in vs.iter().filter(|&&ix| ix < 36) {
                views |= 1u64 << ix;
            }
        }
        out.push(LosObject {
            obj_id: id.to_string(),
            name: clean_name(name),
            xyz: *p,
            heading,
            elevation,
            distance: nalgebra::distance(&here, &there),
            dz: p[2] - here.z,
            views,
            own: own_views.is_some(),
        });
    }
    let total = out.len();
    out.sort_by(|a, b| {
        a.distance
            .total_cmp(&b.distance)
            .then_with(|| a.obj_id.cmp(&b.obj_id))
    });
    out.truncate(cap);
    (out, total)
}

/// REVERIE object candidates at a viewpoint at `here`: its own BBoxes objects, nearest `cap`.
/// Direction from the objpos centre; without a position, from the centre of the largest box
/// (distance and height 0).
pub fn reverie_candidates(
    here: &Point3<f64>,
    own: Option<&BTreeMap<String, ObjectView>>,
    objpos: Option<&BTreeMap<String, [f64; 3]>>,
    cap: usize,
) -> Vec<ObjCandidate> {
    let Some(own) = own else { return Vec::new() };
    let mut out = Vec::with_capacity(own.len());
    for (id, o) in own {
        let lb = largest_box(o);
        let size = lb
            .map(|i| [o.bbox2d[i][2], o.bbox2d[i][3]])
            .unwrap_or([0.0, 0.0]);
        let (heading, elevation, distance, dz) = match objpos.and_then(|m| m.get(id)) {
            Some(p) => {
                let there = Point3::new(p[0], p[1], p[2]);
                let (h, e) = heading_elevation(here, &there);
                (h, e, nalgebra::distance(here, &there), p[2] - here.z)
            }
            None => {
                let (h, e) = match (lb, o.visible_pos.first()) {
                    (Some(i), _) if i < o.visible_pos.len() => {
                        bbox_direction(o.visible_pos[i], &o.bbox2d[i])
                    }
                    (_, Some(&ix)) => (view_heading(ix), view_elevation(ix)),
                    _ => (0.0, 0.0),
                };
                (h, e, 0.0, 0.0)
            }
        };
        out.push(ObjCandidate {
            obj_id: id.clone(),
            name: clean_name(&o.name),
            heading,
            elevation,
            distance,
            dz,
            size,
        });
    }
    out.sort_by(|a, b| {
        a.distance
            .total_cmp(&b.distance)
            .then_with(|| a.obj_id.cmp(&b.obj_id))
    });
    out.truncate(cap);
    out
}

/// Builds the cache for the scans of `opts` and writes it to `out` (a file path, or a
/// directory that receives [`CACHE_FILE`]). Deterministic: the same inputs give the same bytes.
pub fn build_cache(
    data: &DataDir,
    text_encoder_dir: &Path,
    out: &Path,
    opts: &BuildOptions,
) -> Result<CacheReport, SemanticError> {
    let t0 = std::time::Instant::now();
    if opts.detections {
        return Err(SemanticError::Malformed {
            path: data.root().join("objects"),
            msg: "GroundingDINO detections are not supported: their headings matched no direction convention \
                  (median error ≈ random); build without them"
                .into(),
        });
    }
    let out_path = if out.is_dir() {
        out.join(CACHE_FILE)
    } else {
        out.to_path_buf()
    };
    let bbox_path = data.require(
        data.reverie_bboxes(),
        "REVERIE object annotations (BBoxes.json)",
    )?;
    let objpos_path = data.require(
        data.reverie_objpos(),
        "REVERIE object positions (objpos.json)",
    )?;
    let ann = ObjectAnnotations::load(&bbox_path)?;
    let objpos: BTreeMap<String, BTreeMap<String, [f64; 3]>> =
        vln_data::io::read_json(&objpos_path).map_err(vln_tasks::TaskError::from)?;
    let set = ScanSet::new(data.connectivity_dir());
    let mut scans = match &opts.scans {
        Some(s) => s.clone(),
        None => set.list()?,
    };
    scans.sort();
    scans.dedup();
    let encoder = MiniLm::load(text_encoder_dir)?;

    let mut arr = CacheArrays::default();
    // One REVERIE objId per `obj` row; they go into the JSON index.
    let mut obj_ids: Vec<String> = Vec::new();
    let mut index_scans = Vec::new();
    let mut viewpoints = Vec::new();
    let mut names: BTreeSet<String> = BTreeSet::new();
    // Records with names as strings first; name indices are assigned once all names are known.
    let mut los_names: Vec<String> = Vec::new();
    let mut obj_names: Vec<String> = Vec::new();
    let mut st = CacheStats::default();
    let (mut los_sum, mut los_unc_sum, mut own_sum, mut obj_sum, mut cand_sum) =
        (0usize, 0usize, 0usize, 0usize, 0usize);
    arr.los_off.push(0);
    arr.cand_off.push(0);
    arr.obj_off.push(0);
    for scan_id in &scans {
        let scan = set.get(scan_id)?;
        let pos = objpos.get(scan_id.as_str());
        let annotated = |vp: &str| ann.at(scan_id, vp);
        for i in 0..scan.len() {
            let v = scan.viewpoint(i);
            viewpoints.push(v.id.clone());
            arr.vp_pos
                .extend([v.pos.x as f32, v.pos.y as f32, v.pos.z as f32]);
            let (los, total) = line_of_sight_objects(
                &scan,
                i,
                &annotated,
                pos,
                opts.los_cap,
                &mut st.missing_objpos,
            );
            los_unc_sum += total;
            st.los_max_uncapped = st.los_max_uncapped.max(total);
            if los.is_empty() {
                st.vps_without_slots += 1;
            }
            for o in &los {
                if o.distance > 12.0 {
                    st.los_beyond_12m += 1;
                }
                names.insert(o.name.clone());
                los_names.push(o.name.clone());
                arr.los_xyz.extend(o.xyz.map(|x| x as f32));
                arr.los_geo.extend([
                    o.heading as f32,
                    o.elevation as f32,
                    o.distance as f32,
                    o.dz as f32,
                ]);
                arr.los_views.push(o.views);
            }
            los_sum += los.len();
            arr.los_off.push(los_names.len() as u32);

            for c in scan.candidates(i) {
                let dz = scan.viewpoint(c.viewpoint).pos.z - v.pos.z;
                arr.cand_view.push(c.view as u8);
                arr.cand_geo.extend([
                    c.heading as f32,
                    c.elevation as f32,
                    c.distance as f32,
                    dz as f32,
                ]);
                cand_sum += 1;
            }
            arr.cand_off.push(arr.cand_view.len() as u32);

            let own = ann.at(scan_id, &v.id);
            own_sum += own.map_or(0, |o| o.len());
            for c in reverie_candidates(&v.pos, own, pos, opts.obj_cap) {
                names.insert(c.name.clone());
                obj_names.push(c.name);
                arr.obj_geo.extend([
                    c.heading as f32,
                    c.elevation as f32,
                    c.distance as f32,
                    c.dz as f32,
                ]);
                arr.obj_size.extend(c.size.map(|x| x as f32));
                obj_ids.push(c.obj_id);
                obj_sum += 1;
            }
            arr.obj_off.push(obj_ids.len() as u32);
        }
        index_scans.push((scan_id.clone(), scan.len()));
    }
    let names: Vec<String> = names.into_iter().collect();
    let name_ix = |n: &str| {
        names
            .binary_search_by(|x| x.as_str().cmp(n))
            .expect("every name was collected") as u32
    };
    arr.los_name = los_names.iter().map(|n| name_ix(n)).collect();
    arr.obj_name = obj_names.iter().map(|n| name_ix(n)).collect();

    let te = std::time::Instant::now();
    let refs: Vec<&str> = names.iter().map(String::as_str).collect();
    let emb = encoder.sentence_embeddings(&refs)?;
    let embed_secs = te.elapsed().as_secs_f64();
    let emb_flat: Vec<f32> = emb.into_iter().flatten().collect();

    let nv = viewpoints.len();
    let mean = |s: usize| if nv == 0 { 0.0 } else { s as f64 / nv as f64 };
    st.scans = scans.len();
    st.viewpoints = nv;
    st.names = names.len();
    st.los_mean = mean(los_sum);
    st.los_uncapped_mean = mean(los_unc_sum);
    st.own_mean = mean(own_sum);
    st.obj_mean = mean(obj_sum);
    st.cand_mean = mean(cand_sum);

    let index = CacheIndex {
        format: "dart-vln semantic features".into(),
        version: CACHE_VERSION,
        setting: SETTING.into(),
        minilm_dim: MINILM_DIM,
        los_cap: opts.los_cap,
        obj_cap: opts.obj_cap,
        detections: false,
        scans: index_scans,
        viewpoints,
        names,
        obj_ids,
        stats: st.clone(),
    };
    let bytes = serialize(&arr, &emb_flat, &index).map_err(|msg| SemanticError::Malformed {
        path: out_path.clone(),
        msg,
    })?;
    if let Some(dir) = out_path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| SemanticError::io(dir, e))?;
    }
    // Through a temporary file and a rename: a failed or concurrent build leaves no partial cache.
    vln_data::io::write_atomic(&out_path, &bytes).map_err(|e| SemanticError::Malformed {
        path: out_path.clone(),
        msg: e.to_string(),
    })?;
    Ok(CacheReport {
        path: out_path,
        bytes: bytes.len() as u64,
        setting: SETTING.into(),
        stats: st,
        build_secs: t0.elapsed().as_secs_f64(),
        embed_secs,
    })
}

fn serialize(a: &CacheArrays, emb: &[f32], index: &CacheIndex) -> Result<Vec<u8>, String> {
    let nn = index.names.len();
    let emb_bytes: Vec<u8> = emb.iter().flat_map(|x| x.to_le_bytes()).collect();
    let mut tensors = vec![("names.emb", Dtype::F32, vec![nn, MINILM_DIM], emb_bytes)];
    tensors.extend(a.to_tensors(index.viewpoints.len()));
    serialize_cache(&tensors, INDEX_KEY, index)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// Connectivity JSON of viewpoints `(id, x, y, z)`, with `visible[i]` listing who `i` sees
    /// and every pair joined by an edge.
    fn scan(vps: &[(&str, f64, f64, f64)], visible: &[&[usize]]) -> Scan {
        let n = vps.len();
        let items: Vec<_> = vps
            .iter()
            .enumerate()
            .map(|(i, (id, x, y, z))| {
                let vis: Vec<bool> = (0..n).map(|j| visible[i].contains(&j)).collect();
                let unob: Vec<bool> = (0..n).map(|j| j != i).collect();
                let pose = [1.0, 0.0, 0.0, *x, 0.0, 1.0, 0.0, *y, 0.0, 0.0, 1.0, *z, 0.0, 0.0, 0.0, 1.0];
                serde_json::json!({"image_id": id, "pose": pose, "included": true, "visible": vis, "unobstructed": unob, "height": 1.5})
            })
            .collect();
        Scan::from_json(
            &serde_json::to_string(&items).unwrap(),
            Path::new("synthetic.json"),
            "synthetic",
        )
        .unwrap()
    }

    fn obj(name: &str, views: &[usize]) -> ObjectView {
        ObjectView {
            name: name.into(),
            visible_pos: views.to_vec(),
            bbox2d: views
                .iter()
                .map(|&v| vec![0.0, 0.0, 10.0 + v as f64, 20.0])
                .collect(),
        }
    }

    #[test]
    fn object_due_east_at_camera_height_is_in_view_15() {
        let s = scan(&[("a", 0.0, 0.0, 1.5), ("b", 5.0, 5.0, 1.5)], &[&[1], &[0]]);
        let mut at_b = BTreeMap::new();
        at_b.insert("7".to_string(), obj("arm#chair", &[]));
        at_b.insert("8".to_string(), obj("rug", &[]));
        let ann: BTreeMap<&str, BTreeMap<String, ObjectView>> = BTreeMap::from([("b", at_b)]);
        // "7" due east of a at the camera height; "8" due north, 2 m ahead, 1.5 m lower (−36.9°).
        let pos = BTreeMap::from([
            ("7".to_string(), [2.0, 0.0, 1.5]),
            ("8".to_string(), [0.0, 2.0, 0.0]),
        ]);
        let mut missing = 0;
        let (los, total) =
            line_of_sight_objects(&s, 0, &|v| ann.get(v), Some(&pos), 40, &mut missing);
        assert_eq!((total, missing), (2, 0));
        let east = los.iter().find(|o| o.obj_id == "7").unwrap();
        assert_eq!(east.views, 1 << 15, "east at the same height is view 15");
        assert!((east.heading - PI / 2.0).abs() < 1e-12 && east.elevation.abs() < 1e-12);
        assert_eq!(east.name, "arm chair");
        assert!(!east.own);
        let down = los.iter().find(|o| o.obj_id == "8").unwrap();
        assert_eq!(down.views, 1 << 0, "north and below is view 0");
        assert!((down.distance - 2.5).abs() < 1e-12 && (down.dz + 1.5).abs() < 1e-12);
    }

    #[test]
    fn line_of_sight_union_dedupes_and_respects_visibility() {
        // a sees b but not c.
        let s = scan(
            &[
                ("a", 0.0, 0.0, 1.5),
                ("b", 3.0, 0.0, 1.5),
                ("c", 0.0, 9.0, 1.5),
            ],
            &[&[1], &[0, 2], &[1]],
        );
        let ann: BTreeMap<&str, BTreeMap<String, ObjectView>> = BTreeMap::from([
            (
                "a",
                BTreeMap::from([("1".to_string(), obj("lamp", &[13, 25]))]),
            ),
            (
                "b",
                BTreeMap::from([
                    ("1".to_string(), obj("lamp", &[20])),
                    ("2".to_string(), obj("bath#cabinet", &[3])),
                ]),
            ),
            ("c", BTreeMap::from([("3".to_string(), obj("sofa", &[0]))])),
        ]);
        let pos = BTreeMap::from([
            ("1".to_string(), [1.0, 1.0, 2.0]),
            ("2".to_string(), [4.0, 0.0, 1.0]),
            ("3".to_string(), [0.0, 10.0, 1.0]),
        ]);
        let mut missing = 0;
        let (los, total) =
            line_of_sight_objects(&s, 0, &|v| ann.get(v), Some(&pos), 40, &mut missing);
        assert_eq!(total, 2);
        let ids: Vec<&str> = los.iter().map(|o| o.obj_id.as_str()).collect();
        assert_eq!(
            ids,
            vec!["1", "2"],
            "deduped, c's sofa is out of sight, sorted by distance"
        );
        // Own object: its annotated views plus its direction's view (heading 45°, up → 25 or 13).
        assert!(los[0].own);
        let dir_view = closest_view(los[0].heading, los[0].elevation);
        assert_eq!(los[0].views, (1 << 13) | (1 << 25) | (1 << dir_view));
        assert!(!los[1].own && los[1].views.count_ones() == 1);
        // The cap keeps the nearest; a missing position is counted and skipped.
        let (capped, _) =
            line_of_sight_objects(&s, 0, &|v| ann.get(v), Some(&pos), 1, &mut missing);
        assert_eq!(capped.len(), 1);
        assert_eq!(capped[0].obj_id, "1");
        let partial = BTreeMap::from([("2".to_string(), [4.0, 0.0, 1.0])]);
        let (los, total) =
            line_of_sight_objects(&s, 0, &|v| ann.get(v), Some(&partial), 40, &mut missing);
        assert_eq!((los.len(), total, missing), (1, 1, 1));
        // c sees b: b's objects but not a's (c does not see a) — except "1", which b lists too.
        let (los, _) = line_of_sight_objects(&s, 2, &|v| ann.get(v), Some(&pos), 40, &mut 0);
        let ids: BTreeSet<&str> = los.iter().map(|o| o.obj_id.as_str()).collect();
        assert_eq!(ids, BTreeSet::from(["1", "2", "3"]));
    }

    #[test]
    fn reverie_candidates_use_objpos_and_the_largest_box() {
        let own = BTreeMap::from([
            (
                "5".to_string(),
                ObjectView {
                    name: "tv".into(),
                    visible_pos: vec![14, 15],
                    bbox2d: vec![vec![0.0, 0.0, 10.0, 10.0], vec![5.0, 5.0, 30.0, 20.0]],
                },
            ),
            (
                "6".to_string(),
                ObjectView {
                    name: "door".into(),
                    visible_pos: vec![12],
                    bbox2d: vec![vec![270.0, 190.0, 100.0, 100.0]],
                },
            ),
        ]);
        let pos = BTreeMap::from([("5".to_string(), [1.0, 0.0, 1.5])]);
        let c = reverie_candidates(&Point3::new(0.0, 0.0, 1.5), Some(&own), Some(&pos), 20);
        assert_eq!(c.len(), 2);
        // "6" has no position: distance 0 sorts it first; direction from its box centre (view 12 centre).
        assert_eq!(c[0].obj_id, "6");
        assert!(c[0].heading.abs() < 1e-9 && c[0].elevation.abs() < 1e-9);
        assert_eq!(c[1].size, [30.0, 20.0]);
        assert!((c[1].heading - PI / 2.0).abs() < 1e-12 && (c[1].distance - 1.0).abs() < 1e-12);
        assert_eq!(
            reverie_candidates(&Point3::origin(), Some(&own), Some(&pos), 1).len(),
            1
        );
    }

    #[test]
    fn names_are_cleaned() {
        assert_eq!(clean_name("bath#cabinet"), "bath cabinet");
        assert_eq!(clean_name("art#/#deer#statue"), "art / deer statue");
        assert_eq!(clean_name("lamp"), "lamp");
    }
}
