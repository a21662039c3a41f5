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
    #[error(
        "{n} training scans to hold out (train --holdout-scans, splits train-heldout-N and \
         train-kept-N): the training split has only {scans}"
    )]
    HoldOut { n: usize, scans: usize },
    #[error("split {0:?}: train-heldout-N and train-kept-N take a whole number N ≥ 1 of scans")]
    HoldOutCount(String),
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

/// Training episodes split by scan ([`hold_out_scans`]), each part in the split's order.
#[derive(Debug, Clone)]
pub struct HeldOut {
    pub kept: Vec<Episode>,
    pub held_out: Vec<Episode>,
    /// The held-out scans, sorted.
    pub scans: Vec<String>,
}

/// Splits training episodes by scan: `n` scans evenly spaced in sorted order are held out.
///
/// Why: choices judged on val seen reward a model for knowing its training houses (val seen
/// shares them); a model trained on the kept part (`train --holdout-scans N`) meets the
/// held-out houses as it meets unseen ones, and nothing is chosen on val unseen.
pub fn hold_out_scans(eps: Vec<Episode>, n: usize) -> Result<HeldOut, TaskError> {
    let mut scans: Vec<String> = eps.iter().map(|e| e.scan.clone()).collect();
    scans.sort();
    scans.dedup();
    if n >= scans.len() {
        return Err(TaskError::HoldOut {
            n,
            scans: scans.len(),
        });
    }
    let held: Vec<String> = (0..n).map(|i| scans[i * scans.len() / n].clone()).collect();
    let (held_out, kept): (Vec<Episode>, Vec<Episode>) =
        eps.into_iter().partition(|e| held.contains(&e.scan));
    Ok(HeldOut {
        kept,
        held_out,
        scans: held,
    })
}

/// The split names derived from train by [`hold_out_scans`]: `train-heldout-N` (the episodes
/// of the N held-out scans) and `train-kept-N` (the rest): (held-out part?, N).
fn derived_train_split(split: &str) -> Option<(bool, &str)> {
    split
        .strip_prefix("train-heldout-")
        .map(|n| (true, n))
        .or_else(|| split.strip_prefix("train-kept-").map(|n| (false, n)))
}

/// The split file that holds a split's episodes: `train` for the parts of train
/// (`train-heldout-N`, `train-kept-N`), else the split itself. Caches keyed by split use it,
/// so a part of train reads train's entries instead of encoding them again.
pub fn source_split(split: &str) -> &str {
    if derived_train_split(split).is_some() {
        "train"
    } else {
        split
    }
}

/// Episodes of one split, in file order: a split file's name (`train`, `val_seen`,
/// `val_unseen`, ...) or a part of train by scan, `train-heldout-N` / `train-kept-N`
/// ([`hold_out_scans`]).
pub fn load_split(data: &DataDir, task: Task, split: &str) -> Result<Vec<Episode>, TaskError> {
    if let Some((held, n)) = derived_train_split(split) {
        let n = n
            .parse::<usize>()
            .ok()
            .filter(|&n| n > 0)
            .ok_or_else(|| TaskError::HoldOutCount(split.to_string()))?;
        let parts = hold_out_scans(load_split(data, task, "train")?, n)?;
        return Ok(if held { parts.held_out } else { parts.kept });
    }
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

    fn ep(scan: &str, k: usize) -> Episode {
        Episode {
            instr_id: format!("{scan}_{k}"),
            scan: scan.into(),
            path_id: k.to_string(),
            path: vec!["a".into()],
            heading: 0.0,
            instruction: String::new(),
            obj_id: None,
            goals: vec!["a".into()],
        }
    }

    #[test]
    fn held_out_scans_leave_training_entirely() {
        let eps: Vec<Episode> = ["d", "a", "c", "b", "a", "e", "f", "d"]
            .iter()
            .enumerate()
            .map(|(k, s)| ep(s, k))
            .collect();
        let HeldOut {
            kept,
            held_out: out,
            scans: held,
        } = hold_out_scans(eps, 2).unwrap();
        assert_eq!(held, vec!["a".to_string(), "d".to_string()]);
        assert_eq!(out.len(), 4);
        assert!(out.iter().all(|e| held.contains(&e.scan)));
        assert!(kept.iter().all(|e| !held.contains(&e.scan)));
        assert_eq!(kept.len() + out.len(), 8);
        // Order within each part is the split's.
        assert_eq!(kept[0].instr_id, "c_2");
        let err = hold_out_scans(vec![ep("a", 0)], 1).unwrap_err().to_string();
        assert!(err.contains("has only 1"), "{err}");
    }

    /// `train-heldout-N` and `train-kept-N` are the two parts of train that
    /// `hold_out_scans(train, N)` gives; a bad N names the split.
    #[test]
    fn train_parts_by_scan_are_splits() {
        let d = tmpdir("parts");
        std::fs::create_dir_all(d.join("R2R")).unwrap();
        let item = |scan: &str, id: usize| {
            format!(
                r#"{{"scan":"{scan}","path_id":{id},"path":["a","b"],"heading":0.0,"instructions":["go"]}}"#
            )
        };
        let items: Vec<String> = ["s3", "s1", "s2", "s1", "s4"]
            .iter()
            .enumerate()
            .map(|(k, s)| item(s, k))
            .collect();
        write(
            &d.join("R2R"),
            "R2R_train.json",
            &format!("[{}]", items.join(",")),
        );
        let data = DataDir::at(&d).unwrap();
        let ids = |split: &str| -> Vec<String> {
            load_split(&data, Task::R2r, split)
                .unwrap()
                .into_iter()
                .map(|e| e.instr_id)
                .collect()
        };
        // Scans sorted: s1 s2 s3 s4; two held out: s1 and s3.
        assert_eq!(ids("train-heldout-2"), ["0_0", "1_0", "3_0"]);
        assert_eq!(ids("train-kept-2"), ["2_0", "4_0"]);
        assert_eq!(ids("train").len(), 5);
        assert_eq!(source_split("train-heldout-2"), "train");
        assert_eq!(source_split("train-kept-2"), "train");
        assert_eq!(source_split("val_seen"), "val_seen");
        for bad in ["train-kept-0", "train-heldout-x"] {
            let err = load_split(&data, Task::R2r, bad).unwrap_err().to_string();
            assert!(err.contains(bad) && err.contains("whole number"), "{err}");
        }
        let err = load_split(&data, Task::R2r, "train-heldout-4")
            .unwrap_err()
            .to_string();
        assert!(err.contains("has only 4"), "{err}");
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
