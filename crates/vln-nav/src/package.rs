//! A navigator package: the folder that training writes and every evaluation reads —
//! `config.json` (the GridMM config, the loop settings and the observation setting the model
//! was trained on) beside `model.safetensors` (and a model card). One type for both sides, so
//! a default or a field exists once.

use candle_core::Device;
use gridmm::{GridMM, GridMMConfig};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use vln_data::io::{self, FileError};

/// The package's configuration file.
pub const CONFIG_FILE: &str = "config.json";
/// The package's weights.
pub const WEIGHTS_FILE: &str = "model.safetensors";

#[derive(Debug, thiserror::Error)]
pub enum PackageError {
    #[error(transparent)]
    File(#[from] FileError),
    #[error("loading {path}: {source}")]
    Weights {
        path: PathBuf,
        source: gridmm::GridMMError,
    },
    #[error("{config}: ensemble member {name:?} is not a file name inside the package folder")]
    MemberName { config: PathBuf, name: String },
}

/// `config.json` of a navigator package.
///
/// Older packages carry GridMM fields that are no longer read (e.g. `dynamic_memory_*`, which
/// upstream parses but DART controls at run time); unknown fields are ignored, so they load.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelPackage {
    pub model: GridMMConfig,
    /// Decision steps before the episode is ended (upstream `--max_action_len`).
    #[serde(default = "default_max_action_len")]
    pub max_action_len: usize,
    /// Instruction tokens kept (upstream `--max_instr_len`).
    #[serde(default = "default_max_instr_len")]
    pub max_instr_len: usize,
    /// Observation setting the model was trained on (`semantic`, `synthetic:SEED`, `upstream:DIR`).
    #[serde(default)]
    pub features: Option<String>,
    /// The [STOP] row of the node position features the model was trained with; packages
    /// written before the field existed were trained with zeros.
    #[serde(default = "legacy_stop_pos")]
    pub stop_pos: crate::env::StopPosFeature,
    /// See [`crate::NavConfig::view_text_match`]; `model.image_feat_size` counts the appended
    /// columns.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub view_text_match: Vec<[usize; 2]>,
    /// See [`crate::NavConfig::view_room_match`]; `model.image_feat_size` counts the appended
    /// columns.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub view_room_match: Vec<[usize; 2]>,
    /// See [`crate::NavConfig::view_text_profile`]; `model.image_feat_size` counts the appended
    /// columns.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub view_text_profile: bool,
    /// See [`crate::NavConfig::stop_threshold`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_threshold: Option<f32>,
    /// See [`crate::NavConfig::stop_patience`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_patience: Option<usize>,
    /// See [`crate::NavConfig::distance_penalty`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance_penalty: Option<f32>,
    /// See [`crate::NavConfig::stop_head`]; the critic's weights are
    /// [`crate::stop_head::STOP_HEAD_FILE`] in the package folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_head: Option<f32>,
    /// Further weights files in the package folder, each a model of `model`'s config (another
    /// training seed): the navigator averages their fused scores with `model.safetensors`'
    /// ([`crate::Navigator::members`]). Empty: one model.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ensemble: Vec<String>,
}

fn legacy_stop_pos() -> crate::env::StopPosFeature {
    crate::env::StopPosFeature::Zeros
}

fn default_max_action_len() -> usize {
    15
}

fn default_max_instr_len() -> usize {
    200
}

impl ModelPackage {
    /// Reads `dir/config.json`.
    pub fn open(dir: &Path) -> Result<Self, PackageError> {
        Ok(io::read_json(&dir.join(CONFIG_FILE))?)
    }

    /// Writes `dir/config.json` (atomically).
    pub fn write_config(&self, dir: &Path) -> Result<(), PackageError> {
        let text = serde_json::to_string_pretty(self).expect("a package serialises");
        Ok(io::write_atomic(&dir.join(CONFIG_FILE), text.as_bytes())?)
    }

    /// The weights file of the package in `dir`.
    pub fn weights_path(dir: &Path) -> PathBuf {
        dir.join(WEIGHTS_FILE)
    }

    /// Loads the model from `dir/model.safetensors` with this config.
    pub fn load_model(&self, dir: &Path, device: &Device) -> Result<GridMM, PackageError> {
        let path = Self::weights_path(dir);
        GridMM::load(&self.model, &path, device)
            .map_err(|source| PackageError::Weights { path, source })
    }

    /// The weights files of the ensemble members of the package in `dir`, in order; each must
    /// be a plain file name (no folders), so a package folder holds all that it runs.
    pub fn member_paths(&self, dir: &Path) -> Result<Vec<PathBuf>, PackageError> {
        self.ensemble
            .iter()
            .map(|name| {
                let mut parts = Path::new(name).components();
                match (parts.next(), parts.next()) {
                    (Some(std::path::Component::Normal(_)), None) => Ok(dir.join(name)),
                    _ => Err(PackageError::MemberName {
                        config: dir.join(CONFIG_FILE),
                        name: name.clone(),
                    }),
                }
            })
            .collect()
    }

