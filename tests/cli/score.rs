//! `dart-vln score` end to end on the real benchmark data (found as the CLI finds it).

use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::Command;

fn data() -> PathBuf {
    vln_data::DataDir::locate(None)
        .expect("benchmark data (../shared/data or DART_VLN_DATA) is required")
        .root()
        .to_path_buf()
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dart-vln"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dart-vln-score-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs `score`; returns (exit ok, stdout, stderr).
fn score(args: &[&str], traj: &Path) -> (bool, String, String) {
    let out = bin()
        .args(["score", "--data"])
        .arg(data())
        .args(args)
        .arg(traj)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn oracle() -> Vec<Value> {
    let p = data().join("trajectories/val_unseen_shortest_agent.json");
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

fn write(dir: &Path, name: &str, v: &Value) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, serde_json::to_string(v).unwrap()).unwrap();
    p
}

#[test]
fn oracle_trajectories_score_100() {
    let p = data().join("trajectories/val_unseen_shortest_agent.json");
    let (ok, out, err) = score(&["--task", "r2r", "--split", "val_unseen", "--json"], &p);
    assert!(ok, "{err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["episodes"], 2349);
    assert_eq!(v["SR"], 100.0);
    assert_eq!(v["OSR"], 100.0);
    assert_eq!(v["SPL"], 100.0);
    assert_eq!(v["NE"], 0.0);
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(
        keys,
        [
            "episodes",
            "TL",
            "NE",
            "SR",
            "OSR",
            "SPL",
            "nDTW",
            "SDTW",
            "CLS",
            "backtrack_rate",
            "steps"
        ]
    );
    // The table form names the same columns.
    let (ok, table, _) = score(&["--task", "r2r", "--split", "val_unseen"], &p);
    assert!(
        ok && table.contains("SPL") && table.contains("100.00"),
        "{table}"
    );
}

#[test]
fn per_episode_rows_are_written() {
    let d = tmp("per-ep");
    let rows = d.join("rows.csv");
    let p = data().join("trajectories/val_unseen_shortest_agent.json");
    let (ok, _, err) = score(&["--per-episode", rows.to_str().unwrap()], &p);
    assert!(ok, "{err}");
    let text = std::fs::read_to_string(&rows).unwrap();
    assert_eq!(text.lines().count(), 2350, "header + one row per episode");
    assert!(text.starts_with("instr_id,scan,TL,NE,SR"));
}

#[test]
fn reverie_reference_paths_with_the_right_object_score_100() {
    let items: Vec<Value> = serde_json::from_slice(
        &std::fs::read(data().join("REVERIE/REVERIE_val_unseen.json")).unwrap(),
    )
    .unwrap();
    let mut trajs = Vec::new();
    for it in &items {
        for k in 0..it["instructions"].as_array().unwrap().len() {
            let path: Vec<Value> = it["path"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| json!([v]))
                .collect();
            trajs.push(json!({"instr_id": format!("{}_{k}", it["id"].as_str().unwrap()), "trajectory": path, "predObjId": it["objId"]}));
        }
    }
    let d = tmp("reverie");
    let p = write(&d, "rev.json", &Value::Array(trajs));
    let (ok, out, err) = score(
        &["--task", "reverie", "--split", "val_unseen", "--json"],
        &p,
    );
    assert!(ok, "{err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["episodes"], 3521);
    assert_eq!(v["RGS"], 100.0);
    assert_eq!(v["NE"], 0.0);
    // The reference path ends where the object is annotated.
    assert_eq!(v["SR"], 100.0, "{v}");
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(
        keys,
        [
            "episodes",
            "TL",
            "NE",
            "SR",
            "OSR",
            "SPL",
            "RGS",
            "RGSPL",
            "backtrack_rate",
            "steps"
        ]
    );
}

/// Each bad input: exit ≠ 0, a message naming the file and the item, no panic.
#[test]
fn bad_inputs_get_clear_errors() {
    let d = tmp("bad");
    let base = oracle();
    let check =
        |name: &str, v: Option<&Value>, raw: Option<&str>, args: &[&str], needles: &[&str]| {
            let p = match (v, raw) {
                (Some(v), _) => write(&d, name, v),
                (_, Some(r)) => {
                    let p = d.join(name);
                    std::fs::write(&p, r).unwrap();
                    p
                }
                _ => unreachable!(),
            };
            let (ok, _, err) = score(args, &p);
            assert!(!ok, "{name}: should fail");
            assert!(!err.contains("panicked"), "{name}: {err}");
            for n in needles {
                assert!(err.contains(n), "{name}: expected {n:?} in {err:?}");
            }
        };
    let id0 = base[0]["instr_id"].as_str().unwrap().to_string();
    check(
        "trunc.json",
        None,
        Some("[{\"instr_id\": \"1940_1\",\n \"trajectory\": [[\"fe32"),
        &[],
        &["trunc.json", "line 2", "column"],
    );
    check("empty.json", None, Some(""), &[], &["empty.json", "line 1"]);
    let mut v = base.clone();
    v[5]["instr_id"] = json!("999999_0");
    check(
        "unknown.json",
        Some(&Value::Array(v)),
        None,
        &[],
        &["unknown.json", "item 5", "unknown instr_id 999999_0"],
    );
    let mut v = base.clone();
    v[7] = v[3].clone();
    let dup = v[3]["instr_id"].as_str().unwrap().to_string();
    check(
        "dup.json",
        Some(&Value::Array(v)),
        None,
        &[],
        &["dup.json", "item 7", &format!("duplicate instr_id {dup}")],
    );
    let mut v = base.clone();
    let second = v[0]["trajectory"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e[0].clone())
        .find(|vp| *vp != v[0]["trajectory"][0][0])
        .unwrap();
    v[0]["trajectory"] = json!([[second.clone(), 0.0, 0.0]]);
    check(
        "start.json",
        Some(&Value::Array(v)),
        None,
        &[],
        &["start.json", &format!("instr_id {id0}"), "starts at"],
    );
    let mut v = base.clone();
    let start = v[0]["trajectory"][0][0].clone();
    let last = v[0]["trajectory"].as_array().unwrap().last().unwrap()[0].clone();
    v[0]["trajectory"] = json!([[start, 0.0, 0.0], [last, 0.0, 0.0]]);
    check(
        "hop.json",
        Some(&Value::Array(v)),
        None,
        &[],
        &[
            "hop.json",
            &format!("instr_id {id0}"),
            "hop 0",
            "not a navigable edge",
        ],
    );
    let mut v = base.clone();
    let start = v[0]["trajectory"][0][0].clone();
    v[0]["trajectory"] = json!([[start], ["notaviewpoint"]]);
    check(
        "vp.json",
        Some(&Value::Array(v)),
        None,
        &[],
        &["vp.json", "unknown viewpoint notaviewpoint"],
    );
    let mut v = base.clone();
    v.truncate(2000);
    check(
        "missing.json",
        Some(&Value::Array(v.clone())),
        None,
        &[],
        &["missing.json", "349 of 2349 episodes", "--allow-partial"],
    );
    let p = write(&d, "partial.json", &Value::Array(v));
    let (ok, out, err) = score(&["--allow-partial", "--json"], &p);
    assert!(ok, "{err}");
    assert_eq!(
        serde_json::from_str::<Value>(out.trim()).unwrap()["episodes"],
        2000
    );
    check(
        "form.json",
        Some(&json!([{"instr_id": id0, "trajectory": [[1, 2, 3]]}])),
        None,
        &["--allow-partial"],
        &["form.json", "entry 0"],
    );
}

/// A file that cannot be read is named once with its cause, the cause not repeated.
#[test]
fn missing_file_is_named_with_its_cause_once() {
    let p = tmp("missing").join("none.json");
    let (ok, _, err) = score(&["--task", "r2r", "--split", "val_seen"], &p);
    assert!(!ok);
    let line = err.lines().find(|l| l.starts_with("error:")).unwrap_or("");
    assert!(
        line.contains(&format!("cannot read {}", p.display())),
        "{err}"
    );
    assert_eq!(
        line.matches("No such file or directory").count(),
        1,
        "{err}"
    );
}

#[test]
fn unknown_scan_and_split_are_named() {
    // A data folder whose only episode lives in a building without a connectivity file.
    let d = tmp("scan");
    let root = d.join("data");
    std::fs::create_dir_all(root.join("R2R")).unwrap();
    std::fs::create_dir_all(root.join("connectivity")).unwrap();
    let ep = json!([{"scan": "NOSUCHSCAN", "path_id": 1, "path": ["a", "b"], "heading": 0.0, "instructions": ["go"]}]);
    std::fs::write(root.join("R2R/R2R_val_unseen.json"), ep.to_string()).unwrap();
    let traj = write(
        &d,
        "t.json",
        &json!([{"instr_id": "1_0", "trajectory": [["a"], ["b"]]}]),
    );
    let out = bin()
        .arg("score")
        .arg("--data")
        .arg(&root)
        .arg(&traj)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("unknown scan \"NOSUCHSCAN\""),
        "{err}"
    );
    let out = bin()
        .arg("score")
        .arg("--data")
        .arg(&root)
        .args(["--split", "val_nowhere"])
        .arg(&traj)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("val_nowhere"),
        "{err}"
    );
    let out = bin()
        .arg("score")
        .arg("--data")
        .arg("/nonexistent/data")
        .arg(&traj)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("/nonexistent/data"),
        "{err}"
    );
}

