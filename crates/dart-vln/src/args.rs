//! Flag groups that several commands share: the DART controls (every hyper-parameter and
//! switch) and the navigator (model folder, observation setting, text encoder).

use crate::ctx::Ctx;
use crate::session::{Session, SessionSpec, Shard};
use dart::{DartConfig, Variant};
use std::path::PathBuf;
use vln_data::Task;

/// DART controls: a named variant, then any hyper-parameter or switch overridden by flag.
/// Defaults are the paper's values (β_rev 0.06; the upstream code default is 0.0).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct DartArgs {
    /// λ of the read-side decay exp(−λ·age) [0.12].
    #[arg(long)]
    pub decay_lambda: Option<f64>,
    /// α of the read-side repeat factor 1 − α·c/(c+1) [0.15].
    #[arg(long)]
    pub repeat_weight: Option<f64>,
    /// Lower clamp of memory weights, wmin [0.35].
    #[arg(long)]
    pub min_mem_weight: Option<f64>,
    /// Upper clamp of memory weights, wmax [1.0].
    #[arg(long)]
    pub max_mem_weight: Option<f64>,
    /// β_back: penalty when a candidate's first hop is the node just left [0.22].
    #[arg(long)]
    pub backtrack_penalty: Option<f64>,
    /// β_rev: penalty when the first hop was visited ≥ k times [0.06; upstream code: 0.0].
    #[arg(long)]
    pub revisit_penalty: Option<f64>,
    /// k of the revisit penalty [2].
    #[arg(long)]
    pub revisit_thresh: Option<u32>,
    /// First decision step (0-based) at which anti-loop applies [1].
    #[arg(long)]
    pub anti_loop_min_step: Option<usize>,
    /// Write gate g0 [0.15].
    #[arg(long)]
    pub base_gate: Option<f64>,
    /// Write gate λn (novelty) [0.35].
    #[arg(long)]
    pub novelty_weight: Option<f64>,
    /// Write gate λa (age) [0.20].
    #[arg(long)]
    pub age_weight: Option<f64>,
    /// Write gate λc (repeats) [0.15].
    #[arg(long)]
    pub gate_repeat_weight: Option<f64>,
    /// Write gate gmin [0.05].
    #[arg(long)]
    pub min_gate: Option<f64>,
    /// Write gate gmax [0.85].
    #[arg(long)]
    pub max_gate: Option<f64>,
    /// Write gate T_max in steps [20].
    #[arg(long)]
    pub gate_age_horizon: Option<u32>,
    /// Write gate r_match in metres [0.75].
    #[arg(long)]
    pub match_radius: Option<f32>,
    /// Force the write-side update gate on or off (overrides the variant).
    #[arg(long)]
    pub write_update: Option<bool>,
    /// Force the read-side decay on or off (overrides the variant).
    #[arg(long)]
    pub read_decay: Option<bool>,
    /// Force anti-loop on or off (overrides the variant).
    #[arg(long)]
    pub anti_loop: Option<bool>,
}

impl DartArgs {
    /// The configuration for `variant` with every given flag applied on top.
    pub fn config(&self, variant: Variant) -> anyhow::Result<DartConfig> {
        let mut c = DartConfig::for_variant(variant);
        macro_rules! set {
            ($($field:ident => $target:ident),* $(,)?) => { $( if let Some(v) = self.$field { c.$target = v; } )* };
        }
        set!(decay_lambda => decay_lambda, repeat_weight => repeat_weight, min_mem_weight => min_mem_weight,
             max_mem_weight => max_mem_weight, backtrack_penalty => backtrack_penalty, revisit_penalty => revisit_penalty,
             revisit_thresh => revisit_thresh, anti_loop_min_step => min_step, base_gate => base_gate,
             novelty_weight => novelty_weight, age_weight => age_weight, gate_repeat_weight => gate_repeat_weight,
             min_gate => min_gate, max_gate => max_gate, gate_age_horizon => gate_age_horizon, match_radius => match_radius,
             write_update => write_update, read_decay => read_decay, anti_loop => anti_loop);
        c.validate()?;
        Ok(c)
    }
}

/// Which navigator runs, on which observations, with which text encoder (shared by `eval`,
/// `compare` and `show`).
#[derive(clap::Args)]
pub struct ModelArgs {
    /// Navigator folder: config.json + model.safetensors (default: models/<task>-semantic-small).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Observations: `semantic[:FILE]`, `synthetic[:SEED]` or `upstream:DIR` (default: what the model's config names).
    #[arg(long)]
    pub features: Option<String>,
    /// Text-encoder folder with tokenizer.json (default: $DART_VLN_TEXT_ENCODER, ../shared/models/minilm-l6, or the cache's minilm-l6).
    #[arg(long, value_name = "DIR")]
    pub text_encoder: Option<PathBuf>,
}

impl ModelArgs {
    pub fn model_dir(&self, task: Task) -> PathBuf {
        self.model
            .clone()
            .unwrap_or_else(|| crate::session::default_model(task))
    }

    /// Opens the session of `task`/`split` with these model arguments.
    pub fn session(
        &self,
        ctx: &Ctx,
        task: Task,
        split: &str,
        limit: Option<usize>,
        shard: Option<Shard>,
    ) -> anyhow::Result<Session> {
        Session::open(
            ctx,
            &SessionSpec {
                task,
                split,
                model_dir: &self.model_dir(task),
                features: self.features.as_deref(),
                text_encoder: self.text_encoder.as_deref(),
                limit,
                shard,
            },
        )
    }
}

/// A derived-perception setting (what `features build` and `train` build or train on).
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Setting {
    /// REVERIE line-of-sight objects, geometry, MiniLM names.
    Semantic,
    /// Per-view captions, detections and room labels, on top of the semantic setting.
    Captions,
    /// The caption setting without room labels (an ablation).
    CaptionsNorooms,
}
