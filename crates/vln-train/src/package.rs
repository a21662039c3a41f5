//! The checkpoint on disk: a model package (`config.json`, `model.safetensors`) plus the
//! optimizer and `train_state.json` that resume needs, and the kept per-epoch copies.

use crate::error::io_err;
use crate::{Result, TrainError, Trainer};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use vln_data::io::{read_json, sha256_file, write_atomic, write_atomic_with};
use vln_nav::ModelPackage;

/// The resume files beside the package.
const OPTIMIZER_FILE: &str = "optimizer.safetensors";
const STATE_FILE: &str = "train_state.json";

impl Trainer {
    /// Writes the model package (`config.json` with this trainer's model config and the loop
    /// settings of `package`, `model.safetensors`), `optimizer.safetensors` (and the goal head)
    /// and `train_state.json` into `dir` as one unit.
    ///
    /// Why two phases: each file is written through a temporary file, but a run killed between
    /// two of them would leave (say) epoch-19 weights beside epoch-18 moments and state, which a
    /// resume would load without a word and train on to another result. So the weight files are
    /// first staged as `<file>.next`, then `train_state.json` (with each staged file's SHA-256)
    /// is renamed into place — the commit point — and only then are the staged files renamed
    /// over the old ones. [`Self::load`] completes a save killed after its commit point and
    /// refuses files that match no committed state.
    pub fn save(&self, dir: &Path, package: &ModelPackage, state: &TrainState) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        ModelPackage {
            model: self.cfg.clone(),
            ..package.clone()
        }
        .write_config(dir)?;
        let mut files = BTreeMap::new();
        let mut stage = |name: &str, write: &dyn Fn(&Path) -> Result<()>| -> Result<()> {
            let next = staged(dir, name);
            write_atomic_with(&next, write)?;
            files.insert(name.to_string(), sha256_file(&next)?);
            Ok(())
        };
        stage(vln_nav::package::WEIGHTS_FILE, &|tmp| {
            self.varmap.save(tmp).map_err(TrainError::from)
        })?;
        if let Some(head) = &self.goal {
            stage(crate::goal_head::FILE, &|tmp| {
                head.varmap.save(tmp).map_err(TrainError::from)
            })?;
        }
        stage(OPTIMIZER_FILE, &|tmp| {
            self.opt.save(tmp).map_err(TrainError::from)
        })?;
        let on_disk = StateOnDisk {
            state: state.clone(),
            files,
        };
        write_atomic(
            &dir.join(STATE_FILE),
            serde_json::to_string_pretty(&on_disk)
                .expect("json")
                .as_bytes(),
        )?;
        // Past the commit point: the staged files are the committed ones (just hashed), so
        // they are renamed in without a second read; `load` checks them.
        for name in on_disk.files.keys() {
            let path = dir.join(name);
            std::fs::rename(staged(dir, name), &path).map_err(|e| io_err(&path, e))?;
        }
        Ok(())
    }

    /// Replaces the weights (in place, so the optimizer keeps its variables) with `path`'s.
    pub fn load_weights(&mut self, path: &Path) -> Result<()> {
        Ok(self.varmap.load(path)?)
    }

    /// Sets every variable from `weights` (by name; each must be there, with its shape).
    pub fn set_weights(
        &mut self,
        weights: &std::collections::HashMap<String, candle_core::Tensor>,
    ) -> Result<()> {
        for (name, _) in self.opt.vars() {
            let t = weights.get(name).ok_or_else(|| {
                crate::TrainError::Other(format!("no tensor {name} in the weights"))
            })?;
            self.varmap.set_one(name, t)?;
        }
        Ok(())
    }

    /// Restores weights, optimizer moments and returns the state saved by [`Self::save`].
    /// A checkpoint whose files are not the ones its state committed is an error naming the
    /// file; one from before the state recorded digests loads unchecked.
    pub fn load(&mut self, dir: &Path) -> Result<TrainState> {
        let on_disk: StateOnDisk = read_json(&dir.join(STATE_FILE))?;
        settle(dir, &on_disk)?;
        let state = on_disk.state;
        self.load_weights(&ModelPackage::weights_path(dir))?;
        if let Some(head) = &mut self.goal {
            let p = dir.join(crate::goal_head::FILE);
            head.varmap
                .load(&p)
                .map_err(|e| io_err(&p, format!("loading the goal head: {e}")))?;
        }
        self.opt.load(&dir.join(OPTIMIZER_FILE))?;
        self.opt.step_t = state.optimizer_steps;
        Ok(state)
    }
}

/// Whether `dir` holds a checkpoint that [`Trainer::load`] can resume from.
pub(crate) fn has_checkpoint(dir: &Path) -> bool {
    dir.join(STATE_FILE).is_file()
}

