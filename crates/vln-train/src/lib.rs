//! # vln-train — imitation learning of small GridMM navigators (DUET/GridMM fine-tune style)
//!
//! * [`expert`]: DUET's `_teacher_action` on the explored graph (STOP at a goal, else the
//!   non-visited node minimising `d(cur, v) + d(v, goal)` on the full scan graph);
//! * [`TrainPolicy`]: a [`vln_nav::Policy`] that adds `CE(log_softmax(fused_logits), expert)`
//!   at every step (and REVERIE's grounding CE on `obj_logits` at goal viewpoints) and then
//!   follows the expert (teacher forcing) or samples from `softmax(fused_logits)` (sampled
//!   rollouts, still supervised by the expert); the mode is drawn per episode;
//! * [`Trainer`]: the model in a `VarMap`, a saveable [`adamw::AdamW`], mini-batch steps with
//!   episodes in parallel (each thread backpropagates its episode; gradients are summed per
//!   parameter in episode order, so results do not depend on scheduling), checkpoints;
//! * [`train`]: the whole run (text features once, epochs, validation, log, checkpoints, resume);
//! * [`text::MiniLmText`]: frozen MiniLM features for `text_feature_size = 384` models.
//!
//! Resume restores the weights, the AdamW moments and step count, and the epoch counter; the
//! data order and sampling are functions of (seed, epoch, episode), so a resumed run continues
//! exactly where an uninterrupted one would be (up to float summation order, which is fixed).

pub mod adamw;
pub mod expert;
pub mod text;

pub use text::MiniLmText;

