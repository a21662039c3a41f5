//! `dart-vln eval` with a tiny random GridMM on real scan graphs and synthetic features (every
//! variant's trajectories must be accepted by `dart-vln score`), and the text cache of the shipped model.

use crate::common::{dart_vln, dart_vln_env, tiny_model, tiny_model_on, tmp};
use std::path::{Path, PathBuf};

fn every_variant_scores(task: &str) {
    let d = tmp(task);
    tiny_model(&d, task == "reverie");
    let model = d.to_str().unwrap();
    for v in [
        "baseline",
        "update-only",
        "decay-only",
        "full-mode",
        "decay+anti-loop",
        "anti-loop",
    ] {
        let out = d.join(format!("{v}.json"));
        let out = out.to_str().unwrap();
        let (ok, _, err) = dart_vln(&[
            "eval",
            "--task",
            task,
            "--split",
            "val_unseen",
            "--model",
            model,
            "--variant",
            v,
            "--limit",
            "12",
            "--out",
            out,
        ]);
        assert!(ok, "eval {v}: {err}");
        let (ok, js, err) = dart_vln(&[
            "score",
            "--task",
            task,
            "--split",
            "val_unseen",
            "--allow-partial",
            "--json",
            out,
        ]);
        assert!(ok, "score {v}: {err}");
        let s: serde_json::Value = serde_json::from_str(js.trim()).unwrap();
        assert_eq!(s["episodes"], 12, "{v}: {s}");
    }
    // DART flags override the variant: anti-loop forced on with a huge backtrack penalty.
    let out = d.join("flags.json");
    let (ok, _, err) = dart_vln(&[
        "eval",
        "--task",
        task,
        "--model",
        model,
        "--variant",
        "baseline",
        "--anti-loop",
        "true",
        "--backtrack-penalty",
        "2.0",
        "--limit",
        "4",
        "--out",
        out.to_str().unwrap(),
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

/// A part of train by scan is a split like any other: `train-heldout-N` is evaluated and
/// scored, its episodes are not in `train-kept-N`, and a bad N is named.
#[test]
fn training_scans_held_out_are_a_split() {
    let d = tmp("heldout");
    tiny_model(&d, false);
    let out = d.join("held.json");
    let out_s = out.to_str().unwrap();
    let run = |split: &str| {
        dart_vln(&[
            "eval",
            "--task",
            "r2r",
            "--split",
            split,
            "--model",
            d.to_str().unwrap(),
            "--limit",
            "6",
            "--out",
            out_s,
        ])
    };
    let (ok, _, err) = run("train-heldout-6");
    assert!(ok, "{err}");
    let score = |split: &str| {
        dart_vln(&[
            "score",
            "--task",
            "r2r",
            "--split",
            split,
            "--allow-partial",
            "--json",
            out_s,
        ])
    };
    let (ok, js, err) = score("train-heldout-6");
    assert!(ok, "{err}");
    let s: serde_json::Value = serde_json::from_str(js.trim()).unwrap();
    assert_eq!(s["episodes"], 6, "{s}");
    let (ok, _, err) = score("train-kept-6");
    assert!(!ok, "held-out episodes scored as kept ones: {err}");
    let (ok, _, err) = run("train-kept-0");
    assert!(!ok && err.contains("whole number"), "{err}");
}

#[test]
fn bad_variant_and_model_are_named() {
    let d = tmp("bad");
    let (ok, _, err) = dart_vln(&[
        "eval",
        "--model",
        d.to_str().unwrap(),
        "--variant",
        "fastest",
        "--out",
        "/dev/null",
    ]);
    assert!(
        !ok && err.contains("fastest") && err.contains("decay+anti-loop"),
        "{err}"
    );
    let (ok, _, err) = dart_vln(&["eval", "--model", d.to_str().unwrap(), "--out", "/dev/null"]);
    assert!(!ok && err.contains("config.json"), "{err}");
    tiny_model(&d, false);
    let out = d.join("never.json");
    let (ok, _, err) = dart_vln(&[
        "eval",
        "--model",
        d.to_str().unwrap(),
        "--min-mem-weight",
        "0.9",
        "--max-mem-weight",
        "0.5",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("min_mem_weight 0.9 > max_mem_weight 0.5"),
        "{err}"
    );
    assert!(!out.exists(), "no output on a refused configuration");
}

/// A cache folder of its own under `d` (for `DART_VLN_CACHE`), with the default semantic cache
/// linked in where there is one (else the run builds it).
fn isolated_cache(d: &Path) -> PathBuf {
    let cache = d.join("cache");
    std::fs::create_dir_all(&cache).unwrap();
    let sem = vln_data::cache_dir().join(vln_semantic::CACHE_FILE);
    if sem.is_file() {
        std::os::unix::fs::symlink(&sem, cache.join(vln_semantic::CACHE_FILE)).unwrap();
    }
    cache
}

/// `dart-vln eval --task r2r --split SPLIT ARGS --out OUT` with `DART_VLN_CACHE=cache`;
/// returns the trajectory file and stderr.
fn eval_with_cache(cache: &Path, split: &str, out: &Path, args: &[&str]) -> (Vec<u8>, String) {
    let mut a = vec!["eval", "--task", "r2r", "--split", split];
    a.extend_from_slice(args);
    a.extend(["--out", out.to_str().unwrap()]);
    let (ok, _, err) = dart_vln_env(&a, &[("DART_VLN_CACHE", cache.to_str().unwrap())]);
    assert!(ok, "{err}");
    (std::fs::read(out).unwrap(), err)
}

/// The parts of train (`train-kept-N`, `train-heldout-N`) read and add to train's instruction
/// cache: no file of their own, and each part's later run finds what it encoded before, though
/// the other part saved the file in between.
#[test]
fn parts_of_train_share_trains_text_cache() {
    let d = tmp("text-cache-parts");
    let args = ["--variant", "baseline", "--limit", "4"];
    let parts = ["train-kept-6", "train-heldout-6"];
    // The caption cache of these episodes' scans, built in the shared cache folder as above.
    for split in parts {
        let out = d.join(format!("warm-{split}.json"));
        let mut a = vec!["-q", "eval", "--task", "r2r", "--split", split];
        a.extend(args);
        a.extend(["--out", out.to_str().unwrap()]);
        let (ok, _, err) = dart_vln(&a);
        assert!(ok, "{err}");
    }
    let cache = isolated_cache(&d);
    let captions = vln_data::cache_dir().join(vln_semantic::CAPTION_CACHE_FILE);
    std::os::unix::fs::symlink(&captions, cache.join(vln_semantic::CAPTION_CACHE_FILE)).unwrap();
    let run = |split: &str, out: &str| eval_with_cache(&cache, split, &d.join(out), &args).1;
    for (split, out) in parts.iter().zip(["k1.json", "h1.json"]) {
        let err = run(split, out);
        assert!(
            err.contains("0 of 4 instructions found") && err.contains("encoded and saved"),
            "{split}: {err}"
        );
    }
    let files: Vec<String> = std::fs::read_dir(&cache)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("text-"))
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let sha = files[0]
        .strip_prefix("text-r2r-train-")
        .unwrap_or_else(|| panic!("{files:?}"));
    assert!(
        sha.split('.')
            .next()
            .unwrap()
            .chars()
            .all(|c| c.is_ascii_hexdigit()),
        "{files:?}"
    );
    for (split, out) in parts.iter().zip(["k2.json", "h2.json"]) {
        let err = run(split, out);
        assert!(
            err.contains("4 of 4 instructions found") && !err.contains("encoded and saved"),
            "{split}: {err}"
        );
    }
}

/// The instruction features of a split are cached on disk, keyed by task, split and encoder
/// weights: a second run encodes nothing and gives the same trajectories.
#[test]
fn a_second_eval_encodes_no_instruction() {
    let d = tmp("text-cache");
    let args = ["--variant", "baseline", "--limit", "12"];
    // The caption cache these episodes read, from the shared cache folder (built there once,
    // under its build lock, when no other test has yet): only the text cache starts empty.
    let mut warm = vec!["-q", "eval", "--task", "r2r", "--split", "val_unseen"];
    let warm_out = d.join("warm.json");
    warm.extend(args);
    warm.extend(["--out", warm_out.to_str().unwrap()]);
    let (ok, _, err) = dart_vln(&warm);
    assert!(ok, "{err}");
    let cache = isolated_cache(&d);
    let captions = vln_data::cache_dir().join(vln_semantic::CAPTION_CACHE_FILE);
    std::os::unix::fs::symlink(&captions, cache.join(vln_semantic::CAPTION_CACHE_FILE)).unwrap();
    let run = |out: &str| eval_with_cache(&cache, "val_unseen", &d.join(out), &args);
    let (first, err) = run("a.json");
    assert!(
        err.contains("0 of 12 instructions found") && err.contains("encoded and saved"),
        "{err}"
    );
    assert!(!err.contains("building caption features"), "{err}");
    assert_eq!(first, std::fs::read(&warm_out).unwrap());
    let files: Vec<String> = std::fs::read_dir(&cache)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("text-r2r-val_unseen-"))
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let (second, err) = run("b.json");
    assert!(
        err.contains("12 of 12 instructions found") && !err.contains("encoded and saved"),
        "{err}"
    );
    // The shipped model matches views against the instruction's steps: all found too.
    let steps = err
        .split(" instruction steps")
        .next()
        .and_then(|h| h.rsplit(", ").next())
        .unwrap_or_default();
    let (found, of) = steps.split_once(" of ").unwrap_or_else(|| panic!("{err}"));
    assert!(found == of && found != "0", "{err}");
    assert!(
        first == second,
        "the cached features changed the trajectories"
    );
}

/// The caption setting builds its cache on first use for the scans a run visits only, and a
/// second run over them builds nothing (the model embeds the view column groups apart).
#[test]
fn the_caption_cache_is_built_for_the_scans_a_run_needs() {
    let d = tmp("captions-on-demand");
    let cache = isolated_cache(&d);
    let model = d.join("model");
    std::fs::create_dir_all(&model).unwrap();
    tiny_model_on(
        &model,
        false,
        vln_semantic::CAPTION_VIEW_DIM,
        vln_semantic::CAPTION_GRID_DIM,
        // The per-group view embedding of `train --group-view-features`, through a package.
        &vln_semantic::CAPTION_VIEW_GROUPS,
        "captions",
    );
    let m = model.to_str().unwrap();
    let run = |out: &str| {
        eval_with_cache(
            &cache,
            "val_unseen",
            &d.join(out),
            &["--variant", "decay-only", "--limit", "2", "--model", m],
        )
    };
    let (first, err) = run("a.json");
    assert!(err.contains("building caption features"), "{err}");
    let data = vln_data::DataDir::locate(None).unwrap();
    let mut want: Vec<String> = vln_tasks::load_split(&data, vln_data::Task::R2r, "val_unseen")
        .unwrap()
        .into_iter()
        .take(2)
        .map(|e| e.scan)
        .collect();
    want.sort();
    want.dedup();
    let got =
        vln_semantic::caption_cache_scans(&cache.join(vln_semantic::CAPTION_CACHE_FILE)).unwrap();
    assert_eq!(got, want);
    let (second, err) = run("b.json");
    assert!(!err.contains("building caption features"), "{err}");
    assert!(first == second);
    // The same weights as a package of the setting without crop captions: it reads the same
    // cache and says so (what it sees is tested in vln-semantic).
    let cfg_path = model.join("config.json");
    let cfg = std::fs::read_to_string(&cfg_path).unwrap();
    let nocrops = cfg.replace(
        "\"features\": \"captions\"",
        "\"features\": \"captions-nocrops\"",
    );
    assert_ne!(cfg, nocrops, "{cfg}");
    std::fs::write(&cfg_path, nocrops).unwrap();
    let (third, err) = run("c.json");
    assert!(!err.contains("building caption features"), "{err}");
    assert!(
        err.contains(vln_semantic::CAPTION_SETTING_NO_CROPS),
        "{err}"
    );
    assert!(!third.is_empty());
}

/// The shipped models give byte-identical trajectory files (REVERIE: with `predObjId`) at
/// `--batch 1` and in lockstep batches of 8; `--batch 0` is refused.
#[test]
fn lockstep_batches_write_the_trajectories_of_batch_one() {
    let d = tmp("batch");
    for task in ["r2r", "reverie"] {
        let run = |batch: &str| {
            let out = d.join(format!("{task}-{batch}.json"));
            let (ok, _, err) = dart_vln(&[
                "-q",
                "eval",
                "--task",
                task,
                "--split",
                "val_unseen",
                "--variant",
                "decay+anti-loop",
                "--limit",
                "40",
                "--batch",
                batch,
                "--out",
                out.to_str().unwrap(),
            ]);
            assert!(ok, "{task} --batch {batch}: {err}");
            std::fs::read(&out).unwrap()
        };
        let one = run("1");
        assert_eq!(one, run("8"), "{task}: --batch 8 differs from --batch 1");
        if task == "reverie" {
            assert!(String::from_utf8_lossy(&one).contains("predObjId"));
        }
    }
    let (ok, _, err) = dart_vln(&["eval", "--batch", "0", "--out", "x.json"]);
    assert!(!ok && err.contains("--batch 0"), "{err}");
}

/// `--trace` writes one line per episode with every decision, and the same trajectories as a
/// batched run: a decision's probabilities sum to 1 over STOP and its nodes, the first decision
/// stands where the trajectory starts, every later one where the previous action led, a STOP
/// ends the trajectory where it was taken, and the shipped STOP critic's probability is there,
/// with a STOP wherever it reaches the package's 0.85.
#[test]
fn trace_writes_every_decision_of_the_same_trajectories() {
    let d = tmp("trace");
    // The decision limit the shipped package runs with (config.json `max_action_len`).
    let package: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dart_vln::default_model(vln_data::Task::R2r).join("config.json")).unwrap(),
    )
    .unwrap();
    let limit = package["max_action_len"].as_u64().unwrap() as usize;
    let run = |name: &str, extra: &[&str]| {
        let out = d.join(name);
        let mut args = vec![
            "-q",
            "eval",
            "--task",
            "r2r",
            "--split",
            "val_unseen",
            "--variant",
            "decay+anti-loop",
            "--limit",
            "12",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let (ok, _, err) = dart_vln(&args);
        (ok, err, out)
    };
    let trace = d.join("t.jsonl");
    let (ok, err, plain) = run("plain.json", &[]);
    assert!(ok, "{err}");
    let (ok, err, traced) = run("traced.json", &["--trace", trace.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert_eq!(
        std::fs::read(&plain).unwrap(),
        std::fs::read(&traced).unwrap()
    );
    let trajs: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(&traced).unwrap()).unwrap();
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&trace)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 12);
    let mut stops = 0;
    for (t, l) in trajs.iter().zip(&lines) {
        assert_eq!(t["instr_id"], l["instr_id"]);
        let id = &l["instr_id"];
        let path: Vec<&str> = t["trajectory"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p[0].as_str().unwrap())
            .collect();
        let steps = l["steps"].as_array().unwrap();
        assert!(!steps.is_empty() && steps.len() <= limit, "{id}");
        assert_eq!(steps[0]["viewpoint"], path[0]);
        let target = |s: &serde_json::Value| -> Option<String> {
            let a = s["action"].as_u64().unwrap() as usize;
            (a > 0).then(|| s["nodes"][a - 1].as_str().unwrap().to_string())
        };
        for w in steps.windows(2) {
            assert_eq!(target(&w[0]).as_deref(), w[1]["viewpoint"].as_str(), "{id}");
        }
        for s in steps {
            let probs: Vec<f64> = s["probs"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| p.as_f64().unwrap())
                .collect();
            assert_eq!(probs.len(), s["nodes"].as_array().unwrap().len() + 1);
            assert!((probs.iter().sum::<f64>() - 1.0).abs() < 1e-4, "{s}");
            // The shipped package's STOP critic (rule 0.85): a probability at every decision,
            // and where it reaches 0.85 the episode STOPs there.
            let c = s["stop_head"].as_f64().expect("the critic's probability");
            assert!((0.0..=1.0).contains(&c), "{s}");
            if c >= 0.85 {
                assert_eq!(s["action"], 0, "{id}");
            }
        }
        // A STOP ends where it was taken (the limit moves to the best-STOP node instead).
        let last = steps.last().unwrap();
        if last["action"] == 0 {
            assert_eq!(last["viewpoint"].as_str(), path.last().copied(), "{id}");
            stops += 1;
        }
    }
    assert!(stops > 0, "some of the 12 episodes end with STOP");
    let (ok, err, _) = run(
        "same.json",
        &["--trace", d.join("same.json").to_str().unwrap()],
    );
    assert!(!ok && err.contains("the same file as --out"), "{err}");
}
