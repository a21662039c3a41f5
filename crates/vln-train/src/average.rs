//! Checkpoint weight averaging (SWA, Izmailov et al. 2018): the element-wise mean of the weights
//! of several packages of one model, written as a new package. Averaging the epochs of a run's
//! low-learning-rate tail gives one model, as cheap to run as any checkpoint, that generalises
//! better than each of them (docs/results.md has the measured case).

use crate::error::io_err;
use crate::package::differing_fields;
use crate::{Result, TrainError};
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use vln_data::io::write_atomic_with;
use vln_nav::ModelPackage;

/// Writes into `out` the package whose weights are the mean of the weights of the packages
/// `dirs` (summed in the order given, then divided by their count) and whose `config.json` is
/// theirs. Every package must have the same `config.json` (model, observation setting, loop
/// and decoding settings; a difference is refused naming its fields) and the same tensors with
/// the same shapes. Returns the written package.
pub fn average_packages(dirs: &[PathBuf], out: &Path) -> Result<ModelPackage> {
    let [first, rest @ ..] = dirs else {
        return Err(TrainError::Other("no packages to average".into()));
    };
    if rest.is_empty() {
        return Err(TrainError::Other(format!(
            "one package ({}) given: averaging needs at least two",
            first.display()
        )));
    }
    let package = ModelPackage::open(first)?;
    let want = serde_json::to_value(&package).expect("json");
    for dir in rest {
        let got = serde_json::to_value(ModelPackage::open(dir)?).expect("json");
        // The model config's own fields, then the package's others.
        let (a, b) = (first.display(), dir.display());
        let mut differ = differing_fields(&want["model"], &got["model"], &a, &b);
        let without_model = |v: &serde_json::Value| {
            let mut v = v.clone();
            v.as_object_mut().map(|o| o.remove("model"));
            v
        };
        differ.extend(differing_fields(
            &without_model(&want),
            &without_model(&got),
            &a,
            &b,
        ));
        if !differ.is_empty() {
            return Err(TrainError::Other(format!(
                "{} and {} are packages of different models or settings: {}",
                first.display(),
                dir.display(),
                differ.join(", ")
            )));
        }
    }
    let mut sum = load_weights(first)?;
    for dir in rest {
        let mut other = load_weights(dir)?;
        let path = ModelPackage::weights_path(dir);
        if let Some(name) = other.keys().find(|k| !sum.contains_key(*k)) {
            return Err(io_err(
                &path,
                format!("tensor {name} is not in {}", first.display()),
            ));
        }
        for (name, acc) in sum.iter_mut() {
            let t = other.remove(name).ok_or_else(|| {
                io_err(
                    &path,
                    format!("tensor {name} of {} is missing", first.display()),
                )
            })?;
            if t.dims() != acc.dims() {
                return Err(io_err(
                    &path,
                    format!(
                        "tensor {name} is {:?}, in {} {:?}",
                        t.dims(),
                        first.display(),
                        acc.dims()
                    ),
                ));
            }
            *acc = (&*acc + t)?;
        }
    }
    let n = dirs.len() as f64;
    let mean: HashMap<String, Tensor> = sum
        .into_iter()
        .map(|(k, t)| Ok((k, (t / n)?)))
        .collect::<Result<_>>()?;
    std::fs::create_dir_all(out).map_err(|e| io_err(out, e))?;
    write_atomic_with(&ModelPackage::weights_path(out), |tmp| {
        candle_core::safetensors::save(&mean, tmp).map_err(TrainError::from)
    })?;
    // A STOP critic was fitted to one set of weights, not to their mean: the average has none;
    // nor does it carry an input's ensemble members (their files stay where they were).
    let package = ModelPackage {
        stop_head: None,
        ensemble: Vec::new(),
        ..package
    };
    package.write_config(out)?;
    Ok(package)
}

