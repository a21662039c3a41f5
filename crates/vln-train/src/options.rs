//! What a run is told: [`TrainOptions`] and the shipped model config.

use crate::LrSchedule;
use gridmm::GridMMConfig;
use serde::Serialize;
use std::path::PathBuf;
use vln_data::Task;

/// The observation setting a run trains on, with the caches it reads (both must exist).
#[derive(Debug, Clone, Serialize, PartialEq)]
#[serde(tag = "setting", rename_all = "lowercase")]
pub enum Features {
    /// `vln_semantic::SemanticFeatures` over this cache.
    Semantic { cache: PathBuf },
    /// `vln_semantic::CaptionFeatures` over these two caches, with `parts` of the setting.
    Captions {
        semantic: PathBuf,
        captions: PathBuf,
        parts: vln_semantic::CaptionParts,
    },
}

impl Features {
    /// The setting's name as a navigator package records it (`features` in config.json).
    pub fn name(&self) -> &'static str {
        match self {
            Features::Semantic { .. } => "semantic",
            Features::Captions { parts, .. } => parts.name(),
        }
    }

    /// The setting's view column groups (see [`vln_semantic::VIEW_GROUPS`]).
    pub fn view_groups(&self) -> Vec<usize> {
        match self {
            Features::Semantic { .. } => vln_semantic::VIEW_GROUPS.to_vec(),
            Features::Captions { .. } => vln_semantic::CAPTION_VIEW_GROUPS.to_vec(),
        }
    }

    /// The view columns matched against the instruction with `view_text_match` (none when off).
    pub fn text_match_ranges(&self, on: bool) -> Vec<[usize; 2]> {
        match self {
            Features::Captions { .. } if on => vln_semantic::CAPTION_SENTENCE_COLS.to_vec(),
            _ => Vec::new(),
        }
    }

    /// Widens `cfg`'s view input by the instruction-match columns of this setting (one more
    /// column group when the model embeds groups apart). The semantic setting has no sentence
    /// of a view to match, so it refuses.
    pub fn add_text_match(&self, cfg: &mut GridMMConfig) -> crate::Result<()> {
        let extra = self.text_match_ranges(true).len() * vln_nav::text_match::MATCH_COLS;
        self.widen(
            cfg,
            extra,
            "--view-text-match needs a caption setting (views with captions)",
        )
    }

    /// The view columns (room one-hots) matched against the rooms the instruction names with
    /// `view_room_match` (none when off).
    pub fn room_match_ranges(&self, on: bool) -> Vec<[usize; 2]> {
        match self {
            Features::Captions { parts, .. } if on && parts.rooms => {
                vln_semantic::CAPTION_ROOM_COLS.to_vec()
            }
            _ => Vec::new(),
        }
    }

    /// Widens `cfg`'s view input by the room-match columns of this setting (appended after any
    /// text-match columns; one more column group when the model embeds groups apart). Settings
    /// without room labels refuse.
    pub fn add_room_match(&self, cfg: &mut GridMMConfig) -> crate::Result<()> {
        let extra = self.room_match_ranges(true).len() * vln_nav::room_match::ROOM_MATCH_COLS;
        self.widen(
            cfg,
            extra,
            "--view-room-match needs a caption setting with room labels",
        )
    }

    /// Widens `cfg`'s view input by the instruction-profile columns of this setting (appended
    /// after any room-match columns; see [`vln_nav::text_match::profile_columns`]). Only with
    /// the text-match columns, whose ranges it profiles.
    pub fn add_text_profile(&self, cfg: &mut GridMMConfig) -> crate::Result<()> {
        let extra = self.text_match_ranges(true).len() * vln_nav::text_match::PROFILE_COLS;
        self.widen(
            cfg,
            extra,
            "--view-text-profile needs a caption setting (views with captions)",
        )
    }

    /// `extra` appended view columns in `cfg` (one more group when it embeds groups apart);
    /// none means this setting has nothing to match (`needs` says what it lacks).
    fn widen(&self, cfg: &mut GridMMConfig, extra: usize, needs: &str) -> crate::Result<()> {
        if extra == 0 {
            return Err(crate::TrainError::Other(format!(
                "{needs}; {} has none",
                self.name()
            )));
        }
        cfg.image_feat_size += extra;
        if !cfg.image_feat_groups.is_empty() {
            cfg.image_feat_groups.push(extra);
        }
        Ok(())
    }

    /// View and grid-slot feature widths.
    pub fn dims(&self) -> (usize, usize) {
        match self {
            Features::Semantic { .. } => (vln_semantic::VIEW_DIM, vln_semantic::GRID_DIM),
            Features::Captions { .. } => (
                vln_semantic::CAPTION_VIEW_DIM,
                vln_semantic::CAPTION_GRID_DIM,
            ),
        }
    }

    pub(crate) fn open(&self) -> crate::Result<Box<dyn vln_observe::ObservationSource>> {
        Ok(match self {
            Features::Semantic { cache } => Box::new(vln_semantic::SemanticFeatures::open(cache)?),
            Features::Captions {
                semantic,
                captions,
                parts,
            } => Box::new(
                vln_semantic::CaptionFeatures::open(semantic, captions)?.with_parts(*parts),
            ),
        })
    }
}

