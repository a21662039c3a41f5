//! `train` on a caption setting named by its parts, with the per-group view embedding: the
//! package it writes records both and `eval` runs it; an unknown setting is refused by name;
//! `--init` fine-tunes from a package's weights and refuses one of another model; template
//! episodes join a run's stream.

use crate::common::{dart_vln, dart_vln_env, tmp};

#[test]
fn an_unknown_setting_is_refused_with_the_names_it_could_be() {
    let d = tmp("train-bad-setting");
    let out = d.join("run");
    let (ok, _, err) = dart_vln(&[
        "train",
        "--setting",
        "captions-noobjects-nocrops",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(
        err.contains("captions-noobjects-nocrops")
            && err.contains("captions-nocrops-noobjects")
            && err.contains("semantic"),
        "{err}"
    );
    assert!(!out.exists(), "nothing is written for a refused setting");
}

/// `train` of a caption-noobjects model on 3 episodes into `run` (with `flags`): (ok, stderr).
fn train_captions(
    caps: &std::path::Path,
    env: &[(&str, &str)],
    run: &std::path::Path,
    flags: &[&str],
) -> (bool, String) {
    let mut args = vec![
        "-q",
        "train",
        "--task",
        "r2r",
        "--setting",
        "captions-noobjects",
        "--caption-features",
        caps.to_str().unwrap(),
        "--limit",
        "3",
        "--epochs",
        "1",
        "--batch-size",
        "3",
        "--val-episodes",
        "0",
        "--out",
        run.to_str().unwrap(),
    ];
    args.extend_from_slice(flags);
    let (ok, _, err) = dart_vln_env(&args, env);
    (ok, err)
}

/// Trains as [`train_captions`], evaluates the model as [`eval_captions`] and returns its
/// config.json.
fn train_and_eval_captions(
    caps: &std::path::Path,
    env: &[(&str, &str)],
    run: &std::path::Path,
    flags: &[&str],
    out: &std::path::Path,
) -> serde_json::Value {
    let (ok, err) = train_captions(caps, env, run, flags);
    assert!(ok, "{err}");
    eval_captions(caps, env, run, out);
    serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap()
}

/// Evaluates the package `model` on 3 training episodes into `out` (3 trajectories checked).
fn eval_captions(
    caps: &std::path::Path,
    env: &[(&str, &str)],
    model: &std::path::Path,
    out: &std::path::Path,
) {
    let features = format!("captions-noobjects:{}", caps.display());
    let (ok, _, err) = dart_vln_env(
        &[
            "eval",
            "--task",
            "r2r",
            "--split",
            "train",
            "--limit",
            "3",
            "--variant",
            "decay+anti-loop",
            "--model",
            model.to_str().unwrap(),
            "--features",
            &features,
            "--out",
            out.to_str().unwrap(),
        ],
        env,
    );
    assert!(ok, "{err}");
    assert!(
        err.contains("captions-noobjects"),
        "the setting is named: {err}"
    );
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap();
    assert_eq!(t.as_array().map(|a| a.len()), Some(3), "{t}");
}

#[test]
fn a_grouped_caption_model_without_objects_trains_and_evaluates() {
    let d = tmp("train-noobjects");
    let cache = d.join("cache");
    std::fs::create_dir_all(&cache).unwrap();
    let env = [("DART_VLN_CACHE", cache.to_str().unwrap())];
    let data = vln_data::DataDir::locate(None).unwrap();
    let train = vln_tasks::load_split(&data, vln_data::Task::R2r, "train").unwrap();
    let mut scans: Vec<String> = train.iter().take(3).map(|e| e.scan.clone()).collect();
    scans.sort();
    scans.dedup();
    let caps = d.join("captions.safetensors");
    let (ok, _, err) = dart_vln_env(
        &[
            "features",
            "build",
            "--setting",
            "captions-noobjects",
            "--scans",
            &scans.join(","),
            "--out",
            caps.to_str().unwrap(),
        ],
        &env,
    );
    assert!(ok, "{err}");
    let cfg = train_and_eval_captions(
        &caps,
        &env,
        &d.join("run"),
        &["--group-view-features"],
        &d.join("traj.json"),
    );
    assert_eq!(cfg["features"], "captions-noobjects", "{cfg}");
    let groups: Vec<usize> = serde_json::from_value(cfg["model"]["image_feat_groups"].clone())
        .unwrap_or_else(|e| panic!("{e}: {cfg}"));
    assert_eq!(groups, vln_semantic::CAPTION_VIEW_GROUPS.to_vec());
    assert!(cfg.get("view_text_match").is_none(), "{cfg}");

    // With instruction-match columns: the package records the matched ranges, the model's view
    // input (and its group list) counts the appended columns, and eval applies them.
    let cfg = train_and_eval_captions(
        &caps,
        &env,
        &d.join("run-match"),
        &["--group-view-features", "--view-text-match"],
        &d.join("traj-match.json"),
    );
    let ranges: Vec<[usize; 2]> = serde_json::from_value(cfg["view_text_match"].clone())
        .unwrap_or_else(|e| panic!("{e}: {cfg}"));
    assert_eq!(ranges, vln_semantic::CAPTION_SENTENCE_COLS.to_vec());
    let extra = ranges.len() * vln_nav::text_match::MATCH_COLS;
    assert_eq!(
        cfg["model"]["image_feat_size"],
        vln_semantic::CAPTION_VIEW_DIM + extra
    );
    let groups: Vec<usize> =
        serde_json::from_value(cfg["model"]["image_feat_groups"].clone()).unwrap();
    assert_eq!(groups.last(), Some(&extra), "{groups:?}");

    // With room-match columns as well: recorded after the text ranges, counted in the view
    // input (one more group), and applied by eval.
    let cfg = train_and_eval_captions(
        &caps,
        &env,
        &d.join("run-rooms"),
        &[
            "--group-view-features",
            "--view-text-match",
            "--view-room-match",
        ],
        &d.join("traj-rooms.json"),
    );
    let rooms: Vec<[usize; 2]> = serde_json::from_value(cfg["view_room_match"].clone())
        .unwrap_or_else(|e| panic!("{e}: {cfg}"));
    assert_eq!(rooms, vln_semantic::CAPTION_ROOM_COLS.to_vec());
    let room_extra = rooms.len() * vln_nav::room_match::ROOM_MATCH_COLS;
    assert_eq!(
        cfg["model"]["image_feat_size"],
        vln_semantic::CAPTION_VIEW_DIM + extra + room_extra
    );
    let groups: Vec<usize> =
        serde_json::from_value(cfg["model"]["image_feat_groups"].clone()).unwrap();
    assert_eq!(
        groups[groups.len() - 2..],
        [extra, room_extra],
        "{groups:?}"
    );
    assert!(cfg.get("view_text_profile").is_none(), "{cfg}");

    // And instruction-profile columns after them: recorded, counted (one more group), applied.
    let cfg = train_and_eval_captions(
        &caps,
        &env,
        &d.join("run-profile"),
        &[
            "--group-view-features",
            "--view-text-match",
            "--view-room-match",
            "--view-text-profile",
        ],
        &d.join("traj-profile.json"),
    );
    assert_eq!(cfg["view_text_profile"], true, "{cfg}");
    let profile_extra = ranges.len() * vln_nav::text_match::PROFILE_COLS;
    assert_eq!(
        cfg["model"]["image_feat_size"],
        vln_semantic::CAPTION_VIEW_DIM + extra + room_extra + profile_extra
    );
    let groups: Vec<usize> =
        serde_json::from_value(cfg["model"]["image_feat_groups"].clone()).unwrap();
    assert_eq!(groups.last(), Some(&profile_extra), "{groups:?}");
    // The profile reads the text-match ranges: without them the flag is refused.
    let (ok, err) = train_captions(&caps, &env, &d.join("run-bad"), &["--view-text-profile"]);
    assert!(!ok && err.contains("--view-text-match"), "{err}");
    assert!(
        !d.join("run-bad").exists(),
        "nothing is written for refused flags"
    );

    // Fine-tuning: `--init` starts from that package's weights, so at lr 0 the written
    // weights are its own; a package of another model is refused by its differing fields.
    train_and_eval_captions(
        &caps,
        &env,
        &d.join("run-init"),
        &[
            "--group-view-features",
            "--view-text-match",
            "--lr",
            "0",
            "--init",
            d.join("run-match").to_str().unwrap(),
        ],
        &d.join("traj-init.json"),
    );
    let weights = |run: &str| {
        let mut t: Vec<(String, Vec<f32>)> = candle_core::safetensors::load(
            d.join(run).join("model.safetensors"),
            &candle_core::Device::Cpu,
        )
        .unwrap()
        .into_iter()
        .map(|(k, v)| (k, v.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect();
        t.sort_by(|a, b| a.0.cmp(&b.0));
        t
    };
    assert!(
        weights("run-init") == weights("run-match"),
        "--init weights were not loaded"
    );
    assert!(
        weights("run-init") != weights("run"),
        "different models, different weights"
    );
    // Weight averaging: run-match and run-init hold the same weights, so their mean is them
    // exactly; the averaged package evaluates like any other; another model is refused.
    let avg = d.join("run-avg");
    let pkgs = |b: &str| [d.join("run-match"), d.join(b)].map(|p| p.to_str().unwrap().to_string());
    let [a, b] = pkgs("run-init");
    let (ok, _, err) = dart_vln(&["average", "--out", avg.to_str().unwrap(), &a, &b]);
    assert!(ok, "{err}");
    assert!(
        weights("run-avg") == weights("run-match"),
        "mean of equal weights"
    );
    eval_captions(&caps, &env, &avg, &d.join("traj-avg.json"));
    // An ensemble of the same two packages: every decision reads the mean of two equal scores,
    // so it walks as the averaged package does.
    let ens = d.join("run-ens");
    let (ok, _, err) = dart_vln(&["ensemble", "--out", ens.to_str().unwrap(), &a, &b]);
    assert!(ok, "{err}");
    eval_captions(&caps, &env, &ens, &d.join("traj-ens.json"));
    assert_eq!(
        std::fs::read(d.join("traj-ens.json")).unwrap(),
        std::fs::read(d.join("traj-avg.json")).unwrap()
    );
    let [a, b] = pkgs("run");
    for cmd in ["average", "ensemble"] {
        let out = d.join(format!("run-{cmd}-bad"));
        let (ok, _, err) = dart_vln(&[cmd, "--out", out.to_str().unwrap(), &a, &b]);
        assert!(
            !ok && err.contains("different models or settings") && err.contains("image_feat_size"),
            "{cmd}: {err}"
        );
    }
    let (ok, err) = train_captions(
        &caps,
        &env,
        &d.join("run-init-bad"),
        &["--init", d.join("run-match").to_str().unwrap()],
    );
    assert!(
        !ok && err.contains("--init")
            && err.contains("describes another model")
            && err.contains("image_feat_size"),
        "{err}"
    );

    // Capacity: the width sets heads and feed-forward with it, the package records them, eval
    // builds the model from its config; a width the heads cannot split, no cross-modal layer
    // or a weight that is no number is refused up front.
    let cfg = train_and_eval_captions(
        &caps,
        &env,
        &d.join("run-wide"),
        &["--hidden-size", "64", "--x-layers", "1"],
        &d.join("traj-wide.json"),
    );
    let m = &cfg["model"];
    assert_eq!(
        [
            &m["hidden_size"],
            &m["num_attention_heads"],
            &m["intermediate_size"],
            &m["num_x_layers"]
        ],
        [64, 2, 256, 1],
        "{cfg}"
    );
    // A fine-tune takes its package's shape without the flags; a width given against the
    // package is refused by the differing field.
    let cfg = train_and_eval_captions(
        &caps,
        &env,
        &d.join("run-wide-init"),
        &["--lr", "0", "--init", d.join("run-wide").to_str().unwrap()],
        &d.join("traj-wide-init.json"),
    );
    assert_eq!(cfg["model"], *m, "{cfg}");
    assert!(weights("run-wide-init") == weights("run-wide"));
    let (ok, err) = train_captions(
        &caps,
        &env,
        &d.join("run-wide-init-bad"),
        &[
            "--hidden-size",
            "128",
            "--init",
            d.join("run-wide").to_str().unwrap(),
        ],
    );
    assert!(
        !ok && err.contains("describes another model") && err.contains("hidden_size"),
        "{err}"
    );
    for (flag, value) in [
        ("--hidden-size", "100"),
        ("--hidden-size", "0"),
        ("--x-layers", "0"),
    ] {
        let run = d.join("run-wide-bad");
        let (ok, err) = train_captions(&caps, &env, &run, &[flag, value]);
        assert!(!ok && err.contains(&format!("{flag} {value}")), "{err}");
        assert!(!run.join("config.json").exists());
    }

    // Template episodes: as many again as the run's own 3 (share 0.5), in the same scans, so
    // the scans' caption features serve them; the share is recorded with the run's options;
    // a share outside [0, 1) or a REVERIE run is refused before anything is written.
    let (ok, err) = train_captions(
        &caps,
        &env,
        &d.join("run-templates"),
        &["--view-text-match", "--template-train", "0.5"],
    );
    assert!(ok, "{err}");
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(d.join("run-templates").join("train_state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(state["options"]["template_share"], 0.5, "{state}");
    let log = std::fs::read_to_string(d.join("run-templates").join("train-log.jsonl")).unwrap();
    let line: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    assert_eq!(line["episodes"], 6, "3 own + 3 template episodes: {line}");
    for (task, share) in [("r2r", "1"), ("r2r", "-0.1"), ("reverie", "0.2")] {
        let run = d.join("run-templates-bad");
        let (ok, _, err) = dart_vln_env(
            &[
                "train",
                "--task",
                task,
                &format!("--template-train={share}"),
                "--out",
                run.to_str().unwrap(),
            ],
            &env,
        );
        let want = format!("--template-train {share}");
        assert!(!ok && err.contains(&want), "{task} {share}: {err}");
        assert!(!run.exists(), "nothing is written");
    }

    // The semantic setting has no view sentence to match: refused before its cache is read.
    let (ok, _, err) = dart_vln_env(
        &[
            "train",
            "--task",
            "r2r",
            "--view-text-match",
            "--features",
            d.join("no-semantic-cache.safetensors").to_str().unwrap(),
            "--out",
            d.join("run-refused").to_str().unwrap(),
        ],
        &env,
    );
    assert!(
        !ok && err.contains("--view-text-match needs a caption setting"),
        "{err}"
    );
    assert!(!d.join("run-refused").join("config.json").exists());
}
