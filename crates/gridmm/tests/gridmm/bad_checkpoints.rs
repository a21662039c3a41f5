//! Every malformed checkpoint is refused with an error that names the problem.
use crate::common;

use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use gridmm::weights::load_model;
use gridmm::GridMMError;

/// A zip with one `archive/data.pkl` entry (plus optional extra entries), stored uncompressed.
fn write_zip(path: &Path, entries: &[(&str, &[u8])]) {
    let f = std::fs::File::create(path).unwrap();
    let mut z = zip::ZipWriter::new(f);
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in entries {
        z.start_file(*name, opts).unwrap();
        z.write_all(data).unwrap();
    }
    z.finish().unwrap();
}

/// Pickle protocol-2 bytes for `module.name("echo pwned")` called through REDUCE.
fn malicious_pickle(module: &str, name: &str) -> Vec<u8> {
    let mut p = vec![0x80, 0x02, b'c'];
    p.extend_from_slice(format!("{module}\n{name}\n").as_bytes());
    let arg = b"echo pwned";
    p.push(b'X');
    p.extend_from_slice(&(arg.len() as u32).to_le_bytes());
    p.extend_from_slice(arg);
    p.push(0x85); // TUPLE1
    p.push(b'R'); // REDUCE
    p.push(b'.'); // STOP
    p
}

fn err_of(r: gridmm::Result<gridmm::GridMM>) -> GridMMError {
    match r {
        Ok(_) => panic!("expected the checkpoint to be refused"),
        Err(e) => e,
    }
}

#[test]
fn pickle_with_os_system_global_is_refused() {
    let dir = common::scratch("evil");
    let cfg = common::fixture_config();
    for (m, n) in [
        ("os", "system"),
        ("posix", "system"),
        ("builtins", "eval"),
        ("subprocess", "Popen"),
    ] {
        let p = dir.join(format!("{m}_{n}.pt"));
        write_zip(
            &p,
            &[
                ("archive/data.pkl", &malicious_pickle(m, n)),
                ("archive/byteorder", b"little"),
            ],
        );
        let e = err_of(load_model(&cfg, &p, &Device::Cpu));
        match &e {
            GridMMError::ForbiddenGlobal { module, name, .. } => {
                assert_eq!((module.as_str(), name.as_str()), (m, n))
            }
            other => panic!("{m}.{n}: wrong error {other}"),
        }
        let msg = e.to_string();
        assert!(
            msg.contains(&format!("{m}.{n}")) && msg.contains("refusing"),
            "{msg}"
        );
    }
}

#[test]
fn legacy_non_zip_pickle_is_refused_with_resave_hint() {
    let dir = common::scratch("legacy");
    let p = dir.join("legacy.pt");
    // What torch.save(..., _use_new_zipfile_serialization=False) starts with: a protocol-2
    // pickle of the magic number.
    std::fs::write(
        &p,
        [
            0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19,
            b'.',
        ],
    )
    .unwrap();
    let e = err_of(load_model(&common::fixture_config(), &p, &Device::Cpu));
    assert!(matches!(e, GridMMError::LegacyPickle { .. }), "{e}");
    assert!(
        e.to_string()
            .contains("_use_new_zipfile_serialization=True"),
        "{e}"
    );
}

#[test]
fn unknown_and_empty_files_are_refused() {
    let dir = common::scratch("unknown");
    let p = dir.join("notes.txt");
    std::fs::write(&p, b"this is not a checkpoint at all").unwrap();
    let e = err_of(load_model(&common::fixture_config(), &p, &Device::Cpu));
    assert!(matches!(e, GridMMError::UnknownFormat { .. }), "{e}");
    let p = dir.join("empty.pt");
    std::fs::write(&p, b"").unwrap();
    let e = err_of(load_model(&common::fixture_config(), &p, &Device::Cpu));
    assert!(matches!(e, GridMMError::Corrupt { .. }), "{e}");
    let e = err_of(load_model(
        &common::fixture_config(),
        &dir.join("does-not-exist.pt"),
        &Device::Cpu,
    ));
    assert!(matches!(e, GridMMError::Io { .. }), "{e}");
}

#[test]
fn truncated_zip_is_refused() {
    let dir = common::scratch("trunc");
    let src = std::fs::read(common::fixture_dir().join("gridmm_tiny_best.pt")).unwrap();
    let p = dir.join("truncated.pt");
    std::fs::write(&p, &src[..src.len() / 2]).unwrap();
    let e = err_of(load_model(&common::fixture_config(), &p, &Device::Cpu));
    assert!(matches!(e, GridMMError::Corrupt { .. }), "{e}");
}

#[test]
fn truncated_tensor_storage_is_refused() {
    let dir = common::scratch("short-storage");
    let src_path = common::fixture_dir().join("gridmm_tiny_best.pt");
    let mut src = zip::ZipArchive::new(std::fs::File::open(&src_path).unwrap()).unwrap();
    let mut entries: Vec<(String, Vec<u8>)> = Vec::new();
    for i in 0..src.len() {
        let mut f = src.by_index(i).unwrap();
        let name = f.name().unwrap().to_string();
        let mut v = Vec::new();
        f.read_to_end(&mut v).unwrap();
        if name.ends_with("/data/0") {
            v.truncate(v.len() / 3);
        }
        entries.push((name, v));
    }
    let p = dir.join("short.pt");
    let refs: Vec<(&str, &[u8])> = entries
        .iter()
        .map(|(n, v)| (n.as_str(), v.as_slice()))
        .collect();
    write_zip(&p, &refs);
    let e = err_of(load_model(&common::fixture_config(), &p, &Device::Cpu));
    let msg = e.to_string();
    assert!(
        matches!(e, GridMMError::Corrupt { .. }) && msg.contains("data/0"),
        "{msg}"
    );
}

