//! The shipped models on a fixed slice of val unseen (the first 200 episodes) must stay within
//! 5 points of the figures their model cards give for that slice (`models/*/card.json`): SR and
//! SPL for R2R, SR and RGS for REVERIE.

use crate::common::{dart_vln, eval_r2r_12, tmp};

/// Evaluates the shipped model of `task` on its card's slice (the command, without
/// --model: eval finds the shipped model itself) and returns (card, scores). Its log must name
/// the instruction-match columns exactly when the package's config has them.
fn slice_scores(task: &str) -> (serde_json::Value, serde_json::Value) {
    let dir = dart_vln::default_model(match task {
        "r2r" => vln_data::Task::R2r,
        _ => vln_data::Task::Reverie,
    });
    let card: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.join("card.json")).unwrap_or_else(|e| panic!("{}: {e}", dir.display())),
    )
    .unwrap();
    let slice = card["ci_slice"]["episodes"].as_u64().unwrap().to_string();
    let out = tmp(&format!("shipped-{task}")).join("slice.json");
    let (ok, _, err) = dart_vln(&[
        "eval",
        "--task",
        task,
        "--split",
        "val_unseen",
        "--variant",
        "baseline",
        "--limit",
        &slice,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("config.json")).unwrap()).unwrap();
    let matched = config["view_text_match"]
        .as_array()
        .is_some_and(|a| !a.is_empty());
    assert_eq!(
        err.contains("instruction-match columns"),
        matched,
        "eval's log and the package's view_text_match disagree: {err}"
    );
    assert_eq!(
        err.contains("decoding: STOP wherever its probability reaches"),
        config["stop_threshold"].is_number(),
        "eval's log and the package's stop_threshold disagree: {err}"
    );
    let limit = config["max_action_len"].as_u64().unwrap_or(15);
    assert_eq!(
        err.contains(&format!("at most {limit} decisions, upstream 15")),
        limit != 15,
        "eval's log and the package's max_action_len disagree: {err}"
    );
    let (ok, js, err) = dart_vln(&[
        "score",
        "--task",
        task,
        "--split",
        "val_unseen",
        "--allow-partial",
        "--json",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    (card, serde_json::from_str(js.trim()).unwrap())
}

fn within_5(card: &serde_json::Value, scores: &serde_json::Value, card_key: &str, score_key: &str) {
    let want = card["ci_slice"][card_key]
        .as_f64()
        .unwrap_or_else(|| panic!("card has no ci_slice.{card_key}"));
    let got = scores[score_key]
        .as_f64()
        .unwrap_or_else(|| panic!("score has no {score_key}: {scores}"));
    assert!(
        got >= want - 5.0,
        "slice {score_key} {got:.2} fell more than 5 points below the card's {want:.2}"
    );
}

#[test]
fn shipped_r2r_model_keeps_its_slice_sr_and_spl() {
    let (card, s) = slice_scores("r2r");
    within_5(&card, &s, "sr", "SR");
    within_5(&card, &s, "spl", "SPL");
}

/// `eval` of the shipped R2R model on the first 12 val unseen episodes with `flag value`, into
/// `dir/name`: ((ok, stdout, stderr), the trajectory file).
fn eval_12(
    dir: &std::path::Path,
    flag: &str,
    value: &str,
    name: &str,
) -> ((bool, String, String), std::path::PathBuf) {
    let out = dir.join(name);
    (eval_r2r_12(None, &[flag, value], &out), out)
}

/// The number of viewpoints of each trajectory of a leaderboard file.
fn hops(out: &std::path::Path) -> Vec<usize> {
    let t: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap();
    t.iter()
        .map(|e| e["trajectory"].as_array().unwrap().len())
        .collect()
}

/// `--stop-threshold` overrides the package's decoding: `off` is upstream's plain argmax, and
/// a probability of 1e-6 stops every episode where it starts; out-of-range values are refused.
#[test]
fn stop_threshold_flag_overrides_the_package() {
    let dir = tmp("stop-threshold");
    let eval = |flag: &str, name: &str| eval_12(&dir, "--stop-threshold", flag, name);
    let ((ok, _, err), _) = eval("off", "off.json");
    assert!(ok, "{err}");
    assert!(
        !err.contains("STOP wherever its probability reaches"),
        "{err}"
    );
    let ((ok, _, err), out) = eval("0.000001", "all.json");
    assert!(ok, "{err}");
    assert!(
        err.contains("decoding: STOP wherever its probability reaches 0.000001"),
        "{err}"
    );
    assert_eq!(hops(&out), vec![1; 12]);
    for bad in ["0", "1.5", "often"] {
        let ((ok, _, err), _) = eval(bad, "bad.json");
        assert!(
            !ok && err.contains("expected a probability in (0, 1] or `off`"),
            "{bad}: {err}"
        );
    }
}

/// `--stop-patience K` ends episodes K decisions after their best STOP probability: the log
/// names the rule, no episode takes more decisions than without it, and bad values are refused.
#[test]
fn stop_patience_flag_shortens_episodes_and_is_named() {
    let dir = tmp("stop-patience");
    let eval = |flag: &str, name: &str| eval_12(&dir, "--stop-patience", flag, name);
    let ((ok, _, err), off) = eval("off", "off.json");
    assert!(ok, "{err}");
    assert!(
        !err.contains("without a new best STOP probability"),
        "{err}"
    );
    let ((ok, _, err), one) = eval("1", "one.json");
    assert!(ok, "{err}");
    assert!(
        err.contains("end after 1 decisions without a new best STOP probability"),
        "{err}"
    );
    let (off, one) = (hops(&off), hops(&one));
    assert!(
        off.iter().zip(&one).all(|(a, b)| b <= a),
        "{off:?} vs {one:?}"
    );
    assert!(
        one != off,
        "a patience of 1 must end some episode earlier: {one:?}"
    );
    for bad in ["0", "1.5", "often"] {
        let ((ok, _, err), _) = eval(bad, "bad.json");
        assert!(
            !ok && err.contains("expected a number of decisions"),
            "{bad}: {err}"
        );
    }
}

/// `--max-action-len N` overrides the package's decision limit and the log names a limit other
/// than upstream's 15: the limit's decision ends the episode on its best-STOP node, so with a
/// limit of 1 every episode ends where it starts (upstream's limit moves some); bad values are
/// refused.
#[test]
fn max_action_len_flag_overrides_the_package() {
    let dir = tmp("max-action-len");
    let eval = |flag: &str, name: &str| eval_12(&dir, "--max-action-len", flag, name);
    let ((ok, _, err), upstream) = eval("15", "upstream.json");
    assert!(ok, "{err}");
    assert!(!err.contains("decisions, upstream 15"), "{err}");
    assert!(
        hops(&upstream).iter().any(|&h| h > 1),
        "{:?}",
        hops(&upstream)
    );
    let ((ok, _, err), one) = eval("1", "one.json");
    assert!(ok, "{err}");
    assert!(err.contains("at most 1 decisions, upstream 15"), "{err}");
    assert_eq!(hops(&one), vec![1; 12]);
    for bad in ["0", "1.5", "often"] {
        let ((ok, _, err), _) = eval(bad, "bad.json");
        assert!(
            !ok && err.contains("expected a number of decisions (at least 1)"),
            "{bad}: {err}"
        );
    }
}

/// `--distance-penalty G` lowers node probabilities by G per metre: the log names the rule, a
/// huge G leaves STOP the only choice at the start, and bad values are refused.
#[test]
fn distance_penalty_flag_is_named_and_checked() {
    let dir = tmp("distance-penalty");
    let eval = |flag: &str, name: &str| eval_12(&dir, "--distance-penalty", flag, name);
    let ((ok, _, err), _) = eval("off", "off.json");
    assert!(ok, "{err}");
    assert!(!err.contains("per metre of walk"), "{err}");
    let ((ok, _, err), out) = eval("1000", "huge.json");
    assert!(ok, "{err}");
    assert!(
        err.contains("node probabilities lowered by 1000 per metre of walk"),
        "{err}"
    );
    assert_eq!(hops(&out), vec![1; 12]);
    for bad in ["0", "inf", "often"] {
        let ((ok, _, err), _) = eval(bad, "bad.json");
        assert!(
            !ok && err.contains("expected a positive probability per metre or `off`"),
            "{bad}: {err}"
        );
    }
}

#[test]
fn shipped_reverie_model_keeps_its_slice_sr_and_rgs() {
    let (card, s) = slice_scores("reverie");
    within_5(&card, &s, "sr", "SR");
    within_5(&card, &s, "rgs", "RGS");
}
