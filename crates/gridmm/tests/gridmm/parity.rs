//! Parity of the candle GridMM against upstream PyTorch outputs (shared fixture).
use crate::common;

use gridmm::parity::{run_parity, ReadDecay};

/// DART's log-prior, as the CLI passes it.
fn decay() -> ReadDecay<'static> {
    ReadDecay {
        formula: None,
        log_prior: &dart::log_prior,
    }
}

#[test]
fn parity_on_shared_fixture() {
    let dir = common::fixture_dir();
    let report = run_parity(&dir, None, &decay()).expect("parity run");
    println!("{}", report.table());
    assert!(
        report.diffs.len() >= 17,
        "too few tensors compared:\n{}",
        report.table()
    );
    assert!(report.passed(), "parity failed:\n{}", report.table());
}

#[test]
fn convert_to_safetensors_then_parity() {
    let dir = common::fixture_dir();
    let out = common::scratch("convert").join("gridmm_tiny.safetensors");
    let conv = gridmm::convert(&dir.join("gridmm_tiny_best.pt"), &out).expect("convert");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
    let n_keys = meta["state_dict_keys"].as_object().unwrap().len();
    assert_eq!(conv.tensors, n_keys, "converted tensor count");
    // Only inference weights, names stripped of `module.vln_bert.`.
    let sd = gridmm::read_state_dict(&out).unwrap();
    assert!(sd.keys().all(|k| !k.starts_with("module.")
        && !k.starts_with("vln_bert.")
        && !k.starts_with("state2value")));
    let report = run_parity(&dir, Some(&out), &decay()).expect("parity run on safetensors");
    assert!(
        report.passed(),
        "parity failed on converted weights:\n{}",
        report.table()
    );
}

/// The names/shapes the config asks for are exactly the fixture's state dict.
#[test]
fn expected_weights_match_fixture_state_dict() {
    let dir = common::fixture_dir();
    let cfg = common::fixture_config();
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
    let mut want: Vec<(String, Vec<usize>)> = meta["state_dict_keys"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| {
            (
                gridmm::weights::strip_prefix(k).to_string(),
                v.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_u64().unwrap() as usize)
                    .collect(),
            )
        })
        .collect();
    want.sort();
    let got = gridmm::weights::expected_weights(&cfg).unwrap();
    assert_eq!(got, want);
}
