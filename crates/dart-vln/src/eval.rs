//! `dart-vln eval`: run one DART variant of a navigator over a split and write its trajectories.

use crate::dart_args::DartArgs;
use crate::score::write_atomic;
use crate::Ctx;
use anyhow::{bail, Context};
use candle_core::Device;
use dart::Variant;
use gridmm::{GridMM, GridMMConfig};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::Deserialize;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use vln_data::Task;
use vln_nav::{EncodedText, EpisodeResult, NavConfig, Navigator};
use vln_observe::ObservationSource;
use vln_scans::ScanSet;
use vln_tasks::{tokenize::InstructionTokenizer, Episode};

/// A navigator folder: `config.json` + `model.safetensors` (+ a model card).
#[derive(Debug, Clone, Deserialize)]
pub struct ModelPackage {
    pub model: GridMMConfig,
    #[serde(default = "default_max_action_len")]
    pub max_action_len: usize,
    #[serde(default = "default_max_instr_len")]
    pub max_instr_len: usize,
    /// Observation setting the model was trained on (`synthetic:SEED`, `upstream:DIR`, ...).
    #[serde(default)]
    pub features: Option<String>,
    #[serde(skip)]
    pub dir: PathBuf,
}

fn default_max_action_len() -> usize {
    15
}

fn default_max_instr_len() -> usize {
    200
}

impl ModelPackage {
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join("config.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read model config {}", path.display()))?;
        let mut p: ModelPackage = serde_json::from_str(&text)
            .with_context(|| format!("{}: malformed model config", path.display()))?;
        p.dir = dir.to_path_buf();
        Ok(p)
    }

    pub fn load(&self) -> anyhow::Result<GridMM> {
        let w = self.dir.join("model.safetensors");
        GridMM::load(&self.model, &w, &Device::Cpu)
            .with_context(|| format!("loading {}", w.display()))
    }
}

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Benchmark: r2r or reverie.
    #[arg(long, default_value = "r2r")]
    pub task: Task,
    /// Split: val_seen, val_unseen (or train).
    #[arg(long, default_value = "val_unseen")]
    pub split: String,
    /// DART variant: baseline, update-only, decay-only, full-mode, decay+anti-loop, anti-loop.
    #[arg(long, default_value = "baseline")]
    pub variant: Variant,
    #[command(flatten)]
    pub m: ModelArgs,
    /// Leaderboard-format trajectories are written here.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Only the first N episodes of the split.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Run only shard K of N (0 ≤ K < N): episodes whose split index ≡ K mod N.
    #[arg(long, value_name = "K/N")]
    pub shard: Option<Shard>,
    #[command(flatten)]
    pub dart: DartArgs,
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
            .unwrap_or_else(|| crate::compare::default_model(task))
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
            task,
            split,
            &self.model_dir(task),
            self.features.as_deref(),
            self.text_encoder.as_deref(),
            limit,
            shard,
        )
    }
}

/// Builds the observation source named by `spec`.
pub fn observations(
    ctx: &Ctx,
    spec: &str,
    scans: &Arc<ScanSet>,
    cfg: &GridMMConfig,
) -> anyhow::Result<Box<dyn ObservationSource>> {
    let (kind, arg) = spec.split_once(':').unwrap_or((spec, ""));
    match kind {
        "synthetic" => {
            let seed = if arg.is_empty() { 0 } else { arg.parse().with_context(|| format!("bad synthetic seed {arg:?}"))? };
            Ok(Box::new(vln_observe::synthetic::SyntheticObservations {
                scans: scans.clone(),
                view_dim: cfg.image_feat_size,
                grid_dim: cfg.grid_feat_size,
                obj_dim: (cfg.obj_feat_size > 0).then_some(cfg.obj_feat_size),
                seed,
            }))
        }
        "upstream" => {
            if arg.is_empty() {
                bail!("--features upstream:DIR needs the folder of the upstream HDF5 files");
            }
            let opts = vln_observe::hdf5::UpstreamOptions {
                view_dim: cfg.image_feat_size,
                grid_dim: cfg.grid_feat_size,
                obj_dim: cfg.obj_feat_size.max(1),
                scans: Some(scans.clone()),
                ..Default::default()
            };
            Ok(Box::new(vln_observe::hdf5::UpstreamFeatures::open(Path::new(arg), opts)?))
        }
        "semantic" => {
            let path = (!arg.is_empty()).then(|| PathBuf::from(arg));
            Ok(Box::new(crate::features::open_semantic(ctx, path.as_deref())?))
        }
        other => bail!("unknown observation setting {other:?}: expected semantic[:FILE], synthetic[:SEED] or upstream:DIR"),
    }
}

