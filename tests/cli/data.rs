//! `dart-vln data verify` on the real data folder, and on a copy with a missing and an altered file.

use crate::common::{dart_vln, tmp};

#[test]
fn verify_names_missing_and_altered_files() {
    let data = vln_data::DataDir::locate(None)
        .expect("benchmark data is required")
        .root()
        .to_path_buf();
    let (ok, out, err) = dart_vln(&["data", "verify", data.to_str().unwrap()]);
    assert!(ok && out.contains("all 283 files match"), "{out}\n{err}");
    // A mirror of symlinks with one file gone and one changed.
    let d = tmp("verify");
    for sub in [
        "R2R",
        "REVERIE",
        "connectivity",
        "objects",
        "trajectories",
        "captions",
        "rooms",
    ] {
        std::fs::create_dir_all(d.join(sub)).unwrap();
        for e in std::fs::read_dir(data.join(sub)).unwrap() {
            let e = e.unwrap();
            let dst = d.join(sub).join(e.file_name());
            if !dst.exists() {
                std::os::unix::fs::symlink(e.path(), &dst).unwrap();
            }
        }
    }
    std::fs::remove_file(d.join("R2R/R2R_val_seen.json")).unwrap();
    std::fs::remove_file(d.join("REVERIE/objpos.json")).unwrap();
    std::fs::write(d.join("REVERIE/objpos.json"), b"{}").unwrap();
    let (ok, _, err) = dart_vln(&["data", "verify", d.to_str().unwrap()]);
    assert!(!ok, "must fail");
    assert!(
        err.contains("missing: R2R/R2R_val_seen.json")
            && err.contains("altered: REVERIE/objpos.json"),
        "{err}"
    );
    assert!(err.contains("1 missing and 1 altered of 283"), "{err}");
    let bad = d.join("bad.sums");
    std::fs::write(&bad, "nothex  a.json\n").unwrap();
    let (ok, _, err) = dart_vln(&[
        "data",
        "verify",
        d.to_str().unwrap(),
        "--manifest",
        bad.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("bad.sums: line 1"), "{err}");
}
