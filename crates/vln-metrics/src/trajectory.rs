//! Trajectory (submission) files in both forms the community uses.
//!
//! * DUET/GridMM: `"trajectory": [[vp], [vp, vp], …]` — lists of viewpoints per decision;
//! * leaderboard: `"trajectory": [[vp, heading, elevation], …]` — one triple per action,
//!   turning in place repeating the viewpoint.
//!
//! Both flatten to one viewpoint per hop: entries are concatenated and consecutive repeats
//! (turns in place) collapse, since only moves between viewpoints count for every metric.
//! REVERIE files carry the grounded object as `predObjId` (or `pred_objid`).

use crate::MetricsError;
use serde::Serialize;
use serde_json::Value;
use std::path::Path;

/// One submitted trajectory.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Trajectory {
    pub instr_id: String,
    /// Flattened viewpoints, one per hop, start first.
    pub path: Vec<String>,
    #[serde(rename = "predObjId", skip_serializing_if = "Option::is_none")]
    pub pred_obj_id: Option<String>,
}

fn id_of(v: &Value) -> Option<String> {
    match v {
        Value::String(s) => Some(s.clone()),
        Value::Number(n) => Some(n.to_string()),
        _ => None,
    }
}

/// Reads a trajectory file; errors name the file, the item and what is wrong.
pub fn read_trajectories(path: &Path) -> Result<Vec<Trajectory>, MetricsError> {
    let bytes = std::fs::read(path).map_err(|source| MetricsError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_trajectories(&bytes, path)
}

/// Parses trajectory JSON; `path` is used in error messages only.
pub fn parse_trajectories(bytes: &[u8], path: &Path) -> Result<Vec<Trajectory>, MetricsError> {
    let file = path.display().to_string();
    let root: Value = vln_data::io::parse_json(bytes, path)?;
    let items = root.as_array().ok_or_else(|| MetricsError::Invalid {
        file: file.clone(),
        item: "top level".into(),
        msg: "expected a JSON array of {instr_id, trajectory}".into(),
    })?;
    let mut out = Vec::with_capacity(items.len());
    for (i, item) in items.iter().enumerate() {
        let bad = |what: String, msg: String| MetricsError::Invalid {
            file: file.clone(),
            item: what,
            msg,
        };
        let obj = item
            .as_object()
            .ok_or_else(|| bad(format!("item {i}"), "expected an object".into()))?;
        let instr_id = obj
            .get("instr_id")
            .and_then(id_of)
            .ok_or_else(|| bad(format!("item {i}"), "missing or non-string instr_id".into()))?;
        let what = || format!("item {i} (instr_id {instr_id})");
        let traj = obj
            .get("trajectory")
            .and_then(Value::as_array)
            .ok_or_else(|| bad(what(), "missing trajectory array".into()))?;
        let mut flat: Vec<String> = Vec::new();
        let mut push = |vp: &str| {
            if flat.last().map(String::as_str) != Some(vp) {
                flat.push(vp.to_string());
            }
        };
        for (k, entry) in traj.iter().enumerate() {
            match entry {
                Value::String(vp) => push(vp),
                Value::Array(parts) => {
                    let triple = parts.len() == 3
                        && parts[0].is_string()
                        && parts[1].is_number()
                        && parts[2].is_number();
                    if triple {
                        push(parts[0].as_str().unwrap_or_default());
                    } else if !parts.is_empty() && parts.iter().all(Value::is_string) {
                        parts.iter().filter_map(Value::as_str).for_each(&mut push);
                    } else {
                        return Err(bad(what(), format!("trajectory entry {k} is neither [vp, …] nor [vp, heading, elevation]: {entry}")));
                    }
                }
                other => {
                    return Err(bad(
                        what(),
                        format!("trajectory entry {k} is not a viewpoint list: {other}"),
                    ))
                }
            }
        }
        if flat.is_empty() {
            return Err(bad(what(), "empty trajectory".into()));
        }
        let pred_obj_id = obj
            .get("predObjId")
            .or_else(|| obj.get("pred_objid"))
            .filter(|v| !v.is_null())
            .and_then(id_of);
        out.push(Trajectory {
            instr_id,
            path: flat,
            pred_obj_id,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<Vec<Trajectory>, MetricsError> {
        parse_trajectories(s.as_bytes(), Path::new("t.json"))
    }

    #[test]
    fn both_forms_flatten_to_the_same_path() {
        let duet = parse(r#"[{"instr_id":"1_0","trajectory":[["a"],["b","c"],["d"]]}]"#).unwrap();
        let board = parse(r#"[{"instr_id":"1_0","trajectory":[["a",0.0,0.0],["a",0.5,0.0],["b",1,0],["c",1,0],["d",2,0]]}]"#).unwrap();
        assert_eq!(duet[0].path, vec!["a", "b", "c", "d"]);
        assert_eq!(duet, board);
    }

    #[test]
    fn reverie_object_keys() {
        let a = parse(r#"[{"instr_id":"1_5_0","trajectory":[["a"]],"predObjId":5}]"#).unwrap();
        let b = parse(r#"[{"instr_id":"1_5_0","trajectory":[["a"]],"pred_objid":"5"}]"#).unwrap();
        assert_eq!(a[0].pred_obj_id.as_deref(), Some("5"));
        assert_eq!(a, b);
    }

    #[test]
    fn errors_name_file_item_and_position() {
        let e = parse("[{\"instr_id\": \"1_0\",\n \"trajectory\": [[\"a\"]")
            .unwrap_err()
            .to_string();
        assert!(e.contains("t.json") && e.contains("line 2"), "{e}");
        let e = parse(r#"[{"instr_id":"1_0","trajectory":[["a", 1]]}]"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("instr_id 1_0") && e.contains("entry 0"), "{e}");
        let e = parse(r#"[{"trajectory":[["a"]]}]"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("item 0") && e.contains("instr_id"), "{e}");
        let e = parse(r#"{"a": 1}"#).unwrap_err().to_string();
        assert!(e.contains("JSON array"), "{e}");
        let e = parse("").unwrap_err().to_string();
        assert!(e.contains("t.json"), "{e}");
    }
}