/// The small config: MiniLM text features (384), hidden 128, 1 text / 1 panorama / 2 cross
/// layers, view and slot widths of the observation setting (semantic: views 776, slots 386).
pub fn small_config(task: Task, features: &Features) -> GridMMConfig {
    let (view_dim, grid_dim) = features.dims();
    GridMMConfig {
        hidden_size: 128,
        num_attention_heads: 4,
        intermediate_size: 512,
        vocab_size: 1,
        max_position_embeddings: 128,
        grid_feat_size: grid_dim,
        max_action_steps: 20,
        image_feat_size: view_dim,
        obj_feat_size: if task == Task::Reverie {
            vln_semantic::OBJ_DIM
        } else {
            0
        },
        // Object names are MiniLM embeddings, as is the instruction: let the head use the match.
        og_text_match: task == Task::Reverie,
        num_l_layers: 1,
        text_feature_size: vln_text::MINILM_DIM,
        num_pano_layers: 1,
        num_x_layers: 2,
        // REVERIE's object tokens include all-zero rows; with BERT's 1e-12 their LayerNorm
        // gradients reach ~1e5 at init. (The shipped R2R model keeps 1e-12, as trained.)
        layer_norm_eps: if task == Task::Reverie { 1e-5 } else { 1e-12 },
        ..GridMMConfig::full()
    }
}

fn ser_task<S: serde::Serializer>(t: &Task, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(t.name())
}

/// Options of [`crate::train`].
#[derive(Debug, Clone, Serialize)]
pub struct TrainOptions {
    #[serde(serialize_with = "ser_task")]
    pub task: Task,
    /// Epochs to reach (counting those of a resumed run).
    pub epochs: usize,
    /// Episodes per epoch; `None` = the whole training split (shorter "epochs" give more
    /// frequent checkpoints and validation; the data stream stays one shuffled pass after another).
    pub epoch_size: Option<usize>,
    pub lr: f64,
    /// Learning-rate schedule over the optimizer steps of the whole run.
    pub lr_schedule: LrSchedule,
    pub weight_decay: f64,
    pub seed: u64,
    /// Share of teacher-forced episodes (the rest are sampled rollouts, expert-supervised).
    pub teacher_ratio: f64,
    pub batch_size: usize,
    /// Fixed subset of `val_split` for the per-epoch validation (evenly spaced episodes); 0 = none.
    pub val_episodes: usize,
    /// Split the per-epoch validation reads (`val_seen` keeps val unseen for reporting only;
    /// the shipped semantic models were monitored on `val_unseen`).
    pub val_split: String,
    pub out_dir: PathBuf,
    pub resume: bool,
    /// The observation setting and its caches.
    pub features: Features,
    /// Text-encoder folder (default: the located MiniLM-L6).
    pub text_encoder: Option<PathBuf>,
    /// Disk cache of the instruction features (f16); written after first encoding.
    pub text_cache: Option<PathBuf>,
    /// Only the first N training episodes (quick runs).
    pub limit: Option<usize>,
    pub max_action_len: usize,
    pub max_instr_len: usize,
    pub threads: usize,
    pub grounding_weight: f64,
    /// See [`crate::Hyper::stop_weight`].
    pub stop_weight: f64,
    /// See [`crate::Hyper::goal_weight`]. Left out of the recorded options when 0, so runs
    /// from before the flag still resume.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub goal_weight: f64,
    /// See [`crate::Hyper::near_goal_stop`]. Left out of the recorded options when 0, so runs
    /// from before the flag still resume.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub near_goal_stop: f64,
    /// See [`crate::Hyper::path_cost_weight`]. Left out of the recorded options when 0, so
    /// runs from before the flag still resume.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub path_cost_weight: f64,
    /// See [`crate::Hyper::scst_weight`]. Left out of the recorded options when 0, so runs
    /// from before the flag still resume.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub scst_weight: f64,
    pub clip_norm: f64,
    /// EnvDrop-style feature dropout: per episode, this share of view and grid-slot feature
    /// columns is zeroed (0 = off).
    pub feature_dropout: f64,
    /// Upstream-style dropout on the model's hidden states while training (0 = off; see
    /// `gridmm::with_dropout`). Left out of the recorded options when 0, so runs from before
    /// the flag still resume.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub dropout: f64,
    /// Hold these many training scans out of training and validate on their episodes instead
    /// of `val_split` (0 = off): a generalisation check that never reads val unseen.
    pub holdout_scans: usize,
    /// Append instruction-match columns to the caption setting's views (see
    /// [`vln_nav::text_match`]); the model config must count them ([`Features::add_text_match`]).
    /// Left out of the recorded options when off, so runs from before the flag still resume.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub view_text_match: bool,
    /// Append room-match columns to the caption setting's views (see [`vln_nav::room_match`]);
    /// the model config must count them ([`Features::add_room_match`]). Left out of the
    /// recorded options when off.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub view_room_match: bool,
    /// Append instruction-profile columns after those (see
    /// [`vln_nav::text_match::profile_columns`]; needs `view_text_match`); the model config must
    /// count them ([`Features::add_text_profile`]). Left out of the recorded options when off.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub view_text_profile: bool,
    /// Model config (default: [`small_config`]).
    pub model: Option<GridMMConfig>,
    /// Encode all training instructions before the first epoch (else on first use, cached the
    /// same way; training starts at once and the encoder cost is spread over the first pass).
    pub precompute_text: bool,
    pub progress_bar: bool,
    /// Log a progress line every N batches.
    pub log_every: usize,
    /// Also keep each epoch's weights in `epoch-NN/` (config.json + model.safetensors), so the
    /// best epoch on the validation subset is not lost when the next one overwrites the checkpoint.
    pub keep_checkpoints: bool,
    /// Start from this model package's weights (fresh optimizer and schedule) instead of the
    /// seed's initialisation; ignored when a checkpoint is resumed. Left out of the recorded
    /// options when unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<PathBuf>,
    /// Episodes of another task's train split (same training scans, so nothing of a val split)
    /// mixed into the stream as episodes of this task: instruction and reference path, success
    /// and the expert at the path's end, no target object. A seeded subset sized so they make
    /// up `share` of the stream. Left out of the recorded options when unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extra_train: Option<ExtraTrain>,
    /// Share of the stream (in [0, 1), R2R only) made of template episodes: paths sampled in
    /// the training scans with instructions written from their turns, room labels and goal
    /// view (see `templates`). A function of the seed. Left out of the recorded options when 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub template_share: f64,
}