/// Status lines go through `tracing` at info level: shown by default, silenced by `--quiet`
/// (results still on stdout).
#[test]
fn quiet_silences_status_lines_but_not_results() {
    let p = data().join("trajectories/val_unseen_shortest_agent.json");
    let (ok, out, err) = score(&["--task", "r2r", "--split", "val_unseen"], &p);
    assert!(
        ok && out.contains("R2R val_unseen") && err.contains("scored 2349 episodes"),
        "{out}{err}"
    );
    let (ok, out, err) = score(&["--task", "r2r", "--split", "val_unseen", "--quiet"], &p);
    assert!(ok && out.contains("R2R val_unseen"), "{out}");
    assert!(err.trim().is_empty(), "--quiet left {err:?}");
}

/// `--against`: the paired Δ of this file against another of the same episodes. Staying at the
/// start against the oracle loses exactly 100 SR and SPL on every resample; a file against
/// itself is 0 everywhere; files of different episodes are refused, naming both.
#[test]
fn against_prints_the_paired_deltas() {
    let d = tmp("against");
    let oracle_v = oracle();
    let oracle_p = write(&d, "oracle.json", &Value::Array(oracle_v.clone()));
    let stay: Vec<Value> = oracle_v
        .iter()
        .map(|t| json!({"instr_id": t["instr_id"], "trajectory": [t["trajectory"][0]]}))
        .collect();
    let stay_p = write(&d, "stay.json", &Value::Array(stay));
    let against = |traj: &Path, other: &Path, extra: &[&str]| {
        let mut args = vec!["--task", "r2r", "--split", "val_unseen", "--against"];
        args.push(other.to_str().unwrap());
        args.extend(extra);
        score(&args, traj)
    };
    let (ok, out, err) = against(&stay_p, &oracle_p, &["--json"]);
    assert!(ok, "{err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["SR"], 0.0);
    let paired = v["paired"].as_array().unwrap();
    for m in ["SR", "SPL"] {
        let x = paired.iter().find(|x| x["metric"] == m).unwrap();
        assert_eq!(
            (&x["delta"], &x["ci_low"], &x["ci_high"], &x["significant"]),
            (&json!(-100.0), &json!(-100.0), &json!(-100.0), &json!(true)),
            "{x}"
        );
    }
    let (ok, out, err) = against(&oracle_p, &oracle_p, &[]);
    assert!(ok, "{err}");
    assert!(
        out.contains("SR              +0.00 [+0.00, +0.00]\n"),
        "{out}"
    );
    assert!(!out.lines().any(|l| l.ends_with('*')), "{out}");
    let half = write(&d, "half.json", &Value::Array(oracle_v[..1000].to_vec()));
    let (ok, _, err) = against(&half, &oracle_p, &["--allow-partial"]);
    assert!(
        !ok && err.contains("half.json") && err.contains("oracle.json"),
        "{err}"
    );
}