use candle_core::{DType, Device, IndexOp, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use dart::{DartConfig, Variant};
use gridmm::{GridMM, GridMMConfig};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;
use vln_data::{DataDir, Task};
use vln_nav::{NavConfig, NavError, Navigator, Policy, StepView, TextFeatures};
use vln_observe::ObservationSource;
use vln_rng::Rng;
use vln_scans::ScanSet;
use vln_tasks::{tokenize::InstructionTokenizer, Episode};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{0}")]
    Tensor(#[from] candle_core::Error),
    #[error("{0}")]
    Model(#[from] gridmm::GridMMError),
    #[error("{0}")]
    Nav(#[from] NavError),
    #[error("{0}")]
    Data(#[from] vln_data::DataError),
    #[error("{0}")]
    Task(#[from] vln_tasks::TaskError),
    #[error("{0}")]
    Semantic(#[from] vln_semantic::SemanticError),
    #[error("{0}")]
    Metrics(#[from] vln_metrics::MetricsError),
    #[error("{0}")]
    Scan(#[from] vln_scans::ScanError),
    #[error("{path}: {msg}")]
    Io { path: PathBuf, msg: String },
    #[error("{0}")]
    Other(String),
}

pub type Result<T> = std::result::Result<T, TrainError>;

fn io_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Io {
        path: path.to_path_buf(),
        msg: e.to_string(),
    }
}

/// The shipped small config: semantic observations (views 776, grid slots 386), MiniLM text
/// features (384), hidden 128, 1 text / 1 panorama / 2 cross layers.
pub fn small_config(task: Task) -> GridMMConfig {
    GridMMConfig {
        hidden_size: 128,
        num_attention_heads: 4,
        intermediate_size: 512,
        vocab_size: 1,
        max_position_embeddings: 128,
        grid_feat_size: vln_semantic::GRID_DIM,
        max_action_steps: 20,
        image_feat_size: vln_semantic::VIEW_DIM,
        obj_feat_size: if task == Task::Reverie {
            vln_semantic::OBJ_DIM
        } else {
            0
        },
        // Object names are MiniLM embeddings, as is the instruction: let the head use the match.
        og_text_match: task == Task::Reverie,
        num_l_layers: 1,
        text_feature_size: vln_semantic::MINILM_DIM,
        num_pano_layers: 1,
        num_x_layers: 2,
        // REVERIE's object tokens include all-zero rows; with BERT's 1e-12 their LayerNorm
        // gradients reach ~1e5 at init. (The shipped R2R model keeps 1e-12, as trained.)
        layer_norm_eps: if task == Task::Reverie { 1e-5 } else { 1e-12 },
        ..GridMMConfig::full()
    }
}

/// Hyper-parameters of the loss and the rollouts.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Hyper {
    pub task_is_reverie: bool,
    /// Probability that an episode is teacher-forced (else sampled, still expert-supervised).
    pub teacher_ratio: f64,
    /// Weight of the REVERIE grounding CE.
    pub grounding_weight: f64,
    /// Weight of the navigation CE at steps whose expert action is STOP (1 = plain CE). STOP is
    /// one decision per episode against several moves, and a navigator that never stops loses
    /// most of its SPL.
    #[serde(default = "one")]
    pub stop_weight: f64,
    /// Global gradient-norm clip (0 = off).
    pub clip_norm: f64,
    pub seed: u64,
}

fn one() -> f64 {
    1.0
}

/// Per-episode accumulation of the imitation loss while the navigator runs.
pub struct TrainPolicy<'g> {
    pub teacher: bool,
    pub rng: Rng,
    pub goals: &'g [usize],
    pub obj_id: Option<&'g str>,
    pub grounding_weight: f64,
    pub stop_weight: f64,
    pub nav_losses: Vec<Tensor>,
    pub ground_losses: Vec<Tensor>,
    /// Steps where the expert agreed with the model's argmax.
    pub agree: usize,
}

fn ce_at(logits: &Tensor, target: usize) -> candle_core::Result<Tensor> {
    let lp = candle_nn::ops::log_softmax(logits, 1)?;
    lp.i((0, target))?.neg()
}

impl Policy for TrainPolicy<'_> {
    fn choose(&mut self, s: &StepView<'_>) -> std::result::Result<usize, NavError> {
        let terr = |source| NavError::Tensor {
            instr_id: s.episode.instr_id.clone(),
            source,
        };
        let expert = expert::expert_action(s.scan, s.cur, s.nodes, s.visited, self.goals);
        let logits: Vec<f32> = s
            .fused_logits
            .i(0)
            .and_then(|x| x.to_vec1())
            .map_err(terr)?;
        let selectable = |a: usize| a < logits.len() && logits[a].is_finite();
        let argmax = (0..logits.len())
            .filter(|&a| selectable(a))
            .fold(0, |b, a| {
                if logits[a] > logits[b] || !selectable(b) {
                    a
                } else {
                    b
                }
            });
        if let Some(e) = expert.filter(|&e| selectable(e)) {
            let ce = ce_at(s.fused_logits, e).map_err(terr)?;
            // A weight of exactly 1 leaves the graph (and the shipped runs) bit for bit as before.
            let ce = if e == 0 && self.stop_weight != 1.0 {
                (ce * self.stop_weight).map_err(terr)?
            } else {
                ce
            };
            self.nav_losses.push(ce);
            self.agree += (e == argmax) as usize;
        }
        // REVERIE grounding: at a goal viewpoint where the target object is a candidate.
        if let (Some(ol), Some(obj)) = (s.obj_logits, self.obj_id) {
            if self.goals.contains(&s.cur) {
                if let Some(k) = s.obj_ids.iter().position(|o| o == obj) {
                    let l = ce_at(ol, s.obj_token_start + k)
                        .and_then(|x| x * self.grounding_weight)
                        .map_err(terr)?;
                    self.ground_losses.push(l);
                }
            }
        }
        if self.teacher {
            return Ok(expert.filter(|&e| selectable(e)).unwrap_or(argmax));
        }
        let m = logits
            .iter()
            .filter(|x| x.is_finite())
            .fold(f32::NEG_INFINITY, |a, &b| a.max(b));
        let w: Vec<f64> = logits
            .iter()
            .map(|&x| {
                if x.is_finite() {
                    ((x - m) as f64).exp()
                } else {
                    0.0
                }
            })
            .collect();
        Ok(self.rng.categorical(&w).unwrap_or(argmax))
    }
}

/// What the training rollouts need besides the model.
pub struct TrainCtx<'a> {
    pub scans: &'a ScanSet,
    pub observations: &'a dyn ObservationSource,
    pub tokenizer: &'a InstructionTokenizer,
    pub text: &'a dyn TextFeatures,
    pub nav: NavConfig,
    pub hyper: Hyper,
}

/// Statistics of one mini-batch step.
#[derive(Debug, Clone, Default, Serialize)]
pub struct BatchStats {
    pub episodes: usize,
    /// Supervised decision steps.
    pub steps: usize,
    /// Sum of navigation CE over supervised steps.
    pub nav_loss_sum: f64,
    pub ground_loss_sum: f64,
    pub ground_steps: usize,
    pub agree: usize,
    pub grad_norm: f64,
    /// Thread-seconds in rollouts (forward) and in backward.
    pub fwd_secs: f64,
    pub bwd_secs: f64,
}

impl BatchStats {
    /// Adds the counts and sums of `o` (not its gradient norm, which is per step).
    pub fn add(&mut self, o: &BatchStats) {
        self.episodes += o.episodes;
        self.steps += o.steps;
        self.nav_loss_sum += o.nav_loss_sum;
        self.ground_loss_sum += o.ground_loss_sum;
        self.ground_steps += o.ground_steps;
        self.agree += o.agree;
        self.fwd_secs += o.fwd_secs;
        self.bwd_secs += o.bwd_secs;
    }
}

/// The model being trained, its variables and optimizer.
pub struct Trainer {
    pub cfg: GridMMConfig,
    pub varmap: VarMap,
    pub model: GridMM,
    pub opt: adamw::AdamW,
}

impl Trainer {
    /// A freshly initialised model: BERT-style init (N(0, 0.02) weights, zero biases, unit
    /// LayerNorm), drawn from [`Rng`] with `seed` so that it is reproducible.
    pub fn new(cfg: &GridMMConfig, seed: u64, lr: f64, weight_decay: f64) -> Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let model = GridMM::new(cfg, vb)?;
        let mut named: Vec<(String, Var)> = varmap
            .data()
            .lock()
            .expect("varmap lock")
            .iter()
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let mut rng = Rng::new(seed);
        for (_, v) in &named {
            let flat: Vec<f32> = v.as_tensor().flatten_all()?.to_vec1()?;
            let constant = flat.iter().all(|&x| x == flat[0]);
            if !constant {
                let data: Vec<f32> = (0..flat.len())
                    .map(|_| (rng.normal() * 0.02) as f32)
                    .collect();
                v.set(&Tensor::from_vec(data, v.shape(), &Device::Cpu)?)?;
            }
        }
        let opt = adamw::AdamW::new(named, lr, weight_decay)?;
        Ok(Trainer {
            cfg: cfg.clone(),
            varmap,
            model,
            opt,
        })
    }

    pub fn num_params(&self) -> usize {
        self.opt.vars().map(|(_, v)| v.elem_count()).sum()
    }

    pub fn navigator<'a>(&'a self, ctx: &TrainCtx<'a>) -> Navigator<'a> {
        Navigator {
            model: &self.model,
            scans: ctx.scans,
            observations: ctx.observations,
            tokenizer: ctx.tokenizer,
            text_features: Some(ctx.text),
            cfg: ctx.nav.clone(),
        }
    }

    /// Loss and per-parameter gradients of one episode. `key` (the episode's position in the
    /// training stream) seeds its teacher/sample draw and sampling.
    fn episode_grads(
        &self,
        ctx: &TrainCtx<'_>,
        ep: &Episode,
        key: u64,
    ) -> Result<(Vec<Option<Tensor>>, BatchStats)> {
        let nav = self.navigator(ctx);
        let scan = ctx.scans.get(&ep.scan)?;
        let goals = expert::goal_indices(&scan, ep);
        let mut mode = Rng::derive(ctx.hyper.seed, key, 1);
        let teacher = mode.uniform() < ctx.hyper.teacher_ratio;
        let mut pol = TrainPolicy {
            teacher,
            rng: Rng::derive(ctx.hyper.seed, key, 2),
            goals: &goals,
            obj_id: if ctx.hyper.task_is_reverie {
                ep.obj_id.as_deref()
            } else {
                None
            },
            grounding_weight: ctx.hyper.grounding_weight,
            stop_weight: ctx.hyper.stop_weight,
            nav_losses: Vec::new(),
            ground_losses: Vec::new(),
            agree: 0,
        };
        let t0 = Instant::now();
        let text = nav.encode_text(ep)?;
        nav.run_with(ep, &text, Some(&mut pol))?;
        let fwd_secs = t0.elapsed().as_secs_f64();
        let mut st = BatchStats {
            episodes: 1,
            steps: pol.nav_losses.len(),
            ground_steps: pol.ground_losses.len(),
            agree: pol.agree,
            fwd_secs,
            ..Default::default()
        };
        let all: Vec<Tensor> = pol
            .nav_losses
            .iter()
            .chain(pol.ground_losses.iter())
            .cloned()
            .collect();
        if all.is_empty() {
            return Ok((vec![None; self.opt.len()], st));
        }
        if !pol.nav_losses.is_empty() {
            st.nav_loss_sum = Tensor::stack(&pol.nav_losses, 0)?
                .sum_all()?
                .to_scalar::<f32>()? as f64;
        }
        if !pol.ground_losses.is_empty() {
            st.ground_loss_sum = Tensor::stack(&pol.ground_losses, 0)?
                .sum_all()?
                .to_scalar::<f32>()? as f64;
        }
        let total = Tensor::stack(&all, 0)?.sum_all()?;
        let t1 = Instant::now();
        let grads = total.backward()?;
        st.bwd_secs = t1.elapsed().as_secs_f64();
        Ok((
            self.opt
                .vars()
                .map(|(_, v)| grads.get(v.as_tensor()).cloned())
                .collect(),
            st,
        ))
    }

    /// One mini-batch: every episode's summed loss, averaged over the batch, one AdamW step.
    /// `batch` pairs each episode with its key (see [`Self::episode_grads`]).
    pub fn batch_step(
        &mut self,
        ctx: &TrainCtx<'_>,
        batch: &[(u64, &Episode)],
    ) -> Result<BatchStats> {
        let per: Vec<Result<(Vec<Option<Tensor>>, BatchStats)>> = batch
            .par_iter()
            .map(|(k, ep)| self.episode_grads(ctx, ep, *k))
            .collect();
        let b = batch.len().max(1) as f64;
        let mut sum: Vec<Option<Tensor>> = vec![None; self.opt.len()];
        let mut st = BatchStats::default();
        for r in per {
            let (g, s) = r?;
            for (acc, gi) in sum.iter_mut().zip(g) {
                if let Some(gi) = gi {
                    *acc = Some(match acc.take() {
                        Some(a) => (a + gi)?,
                        None => gi,
                    });
                }
            }
            st.add(&s);
        }
        let mut sq = 0f64;
        for g in sum.iter_mut().flatten() {
            *g = (&*g / b)?;
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
        st.grad_norm = sq.sqrt();
        if ctx.hyper.clip_norm > 0.0 && st.grad_norm > ctx.hyper.clip_norm {
            let s = ctx.hyper.clip_norm / st.grad_norm;
            for g in sum.iter_mut().flatten() {
                *g = (&*g * s)?;
            }
        }
        if st.grad_norm.is_finite() {
            self.opt.step(&sum)?;
        }
        Ok(st)
    }

    /// Writes `config.json`, `model.safetensors`, `optimizer.safetensors` and `train_state.json`
    /// into `dir`, each through a temporary file; the state file is written last.
    pub fn save(&self, dir: &Path, package: &PackageMeta, state: &TrainState) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        let cfg = serde_json::json!({
            "model": self.cfg,
            "max_action_len": package.max_action_len,
            "max_instr_len": package.max_instr_len,
            "features": package.features,
        });
        write_atomic(
            &dir.join("config.json"),
            serde_json::to_string_pretty(&cfg).expect("json").as_bytes(),
        )?;
        let w = dir.join("model.safetensors");
        let tmp = dir.join("model.safetensors.tmp");
        self.varmap.save(&tmp)?;
        std::fs::rename(&tmp, &w).map_err(|e| io_err(&w, e))?;
        let o = dir.join("optimizer.safetensors");
        let tmp = dir.join("optimizer.safetensors.tmp");
        self.opt.save(&tmp)?;
        std::fs::rename(&tmp, &o).map_err(|e| io_err(&o, e))?;
        write_atomic(
            &dir.join("train_state.json"),
            serde_json::to_string_pretty(state)
                .expect("json")
                .as_bytes(),
        )?;
        Ok(())
    }

    /// Restores weights, optimizer moments and returns the state saved by [`Self::save`].
    pub fn load(&mut self, dir: &Path) -> Result<TrainState> {
        let sp = dir.join("train_state.json");
        let text = std::fs::read_to_string(&sp).map_err(|e| io_err(&sp, e))?;
        let state: TrainState = serde_json::from_str(&text).map_err(|e| io_err(&sp, e))?;
        self.varmap.load(dir.join("model.safetensors"))?;
        self.opt.load(&dir.join("optimizer.safetensors"))?;
        self.opt.step_t = state.optimizer_steps;
        Ok(state)
    }
}

/// Copies the checkpoint's `config.json` and `model.safetensors` into `dir/epoch-NN/`: a model
/// package that `eval --model` loads like a shipped one.
fn keep_epoch(dir: &Path, epoch: usize) -> Result<()> {
    let kept = dir.join(format!("epoch-{epoch:02}"));
    std::fs::create_dir_all(&kept).map_err(|e| io_err(&kept, e))?;
    for f in ["config.json", "model.safetensors"] {
        let (from, to) = (dir.join(f), kept.join(f));
        std::fs::copy(&from, &to)
            .map_err(|e| io_err(&to, format!("copying {}: {e}", from.display())))?;
    }
    Ok(())
}

pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| io_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
}

/// The `ModelPackage` fields besides the model config.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PackageMeta {
    pub max_action_len: usize,
    pub max_instr_len: usize,
    pub features: String,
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

fn ser_task<S: serde::Serializer>(t: &Task, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(t.name())
}

/// Options of [`train`].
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
    /// Fixed val_unseen subset for the per-epoch validation (evenly spaced episodes); 0 = none.
    pub val_episodes: usize,
    pub out_dir: PathBuf,
    pub resume: bool,
    /// Semantic feature cache (default: `$DART_VLN_CACHE/semantic-features.safetensors`, built if missing... not here: must exist).
    pub features: PathBuf,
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
    /// See [`Hyper::stop_weight`].
    pub stop_weight: f64,
    pub clip_norm: f64,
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
}

