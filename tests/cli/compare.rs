//! `dart-vln compare` with a tiny random model: outputs, tables, determinism across thread counts.

use crate::common::{dart_vln_env, tiny_model, tmp};

#[test]
fn compare_writes_tables_and_is_deterministic_across_thread_counts() {
    let d = tmp("compare");
    tiny_model(&d, false);
    let model = d.to_str().unwrap();
    let run = |out: &str, threads: &str| {
        let (ok, stdout, err) = dart_vln_env(
            &[
                "compare",
                "--task",
                "r2r",
                "--split",
                "val_unseen",
                "--model",
                model,
                "--limit",
                "16",
                "--resamples",
                "300",
                "--out",
                out,
                "--profile",
            ],
            &[("RAYON_NUM_THREADS", threads)],
        );
        assert!(ok, "{err}");
        assert!(
            err.contains("ms/step"),
            "--profile prints ms per step: {err}"
        );
        stdout
    };
    let (a, b) = (d.join("a"), d.join("b"));
    let tables = run(a.to_str().unwrap(), "1");
    run(b.to_str().unwrap(), "2");
    assert!(
        tables.contains("Table I")
            && tables.contains("Table III")
            && tables.contains("decay+anti-loop"),
        "{tables}"
    );
    for f in [
        "summary.json",
        "tables.md",
        "per_episode.csv",
        "baseline.json",
        "update-only.json",
        "decay-only.json",
        "full-mode.json",
        "decay+anti-loop.json",
    ] {
        assert!(a.join(f).is_file(), "missing {f}");
    }
    let csv = std::fs::read_to_string(a.join("per_episode.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 5 * 16);
    // Identical numbers (runtime aside) with 1 and 2 threads.
    assert_eq!(
        csv,
        std::fs::read_to_string(b.join("per_episode.csv")).unwrap()
    );
    for v in ["baseline", "decay+anti-loop"] {
        assert_eq!(
            std::fs::read(a.join(format!("{v}.json"))).unwrap(),
            std::fs::read(b.join(format!("{v}.json"))).unwrap()
        );
    }
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("summary.json")).unwrap()).unwrap();
    let vs = s["variants"].as_array().unwrap();
    assert_eq!(vs.len(), 5);
    assert!(
        vs[0]["deltas"].as_array().unwrap().is_empty(),
        "the baseline is the reference"
    );
    let metrics: Vec<&str> = vs[1]["deltas"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["metric"].as_str().unwrap())
        .collect();
    assert_eq!(metrics, ["SR", "SPL", "TL", "NE", "backtrack_rate"]);
    let strip = |v: &serde_json::Value| {
        let mut v = v.clone();
        for x in v["variants"].as_array_mut().unwrap() {
            x["runtime_s"] = serde_json::Value::Null;
            x["ms_per_step"] = serde_json::Value::Null;
            x["episode_seconds_sum"] = serde_json::Value::Null;
        }
        v["text_encoding_s"] = serde_json::Value::Null;
        v
    };
    let s2: serde_json::Value =
        serde_json::from_slice(&std::fs::read(b.join("summary.json")).unwrap()).unwrap();
    assert_eq!(strip(&s)["variants"], strip(&s2)["variants"]);
}
