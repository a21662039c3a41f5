//! `compare --shard K/N` + `merge` gives exactly the numbers of a single run.

use crate::common::{dart_vln, tiny_model, tmp};

#[test]
fn merged_shards_equal_a_single_run() {
    let d = tmp("shards");
    tiny_model(&d, false);
    let model = d.to_str().unwrap();
    let run = |out: &std::path::Path, shard: Option<&str>| {
        let mut args = vec![
            "compare",
            "--model",
            model,
            "--variants",
            "baseline,decay-only,decay+anti-loop",
            "--limit",
            "30",
            "--resamples",
            "500",
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ];
        if let Some(s) = shard {
            args.extend(["--shard", s]);
        }
        let (ok, _, err) = dart_vln(&args);
        assert!(ok, "{err}");
    };
    let (single, s0, s1, s2, merged) = (
        d.join("single"),
        d.join("s0"),
        d.join("s1"),
        d.join("s2"),
        d.join("merged"),
    );
    run(&single, None);
    run(&s0, Some("0/3"));
    run(&s1, Some("1/3"));
    run(&s2, Some("2/3"));
    let n0 = std::fs::read_to_string(s0.join("per_episode.csv"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(n0, 1 + 3 * 10, "shard 0/3 of 30 episodes holds 10");
    let (ok, tables, err) = dart_vln(&[
        "merge",
        "--out",
        merged.to_str().unwrap(),
        s0.to_str().unwrap(),
        s1.to_str().unwrap(),
        s2.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(tables.contains("Table I"));
    for f in [
        "per_episode.csv",
        "baseline.json",
        "decay-only.json",
        "decay+anti-loop.json",
    ] {
        assert_eq!(
            std::fs::read(single.join(f)).unwrap(),
            std::fs::read(merged.join(f)).unwrap(),
            "{f} differs"
        );
    }
    let read = |p: &std::path::Path| {
        serde_json::from_slice::<serde_json::Value>(&std::fs::read(p.join("summary.json")).unwrap())
            .unwrap()
    };
    let (a, b) = (read(&single), read(&merged));
    for k in 0..3 {
        assert_eq!(a["variants"][k]["summary"], b["variants"][k]["summary"]);
        assert_eq!(
            a["variants"][k]["deltas"], b["variants"][k]["deltas"],
            "bootstrap CIs are recomputed identically"
        );
    }
    // The exported submission scores back to the same numbers.
    let sub = d.join("submission.json");
    let (ok, _, err) = dart_vln(&[
        "export",
        "--results",
        merged.to_str().unwrap(),
        "--variant",
        "decay+anti-loop",
        "--out",
        sub.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let (ok, js, err) = dart_vln(&["score", "--allow-partial", "--json", sub.to_str().unwrap()]);
    assert!(ok, "{err}");
    let scored: serde_json::Value = serde_json::from_str(js.trim()).unwrap();
    assert_eq!(
        scored, b["variants"][2]["summary"],
        "score reads the export back identically"
    );
    // A compare folder's own journal (it starts with its run id) exports too.
    let sub0 = d.join("submission-s0.json");
    let (ok, out, err) = dart_vln(&[
        "export",
        "--results",
        s0.to_str().unwrap(),
        "--variant",
        "baseline",
        "--out",
        sub0.to_str().unwrap(),
    ]);
    assert!(ok && out.contains("wrote 10 trajectories"), "{out}{err}");
    // The merged journal carries the shards' run id.
    let first_line = |p: std::path::PathBuf| {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .next()
            .unwrap()
            .to_string()
    };
    assert!(first_line(s0.join("baseline.jsonl")).starts_with("{\"run\":"));
    assert_eq!(
        first_line(merged.join("baseline.jsonl")),
        first_line(single.join("baseline.jsonl"))
    );
    // ... so a compare of the whole run resumes into the merged folder (nothing left to run).
    let before = std::fs::read(merged.join("per_episode.csv")).unwrap();
    run(&merged, None);
    assert_eq!(
        std::fs::read(merged.join("per_episode.csv")).unwrap(),
        before
    );
    // A shard whose journal was made by another run (other weights at the same path, say) is refused.
    let j1 = s1.join("decay-only.jsonl");
    let text = std::fs::read_to_string(&j1).unwrap();
    let (_, rest) = text.split_once('\n').unwrap();
    std::fs::write(&j1, format!("{{\"run\":\"0123456789abcdef\"}}\n{rest}")).unwrap();
    let (ok, _, err) = dart_vln(&[
        "merge",
        "--out",
        d.join("mixed").to_str().unwrap(),
        s0.to_str().unwrap(),
        s1.to_str().unwrap(),
        s2.to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("different runs") && err.contains("decay-only.jsonl"),
        "{err}"
    );
    // Overlapping shards are refused.
    let (ok, _, err) = dart_vln(&[
        "merge",
        "--out",
        d.join("bad").to_str().unwrap(),
        s0.to_str().unwrap(),
        s0.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("more than one shard"), "{err}");
    let (ok, _, err) = dart_vln(&[
        "compare",
        "--model",
        model,
        "--shard",
        "3/3",
        "--out",
        d.join("x").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("0 <= K < N"), "{err}");
}