impl TrainOptions {
    pub fn new(task: Task, out_dir: PathBuf, features: PathBuf) -> Self {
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
            clip_norm: 10.0,
            model: None,
            precompute_text: true,
            progress_bar: true,
            log_every: 50,
            keep_checkpoints: false,
        }
    }
}

/// How the learning rate moves over a run of `total` optimizer steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    Constant,
    /// Linear warm-up over the first `warmup` steps, then linear decay to 10 % of the peak at
    /// the last step (from-scratch transformers are unstable at full rate on the first steps,
    /// and a decaying rate settles the final weights).
    WarmupLinear {
        warmup: usize,
    },
}

impl LrSchedule {
    /// Factor on the peak rate at optimizer step `t` (0-based) of `total`.
    pub fn factor(&self, t: usize, total: usize) -> f64 {
        match *self {
            LrSchedule::Constant => 1.0,
            LrSchedule::WarmupLinear { warmup } => {
                let up = if warmup == 0 {
                    1.0
                } else {
                    ((t + 1) as f64 / warmup as f64).min(1.0)
                };
                let span = total.saturating_sub(warmup).max(1) as f64;
                let down = 1.0 - 0.9 * (t.saturating_sub(warmup) as f64 / span).min(1.0);
                up * down
            }
        }
    }
}