/// Copies the checkpoint's `config.json` and `model.safetensors` into `dir/epoch-NN/`: a model
/// package that `eval --model` loads like a shipped one.
pub(crate) fn keep_epoch(dir: &Path, epoch: usize) -> Result<()> {
    let kept = dir.join(format!("epoch-{epoch:02}"));
    std::fs::create_dir_all(&kept).map_err(|e| io_err(&kept, e))?;
    for f in [
        vln_nav::package::CONFIG_FILE,
        vln_nav::package::WEIGHTS_FILE,
    ] {
        let (from, to) = (dir.join(f), kept.join(f));
        std::fs::copy(&from, &to)
            .map_err(|e| io_err(&to, format!("copying {}: {e}", from.display())))?;
    }
    Ok(())
}

/// The top-level fields in which two `config.json` values differ, each as
/// `field (<a_label> value, <b_label> value)`; empty when they are equal.
pub(crate) fn differing_fields(
    a: &serde_json::Value,
    b: &serde_json::Value,
    a_label: &dyn std::fmt::Display,
    b_label: &dyn std::fmt::Display,
) -> Vec<String> {
    let (Some(a_obj), Some(b_obj)) = (a.as_object(), b.as_object()) else {
        return match a == b {
            true => Vec::new(),
            false => vec![format!("({a_label} {a}, {b_label} {b})")],
        };
    };
    let mut keys: Vec<&String> = a_obj.keys().chain(b_obj.keys()).collect();
    keys.sort();
    keys.dedup();
    let null = serde_json::Value::Null;
    keys.into_iter()
        .filter_map(|k| {
            let (x, y) = (
                a.get(k.as_str()).unwrap_or(&null),
                b.get(k.as_str()).unwrap_or(&null),
            );
            (x != y).then(|| format!("{k} ({a_label} {x}, {b_label} {y})"))
        })
        .collect()
}

/// `train_state.json`: where a run stands after a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainState {
    /// Epochs completed.
    pub epoch: usize,
    pub seed: u64,
    pub optimizer_steps: usize,
    /// Training-stream position (episodes consumed).
    pub stream_pos: u64,
    pub train_secs: f64,
    pub options: serde_json::Value,
}

/// `train_state.json` as written: the state and the SHA-256 of each file it commits.
#[derive(Serialize, Deserialize)]
struct StateOnDisk {
    #[serde(flatten)]
    state: TrainState,
    /// Empty in checkpoints written before the two-phase save.
    #[serde(default)]
    files: BTreeMap<String, String>,
}

/// Where [`Trainer::save`] stages `name` before its commit point.
fn staged(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.next"))
}

/// Brings `dir` to the state `on_disk` committed: a staged file with the committed digest is
/// renamed into place (a save killed after its commit point), one with another digest is
/// removed (a save killed before it); then every committed file must have its digest.
fn settle(dir: &Path, on_disk: &StateOnDisk) -> Result<()> {
    for (name, digest) in &on_disk.files {
        let (path, next) = (dir.join(name), staged(dir, name));
        if next.is_file() {
            match sha256_file(&next)? == *digest {
                true => std::fs::rename(&next, &path).map_err(|e| io_err(&path, e))?,
                false => std::fs::remove_file(&next).map_err(|e| io_err(&next, e))?,
            }
        }
        if sha256_file(&path)? != *digest {
            return Err(io_err(
                &path,
                format!(
                    "not the file {STATE_FILE} (epoch {}) was saved with: the checkpoint \
                     holds files of different saves, so resuming it would not continue the \
                     run; the weights of each kept epoch (`--keep-checkpoints`) are in {}/epoch-NN \
                     (`train --init` starts from one with a fresh optimizer)",
                    on_disk.state.epoch,
                    dir.display()
                ),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn keep_epoch_copies_the_package_and_names_a_missing_file() {
        let dir = std::env::temp_dir().join(format!("vln-train-keep-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("config.json"), b"{\"a\":1}").unwrap();
        std::fs::write(dir.join("model.safetensors"), b"weights-3").unwrap();
        super::keep_epoch(&dir, 3).unwrap();
        let kept = dir.join("epoch-03");
        assert_eq!(
            std::fs::read(kept.join("model.safetensors")).unwrap(),
            b"weights-3"
        );
        assert_eq!(
            std::fs::read(kept.join("config.json")).unwrap(),
            b"{\"a\":1}"
        );
        // The next epoch's checkpoint overwrites the top level, not the kept copy.
        std::fs::write(dir.join("model.safetensors"), b"weights-4").unwrap();
        super::keep_epoch(&dir, 4).unwrap();
        assert_eq!(
            std::fs::read(kept.join("model.safetensors")).unwrap(),
            b"weights-3"
        );
        std::fs::remove_file(dir.join("model.safetensors")).unwrap();
        let err = super::keep_epoch(&dir, 5).unwrap_err().to_string();
        assert!(err.contains("epoch-05"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
