//! `dart-vln sweep` with a tiny random model: the grid, the choice on the tuning split, the
//! report against the defaults on the other split, the files, resuming, and bad flags.

use crate::common::{dart_vln, tiny_model, tmp};

fn json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn jsonl_files(dir: &std::path::Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".jsonl"))
        .collect();
    v.sort();
    v
}

#[test]
fn sweep_chooses_on_val_seen_and_reports_on_val_unseen() {
    let d = tmp("sweep");
    tiny_model(&d, false);
    let out = d.join("out");
    let sweep = |values: &str| {
        let (ok, stdout, err) = dart_vln(&[
            "sweep",
            "--task",
            "r2r",
            "--model",
            d.to_str().unwrap(),
            "--limit",
            "10",
            "--resamples",
            "200",
            "--backtrack-penalty",
            values,
            "--decay-lambda",
            "0.12",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        stdout
    };
    let md = sweep("0,0.5,3");
    let s = json(&out.join("sweep.json"));
    let points = s["points"].as_array().unwrap();
    assert_eq!(points.len(), 3);
    // Only the varied flag labels a setting; the constant one is applied to all.
    assert_eq!(points[2]["label"], "--backtrack-penalty 3");
    for (p, b) in points.iter().zip([0.0, 0.5, 3.0]) {
        assert_eq!(p["config"]["backtrack_penalty"], b);
        assert_eq!(p["config"]["decay_lambda"], 0.12);
        assert_eq!(p["config"]["anti_loop"], true, "the variant's switches");
    }
    // The choice is the first best SPL of the tuning split.
    let spl: Vec<f64> = points
        .iter()
        .map(|p| p["summary"]["SPL"].as_f64().unwrap())
        .collect();
    let best = spl.iter().cloned().fold(f64::MIN, f64::max);
    let chosen = s["chosen"].as_u64().unwrap() as usize;
    assert_eq!(chosen, spl.iter().position(|&x| x == best).unwrap());
    assert_eq!(s["tune_split"], "val_seen");
    assert_eq!(s["report"]["split"], "val_unseen");
    assert_eq!(s["tune"]["chosen"], points[chosen]["summary"]);
    assert_eq!(s["defaults"]["backtrack_penalty"], 0.22);
    let metrics: Vec<&str> = s["report"]["deltas"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["metric"].as_str().unwrap())
        .collect();
    assert_eq!(metrics, ["SR", "SPL", "TL", "NE", "backtrack_rate"]);
    // Files: table (also printed), CSV with one row per setting, figure with one bar each.
    assert_eq!(md, std::fs::read_to_string(out.join("sweep.md")).unwrap());
    assert!(
        md.contains("**(chosen)**") && md.contains("## Reported: val_unseen"),
        "{md}"
    );
    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 4, "{csv}");
    assert!(
        lines[0].starts_with("setting,backtrack-penalty,TL,NE,SR"),
        "{csv}"
    );
    assert!(lines[3].starts_with("3,3,"), "{csv}");
    let svg_path = out.join("sweep.svg");
    let svg = std::fs::read_to_string(&svg_path).unwrap();
    assert_eq!(svg.matches("class=\"bar\"").count(), 3);
    assert_eq!(svg.matches("class=\"defaults\"").count(), 1);
    let (tree, _) = crate::compare::render_svg(&svg_path);
    assert!(tree.size().width() > 100.0);
    // Journals: one per setting on val seen plus the defaults; defaults + chosen on val unseen.
    assert_eq!(jsonl_files(&out.join("val_seen")).len(), 4);
    assert_eq!(jsonl_files(&out.join("val_unseen")).len(), 2);

    // A rerun resumes every setting (same numbers); a grown grid runs only its new setting.
    let before = jsonl_files(&out.join("val_seen"));
    sweep("0,0.5,3");
    let again = json(&out.join("sweep.json"));
    let strip = |v: &serde_json::Value| {
        let mut v = v.clone();
        for p in v["points"].as_array_mut().unwrap() {
            p["runtime_s"] = serde_json::Value::Null;
            p["resumed_episodes"] = serde_json::Value::Null;
        }
        v
    };
    assert_eq!(strip(&again), strip(&s));
    assert!(s["points"][0]["resumed_episodes"] == 0);
    assert!(again["points"]
        .as_array()
        .unwrap()
        .iter()
        .all(|p| p["resumed_episodes"] == 10));
    let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert!(md.contains("(resumed 10 episodes)"), "{md}");
    assert_eq!(jsonl_files(&out.join("val_seen")), before);
    sweep("0,0.5,3,1");
    assert_eq!(jsonl_files(&out.join("val_seen")).len(), 5);
    let grown = json(&out.join("sweep.json"));
    assert_eq!(grown["points"][1]["summary"], s["points"][1]["summary"]);
}

#[test]
fn sweep_and_compare_refuse_what_they_cannot_run() {
    let d = tmp("sweep-bad");
    tiny_model(&d, false);
    let model = d.to_str().unwrap();
    let run = |extra: &[&str]| {
        let mut args = vec![extra[0], "--model", model, "--limit", "4"];
        args.extend_from_slice(&extra[1..]);
        let (ok, _, err) = dart_vln(&args);
        assert!(!ok, "{extra:?} must fail");
        assert!(!err.contains("panicked"), "{err}");
        err
    };
    let e = run(&["sweep", "--metric", "speed"]);
    assert!(
        e.contains("unknown --metric \"speed\"") && e.contains("nDTW"),
        "{e}"
    );
    let e = run(&["sweep", "--tune-split", "val_unseen"]);
    assert!(e.contains("--tune-split and --report-split"), "{e}");
    let e = run(&["sweep", "--min-mem-weight", "0.2,2"]);
    assert!(
        e.contains("sweep setting --min-mem-weight 2") && e.contains("min_mem_weight"),
        "{e}"
    );
    let e = run(&["compare", "--decay-lambda", "0.1,0.2"]);
    assert!(
        e.contains("--decay-lambda has 2 values") && e.contains("sweep"),
        "{e}"
    );
}
