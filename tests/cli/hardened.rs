//! Bad input of every kind the CLI reads: a clear message naming the item, exit ≠ 0, no panic,
//! no partial output left behind.

use crate::common::{dart_vln, has_temp_file, tiny_model, tmp};
use std::path::PathBuf;

fn real_data() -> PathBuf {
    vln_data::DataDir::locate(None)
        .expect("benchmark data is required")
        .root()
        .to_path_buf()
}

/// A data folder of symlinks to the real one, with `replace` files swapped for given bytes.
fn data_with(tag: &str, replace: &[(&str, &[u8])]) -> PathBuf {
    let real = real_data();
    let d = tmp(tag).join("data");
    for sub in ["R2R", "REVERIE", "connectivity"] {
        std::fs::create_dir_all(d.join(sub)).unwrap();
        for e in std::fs::read_dir(real.join(sub)).unwrap() {
            let e = e.unwrap();
            let dst = d.join(sub).join(e.file_name());
            if !dst.exists() {
                std::os::unix::fs::symlink(e.path(), &dst).unwrap();
            }
        }
    }
    for (rel, bytes) in replace {
        let p = d.join(rel);
        let _ = std::fs::remove_file(&p);
        std::fs::write(&p, bytes).unwrap();
    }
    d
}

fn fails_with(args: &[&str], needles: &[&str]) {
    let (ok, _, err) = dart_vln(args);
    assert!(!ok, "{args:?} should fail");
    assert!(!err.contains("panicked"), "{args:?}: {err}");
    for n in needles {
        assert!(err.contains(n), "{args:?}: expected {n:?} in {err:?}");
    }
}

fn oracle() -> String {
    real_data()
        .join("trajectories/val_unseen_shortest_agent.json")
        .to_str()
        .unwrap()
        .to_string()
}

#[test]
fn garbled_episode_and_connectivity_files_are_named() {
    let d = data_with(
        "garbled-episodes",
        &[(
            "R2R/R2R_val_unseen.json",
            b"[{\"scan\": \"8194nk5LbLH\", \"path_id\": ",
        )],
    );
    fails_with(
        &["score", "--data", d.to_str().unwrap(), &oracle()],
        &["R2R_val_unseen.json", "line 1"],
    );
    let d = data_with("empty-episodes", &[("R2R/R2R_val_unseen.json", b"")]);
    fails_with(
        &["score", "--data", d.to_str().unwrap(), &oracle()],
        &["R2R_val_unseen.json"],
    );
    // The first episode of val_unseen lives in 8194nk5LbLH.
    let d = data_with(
        "garbled-graph",
        &[(
            "connectivity/8194nk5LbLH_connectivity.json",
            b"[{\"image_id\": \"a\", \"pose\": [1, 2",
        )],
    );
    fails_with(
        &["score", "--data", d.to_str().unwrap(), &oracle()],
        &["8194nk5LbLH_connectivity.json", "line 1"],
    );
    let d = data_with(
        "garbled-bboxes",
        &[(
            "REVERIE/BBoxes.json",
            b"{\"scan_vp\": {\"1\": {\"name\": 3}}}",
        )],
    );
    let t = tmp("rev-traj").join("t.json");
    std::fs::write(&t, "[]").unwrap();
    fails_with(
        &[
            "score",
            "--task",
            "reverie",
            "--data",
            d.to_str().unwrap(),
            t.to_str().unwrap(),
        ],
        &["BBoxes.json"],
    );
}

#[test]
fn bad_model_folders_are_named_and_leave_no_output() {
    let d = tmp("bad-model");
    let out = d.join("traj.json");
    let o = out.to_str().unwrap();
    std::fs::write(d.join("config.json"), b"{\"model\": {\"hidden_size\": ").unwrap();
    fails_with(
        &[
            "eval",
            "--model",
            d.to_str().unwrap(),
            "--limit",
            "2",
            "--out",
            o,
        ],
        &["config.json"],
    );
    // Weights with NaN: refused, naming the tensor.
    tiny_model(&d, false);
    let w = d.join("model.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut owned: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    let t = owned
        .iter_mut()
        .find(|t| t.0 == "text_proj.weight")
        .unwrap();
    t.3[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
    let views: Vec<_> = owned
        .iter()
        .map(|(n, dt, sh, data)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*dt, sh.clone(), data).unwrap(),
            )
        })
        .collect();
    safetensors::serialize_to_file(views, None, &w).unwrap();
    fails_with(
        &[
            "eval",
            "--model",
            d.to_str().unwrap(),
            "--limit",
            "2",
            "--out",
            o,
        ],
        &["text_proj.weight"],
    );
    std::fs::write(&w, b"not safetensors at all").unwrap();
    fails_with(
        &[
            "eval",
            "--model",
            d.to_str().unwrap(),
            "--limit",
            "2",
            "--out",
            o,
        ],
        &["model.safetensors"],
    );
    assert!(
        !out.exists() && !has_temp_file(out.parent().unwrap()),
        "no partial output"
    );
}

#[test]
fn a_corrupt_journal_line_is_named() {
    let d = tmp("journal");
    tiny_model(&d, false);
    let res = d.join("res");
    std::fs::create_dir_all(&res).unwrap();
    std::fs::write(res.join("baseline.jsonl"), "{\"instr_id\": 1}\n{}\n").unwrap();
    fails_with(
        &[
            "compare",
            "--model",
            d.to_str().unwrap(),
            "--variants",
            "baseline",
            "--limit",
            "3",
            "--out",
            res.to_str().unwrap(),
        ],
        &["baseline.jsonl", "line 1"],
    );
    assert!(!res.join("summary.json").exists());
}
