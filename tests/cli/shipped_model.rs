//! The shipped models on a fixed slice of val unseen (the first 200 episodes) must stay within
//! 5 points of the figures their model cards give for that slice (`models/*/card.json`): SR for
//! R2R, SR and RGS for REVERIE.

use crate::common::{dart_vln, tmp};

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
fn shipped_r2r_model_keeps_its_slice_sr() {
    let (card, s) = slice_scores("r2r");
    within_5(&card, &s, "sr", "SR");
}

#[test]
fn shipped_reverie_model_keeps_its_slice_sr_and_rgs() {
    let (card, s) = slice_scores("reverie");
    within_5(&card, &s, "sr", "SR");
    within_5(&card, &s, "rgs", "RGS");
}
