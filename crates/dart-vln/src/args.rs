//! Flag groups that several commands share: the DART controls (every hyper-parameter and
//! switch) and the navigator (model folder, observation setting, text encoder).

use crate::ctx::Ctx;
use crate::session::{Session, SessionSpec, Shard};
use dart::{DartConfig, Variant};
use std::path::PathBuf;
use vln_data::Task;
use vln_metrics::bootstrap::Resampling;

/// DART controls: a named variant, then any hyper-parameter or switch overridden by flag.
/// Defaults are the paper's values (β_rev 0.06; the upstream code default is 0.0).
///
/// Every flag takes a comma-separated list: `eval` and `compare` accept one value per flag,
/// `sweep` runs the grid of all combinations ([`DartArgs::grid`]).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct DartArgs {
    /// λ of the read-side decay exp(−λ·age) [0.12].
    #[arg(long, value_delimiter = ',')]
    pub decay_lambda: Vec<f64>,
    /// α of the read-side repeat factor 1 − α·c/(c+1) [0.15].
    #[arg(long, value_delimiter = ',')]
    pub repeat_weight: Vec<f64>,
    /// Lower clamp of memory weights, wmin [0.35] (also the floor at which `decay-prune` drops a slot).
    #[arg(long, value_delimiter = ',')]
    pub min_mem_weight: Vec<f64>,
    /// Upper clamp of memory weights, wmax [1.0].
    #[arg(long, value_delimiter = ',')]
    pub max_mem_weight: Vec<f64>,
    /// β_back: penalty when a candidate's first hop is the node just left [0.22].
    #[arg(long, value_delimiter = ',')]
    pub backtrack_penalty: Vec<f64>,
    /// β_rev: penalty when the first hop was visited ≥ k times [0.06; upstream code: 0.0].
    #[arg(long, value_delimiter = ',')]
    pub revisit_penalty: Vec<f64>,
    /// k of the revisit penalty [2].
    #[arg(long, value_delimiter = ',')]
    pub revisit_thresh: Vec<u32>,
    /// First decision step (0-based) at which anti-loop applies [1].
    #[arg(long, value_delimiter = ',')]
    pub anti_loop_min_step: Vec<usize>,
    /// Write gate g0 [0.15].
    #[arg(long, value_delimiter = ',')]
    pub base_gate: Vec<f64>,
    /// Write gate λn (novelty) [0.35].
    #[arg(long, value_delimiter = ',')]
    pub novelty_weight: Vec<f64>,
    /// Write gate λa (age) [0.20].
    #[arg(long, value_delimiter = ',')]
    pub age_weight: Vec<f64>,
    /// Write gate λc (repeats) [0.15].
    #[arg(long, value_delimiter = ',')]
    pub gate_repeat_weight: Vec<f64>,
    /// Write gate gmin [0.05].
    #[arg(long, value_delimiter = ',')]
    pub min_gate: Vec<f64>,
    /// Write gate gmax [0.85].
    #[arg(long, value_delimiter = ',')]
    pub max_gate: Vec<f64>,
    /// Write gate T_max in steps [20].
    #[arg(long, value_delimiter = ',')]
    pub gate_age_horizon: Vec<u32>,
    /// Write gate r_match in metres [0.75].
    #[arg(long, value_delimiter = ',')]
    pub match_radius: Vec<f32>,
    /// Force the write-side update gate on or off (overrides the variant).
    #[arg(long, value_delimiter = ',')]
    pub write_update: Vec<bool>,
    /// Force the read-side decay on or off (overrides the variant).
    #[arg(long, value_delimiter = ',')]
    pub read_decay: Vec<bool>,
    /// Force anti-loop on or off (overrides the variant).
    #[arg(long, value_delimiter = ',')]
    pub anti_loop: Vec<bool>,
    /// Force pruning of floored slots from the readout on or off (overrides the variant).
    #[arg(long, value_delimiter = ',')]
    pub read_prune: Vec<bool>,
}

/// How one flag value sets a [`DartConfig`].
type SetConfig = Box<dyn Fn(&mut DartConfig)>;

/// One flag of [`DartArgs`] that was given: its values, and how each sets a [`DartConfig`].
struct Axis {
    flag: String,
    values: Vec<(String, SetConfig)>,
}

/// One setting of a [`DartArgs::grid`]: the flag values that make it, and its configuration.
#[derive(Debug, Clone)]
pub struct GridPoint {
    /// `(flag, value)` of every flag with more than one value, in flag order.
    pub varied: Vec<(String, String)>,
    pub config: DartConfig,
}

impl GridPoint {
    /// `--decay-lambda 0.05 --backtrack-penalty 0.4` (or "defaults" for a grid of one).
    pub fn label(&self) -> String {
        if self.varied.is_empty() {
            return "defaults".into();
        }
        let parts: Vec<String> = self
            .varied
            .iter()
            .map(|(f, v)| format!("{f} {v}"))
            .collect();
        parts.join(" ")
    }
}