/// The fixture's weights as a stripped state dict, to be damaged per test.
fn good_state_dict() -> HashMap<String, Tensor> {
    gridmm::read_state_dict(&common::fixture_dir().join("gridmm_tiny_best.pt")).unwrap()
}

fn load_safetensors(name: &str, sd: &HashMap<String, Tensor>) -> gridmm::Result<gridmm::GridMM> {
    let p = common::scratch(name).join("w.safetensors");
    candle_core::safetensors::save(sd, &p).unwrap();
    load_model(&common::fixture_config(), &p, &Device::Cpu)
}

#[test]
fn good_safetensors_loads() {
    load_safetensors("good", &good_state_dict()).expect("undamaged weights must load");
}

#[test]
fn safetensors_missing_key_is_named_with_shape() {
    let mut sd = good_state_dict();
    sd.remove("text_proj.weight").unwrap();
    sd.remove("lang_encoder.layer.1.output.LayerNorm.bias")
        .unwrap();
    match err_of(load_safetensors("missing", &sd)) {
        GridMMError::WeightMismatch(r) => {
            assert_eq!(
                r.missing,
                vec![
                    (
                        "lang_encoder.layer.1.output.LayerNorm.bias".to_string(),
                        vec![64]
                    ),
                    ("text_proj.weight".to_string(), vec![40, 64])
                ]
            );
            assert!(r.unexpected.is_empty() && r.wrong_shape.is_empty());
        }
        other => panic!("wrong error {other}"),
    }
}

#[test]
fn safetensors_unexpected_keys_are_listed() {
    let mut sd = good_state_dict();
    sd.insert(
        "foo.bar".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    sd.insert(
        "global_encoder.encoder.x_layers.0.visn_inter.dense.bias".into(),
        Tensor::zeros(128, DType::F32, &Device::Cpu).unwrap(),
    );
    let e = err_of(load_safetensors("extra", &sd));
    let msg = e.to_string();
    match e {
        GridMMError::WeightMismatch(r) => {
            let names: Vec<&str> = r.unexpected.iter().map(|(k, _)| k.as_str()).collect();
            assert_eq!(
                names,
                vec![
                    "foo.bar",
                    "global_encoder.encoder.x_layers.0.visn_inter.dense.bias"
                ]
            );
            assert!(r.missing.is_empty());
            assert!(msg.contains("foo.bar"), "{msg}");
        }
        other => panic!("wrong error {other}"),
    }
}

#[test]
fn safetensors_wrong_shape_reports_expected_and_got() {
    let mut sd = good_state_dict();
    sd.insert(
        "grid_proj.weight".into(),
        Tensor::zeros((64, 41), DType::F32, &Device::Cpu).unwrap(),
    );
    let e = err_of(load_safetensors("shape", &sd));
    let msg = e.to_string();
    match e {
        GridMMError::WeightMismatch(r) => {
            assert_eq!(r.wrong_shape.len(), 1);
            let m = &r.wrong_shape[0];
            assert_eq!(
                (m.name.as_str(), m.expected.clone(), m.got.clone()),
                ("grid_proj.weight", vec![64, 40], vec![64, 41])
            );
            assert!(msg.contains("expected [64, 40] got [64, 41]"), "{msg}");
        }
        other => panic!("wrong error {other}"),
    }
}

#[test]
fn safetensors_wrong_dtype_is_refused() {
    let mut sd = good_state_dict();
    sd.insert(
        "og_head.net.3.bias".into(),
        Tensor::zeros(1, DType::I64, &Device::Cpu).unwrap(),
    );
    match err_of(load_safetensors("dtype", &sd)) {
        GridMMError::WeightMismatch(r) => {
            assert_eq!(
                r.wrong_dtype,
                vec![("og_head.net.3.bias".to_string(), "I64".to_string())]
            );
        }
        other => panic!("wrong error {other}"),
    }
}

#[test]
fn safetensors_nan_and_inf_are_refused() {
    let mut sd = good_state_dict();
    let w = sd["global_sap_head.net.0.weight"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let mut bad = w.clone();
    bad[17] = f32::NAN;
    sd.insert(
        "global_sap_head.net.0.weight".into(),
        Tensor::from_vec(bad, (64, 64), &Device::Cpu).unwrap(),
    );
    let mut b2 = sd["embeddings.LayerNorm.bias"].to_vec1::<f32>().unwrap();
    b2[0] = f32::INFINITY;
    sd.insert(
        "embeddings.LayerNorm.bias".into(),
        Tensor::from_vec(b2, 64, &Device::Cpu).unwrap(),
    );
    match err_of(load_safetensors("nan", &sd)) {
        GridMMError::NonFinite(names) => {
            assert_eq!(
                names,
                vec![
                    "embeddings.LayerNorm.bias".to_string(),
                    "global_sap_head.net.0.weight".to_string()
                ]
            )
        }
        other => panic!("wrong error {other}"),
    }
}

#[test]
fn corrupt_safetensors_is_refused() {
    let dir = common::scratch("bad-st");
    let p = dir.join("w.safetensors");
    candle_core::safetensors::save(&good_state_dict(), &p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 100]).unwrap();
    let e = err_of(load_model(&common::fixture_config(), &p, &Device::Cpu));
    assert!(matches!(e, GridMMError::Corrupt { .. }), "{e}");
}
