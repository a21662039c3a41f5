//! R2R and REVERIE episodes: instructions, reference paths and goals.
//!
//! One [`Episode`] is one instruction, identified as the community does:
//! R2R `instr_id = <path_id>_<k>`, REVERIE `instr_id = <id>_<k>` with `id = <path_id>_<objId>`.
//! REVERIE goals are the viewpoints whose `BBoxes.json` entry lists the target object
//! ([`ObjectAnnotations`]). [`tokenize`] turns instructions into BERT-uncased WordPiece ids.

pub mod objects;
pub mod tokenize;

pub use objects::ObjectAnnotations;
pub use vln_data::{DataDir, Task};

use serde::Deserialize;
use std::collections::HashSet;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    #[error(transparent)]
    File(#[from] vln_data::io::FileError),
    #[error("{path}: item {index}: {msg}")]
    Malformed {
        path: PathBuf,
        index: usize,
        msg: String,
    },
    #[error("no episode file for {task} split {split:?}: expected {path}")]
    UnknownSplit {
        task: Task,
        split: String,
        path: PathBuf,
    },
    #[error("{0}")]
    Tokenizer(String),
}

use vln_data::io::read_json;

/// One instruction to follow.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub instr_id: String,
    pub scan: String,
    pub path_id: String,
    /// Reference path, start first (only the start on test splits).
    pub path: Vec<String>,
    /// Start heading, radians.
    pub heading: f64,
    pub instruction: String,
    /// REVERIE target object id.
    pub obj_id: Option<String>,
    /// Viewpoints that count as success: the path end (R2R) or the object's viewpoints (REVERIE).
    pub goals: Vec<String>,
}

impl Episode {
    pub fn start(&self) -> &str {
        &self.path[0]
    }

    /// Whether the split carries a reference path to score against.
    pub fn has_reference(&self) -> bool {
        self.path.len() > 1
    }
}

#[derive(Deserialize)]
struct RawItem {
    scan: String,
    path_id: serde_json::Value,
    path: Vec<String>,
    heading: f64,
    instructions: Vec<String>,
    #[serde(default)]
    id: Option<String>,
    #[serde(default, rename = "objId")]
    obj_id: Option<serde_json::Value>,
}

fn id_string(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// Episodes of one split, in file order.
pub fn load_split(data: &DataDir, task: Task, split: &str) -> Result<Vec<Episode>, TaskError> {
    let path = data.split_file(task, split);
    if !path.is_file() {
        return Err(TaskError::UnknownSplit {
            task,
            split: split.to_string(),
            path,
        });
    }
    match task {
        Task::R2r => parse_items(&path, None),
        Task::Reverie => {
            let objects = ObjectAnnotations::load(&data.reverie_bboxes())?;
            parse_items(&path, Some(&objects))
        }
    }
}

/// Parses an R2R (`objects == None`) or REVERIE episode file.
pub fn parse_items(
    path: &Path,
    objects: Option<&ObjectAnnotations>,
) -> Result<Vec<Episode>, TaskError> {
    let items: Vec<RawItem> = read_json(path)?;
    let mut out = Vec::new();
    let mut seen = HashSet::new();
    for (index, it) in items.into_iter().enumerate() {
        let bad = |msg: String| TaskError::Malformed {
            path: path.to_path_buf(),
            index,
            msg,
        };
        if it.path.is_empty() {
            return Err(bad("empty path".into()));
        }
        let path_id = id_string(&it.path_id);
        let (prefix, obj_id, goals) = match objects {
            None => (
                path_id.clone(),
                None,
                vec![it.path.last().cloned().unwrap_or_default()],
            ),
            Some(objs) => {
                let obj = it
                    .obj_id
                    .as_ref()
                    .map(id_string)
                    .ok_or_else(|| bad("REVERIE item without objId".into()))?;
                let prefix = it.id.clone().unwrap_or_else(|| format!("{path_id}_{obj}"));
                let goals = objs.viewpoints_of(&it.scan, &obj);
                (prefix, Some(obj), goals)
            }
        };
        for (k, instruction) in it.instructions.into_iter().enumerate() {
            let instr_id = format!("{prefix}_{k}");
            if !seen.insert(instr_id.clone()) {
                return Err(bad(format!("duplicate instr_id {instr_id}")));
            }
            out.push(Episode {
                instr_id,
                scan: it.scan.clone(),
                path_id: path_id.clone(),
                path: it.path.clone(),
                heading: it.heading,
                instruction,
                obj_id: obj_id.clone(),
                goals: goals.clone(),
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("vln-tasks-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn r2r_instr_ids_are_path_id_and_index() {
        let d = tmpdir("r2r");
        let p = write(
            &d,
            "r.json",
            r#"[{"scan":"s","path_id":7,"path":["a","b"],"heading":1.5,"instructions":["go","walk"],"distance":3.0}]"#,
        );
        let e = parse_items(&p, None).unwrap();
        assert_eq!(e.len(), 2);
        assert_eq!(e[1].instr_id, "7_1");
        assert_eq!(e[1].instruction, "walk");
        assert_eq!(e[0].goals, vec!["b".to_string()]);
        assert!(e[0].has_reference());
    }

    #[test]
    fn reverie_goals_come_from_bboxes() {
        let d = tmpdir("rev");
        let bb = write(
            &d,
            "BBoxes.json",
            r#"{"s_a":{"5":{"name":"lamp","visible_pos":[1],"bbox2d":[[0,0,1,1]]}},"s_c":{"5":{"name":"lamp","visible_pos":[2],"bbox2d":[[0,0,1,1]]},"6":{"name":"rug","visible_pos":[3],"bbox2d":[[0,0,1,1]]}},"t_c":{"5":{"name":"x","visible_pos":[],"bbox2d":[]}}}"#,
        );
        let objs = ObjectAnnotations::load(&bb).unwrap();
        let p = write(
            &d,
            "v.json",
            r#"[{"scan":"s","path_id":9,"id":"9_5","objId":5,"path":["b","c"],"heading":0.0,"instructions":["find the lamp"]}]"#,
        );
        let e = parse_items(&p, Some(&objs)).unwrap();
        assert_eq!(e[0].instr_id, "9_5_0");
        assert_eq!(e[0].obj_id.as_deref(), Some("5"));
        assert_eq!(e[0].goals, vec!["a".to_string(), "c".to_string()]);
    }

    #[test]
    fn malformed_file_names_line_and_item() {
        let d = tmpdir("bad");
        let p = write(&d, "bad.json", "[\n{\"scan\": \"s\",\n \"path_id\": 1, \"path\": [], \"heading\": 0, \"instructions\": []}]");
        let err = parse_items(&p, None).unwrap_err().to_string();
        assert!(
            err.contains("item 0") && err.contains("empty path"),
            "{err}"
        );
        let p = write(&d, "trunc.json", "[\n{\"scan\": ");
        let err = parse_items(&p, None).unwrap_err().to_string();
        assert!(
            err.contains("trunc.json") && err.contains("line 2"),
            "{err}"
        );
    }
}