/// Validation scores of one epoch (val_unseen subset, baseline variant, argmax).
#[derive(Debug, Clone, Serialize)]
pub struct ValScores {
    pub episodes: usize,
    pub sr: f64,
    pub spl: f64,
    pub ne: f64,
    pub osr: f64,
    pub rgs: f64,
    pub rgspl: f64,
    pub secs: f64,
}

/// One line of `train-log.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct EpochLog {
    pub epoch: usize,
    pub episodes: usize,
    pub optimizer_steps: usize,
    /// Mean navigation CE per supervised step.
    pub loss: f64,
    pub ground_loss: f64,
    /// Share of supervised steps where the model's argmax equals the expert.
    pub expert_agreement: f64,
    pub val: Option<ValScores>,
    /// Learning rate of the epoch's last optimizer step.
    pub lr: f64,
    /// Training seconds of this epoch (validation excluded).
    pub secs: f64,
    /// Wall milliseconds per supervised decision step (forward + backward, all threads).
    pub ms_per_step: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub epochs_done: usize,
    pub logs: Vec<EpochLog>,
    pub params: usize,
    pub out_dir: PathBuf,
    pub text_secs: f64,
}

/// A tokenizer whose ids are all 0: models with `text_feature_size > 0` and `vocab_size 1` take
/// their text from [`TextFeatures`], but [`Navigator::encode_text`] still tokenizes and checks
/// ids against the vocabulary.
pub fn zero_id_tokenizer() -> Result<InstructionTokenizer> {
    let json = r#"{"version":"1.0","truncation":null,"padding":null,"added_tokens":[],"normalizer":null,
"pre_tokenizer":{"type":"Whitespace"},"post_processor":null,"decoder":null,
"model":{"type":"WordLevel","vocab":{"[UNK]":0},"unk_token":"[UNK]"}}"#;
    // A file per call: concurrent callers must not read a file another one is removing.
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    let p = std::env::temp_dir().join(format!(
        "vln-train-zero-tokenizer-{}-{n}.json",
        std::process::id()
    ));
    std::fs::write(&p, json).map_err(|e| io_err(&p, e))?;
    let t = InstructionTokenizer::from_file(&p);
    let _ = std::fs::remove_file(&p);
    Ok(t?)
}