    /// Loads the ensemble members of the package in `dir` (none for a one-model package).
    pub fn load_members(&self, dir: &Path, device: &Device) -> Result<Vec<GridMM>, PackageError> {
        self.member_paths(dir)?
            .into_iter()
            .map(|path| {
                GridMM::load(&self.model, &path, device)
                    .map_err(|source| PackageError::Weights { path, source })
            })
            .collect()
    }

    /// The STOP critic of the package in `dir`, when its decoding rule is set.
    pub fn load_stop_head(
        &self,
        dir: &Path,
    ) -> Result<Option<crate::StopHead>, crate::stop_head::StopHeadError> {
        self.stop_head
            .map(|_| crate::StopHead::load(&dir.join(crate::stop_head::STOP_HEAD_FILE)))
            .transpose()
    }

    /// The loop settings of this package with the given DART controls.
    pub fn nav_config(&self, dart: dart::DartConfig) -> crate::NavConfig {
        crate::NavConfig {
            max_action_len: self.max_action_len,
            max_instr_len: self.max_instr_len,
            dart,
            stop_pos: self.stop_pos,
            view_text_match: self.view_text_match.clone(),
            view_room_match: self.view_room_match.clone(),
            view_text_profile: self.view_text_profile,
            stop_threshold: self.stop_threshold,
            stop_patience: self.stop_patience,
            distance_penalty: self.distance_penalty,
            stop_head: self.stop_head,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_what_it_reads_and_old_fields_are_ignored() {
        let dir = std::env::temp_dir().join(format!("vln-nav-package-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = ModelPackage {
            model: GridMMConfig::tiny(),
            max_action_len: 9,
            max_instr_len: 40,
            features: Some("semantic".into()),
            stop_pos: crate::env::StopPosFeature::Upstream,
            view_text_match: Vec::new(),
            view_room_match: vec![[3, 7]],
            view_text_profile: true,
            stop_threshold: Some(0.4),
            stop_patience: Some(3),
            distance_penalty: Some(0.02),
            stop_head: Some(0.6),
            ensemble: vec!["member-1.safetensors".into()],
        };
        p.write_config(&dir).unwrap();
        let back = ModelPackage::open(&dir).unwrap();
        assert_eq!(
            serde_json::to_value(&back).unwrap(),
            serde_json::to_value(&p).unwrap()
        );
        // A package written before the dead `dynamic_memory_*` fields were dropped.
        let mut old = serde_json::to_value(&p).unwrap();
        old["model"]["dynamic_memory_enabled"] = false.into();
        old["model"]["dynamic_memory_mode"] = "off".into();
        old["model"]["dynamic_memory_decay_lambda"] = 0.12.into();
        std::fs::write(dir.join(CONFIG_FILE), serde_json::to_vec(&old).unwrap()).unwrap();
        let back = ModelPackage::open(&dir).unwrap();
        assert_eq!(
            serde_json::to_value(&back).unwrap(),
            serde_json::to_value(&p).unwrap()
        );
        // Defaults of a minimal config.
        std::fs::write(
            dir.join(CONFIG_FILE),
            serde_json::to_vec(
                &serde_json::json!({"model": serde_json::to_value(&p.model).unwrap()}),
            )
            .unwrap(),
        )
        .unwrap();
        let min = ModelPackage::open(&dir).unwrap();
        assert_eq!(
            (
                min.max_action_len,
                min.max_instr_len,
                min.features,
                min.stop_pos,
                min.stop_threshold,
                min.stop_patience,
                min.distance_penalty
            ),
            (
                15,
                200,
                None,
                crate::env::StopPosFeature::Zeros,
                None,
                None,
                None
            )
        );
        // Malformed config names the file.
        std::fs::write(dir.join(CONFIG_FILE), b"{\"model\": ").unwrap();
        let e = ModelPackage::open(&dir).unwrap_err().to_string();
        assert!(
            e.contains("config.json") && e.contains("malformed JSON"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn ensemble_members_stay_inside_the_package_folder() {
        let dir = Path::new("pkg");
        let mut p: ModelPackage = serde_json::from_value(
            serde_json::json!({"model": serde_json::to_value(GridMMConfig::tiny()).unwrap()}),
        )
        .unwrap();
        assert!(p.member_paths(dir).unwrap().is_empty());
        p.ensemble = vec!["seed-5.safetensors".into()];
        assert_eq!(
            p.member_paths(dir).unwrap(),
            vec![dir.join("seed-5.safetensors")]
        );
        for bad in [
            "../seed-5.safetensors",
            "sub/seed-5.safetensors",
            "/tmp/x",
            "",
        ] {
            p.ensemble = vec!["ok.safetensors".into(), bad.into()];
            let e = p.member_paths(dir).unwrap_err().to_string();
            assert!(
                e.contains("config.json") && e.contains(&format!("{bad:?}")),
                "{e}"
            );
        }
        // A missing member file is an error naming it.
        p.ensemble = vec!["absent.safetensors".into()];
        let e = p
            .load_members(&std::env::temp_dir(), &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(e.contains("absent.safetensors"), "{e}");
    }
}
