//! `train-stop-head` fits a STOP critic to the shipped R2R model's own train decisions and
//! writes a package with it; `eval --stop-head` uses it, and refuses a package whose critic
//! file is missing.

use crate::common::{dart_vln, eval_r2r_12 as eval, tmp};
use std::path::Path;

/// `train-stop-head` of the shipped R2R model on the first 8 train episodes, with `flags`.
fn fit(out: &Path, flags: &[&str]) -> (bool, String, String) {
    let mut args = vec![
        "train-stop-head",
        "--task",
        "r2r",
        "--limit",
        "8",
        "--holdout",
        "0.3",
    ];
    args.extend(flags);
    args.extend(["--out", out.to_str().unwrap()]);
    dart_vln(&args)
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn a_fitted_critic_is_packaged_and_used_by_eval() {
    let d = tmp("stop-head");
    let pkg = d.join("pkg");
    let pkg_s = pkg.to_str().unwrap();
    let (ok, _, err) = fit(
        &pkg,
        &["--epochs", "3", "--hidden", "8", "--threshold", "0.7"],
    );
    assert!(ok, "{err}");
    assert!(err.contains("held-out ROC AUC"), "{err}");
    let cfg = read_json(&pkg.join("config.json"));
    assert_eq!(cfg["stop_head"].as_f64().unwrap() as f32, 0.7);
    let log = read_json(&pkg.join("stop-head-log.json"));
    assert_eq!(log["episodes"], 8);
    let decisions = log["decisions"].as_u64().unwrap();
    assert!(decisions >= 8, "{log}");
    assert_eq!(
        log["train_decisions"].as_u64().unwrap() + log["holdout_decisions"].as_u64().unwrap(),
        decisions
    );
    assert_eq!(log["epochs"].as_array().unwrap().len(), 3);
    let auc = log["holdout_auc"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&auc), "{log}");

    // The package's rule is named; with the rule off it is the shipped model's weights without
    // the rule, trajectory for trajectory.
    let (ok, _, err) = eval(Some(pkg_s), &[], &d.join("critic.json"));
    assert!(ok, "{err}");
    assert!(
        err.contains("STOP critic gives success at least 0.7"),
        "{err}"
    );
    let (ok, _, err) = eval(Some(pkg_s), &["--stop-head", "off"], &d.join("off.json"));
    assert!(ok && !err.contains("STOP critic"), "{err}");
    let (ok, _, err) = eval(None, &["--stop-head", "off"], &d.join("shipped-off.json"));
    assert!(ok, "{err}");
    assert_eq!(
        read_json(&d.join("off.json")),
        read_json(&d.join("shipped-off.json"))
    );

    // A critic on the scalars alone (7 inputs) is packaged and used the same way.
    let pkg2 = d.join("scalars");
    let pkg2_s = pkg2.to_str().unwrap();
    let (ok, _, err) = fit(
        &pkg2,
        &["--epochs", "2", "--hidden", "4", "--inputs", "scalars"],
    );
    assert!(ok, "{err}");
    let log2 = read_json(&pkg2.join("stop-head-log.json"));
    assert_eq!(log2["inputs"], "scalars");
    let (ok, _, err) = eval(Some(pkg2_s), &[], &d.join("scalars.json"));
    assert!(
        ok && err.contains("STOP critic gives success at least 0.5"),
        "{err}"
    );

    // One that also reads the instruction-match summary of the views here (the shipped model
    // has match columns): 2 × 128 token entries + 7 scalars + 6 match columns.
    let pkg3 = d.join("all-match");
    let (ok, _, err) = fit(
        &pkg3,
        &["--epochs", "2", "--hidden", "4", "--inputs", "all-match"],
    );
    assert!(ok, "{err}");
    assert_eq!(
        read_json(&pkg3.join("stop-head-log.json"))["inputs"],
        "all-match"
    );
    let head = vln_nav::StopHead::load(&pkg3.join("stop-head.safetensors")).unwrap();
    assert_eq!(head.inputs(), 2 * 128 + 7 + 6);
    let (ok, _, err) = eval(pkg3.to_str(), &[], &d.join("all-match.json"));
    assert!(
        ok && err.contains("STOP critic gives success at least 0.5"),
        "{err}"
    );

    // A package whose critic file is missing, a bad probability, the model's own folder as --out.
    std::fs::remove_file(pkg.join("stop-head.safetensors")).unwrap();
    let (ok, _, err) = eval(Some(pkg_s), &[], &d.join("none.json"));
    assert!(!ok && err.contains("stop-head.safetensors"), "{err}");
    let (ok, _, err) = eval(Some(pkg_s), &["--stop-head", "1.5"], &d.join("bad.json"));
    assert!(
        !ok && err.contains("expected a probability in (0, 1]"),
        "{err}"
    );
    let (ok, _, err) = dart_vln(&["train-stop-head", "--model", pkg_s, "--out", pkg_s]);
    assert!(!ok && err.contains("the model's own folder"), "{err}");
}
