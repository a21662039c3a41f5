//! REVERIE object annotations (`BBoxes.json`): which objects each viewpoint sees, and where.

use crate::TaskError;
use serde::Deserialize;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use vln_data::io::read_json;

/// One annotated object as seen from one viewpoint.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct ObjectView {
    /// Category name, words joined by `#` in the file (e.g. `bath#cabinet`).
    pub name: String,
    /// Views (0..36) in which the object is visible.
    pub visible_pos: Vec<usize>,
    /// 2-D boxes `[x, y, w, h]` (640×480 image), one per visible view.
    #[serde(default)]
    pub bbox2d: Vec<Vec<f64>>,
}

/// `BBoxes.json`: objects per `<scan>_<viewpoint>`, with the inverse map object → viewpoints.
#[derive(Debug, Default)]
pub struct ObjectAnnotations {
    /// scan → viewpoint → objId → view
    by_vp: HashMap<String, HashMap<String, BTreeMap<String, ObjectView>>>,
    /// scan → objId → viewpoints (sorted)
    obj_vps: HashMap<String, HashMap<String, Vec<String>>>,
}

impl ObjectAnnotations {
    pub fn load(path: &Path) -> Result<Self, TaskError> {
        let raw: HashMap<String, BTreeMap<String, ObjectView>> = read_json(path)?;
        let mut out = ObjectAnnotations::default();
        for (key, objs) in raw {
            // Scan ids contain no '_' but viewpoint hashes never do either; split at the first.
            let Some((scan, vp)) = key.split_once('_') else {
                return Err(TaskError::Malformed {
                    path: path.to_path_buf(),
                    index: 0,
                    msg: format!("key {key:?} is not <scan>_<viewpoint>"),
                });
            };
            for obj in objs.keys() {
                out.obj_vps
                    .entry(scan.to_string())
                    .or_default()
                    .entry(obj.clone())
                    .or_default()
                    .push(vp.to_string());
            }
            out.by_vp
                .entry(scan.to_string())
                .or_default()
                .insert(vp.to_string(), objs);
        }
        for objs in out.obj_vps.values_mut() {
            for vps in objs.values_mut() {
                vps.sort();
            }
        }
        Ok(out)
    }

    /// Viewpoints of `scan` whose annotation lists `obj` (REVERIE goal viewpoints).
    pub fn viewpoints_of(&self, scan: &str, obj: &str) -> Vec<String> {
        self.obj_vps
            .get(scan)
            .and_then(|m| m.get(obj))
            .cloned()
            .unwrap_or_default()
    }

    /// Objects annotated at a viewpoint, by objId.
    pub fn at(&self, scan: &str, vp: &str) -> Option<&BTreeMap<String, ObjectView>> {
        self.by_vp.get(scan).and_then(|m| m.get(vp))
    }
}