/// `K/N`: the episodes whose index in the split is ≡ K (mod N), 0 ≤ K < N.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub k: usize,
    pub n: usize,
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("bad shard {s:?}: expected K/N with 0 <= K < N, e.g. 0/4");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (k, n): (usize, usize) = (
            k.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if n == 0 || k >= n {
            return Err(bad());
        }
        Ok(Shard { k, n })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.k, self.n)
    }
}

/// Everything a run of one or more variants shares.
pub struct Session {
    pub episodes: Vec<Episode>,
    pub scans: Arc<ScanSet>,
    pub model: GridMM,
    pub package: ModelPackage,
    pub observations: Box<dyn ObservationSource>,
    pub tokenizer: InstructionTokenizer,
    /// The frozen MiniLM encoder, for models that take text features.
    pub text_features: Option<vln_train::MiniLmText>,
    /// SHA-256 of `model.safetensors`, read once (part of every variant's run id).
    weights_sha256: String,
}

impl Session {
    #[allow(clippy::too_many_arguments)]
    pub fn open(
        ctx: &Ctx,
        task: Task,
        split: &str,
        model_dir: &Path,
        features: Option<&str>,
        text_encoder: Option<&Path>,
        limit: Option<usize>,
        shard: Option<Shard>,
    ) -> anyhow::Result<Self> {
        let data = ctx.data_dir()?;
        let mut episodes = vln_tasks::load_split(&data, task, split)?;
        if let Some(n) = limit {
            episodes.truncate(n);
        }
        if let Some(s) = shard {
            episodes = episodes
                .into_iter()
                .enumerate()
                .filter(|(i, _)| i % s.n == s.k)
                .map(|(_, e)| e)
                .collect();
        }
        let scans = Arc::new(ScanSet::new(data.connectivity_dir()));
        let package = ModelPackage::open(model_dir)?;
        let model = package.load()?;
        let spec = features
            .map(String::from)
            .or_else(|| package.features.clone())
            .unwrap_or_else(|| "synthetic".into());
        let observations = observations(ctx, &spec, &scans, &package.model)?;
        let enc = vln_data::locate_text_encoder(text_encoder)?;
        let tokenizer = InstructionTokenizer::from_file(&enc.join("tokenizer.json"))?;
        let text_features = if package.model.text_feature_size > 0 {
            Some(vln_train::MiniLmText::load(&enc).map_err(anyhow::Error::msg)?)
        } else {
            None
        };
        let w = package.dir.join("model.safetensors");
        let weights_sha256 = crate::data_cmd::sha256_file(&w)
            .with_context(|| format!("cannot read {}", w.display()))?;
        Ok(Session {
            text_features,
            episodes,
            scans,
            model,
            package,
            observations,
            tokenizer,
            weights_sha256,
        })
    }