/// Evenly spaced fixed subset of `n` episodes.
pub fn fixed_subset(eps: &[Episode], n: usize) -> Vec<Episode> {
    if n >= eps.len() {
        return eps.to_vec();
    }
    (0..n).map(|i| eps[i * eps.len() / n].clone()).collect()
}

/// Argmax (DART baseline) navigation of `eps`, scored with `vln_metrics::score`.
pub fn validate(
    model: &GridMM,
    scans: &ScanSet,
    obs: &dyn ObservationSource,
    tok: &InstructionTokenizer,
    text: &dyn TextFeatures,
    task: Task,
    eps: &[Episode],
    max_action_len: usize,
    max_instr_len: usize,
) -> Result<ValScores> {
    let t0 = Instant::now();
    let nav = Navigator {
        model,
        scans,
        observations: obs,
        tokenizer: tok,
        text_features: Some(text),
        cfg: NavConfig {
            max_action_len,
            max_instr_len,
            dart: DartConfig::for_variant(Variant::Baseline),
        },
    };
    let res: std::result::Result<Vec<_>, NavError> = eps
        .par_iter()
        .map(|ep| {
            let t = nav.encode_text(ep)?;
            nav.run(ep, &t)
        })
        .collect();
    let trajs: Vec<vln_metrics::trajectory::Trajectory> = res?
        .into_iter()
        .map(|r| vln_metrics::trajectory::Trajectory {
            instr_id: r.instr_id,
            path: r.path,
            pred_obj_id: r.pred_obj_id,
        })
        .collect();
    let ev = vln_metrics::score(
        task,
        eps,
        &trajs,
        scans,
        "validation",
        &vln_metrics::ScoreOptions::default(),
    )?;
    let s = ev.summary;
    Ok(ValScores {
        episodes: s.episodes,
        sr: s.sr,
        spl: s.spl,
        ne: s.ne,
        osr: s.osr,
        rgs: s.rgs,
        rgspl: s.rgspl,
        secs: t0.elapsed().as_secs_f64(),
    })
}

