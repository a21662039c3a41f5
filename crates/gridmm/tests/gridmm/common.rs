#![allow(dead_code)]
use std::path::PathBuf;

/// `shared/` of the project: `$DART_VLN_SHARED`, else the checkout's sibling `shared/`.
pub fn shared_dir() -> PathBuf {
    match std::env::var_os("DART_VLN_SHARED") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared")),
    }
}

/// The GridMM parity fixture; panics (fails the test) with a clear message if it is missing.
pub fn fixture_dir() -> PathBuf {
    let p = shared_dir().join("fixtures").join("gridmm-parity");
    for f in ["meta.json", "io.safetensors", "gridmm_tiny_best.pt"] {
        assert!(
            p.join(f).is_file(),
            "GridMM parity fixture missing: {} not found (set DART_VLN_SHARED to the shared/ directory that holds fixtures/gridmm-parity)",
            p.join(f).display()
        );
    }
    p
}

/// A fresh, empty scratch directory for one test.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gridmm-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("create scratch dir");
    d
}

pub fn fixture_config() -> gridmm::GridMMConfig {
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture_dir().join("meta.json")).unwrap())
            .unwrap();
    gridmm::GridMMConfig::from_json_value(&meta["config"]).unwrap()
}
