//! Helpers shared by the end-to-end tests: scratch folders, the binary, a tiny random model.
#![allow(dead_code)]

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use std::path::{Path, PathBuf};
use std::process::Command;

pub fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dart-vln-e2e-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs the binary; returns (exit ok, stdout, stderr).
pub fn dart_vln(args: &[&str]) -> (bool, String, String) {
    dart_vln_env(args, &[])
}

pub fn dart_vln_env(args: &[&str], env: &[(&str, &str)]) -> (bool, String, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dart-vln"));
    c.args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    let out = c.output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

/// Writes a navigator folder with random tiny weights and synthetic observations.
pub fn tiny_model(dir: &Path, reverie: bool) {
    let cfg = gridmm::GridMMConfig::tiny();
    let (v, g) = (cfg.image_feat_size, cfg.grid_feat_size);
    tiny_model_on(dir, reverie, v, g, &[], "synthetic:11");
}

/// A navigator folder with random tiny weights for the observation setting `features`, whose
/// views and grid slots are `view_dim` and `grid_dim` wide (`view_groups`: the config's
/// `image_feat_groups`, empty for one view embedding).
pub fn tiny_model_on(
    dir: &Path,
    reverie: bool,
    view_dim: usize,
    grid_dim: usize,
    view_groups: &[usize],
    features: &str,
) {
    let mut cfg = gridmm::GridMMConfig::tiny();
    cfg.image_feat_size = view_dim;
    cfg.image_feat_groups = view_groups.to_vec();
    cfg.grid_feat_size = grid_dim;
    cfg.vocab_size = 30522;
    cfg.max_position_embeddings = 128;
    if reverie {
        cfg.obj_feat_size = 16;
    }
    let vm = VarMap::new();
    gridmm::GridMM::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    vm.save(vln_nav::ModelPackage::weights_path(dir)).unwrap();
    vln_nav::ModelPackage {
        model: cfg,
        max_action_len: 15,
        max_instr_len: 200,
        features: Some(features.into()),
        stop_pos: vln_nav::env::StopPosFeature::Upstream,
        view_text_match: Vec::new(),
        view_room_match: Vec::new(),
        view_text_profile: false,
        stop_threshold: None,
        stop_patience: None,
        distance_penalty: None,
        stop_head: None,
        ensemble: Vec::new(),
    }
    .write_config(dir)
    .unwrap();
}

/// Whether `dir` holds a temporary file of an atomic write (`*.tmp`).
pub fn has_temp_file(dir: &Path) -> bool {
    std::fs::read_dir(dir)
        .unwrap()
        .any(|e| e.unwrap().file_name().to_string_lossy().ends_with(".tmp"))
}

/// `eval` of the R2R model `model` (the shipped one if `None`) on the first 12 val unseen
/// episodes with `flags`, into `out`: (exit ok, stdout, stderr).
pub fn eval_r2r_12(model: Option<&str>, flags: &[&str], out: &Path) -> (bool, String, String) {
    let mut args = vec![
        "eval",
        "--task",
        "r2r",
        "--split",
        "val_unseen",
        "--limit",
        "12",
    ];
    if let Some(m) = model {
        args.extend(["--model", m]);
    }
    args.extend(flags);
    args.extend(["--out", out.to_str().unwrap()]);
    dart_vln(&args)
}