/// The training stream: pass `p` is a shuffle of all episodes with `Rng::derive(seed, p, 7)`.
fn stream_index(n: usize, seed: u64, pos: u64, cache: &mut Option<(u64, Vec<usize>)>) -> usize {
    let pass = pos / n as u64;
    if cache.as_ref().is_none_or(|(p, _)| *p != pass) {
        let mut order: Vec<usize> = (0..n).collect();
        Rng::derive(seed, pass, 7).shuffle(&mut order);
        *cache = Some((pass, order));
    }
    cache.as_ref().expect("set above").1[(pos % n as u64) as usize]
}

/// Runs the training described by `opts`; `log` receives human-readable progress lines.
///
/// Episodes run one per pool thread, so candle's GEMM must not spread each small matmul over
/// threads of its own: it reads `RAYON_NUM_THREADS` for that, and this sets it to 1 unless the
/// caller set it (nested threading made training 1.8x slower on 2 cores, same results).
pub fn train(opts: &TrainOptions, log: &mut (dyn FnMut(&str) + Send)) -> Result<TrainReport> {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.threads.max(1))
        .build()
        .map_err(|e| TrainError::Other(e.to_string()))?;
    pool.install(|| train_inner(opts, log))
}

fn train_inner(opts: &TrainOptions, log: &mut (dyn FnMut(&str) + Send)) -> Result<TrainReport> {
    let data = DataDir::locate(None)?;
    let mut train_eps = vln_tasks::load_split(&data, opts.task, "train")?;
    if let Some(n) = opts.limit {
        train_eps.truncate(n);
    }
    let val_all = vln_tasks::load_split(&data, opts.task, "val_unseen")?;
    let val_eps = fixed_subset(&val_all, opts.val_episodes);
    let scans = ScanSet::new(data.connectivity_dir());
    let obs = vln_semantic::SemanticFeatures::open(&opts.features)?;
    let tok = zero_id_tokenizer()?;
    let enc_dir = vln_data::locate_text_encoder(opts.text_encoder.as_deref())?;
    let text = MiniLmText::load(&enc_dir).map_err(TrainError::Other)?;
    let cfg = opts
        .model
        .clone()
        .unwrap_or_else(|| small_config(opts.task));
    let max_len = opts.max_instr_len.min(cfg.max_position_embeddings);

    // Instruction features: once, frozen, cached (disk cache optional).
    let t_text = Instant::now();
    let all_texts: Vec<&str> = train_eps
        .iter()
        .chain(val_eps.iter())
        .map(|e| e.instruction.as_str())
        .collect();
    let texts: Vec<&str> = if opts.precompute_text {
        all_texts.clone()
    } else {
        val_eps.iter().map(|e| e.instruction.as_str()).collect()
    };
    if let Some(p) = &opts.text_cache {
        let n = text
            .load_disk(p, &all_texts, max_len)
            .map_err(TrainError::Other)?;
        log(&format!(
            "text cache {}: {n} instructions loaded",
            p.display()
        ));
    }
    let total = texts.len();
    let computed = text
        .precompute(&texts, max_len, &|k| {
            if k % 2000 == 0 {
                tracing::info!("MiniLM: {k} instructions encoded");
            }
        })
        .map_err(TrainError::Other)?;
    if computed > 0 {
        if let Some(p) = &opts.text_cache {
            text.save_disk(p, max_len).map_err(TrainError::Other)?;
        }
    }
    let text_secs = t_text.elapsed().as_secs_f64();
    log(&format!(
        "text features: {} instructions ({computed} encoded) in {text_secs:.1} s",
        total
    ));

    let hyper = Hyper {
        task_is_reverie: opts.task == Task::Reverie,
        teacher_ratio: opts.teacher_ratio,
        grounding_weight: opts.grounding_weight,
        stop_weight: opts.stop_weight,
        clip_norm: opts.clip_norm,
        seed: opts.seed,
    };
    let mut trainer = Trainer::new(&cfg, opts.seed, opts.lr, opts.weight_decay)?;
    let meta = PackageMeta {
        max_action_len: opts.max_action_len,
        max_instr_len: opts.max_instr_len,
        features: "semantic".into(),
    };
    let mut state = TrainState {
        epoch: 0,
        seed: opts.seed,
        optimizer_steps: 0,
        stream_pos: 0,
        train_secs: 0.0,
        options: serde_json::to_value(opts).expect("json"),
    };
    let log_path = opts.out_dir.join("train-log.jsonl");
    std::fs::create_dir_all(&opts.out_dir).map_err(|e| io_err(&opts.out_dir, e))?;
    if opts.resume && opts.out_dir.join("train_state.json").is_file() {
        let s = trainer.load(&opts.out_dir)?;
        log(&format!(
            "resumed from {} after epoch {} ({} optimizer steps; AdamW moments restored)",
            opts.out_dir.display(),
            s.epoch,
            s.optimizer_steps
        ));
        state = TrainState {
            options: state.options,
            ..s
        };
    } else if !opts.resume {
        let _ = std::fs::remove_file(&log_path);
    }
    log(&format!(
        "model: {} parameters; {} training episodes, {} validation episodes",
        trainer.num_params(),
        train_eps.len(),
        val_eps.len()
    ));
    let ctx = TrainCtx {
        scans: &scans,
        observations: &obs,
        tokenizer: &tok,
        text: &text,
        nav: NavConfig {
            max_action_len: opts.max_action_len,
            max_instr_len: opts.max_instr_len,
            dart: DartConfig::for_variant(Variant::Baseline),
        },
        hyper,
    };
    let epoch_size = opts.epoch_size.unwrap_or(train_eps.len()).max(1);
    let mut logs = Vec::new();
    let mut order_cache = None;
    let total_steps = opts.epochs * epoch_size.div_ceil(opts.batch_size.max(1));
    while state.epoch < opts.epochs {
        let epoch = state.epoch + 1;
        let t0 = Instant::now();
        let bar = if opts.progress_bar {
            ProgressBar::new(epoch_size as u64)
        } else {
            ProgressBar::hidden()
        };
        bar.set_style(
            ProgressStyle::with_template(
                "epoch {msg} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}",
            )
            .expect("template")
            .progress_chars("=> "),
        );
        bar.set_message(epoch.to_string());
        let mut agg = BatchStats::default();
        let mut done = 0usize;
        let mut batches = 0usize;
        while done < epoch_size {
            let b = opts.batch_size.min(epoch_size - done);
            let batch: Vec<(u64, &Episode)> = (0..b)
                .map(|i| {
                    let pos = state.stream_pos + i as u64;
                    (
                        pos,
                        &train_eps[stream_index(train_eps.len(), opts.seed, pos, &mut order_cache)],
                    )
                })
                .collect();
            trainer.opt.lr = opts.lr * opts.lr_schedule.factor(trainer.opt.step_t, total_steps);
            let st = trainer.batch_step(&ctx, &batch)?;
            state.stream_pos += b as u64;
            state.optimizer_steps = trainer.opt.step_t;
            done += b;
            batches += 1;
            agg.add(&st);
            bar.inc(b as u64);
            if opts.log_every > 0 && batches % opts.log_every == 0 {
                let el = t0.elapsed().as_secs_f64();
                log(&format!(
                    "epoch {epoch} {done}/{epoch_size} loss {:.4} agree {:.3} gnorm {:.2} {:.1} ms/step {:.2} eps/s (fwd {:.0} / bwd {:.0} thread-ms/step)",
                    agg.nav_loss_sum / agg.steps.max(1) as f64,
                    agg.agree as f64 / agg.steps.max(1) as f64,
                    st.grad_norm,
                    1e3 * el / agg.steps.max(1) as f64,
                    done as f64 / el,
                    1e3 * agg.fwd_secs / agg.steps.max(1) as f64,
                    1e3 * agg.bwd_secs / agg.steps.max(1) as f64,
                ));
            }
        }
        bar.finish_and_clear();
        let secs = t0.elapsed().as_secs_f64();
        state.train_secs += secs;
        state.epoch = epoch;
        let val = if val_eps.is_empty() {
            None
        } else {
            Some(validate(
                &trainer.model,
                &scans,
                &obs,
                &tok,
                &text,
                opts.task,
                &val_eps,
                opts.max_action_len,
                opts.max_instr_len,
            )?)
        };
        trainer.save(&opts.out_dir, &meta, &state)?;
        if opts.keep_checkpoints {
            keep_epoch(&opts.out_dir, epoch)?;
        }
        if let (Some(p), false) = (&opts.text_cache, opts.precompute_text) {
            text.save_disk(p, max_len).map_err(TrainError::Other)?;
        }
        let l = EpochLog {
            epoch,
            episodes: agg.episodes,
            optimizer_steps: state.optimizer_steps,
            loss: agg.nav_loss_sum / agg.steps.max(1) as f64,
            ground_loss: agg.ground_loss_sum / agg.ground_steps.max(1) as f64,
            expert_agreement: agg.agree as f64 / agg.steps.max(1) as f64,
            val,
            lr: trainer.opt.lr,
            secs,
            ms_per_step: 1e3 * secs / agg.steps.max(1) as f64,
        };
        let line = serde_json::to_string(&l).expect("json");
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .map_err(|e| io_err(&log_path, e))?;
        writeln!(f, "{line}").map_err(|e| io_err(&log_path, e))?;
        log(&format!("epoch {epoch} done: {line}"));
        logs.push(l);
    }
    Ok(TrainReport {
        epochs_done: state.epoch,
        logs,
        params: trainer.num_params(),
        out_dir: opts.out_dir.clone(),
        text_secs,
    })
}

#[cfg(test)]
mod schedule_tests {
    use super::LrSchedule;

    #[test]
    fn warmup_linear_rises_then_decays_to_a_tenth() {
        let s = LrSchedule::WarmupLinear { warmup: 10 };
        assert!((s.factor(0, 110) - 0.1).abs() < 1e-12);
        assert!((s.factor(9, 110) - 1.0).abs() < 1e-12);
        assert!((s.factor(60, 110) - 0.55).abs() < 1e-12);
        assert!((s.factor(110, 110) - 0.1).abs() < 1e-12);
        assert!((s.factor(500, 110) - 0.1).abs() < 1e-12);
        assert_eq!(LrSchedule::Constant.factor(7, 10), 1.0);
    }
}

#[cfg(test)]
mod keep_tests {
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