impl DartArgs {
    /// The given flags in declaration order (the one list of DART flags and their fields).
    fn axes(&self) -> Vec<Axis> {
        let mut out = Vec::new();
        macro_rules! axes {
            ($($field:ident => $target:ident),* $(,)?) => { $(
                if !self.$field.is_empty() {
                    out.push(Axis {
                        flag: format!("--{}", stringify!($field).replace('_', "-")),
                        values: self.$field.iter().map(|&v| {
                            let set: SetConfig =
                                Box::new(move |c: &mut DartConfig| c.$target = v);
                            (v.to_string(), set)
                        }).collect(),
                    });
                }
            )* };
        }
        axes!(decay_lambda => decay_lambda, repeat_weight => repeat_weight, min_mem_weight => min_mem_weight,
             max_mem_weight => max_mem_weight, backtrack_penalty => backtrack_penalty, revisit_penalty => revisit_penalty,
             revisit_thresh => revisit_thresh, anti_loop_min_step => min_step, base_gate => base_gate,
             novelty_weight => novelty_weight, age_weight => age_weight, gate_repeat_weight => gate_repeat_weight,
             min_gate => min_gate, max_gate => max_gate, gate_age_horizon => gate_age_horizon, match_radius => match_radius,
             write_update => write_update, read_decay => read_decay, anti_loop => anti_loop, read_prune => read_prune);
        out
    }

    /// The configuration for `variant` with every given flag applied on top; a flag with more
    /// than one value is an error here (a grid is `sweep`'s).
    pub fn config(&self, variant: Variant) -> anyhow::Result<DartConfig> {
        let mut c = DartConfig::for_variant(variant);
        for axis in self.axes() {
            if axis.values.len() > 1 {
                anyhow::bail!(
                    "{} has {} values; a grid of settings is run by `dart-vln sweep`",
                    axis.flag,
                    axis.values.len()
                );
            }
            (axis.values[0].1)(&mut c);
        }
        c.validate()?;
        Ok(c)
    }

    /// Every combination of the given values on top of `variant`, the last flag varying
    /// fastest. Each is validated; an invalid one is an error naming its flags.
    pub fn grid(&self, variant: Variant) -> anyhow::Result<Vec<GridPoint>> {
        let axes = self.axes();
        let mut points = vec![GridPoint {
            varied: Vec::new(),
            config: DartConfig::for_variant(variant),
        }];
        for axis in &axes {
            let mut next = Vec::with_capacity(points.len() * axis.values.len());
            for p in &points {
                for (label, set) in &axis.values {
                    let mut q = p.clone();
                    set(&mut q.config);
                    if axis.values.len() > 1 {
                        q.varied.push((axis.flag.clone(), label.clone()));
                    }
                    next.push(q);
                }
            }
            points = next;
        }
        for p in &points {
            p.config
                .validate()
                .map_err(|e| anyhow::anyhow!("sweep setting {}: {e}", p.label()))?;
        }
        Ok(points)
    }
}

/// The paired bootstrap of a report's intervals (`compare`, `sweep`).
#[derive(clap::Args, Clone, Copy)]
pub struct BootstrapArgs {
    /// Bootstrap resamples.
    #[arg(long = "resamples", default_value_t = Resampling::DEFAULT.resamples)]
    resamples: usize,
    /// Bootstrap seed.
    #[arg(long = "seed", default_value_t = Resampling::DEFAULT.seed)]
    seed: u64,
}

impl BootstrapArgs {
    pub fn resampling(&self) -> Resampling {
        Resampling {
            resamples: self.resamples,
            seed: self.seed,
        }
    }
}

/// Which navigator runs, on which observations, with which text encoder (shared by `eval`,
/// `compare` and `show`).
#[derive(clap::Args)]
pub struct ModelArgs {
    /// Navigator folder: config.json + model.safetensors (default: the shipped model of the task, models/r2r-captions-small or models/reverie-captions-small).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Observations: `semantic[:FILE]`, `synthetic[:SEED]` or `upstream:DIR` (default: what the model's config names).
    #[arg(long)]
    pub features: Option<String>,
    /// Text-encoder folder with tokenizer.json (default: $DART_VLN_TEXT_ENCODER, ../shared/models/minilm-l6, or the cache's minilm-l6).
    #[arg(long, value_name = "DIR")]
    pub text_encoder: Option<PathBuf>,
    /// Episodes per lockstep batch: each decision step of a batch is one padded model call
    /// (instructions of one length share a batch). Results equal batch 1's; only speed differs.
    #[arg(long, default_value_t = DEFAULT_BATCH, value_name = "N")]
    pub batch: usize,
    /// STOP wherever STOP's probability reaches P, even where a node scores higher (default: the model's config.json `stop_threshold`; `off` = upstream's plain argmax).
    #[arg(long, value_name = "P|off", value_parser = parse_stop_threshold)]
    pub stop_threshold: Option<OffOr<f32>>,
    /// Decisions before an episode ends on its best-STOP node (default: the model's config.json `max_action_len`; upstream's is 15).
    #[arg(long, value_name = "N", value_parser = parse_max_action_len)]
    pub max_action_len: Option<usize>,
    /// End an episode (on its best-STOP node, as at the decision limit) after K decisions without a new best STOP probability (default: the model's config.json `stop_patience`; `off` = upstream: STOP or the limit only).
    #[arg(long, value_name = "K|off", value_parser = parse_stop_patience)]
    pub stop_patience: Option<OffOr<usize>>,
    /// Lower each node's probability by G per metre of the walk to it on the explored graph before the argmax (STOP: no walk, never lowered) (default: the model's config.json `distance_penalty`; `off` = upstream).
    #[arg(long, value_name = "G|off", value_parser = parse_distance_penalty)]
    pub distance_penalty: Option<OffOr<f32>>,
    /// STOP wherever the model's STOP critic (`stop-head.safetensors`, from `train-stop-head`) gives stopping here a success probability of at least P (default: the model's config.json `stop_head`; `off` = the navigator's own STOP score only).
    #[arg(long, value_name = "P|off", value_parser = parse_stop_threshold)]
    pub stop_head: Option<OffOr<f32>>,
}

