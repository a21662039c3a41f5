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
    // How episodes ended: each counted once, as its journal line says, and shown in Table III.
    for v in vs {
        let name = v["variant"].as_str().unwrap();
        let count = |k: &str| {
            v["endings"][k]
                .as_u64()
                .unwrap_or_else(|| panic!("{name}: {k}"))
        };
        let journal = std::fs::read_to_string(a.join(format!("{name}.jsonl"))).unwrap();
        let at_limit = journal
            .lines()
            .filter(|l| l.contains("\"stop_reason\":\"max_steps\""))
            .count() as u64;
        assert_eq!(count("max_steps"), at_limit, "{name}");
        assert_eq!(
            count("stop") + count("max_steps") + count("no_node_left"),
            16,
            "{name}"
        );
    }
    assert!(tables.contains("at the decision limit (%)"), "{tables}");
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

/// Renders an SVG file with the system fonts (DejaVu Sans first), as a reader's viewer would.
pub fn render_svg(path: &std::path::Path) -> (resvg::usvg::Tree, resvg::tiny_skia::Pixmap) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut opt = resvg::usvg::Options::default();
    opt.fontdb_mut().load_system_fonts();
    opt.fontdb_mut().set_sans_serif_family("DejaVu Sans");
    let tree = resvg::usvg::Tree::from_str(&text, &opt)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let size = tree.size().to_int_size();
    let mut px = resvg::tiny_skia::Pixmap::new(size.width(), size.height()).unwrap();
    resvg::render(
        &tree,
        resvg::tiny_skia::Transform::default(),
        &mut px.as_mut(),
    );
    (tree, px)
}

/// Every text of the tree lies inside the picture (nothing cut at an edge).
fn texts_inside(group: &resvg::usvg::Group, w: f32, h: f32, what: &str) -> usize {
    let mut n = 0;
    for node in group.children() {
        match node {
            resvg::usvg::Node::Group(g) => n += texts_inside(g, w, h, what),
            resvg::usvg::Node::Text(t) => {
                let b = t.abs_bounding_box();
                assert!(
                    b.left() >= 0.0 && b.top() >= 0.0 && b.right() <= w && b.bottom() <= h,
                    "{what}: a text runs off the picture: {b:?} in {w}×{h}"
                );
                n += 1;
            }
            _ => {}
        }
    }
    n
}

#[test]
fn compare_draws_the_deltas_and_the_time_per_step() {
    let d = tmp("compare-figures");
    tiny_model(&d, true);
    let out = d.join("out");
    let (ok, _, err) = crate::common::dart_vln(&[
        "compare",
        "--task",
        "reverie",
        "--split",
        "val_unseen",
        "--model",
        d.to_str().unwrap(),
        "--limit",
        "12",
        "--resamples",
        "200",
        "--variants",
        "baseline,decay-only,decay+anti-loop",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let tables = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert!(
        tables.contains("](deltas.svg)") && tables.contains("](ms_per_step.svg)"),
        "tables.md links the figures: {tables}"
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();

    // Deltas: one panel per bootstrapped metric (REVERIE adds RGSPL), one CI per variant and
    // metric, a zero line in each panel, the numbers printed beside each bar.
    let svg = std::fs::read_to_string(out.join("deltas.svg")).unwrap();
    for m in ["SR", "SPL", "TL", "NE", "backtrack_rate", "RGSPL"] {
        assert!(svg.contains(&format!("id=\"panel-{m}\"")), "no {m} panel");
    }
    assert_eq!(svg.matches("class=\"zero\"").count(), 6);
    assert_eq!(svg.matches("class=\"ci\"").count(), 2 * 6);
    for v in ["decay-only", "decay+anti-loop"] {
        assert_eq!(
            svg.matches(&format!("data-variant=\"{v}\"")).count(),
            6,
            "{v}"
        );
        let sr = summary["variants"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["variant"] == v)
            .unwrap()["deltas"][0]
            .clone();
        assert_eq!(sr["metric"], "SR");
        let label = format!(
            "{:+.2} [{:+.2}, {:+.2}]",
            sr["delta"].as_f64().unwrap(),
            sr["ci_low"].as_f64().unwrap(),
            sr["ci_high"].as_f64().unwrap()
        );
        assert!(svg.contains(&label), "{v}: no {label} in the figure");
    }
    assert!(svg.contains("Δ SR (points)") && svg.contains("Δ TL (m)"));
    let (tree, px) = render_svg(&out.join("deltas.svg"));
    let (w, h) = (tree.size().width(), tree.size().height());
    assert!(texts_inside(tree.root(), w, h, "deltas.svg") > 30);
    let dark = px
        .pixels()
        .iter()
        .filter(|p| p.red() < 100 && p.alpha() > 200)
        .count();
    assert!(
        dark > 500,
        "only {dark} dark pixels: text and zero lines not drawn"
    );

    // Time per step: one line per variant, a legend naming each, axes labelled.
    let svg = std::fs::read_to_string(out.join("ms_per_step.svg")).unwrap();
    assert_eq!(svg.matches("class=\"series\"").count(), 3);
    assert!(svg.contains("decision step (0-based)") && svg.contains("ms per step"));
    for v in ["baseline", "decay-only", "decay+anti-loop"] {
        assert!(svg.contains(&format!(">{v}</text>")), "legend lacks {v}");
    }
    let (tree, px) = render_svg(&out.join("ms_per_step.svg"));
    let (w, h) = (tree.size().width(), tree.size().height());
    assert!(texts_inside(tree.root(), w, h, "ms_per_step.svg") > 8);
    let blue = px
        .pixels()
        .iter()
        .filter(|p| p.blue() > 150 && p.red() < 60 && p.alpha() > 200)
        .count();
    assert!(
        blue > 100,
        "the first variant's line is not visible ({blue} px)"
    );
}
