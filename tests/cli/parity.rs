//! `dart-vln parity` and `convert` on the upstream fixture (shared/fixtures/gridmm-parity).

use std::path::PathBuf;
use std::process::Command;

fn fixture() -> PathBuf {
    let shared = vln_data::shared_dir().expect("../shared (or DART_VLN_SHARED) is required");
    let f = shared.join("fixtures/gridmm-parity");
    assert!(
        f.join("meta.json").is_file(),
        "missing parity fixture at {}",
        f.display()
    );
    f
}

fn dart_vln(args: &[&std::ffi::OsStr]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_dart-vln"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dart-vln-parity-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn parity_passes_on_the_official_format_checkpoint_and_after_convert() {
    let f = fixture();
    let (ok, out, err) = dart_vln(&["parity".as_ref(), f.as_os_str()]);
    assert!(ok, "{out}\n{err}");
    assert!(
        out.contains("PASS") && out.contains("fused_logits") && out.contains("[DART formula]"),
        "{out}"
    );
    let st = tmp("convert").join("tiny.safetensors");
    let (ok, out, err) = dart_vln(&[
        "convert".as_ref(),
        f.join("gridmm_tiny_best.pt").as_os_str(),
        st.as_os_str(),
    ]);
    assert!(ok && out.contains("wrote"), "{out}\n{err}");
    let (ok, out, err) = dart_vln(&[
        "parity".as_ref(),
        f.as_os_str(),
        "--weights".as_ref(),
        st.as_os_str(),
    ]);
    assert!(ok && out.contains("PASS"), "{out}\n{err}");
}

#[test]
fn parity_fails_when_an_upstream_output_is_off_by_more_than_the_tolerance() {
    let f = fixture();
    let d = tmp("perturbed");
    for name in ["meta.json", "gridmm_tiny_best.pt"] {
        std::fs::copy(f.join(name), d.join(name)).unwrap();
    }
    let bytes = std::fs::read(f.join("io.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut owned: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    let target = owned
        .iter_mut()
        .find(|t| t.0 == "output.txt_embeds")
        .expect("fixture has output.txt_embeds");
    let x = f32::from_le_bytes(target.3[0..4].try_into().unwrap()) + 1e-3;
    target.3[0..4].copy_from_slice(&x.to_le_bytes());
    let views: Vec<(String, safetensors::tensor::TensorView)> = owned
        .iter()
        .map(|(n, dt, sh, data)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*dt, sh.clone(), data).unwrap(),
            )
        })
        .collect();
    safetensors::serialize_to_file(views, None, &d.join("io.safetensors")).unwrap();
    let (ok, out, err) = dart_vln(&["parity".as_ref(), d.as_os_str()]);
    assert!(!ok, "a 1e-3 difference must fail: {out}");
    assert!(
        out.contains("FAIL") && err.contains("parity failed"),
        "{out}\n{err}"
    );
}

#[test]
fn convert_refuses_a_non_checkpoint_with_a_clear_message() {
    let d = tmp("bad");
    let p = d.join("notes.pt");
    std::fs::write(&p, b"this is not a checkpoint").unwrap();
    let out = d.join("out.safetensors");
    let (ok, _, err) = dart_vln(&["convert".as_ref(), p.as_os_str(), out.as_os_str()]);
    assert!(!ok && err.contains("notes.pt"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        !out.exists() && !crate::common::has_temp_file(&d),
        "no partial output is left behind"
    );
}

/// The rollout fixtures made by `tools/upstream-rollout` from the upstream agent (`r2r`,
/// `reverie`; they share `features/`).
fn rollout_fixture(task: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/upstream-rollout")
        .join(task)
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn every_variant_rolls_out_as_the_upstream_agent() {
    let ckpt = fixture().join("gridmm_tiny_best.pt");
    for (task, objects) in [("r2r", "—"), ("reverie", "12/12")] {
        let (ok, out, err) = dart_vln(&[
            "parity".as_ref(),
            rollout_fixture(task).as_os_str(),
            "--weights".as_ref(),
            ckpt.as_os_str(),
        ]);
        assert!(ok, "{task}: {out}\n{err}");
        for run in [
            "baseline",
            "update-only",
            "decay-only",
            "full-mode",
            "decay+anti-loop",
            "decay+anti-loop@revisit=0.06",
        ] {
            assert!(
                out.contains(&format!("| {run} | 12/12 | {objects} |")),
                "{task} {run} not fully identical:\n{out}"
            );
        }
        assert!(out.contains("PASS"), "{out}");
    }
}

#[test]
fn rollout_parity_names_the_first_divergence_and_refuses_other_weights() {
    let ckpt = fixture().join("gridmm_tiny_best.pt");
    // A reference whose first episode took another action at step 0 (and whose logit moved).
    let root = tmp("rollout");
    copy_dir(&rollout_fixture("r2r").join(".."), &root);
    let d = root.join("reverie");
    let path = d.join("rollouts.json");
    let mut runs: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let ep = runs["baseline"]["episodes"]
        .as_object_mut()
        .unwrap()
        .values_mut()
        .next()
        .unwrap();
    let step = &mut ep["steps"][0];
    step["action"] = (step["action"].as_u64().unwrap() + 1).into();
    // ... and a decay-only episode whose grounded object differs.
    let ep = runs["decay-only"]["episodes"]
        .as_object_mut()
        .unwrap()
        .values_mut()
        .find(|e| !e["pred_objid"].is_null())
        .unwrap();
    ep["pred_objid"] = "no-such-object".into();
    std::fs::write(&path, serde_json::to_vec(&runs).unwrap()).unwrap();
    let (ok, out, _) = dart_vln(&[
        "parity".as_ref(),
        d.as_os_str(),
        "--weights".as_ref(),
        ckpt.as_os_str(),
    ]);
    assert!(!ok, "{out}");
    assert!(
        out.contains("| baseline | 11/12 |")
            && out.contains("step 0: action")
            && out.contains("| decay-only | 12/12 | 11/12 |")
            && out.contains("no-such-object")
            && out.contains("FAIL"),
        "{out}"
    );
    // No weights, or weights that are not the fixture's.
    let (ok, _, err) = dart_vln(&["parity".as_ref(), d.as_os_str()]);
    assert!(!ok && err.contains("needs --weights"), "{err}");
    let other = tmp("rollout-w").join("other.pt");
    std::fs::write(&other, b"not a checkpoint").unwrap();
    let (ok, _, err) = dart_vln(&[
        "parity".as_ref(),
        d.as_os_str(),
        "--weights".as_ref(),
        other.as_os_str(),
    ]);
    assert!(
        !ok && err.contains("is not the fixture's checkpoint"),
        "{err}"
    );
}