/// Another task's training episodes mixed into a run's stream ([`TrainOptions::extra_train`]).
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct ExtraTrain {
    #[serde(serialize_with = "ser_task")]
    pub task: Task,
    /// Share of the training stream they make up, in (0, 1).
    pub share: f64,
}

impl ExtraTrain {
    /// The share must lie in (0, 1); checked here for callers that build the struct directly.
    pub(crate) fn check(&self) -> std::result::Result<(), String> {
        if self.share > 0.0 && self.share < 1.0 {
            Ok(())
        } else {
            Err(format!(
                "--extra-train {}:{}: the share must lie in (0, 1)",
                self.task.name(),
                self.share
            ))
        }
    }
}

/// `TASK:SHARE`, e.g. `reverie:0.25` (the `train --extra-train` syntax).
impl std::str::FromStr for ExtraTrain {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (task, share) = s
            .split_once(':')
            .ok_or_else(|| format!("{s:?}: expected TASK:SHARE, e.g. reverie:0.25"))?;
        let share: f64 = share
            .parse()
            .map_err(|_| format!("{s:?}: the share {share:?} is not a number"))?;
        let extra = ExtraTrain {
            task: task.parse()?,
            share,
        };
        extra.check()?;
        Ok(extra)
    }
}

/// `--template-train SHARE` must lie in [0, 1), and only an R2R run takes it (template episodes
/// have no target object); the one check for the command line and for callers of the crate.
pub fn check_template_share(task: Task, share: f64) -> std::result::Result<(), String> {
    if (0.0..1.0).contains(&share) && (share == 0.0 || task == Task::R2r) {
        Ok(())
    } else {
        Err(format!(
            "--template-train {share}: a share in [0, 1) of an R2R run is expected (template \
             episodes have no target object)"
        ))
    }
}

/// How many added episodes make up `share` of a stream that also holds `n_own` of the run's own.
pub(crate) fn share_count(share: f64, n_own: usize) -> usize {
    (share / (1.0 - share) * n_own as f64).round() as usize
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl TrainOptions {
    pub fn new(task: Task, out_dir: PathBuf, features: Features) -> Self {
        TrainOptions {
            task,
            epochs: 3,
            epoch_size: None,
            lr: 5e-4,
            lr_schedule: LrSchedule::Constant,
            weight_decay: 0.01,
            seed: 0,
            teacher_ratio: 0.5,
            batch_size: 8,
            val_episodes: 200,
            val_split: "val_seen".into(),
            out_dir,
            resume: false,
            features,
            text_encoder: None,
            text_cache: None,
            limit: None,
            max_action_len: 15,
            max_instr_len: 80,
            threads: 2,
            grounding_weight: 1.0,
            stop_weight: 1.0,
            goal_weight: 0.0,
            near_goal_stop: 0.0,
            template_share: 0.0,
            path_cost_weight: 0.0,
            scst_weight: 0.0,
            clip_norm: 10.0,
            feature_dropout: 0.0,
            dropout: 0.0,
            holdout_scans: 0,
            view_text_match: false,
            view_room_match: false,
            view_text_profile: false,
            model: None,
            precompute_text: true,
            progress_bar: true,
            log_every: 50,
            keep_checkpoints: false,
            init: None,
            extra_train: None,
        }
    }
}