/// A flag value that is a number or none (`off`), for the decoding rules whose default is the
/// model's config.json.
#[derive(Debug, Clone, Copy)]
pub struct OffOr<T>(pub Option<T>);

/// Parses `off` or a `T` that passes `valid` (`expected` names the valid values).
fn parse_off_or<T: std::str::FromStr>(
    s: &str,
    valid: impl Fn(&T) -> bool,
    expected: &str,
) -> Result<OffOr<T>, String> {
    if s == "off" {
        return Ok(OffOr(None));
    }
    parse_valid(s, valid, &format!("{expected} or `off`")).map(|v| OffOr(Some(v)))
}

/// Parses a `T` that passes `valid` (`expected` names the valid values).
fn parse_valid<T: std::str::FromStr>(
    s: &str,
    valid: impl Fn(&T) -> bool,
    expected: &str,
) -> Result<T, String> {
    match s.parse::<T>() {
        Ok(v) if valid(&v) => Ok(v),
        _ => Err(format!("{s:?}: expected {expected}")),
    }
}

fn is_probability(p: &f32) -> bool {
    *p > 0.0 && *p <= 1.0
}

fn parse_stop_threshold(s: &str) -> Result<OffOr<f32>, String> {
    parse_off_or(s, is_probability, "a probability in (0, 1]")
}

/// A probability in (0, 1] (no `off`), e.g. the threshold `train-stop-head` writes.
pub(crate) fn parse_probability(s: &str) -> Result<f32, String> {
    parse_valid(s, is_probability, "a probability in (0, 1]")
}

/// A number of decisions: at least one.
const DECISIONS: &str = "a number of decisions (at least 1)";

fn parse_stop_patience(s: &str) -> Result<OffOr<usize>, String> {
    parse_off_or(s, |k: &usize| *k >= 1, DECISIONS)
}

fn parse_max_action_len(s: &str) -> Result<usize, String> {
    parse_valid(s, |n: &usize| *n >= 1, DECISIONS)
}

fn parse_distance_penalty(s: &str) -> Result<OffOr<f32>, String> {
    parse_off_or(
        s,
        |g: &f32| g.is_finite() && *g > 0.0,
        "a positive probability per metre",
    )
}

/// Default `--batch`: see the README's latency table for how it was chosen.
pub const DEFAULT_BATCH: usize = 8;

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
        if self.batch == 0 {
            anyhow::bail!("--batch 0: at least one episode per batch is needed");
        }
        let mut s = Session::open(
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
        )?;
        s.batch = self.batch;
        if let Some(OffOr(p)) = self.stop_threshold {
            s.package.stop_threshold = p;
        }
        if let Some(n) = self.max_action_len {
            s.package.max_action_len = n;
        }
        if let Some(OffOr(k)) = self.stop_patience {
            s.package.stop_patience = k;
        }
        if let Some(OffOr(g)) = self.distance_penalty {
            s.package.distance_penalty = g;
        }
        if let Some(OffOr(p)) = self.stop_head {
            s.package.stop_head = p;
        }
        s.load_stop_head(&self.model_dir(task))?;
        Ok(s)
    }
}

/// A derived-perception setting (what `features build` and `train` build or train on):
/// `semantic` (REVERIE line-of-sight objects, geometry, MiniLM names), or a caption setting
/// named by [`vln_semantic::CaptionParts`] (per-view captions, detections and room labels on
/// top of the semantic setting, or the parts of it the name keeps).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Setting {
    Semantic,
    Captions(vln_semantic::CaptionParts),
}

impl std::str::FromStr for Setting {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "semantic" {
            return Ok(Setting::Semantic);
        }
        vln_semantic::CaptionParts::from_name(s)
            .map(Setting::Captions)
            .ok_or_else(|| {
                let names: Vec<&str> = vln_semantic::CaptionParts::names().collect();
                format!("unknown setting {s:?}: semantic, {}", names.join(", "))
            })
    }
}
