//! `dart-vln eval` with a tiny random GridMM on real scan graphs and synthetic features:
//! every variant's trajectories must be accepted by `dart-vln score`.

use crate::common::{dart_vln, tiny_model, tmp};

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
