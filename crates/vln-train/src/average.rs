//! Packages of one model combined into one: checkpoint weight averaging (SWA, Izmailov et al.
//! 2018), the element-wise mean of their weights ([`average_packages`]; averaging the epochs of
//! a run's low-learning-rate tail gives one model, as cheap to run as any checkpoint, that
//! generalises better than each of them — docs/results.md has the measured case), and an
//! ensemble ([`ensemble_packages`]; every model runs and the decisions read their mean score).

use crate::error::io_err;
use crate::package::differing_fields;
use crate::{Result, TrainError};
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use vln_data::io::write_atomic_with;
use vln_nav::ModelPackage;

/// Writes into `out` the package whose weights are the mean of the weights of the packages
/// `dirs` (summed in the order given, then divided by their count). Every package must be of
/// one model (model config, observation setting and instruction length; a difference is
/// refused naming its fields) with the same tensors and shapes. The loop and decoding settings
/// are the first package's, as for an ensemble: a soup of a fine-tune with the package it
/// started from is the common case where they differ, and the differences are logged. Returns
/// the written package.
pub fn average_packages(dirs: &[PathBuf], out: &Path) -> Result<ModelPackage> {
    let (first, rest) = at_least_two(dirs, "averaging")?;
    let package = ModelPackage::open(first)?;
    for dir in rest {
        let other = ModelPackage::open(dir)?;
        refuse_other_models(first, &package, dir, &other)?;
        // The critic and the ensemble members are dropped below whatever they were.
        let differ = setting_differences(first, &package, dir, &other, &|k| {
            !["stop_head", "ensemble"].contains(&k)
        });
        if !differ.is_empty() {
            tracing::info!(
                "loop and decoding settings of {} kept (the average's are the first package's): {}",
                first.display(),
                differ.join(", ")
            );
        }
    }
    let mut sum = load_weights(first)?;
    for dir in rest {
        let mut other = load_weights(dir)?;
        refuse_other_tensors(first, &sum, dir, &other)?;
        for (name, acc) in sum.iter_mut() {
            let t = other.remove(name).expect("checked: the same tensors");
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

/// `dirs` split into the first and the rest, which must not be empty (`what` needs two).
fn at_least_two<'d>(dirs: &'d [PathBuf], what: &str) -> Result<(&'d PathBuf, &'d [PathBuf])> {
    match dirs {
        [] => Err(TrainError::Other(format!(
            "no packages given: {what} needs at least two"
        ))),
        [one] => Err(TrainError::Other(format!(
            "one package ({}) given: {what} needs at least two",
            one.display()
        ))),
        [first, rest @ ..] => Ok((first, rest)),
    }
}

/// Refuses the weights `got` of the package in `dir` unless they have the tensors of `want`
/// (of `first`), with the same shapes; the error names the file and the tensor.
fn refuse_other_tensors(
    first: &Path,
    want: &HashMap<String, Tensor>,
    dir: &Path,
    got: &HashMap<String, Tensor>,
) -> Result<()> {
    let path = ModelPackage::weights_path(dir);
    if let Some(name) = got.keys().find(|k| !want.contains_key(*k)) {
        return Err(io_err(
            &path,
            format!("tensor {name} is not in {}", first.display()),
        ));
    }
    for (name, t) in want {
        let Some(u) = got.get(name) else {
            return Err(io_err(
                &path,
                format!("tensor {name} of {} is missing", first.display()),
            ));
        };
        if u.dims() != t.dims() {
            return Err(io_err(
                &path,
                format!(
                    "tensor {name} is {:?}, in {} {:?}",
                    u.dims(),
                    first.display(),
                    t.dims()
                ),
            ));
        }
    }
    Ok(())
}

/// Refuses `got` (the package in `dir`) unless it is a package of the model of `want` (in
/// `first`): the same model config, observation setting and instruction length. Loop and
/// decoding settings may differ: an ensemble's and an average's are the first package's. The
/// error names every field that differs.
fn refuse_other_models(
    first: &Path,
    want: &ModelPackage,
    dir: &Path,
    got: &ModelPackage,
) -> Result<()> {
    let differ = setting_differences(first, want, dir, got, &|k| MODEL_FIELDS.contains(&k));
    if differ.is_empty() {
        return Ok(());
    }
    Err(TrainError::Other(format!(
        "{} and {} are packages of different models or settings: {}",
        first.display(),
        dir.display(),
        differ.join(", ")
    )))
}

/// The config.json fields that make the model (the rest are loop and decoding settings).
const MODEL_FIELDS: [&str; 7] = [
    "model",
    "features",
    "stop_pos",
    "view_text_match",
    "view_room_match",
    "view_text_profile",
    "max_instr_len",
];

/// The config.json fields among those `keep` accepts in which `got` (in `dir`) differs from
/// `want` (in `first`), each with both values: the model's own fields, then the package's others.
fn setting_differences(
    first: &Path,
    want: &ModelPackage,
    dir: &Path,
    got: &ModelPackage,
    keep: &dyn Fn(&str) -> bool,
) -> Vec<String> {
    let json = |p: &ModelPackage| {
        let mut v = serde_json::to_value(p).expect("json");
        v.as_object_mut().expect("an object").retain(|k, _| keep(k));
        v
    };
    let (want, got) = (json(want), json(got));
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
    differ
}

/// Writes into `out` an ensemble package of the packages `dirs`: the first one's config.json
/// and weights, and each other's weights as `member-K.safetensors` (K = 1, 2, …), listed in
/// `ensemble` (the navigator averages the models' fused scores, `vln_nav::Navigator::members`).
/// Every package must be of one model (model config, observation setting and instruction
/// length; the loop and decoding settings are the first's) with the same tensors and shapes, and none an ensemble itself. A
/// STOP critic, fitted to one model, is dropped. Returns the written package.
pub fn ensemble_packages(dirs: &[PathBuf], out: &Path) -> Result<ModelPackage> {
    let (first, rest) = at_least_two(dirs, "an ensemble")?;
    let package = ModelPackage::open(first)?;
    let same_dir = |d: &Path| {
        let canon = |p: &Path| std::fs::canonicalize(p).ok();
        canon(d).is_some() && canon(d) == canon(out)
    };
    let base = load_weights(first)?;
    let check = |dir: &Path, p: &ModelPackage| {
        if !p.ensemble.is_empty() {
            return Err(TrainError::Other(format!(
                "{} is an ensemble already: give its models' packages instead",
                dir.display()
            )));
        }
        if same_dir(dir) {
            return Err(TrainError::Other(format!(
                "the output folder {} is one of the packages: write the ensemble elsewhere",
                out.display()
            )));
        }
        Ok(())
    };
    check(first, &package)?;
    for dir in rest {
        let p = ModelPackage::open(dir)?;
        check(dir, &p)?;
        refuse_other_models(first, &package, dir, &p)?;
        refuse_other_tensors(first, &base, dir, &load_weights(dir)?)?;
    }
    std::fs::create_dir_all(out).map_err(|e| io_err(out, e))?;
    let mut members = Vec::with_capacity(rest.len());
    for (k, dir) in dirs.iter().enumerate() {
        let to = match k {
            0 => ModelPackage::weights_path(out),
            _ => {
                let name = format!("member-{k}.safetensors");
                members.push(name.clone());
                out.join(name)
            }
        };
        let from = ModelPackage::weights_path(dir);
        write_atomic_with(&to, |tmp| {
            std::fs::copy(&from, tmp)
                .map(|_| ())
                .map_err(|e| io_err(&from, e))
        })?;
    }
    let package = ModelPackage {
        stop_head: None,
        ensemble: members,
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

    /// A soup of a fine-tune with its starting package: their decoding settings differ, and
    /// the average takes the first package's instead of refusing.
    #[test]
    fn the_average_takes_the_first_packages_decoding_settings() {
        let d = tmp("decoding");
        for (name, w, tau, limit) in [("a", 1.0, Some(0.35), 13), ("b", 3.0, None, 15)] {
            package(&d.join(name), "semantic", &[("w", vec![w])]);
            let mut p = ModelPackage::open(&d.join(name)).unwrap();
            p.stop_threshold = tau;
            p.max_action_len = limit;
            p.write_config(&d.join(name)).unwrap();
        }
        average_packages(&[d.join("a"), d.join("b")], &d.join("ab")).unwrap();
        let cfg = ModelPackage::open(&d.join("ab")).unwrap();
        assert_eq!((cfg.stop_threshold, cfg.max_action_len), (Some(0.35), 13));
        average_packages(&[d.join("b"), d.join("a")], &d.join("ba")).unwrap();
        let cfg = ModelPackage::open(&d.join("ba")).unwrap();
        assert_eq!((cfg.stop_threshold, cfg.max_action_len), (None, 15));
        let w = load_weights(&d.join("ba")).unwrap();
        assert_eq!(w["w"].to_vec1::<f32>().unwrap(), vec![2.0]);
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

    /// The ensemble holds the first package's weights and config (its decoding), the others'
    /// weights as listed members byte for byte, and no critic; other models are refused.
    #[test]
    fn an_ensemble_lists_the_other_weights_as_members() {
        let d = tmp("ensemble");
        for (name, w) in [("a", 1.0), ("b", 3.0), ("c", 5.0)] {
            package(&d.join(name), "semantic", &[("w", vec![w, w])]);
        }
        let mut p = ModelPackage::open(&d.join("a")).unwrap();
        (p.stop_threshold, p.stop_head) = (Some(0.35), Some(0.85));
        p.write_config(&d.join("a")).unwrap();
        let mut p = ModelPackage::open(&d.join("b")).unwrap();
        p.stop_threshold = Some(0.5);
        p.write_config(&d.join("b")).unwrap();
        let dirs = [d.join("a"), d.join("b"), d.join("c")];
        let out = d.join("ens");
        let ens = ensemble_packages(&dirs, &out).unwrap();
        let cfg = ModelPackage::open(&out).unwrap();
        assert_eq!(
            cfg.ensemble,
            vec!["member-1.safetensors", "member-2.safetensors"]
        );
        assert_eq!((cfg.stop_threshold, cfg.stop_head), (Some(0.35), None));
        assert_eq!(ens.ensemble, cfg.ensemble);
        let read = |p: PathBuf| std::fs::read(p).unwrap();
        assert_eq!(
            read(ModelPackage::weights_path(&out)),
            read(ModelPackage::weights_path(&dirs[0]))
        );
        for (k, dir) in dirs[1..].iter().enumerate() {
            assert_eq!(
                read(cfg.member_paths(&out).unwrap()[k].clone()),
                read(ModelPackage::weights_path(dir))
            );
        }
        // Refused: another setting, other tensors, an ensemble as input, the output among the
        // inputs, one package.
        package(&d.join("other"), "captions", &[("w", vec![1.0, 2.0])]);
        package(&d.join("wide"), "semantic", &[("w", vec![1.0, 2.0, 3.0])]);
        let run =
            |dirs: &[PathBuf], out: &Path| ensemble_packages(dirs, out).unwrap_err().to_string();
        let e = run(&[d.join("a"), d.join("other")], &d.join("x"));
        assert!(
            e.contains("different models or settings") && e.contains("features"),
            "{e}"
        );
        let e = run(&[d.join("a"), d.join("wide")], &d.join("x"));
        assert!(e.contains("tensor w is [3]"), "{e}");
        let e = run(&[d.join("a"), out.clone()], &d.join("x"));
        assert!(e.contains("an ensemble already"), "{e}");
        let e = run(&[d.join("a"), d.join("b")], &d.join("b"));
        assert!(e.contains("is one of the packages"), "{e}");
        let e = run(&[d.join("a")], &d.join("x"));
        assert!(e.contains("at least two"), "{e}");
        assert!(!d.join("x").exists(), "nothing is written on a refusal");
    }
}