/// The f32 tensors of `dir/model.safetensors` by name.
fn load_weights(dir: &Path) -> Result<HashMap<String, Tensor>> {
    let path = ModelPackage::weights_path(dir);
    let weights = candle_core::safetensors::load(&path, &Device::Cpu)
        .map_err(|e| io_err(&path, format!("reading the weights: {e}")))?;
    if let Some((name, t)) = weights
        .iter()
        .find(|(_, t)| t.dtype() != candle_core::DType::F32)
    {
        return Err(io_err(
            &path,
            format!(
                "tensor {name} is {:?}, only f32 weights are averaged",
                t.dtype()
            ),
        ));
    }
    Ok(weights)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn package(dir: &Path, features: &str, weights: &[(&str, Vec<f32>)]) {
        std::fs::create_dir_all(dir).unwrap();
        let pkg: ModelPackage = serde_json::from_value(serde_json::json!({
            "model": gridmm::GridMMConfig::tiny(),
            "features": features,
        }))
        .unwrap();
        pkg.write_config(dir).unwrap();
        let map: HashMap<String, Tensor> = weights
            .iter()
            .map(|(k, v)| {
                let t = Tensor::from_vec(v.clone(), (v.len(),), &Device::Cpu).unwrap();
                (k.to_string(), t)
            })
            .collect();
        candle_core::safetensors::save(&map, ModelPackage::weights_path(dir)).unwrap();
    }

    fn tmp(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("vln-train-average-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn writes_the_mean_and_the_shared_config() {
        let d = tmp("mean");
        package(
            &d.join("a"),
            "semantic",
            &[("w", vec![1.0, 2.0]), ("b", vec![0.0])],
        );
        package(
            &d.join("b"),
            "semantic",
            &[("w", vec![3.0, 6.0]), ("b", vec![1.0])],
        );
        package(
            &d.join("c"),
            "semantic",
            &[("w", vec![2.0, 1.0]), ("b", vec![5.0])],
        );
        let dirs = [d.join("a"), d.join("b"), d.join("c")];
        average_packages(&dirs, &d.join("avg")).unwrap();
        let w = load_weights(&d.join("avg")).unwrap();
        assert_eq!(w["w"].to_vec1::<f32>().unwrap(), vec![2.0, 3.0]);
        assert_eq!(w["b"].to_vec1::<f32>().unwrap(), vec![2.0]);
        let cfg = ModelPackage::open(&d.join("avg")).unwrap();
        assert_eq!(cfg.features.as_deref(), Some("semantic"));
    }

    /// Decoding rules carry over, but not a STOP critic: it belongs to one set of weights.
    #[test]
    fn the_average_keeps_the_stop_threshold_and_drops_the_critic() {
        let d = tmp("critic");
        for (name, w) in [("a", 1.0), ("b", 3.0)] {
            package(&d.join(name), "semantic", &[("w", vec![w])]);
            let mut p = ModelPackage::open(&d.join(name)).unwrap();
            p.stop_threshold = Some(0.35);
            p.stop_head = Some(0.85);
            p.write_config(&d.join(name)).unwrap();
        }
        let avg = average_packages(&[d.join("a"), d.join("b")], &d.join("avg")).unwrap();
        let cfg = ModelPackage::open(&d.join("avg")).unwrap();
        assert_eq!((cfg.stop_threshold, cfg.stop_head), (Some(0.35), None));
        assert_eq!(avg.stop_head, None);
    }

    #[test]
    fn refuses_other_settings_missing_tensors_and_shapes() {
        let d = tmp("refuse");
        package(&d.join("a"), "semantic", &[("w", vec![1.0, 2.0])]);
        package(&d.join("other"), "captions", &[("w", vec![1.0, 2.0])]);
        package(&d.join("fewer"), "semantic", &[("v", vec![1.0, 2.0])]);
        package(&d.join("wide"), "semantic", &[("w", vec![1.0, 2.0, 3.0])]);
        let run = |b: &str| {
            average_packages(&[d.join("a"), d.join(b)], &d.join("avg"))
                .unwrap_err()
                .to_string()
        };
        let e = run("other");
        assert!(
            e.contains("different models or settings") && e.contains("features"),
            "{e}"
        );
        let e = run("fewer");
        assert!(e.contains("tensor v") && e.contains("fewer"), "{e}");
        let e = run("wide");
        assert!(e.contains("tensor w is [3]"), "{e}");
        let e = average_packages(&[d.join("a")], &d.join("avg"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("at least two"), "{e}");
        assert!(!d.join("avg").exists(), "nothing is written on a refusal");
    }
}