    pub fn navigator(&self, dart: dart::DartConfig) -> Navigator<'_> {
        Navigator {
            model: &self.model,
            scans: &self.scans,
            observations: self.observations.as_ref(),
            tokenizer: &self.tokenizer,
            text_features: self
                .text_features
                .as_ref()
                .map(|t| t as &dyn vln_nav::TextFeatures),
            cfg: NavConfig {
                max_action_len: self.package.max_action_len,
                max_instr_len: self.package.max_instr_len,
                dart,
            },
        }
    }

    /// What makes this session's results what they are — the weights, the model config, the
    /// observation setting and the loop/DART settings of `nav` — as a short hash. Journals carry
    /// it, so resuming under another model or variant is refused.
    pub fn run_id(&self, nav: &Navigator<'_>) -> anyhow::Result<String> {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        h.update(self.weights_sha256.as_bytes());
        h.update(serde_json::to_vec(&self.package.model)?);
        h.update(self.observations.setting().as_bytes());
        h.update(format!("{:?}", nav.cfg).as_bytes());
        Ok(h.finalize()
            .iter()
            .take(8)
            .map(|b| format!("{b:02x}"))
            .collect())
    }

    /// Encodes every instruction once (in parallel), in split order.
    pub fn encode_all(&self, nav: &Navigator<'_>) -> anyhow::Result<Vec<EncodedText>> {
        Ok(self
            .episodes
            .par_iter()
            .map(|ep| nav.encode_text(ep))
            .collect::<Result<Vec<_>, _>>()?)
    }

    /// Runs every episode (in parallel) with pre-encoded instructions, in split order.
    ///
    /// With a `journal`, each finished episode is appended to it as one JSON line (flushed), and
    /// episodes already in it are not run again: an interrupted run resumes where it stopped.
    pub fn run(
        &self,
        nav: &Navigator<'_>,
        texts: &[EncodedText],
        label: &str,
        quiet: bool,
        journal: Option<&Path>,
    ) -> anyhow::Result<Vec<EpisodeResult>> {
        let run_id = self.run_id(nav)?;
        let done = match journal {
            Some(p) => crate::journal::resume(p, &self.episodes, Some(&run_id))?,
            None => Default::default(),
        };
        let writer = journal
            .map(|p| crate::journal::Appender::open(p, &run_id))
            .transpose()?;
        let todo: Vec<usize> = (0..self.episodes.len())
            .filter(|&i| !done.contains_key(&self.episodes[i].instr_id))
            .collect();
        let bar = if quiet {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(self.episodes.len() as u64)
        };
        bar.set_style(
            ProgressStyle::with_template(
                "{msg:>16} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar.set_message(label.to_string());
        bar.set_position(done.len() as u64);
        let new: Vec<EpisodeResult> = todo
            .par_iter()
            .map(|&i| -> anyhow::Result<EpisodeResult> {
                let r = nav.run(&self.episodes[i], &texts[i])?;
                if let Some(w) = &writer {
                    w.append(&r)?;
                }
                bar.inc(1);
                Ok(r)
            })
            .collect::<anyhow::Result<_>>()?;
        bar.finish_and_clear();
        let mut by_id = done;
        for r in new {
            by_id.insert(r.instr_id.clone(), r);
        }
        Ok(self
            .episodes
            .iter()
            .map(|e| by_id.remove(&e.instr_id).expect("every episode ran"))
            .collect())
    }
}

/// Leaderboard submission: `[{instr_id, trajectory: [[vp, heading, elevation], …], predObjId?}]`.
pub fn leaderboard_json(results: &[EpisodeResult]) -> serde_json::Value {
    serde_json::Value::Array(
        results
            .iter()
            .map(|r| {
                let traj: Vec<_> = r
                    .path
                    .iter()
                    .zip(&r.headings)
                    .map(|(vp, (h, e))| json!([vp, h, e]))
                    .collect();
                let mut o = json!({"instr_id": r.instr_id, "trajectory": traj});
                if let Some(obj) = &r.pred_obj_id {
                    o["predObjId"] = json!(obj);
                }
                o
            })
            .collect(),
    )
}

pub fn run(ctx: &Ctx, a: EvalArgs) -> anyhow::Result<()> {
    let session = a.m.session(ctx, a.task, &a.split, a.limit, a.shard)?;
    let cfg = a.dart.config(a.variant)?;
    let nav = session.navigator(cfg);
    let t0 = std::time::Instant::now();
    let texts = session.encode_all(&nav)?;
    let journal = a.out.with_extension("jsonl");
    let results = session.run(
        &nav,
        &texts,
        &a.variant.to_string(),
        ctx.quiet,
        Some(&journal),
    )?;
    let secs = t0.elapsed().as_secs_f64();
    let text = serde_json::to_vec(&leaderboard_json(&results))?;
    write_atomic(&a.out, &text)?;
    tracing::info!(
        "{} episodes of {} {} with variant {} ({}) in {:.1} s; trajectories in {}",
        results.len(),
        a.task,
        a.split,
        a.variant,
        session.observations.setting(),
        secs,
        a.out.display()
    );
    Ok(())
}
