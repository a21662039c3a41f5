//! `dart-vln eval` with a tiny random GridMM on real scan graphs and synthetic features:
//! every variant's trajectories must be accepted by `dart-vln score`.

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use std::path::{Path, PathBuf};
use std::process::Command;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dart-vln-eval-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Writes a navigator folder with random tiny weights.
fn tiny_model(dir: &Path, reverie: bool) {
    let mut cfg = gridmm::GridMMConfig::tiny();
    cfg.vocab_size = 30522;
    cfg.max_position_embeddings = 128;
    if reverie {
        cfg.obj_feat_size = 16;
    }
    let vm = VarMap::new();
    gridmm::GridMM::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    vm.save(dir.join("model.safetensors")).unwrap();
    let pkg = serde_json::json!({"model": cfg, "features": "synthetic:11", "max_action_len": 15});
    std::fs::write(dir.join("config.json"), pkg.to_string()).unwrap();
}

fn dart_vln(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_dart-vln")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

fn every_variant_scores(task: &str) {
    let d = tmp(task);
    tiny_model(&d, task == "reverie");
    let model = d.to_str().unwrap();
    for v in ["baseline", "update-only", "decay-only", "full-mode", "decay+anti-loop", "anti-loop"] {
        let out = d.join(format!("{v}.json"));
        let out = out.to_str().unwrap();
        let (ok, _, err) = dart_vln(&["eval", "--task", task, "--split", "val_unseen", "--model", model, "--variant", v, "--limit", "12", "--out", out]);
        assert!(ok, "eval {v}: {err}");
        let (ok, js, err) = dart_vln(&["score", "--task", task, "--split", "val_unseen", "--allow-partial", "--json", out]);
        assert!(ok, "score {v}: {err}");
        let s: serde_json::Value = serde_json::from_str(js.trim()).unwrap();
        assert_eq!(s["episodes"], 12, "{v}: {s}");
    }
    // DART flags override the variant: anti-loop forced on with a huge backtrack penalty.
    let out = d.join("flags.json");
    let (ok, _, err) = dart_vln(&[
        "eval", "--task", task, "--model", model, "--variant", "baseline", "--anti-loop", "true", "--backtrack-penalty", "2.0",
        "--limit", "4", "--out", out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
}

#[test]
fn r2r_every_variant_is_scored() {
    every_variant_scores("r2r");
}

#[test]
fn reverie_every_variant_is_scored() {
    every_variant_scores("reverie");
}

#[test]
fn bad_variant_and_model_are_named() {
    let d = tmp("bad");
    let (ok, _, err) = dart_vln(&["eval", "--model", d.to_str().unwrap(), "--variant", "fastest", "--out", "/dev/null"]);
    assert!(!ok && err.contains("fastest") && err.contains("decay+anti-loop"), "{err}");
    let (ok, _, err) = dart_vln(&["eval", "--model", d.to_str().unwrap(), "--out", "/dev/null"]);
    assert!(!ok && err.contains("config.json"), "{err}");
    tiny_model(&d, false);
    let out = d.join("never.json");
    let (ok, _, err) = dart_vln(&["eval", "--model", d.to_str().unwrap(), "--min-mem-weight", "0.9", "--max-mem-weight", "0.5", "--out", out.to_str().unwrap()]);
    assert!(!ok && err.contains("min_mem_weight 0.9 > max_mem_weight 0.5"), "{err}");
    assert!(!out.exists(), "no output on a refused configuration");
}
