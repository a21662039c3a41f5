//! A session: the episodes of a task/split, the scan graphs, a navigator package (model,
//! observation setting, text encoder) and the loop that runs them, with journals. Every command
//! that runs the navigator (`eval`, `compare`, `show`) opens one; none opens the parts itself.

use crate::ctx::Ctx;
use anyhow::{bail, Context};
use candle_core::Device;
use gridmm::{GridMM, GridMMConfig};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use vln_data::Task;
use vln_nav::{EncodedText, EpisodeResult, ModelPackage, Navigator};
use vln_observe::ObservationSource;
use vln_scans::ScanSet;
use vln_tasks::{tokenize::InstructionTokenizer, Episode};

/// The shipped model of a task (`models/<name>` beside the working directory or in the
/// checkout this binary was built from); both read the caption setting.
pub fn default_model(task: Task) -> PathBuf {
    let name = match task {
        Task::R2r => "r2r-captions-small",
        Task::Reverie => "reverie-captions-small",
    };
    let here = PathBuf::from("models").join(name);
    if here.is_dir() {
        return here;
    }
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../models")
        .join(name)
}

/// Builds the observation source named by `spec`; `needed` are the scans the run will visit
/// (a cache built on demand covers those).
pub fn observations(
    ctx: &Ctx,
    spec: &str,
    scans: &Arc<ScanSet>,
    needed: &[String],
    cfg: &GridMMConfig,
) -> anyhow::Result<Box<dyn ObservationSource>> {
    let (kind, arg) = spec.split_once(':').unwrap_or((spec, ""));
    if let Some(parts) = vln_semantic::CaptionParts::from_name(kind) {
        let path = (!arg.is_empty()).then(|| PathBuf::from(arg));
        let f = crate::feature_cache::open_captions(ctx, path.as_deref(), needed)?;
        return Ok(Box::new(f.with_parts(parts)));
    }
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
            Ok(Box::new(crate::feature_cache::open(ctx, path.as_deref())?))
        }
        other => bail!(
            "unknown observation setting {other:?}: expected semantic[:FILE], {}, synthetic[:SEED] or upstream:DIR",
            vln_semantic::CaptionParts::names().map(|n| format!("{n}[:FILE]")).collect::<Vec<_>>().join(", ")
        ),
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

/// What a session is opened on.
pub struct SessionSpec<'a> {
    pub task: Task,
    /// `val_seen`, `val_unseen`, `train`, ...
    pub split: &'a str,
    /// Navigator package folder (see [`ModelPackage`]).
    pub model_dir: &'a Path,
    /// Observation setting; `None` = the one the package names (else `synthetic`).
    pub features: Option<&'a str>,
    /// Text-encoder folder; `None` = the usual lookup (`vln_data::locate_text_encoder`).
    pub text_encoder: Option<&'a Path>,
    /// Only the first N episodes of the split.
    pub limit: Option<usize>,
    /// Only this shard of those.
    pub shard: Option<Shard>,
}

/// Everything a run of one or more variants shares.
pub struct Session {
    pub episodes: Vec<Episode>,
    pub scans: Arc<ScanSet>,
    pub model: GridMM,
    /// The package's ensemble members ([`Navigator::members`]; empty for one model).
    pub members: Vec<GridMM>,
    pub package: ModelPackage,
    pub observations: Box<dyn ObservationSource>,
    pub tokenizer: InstructionTokenizer,
    /// The frozen MiniLM encoder, for models that take text features.
    pub text_features: Option<vln_text::MiniLmText>,
    /// Disk cache of this split's instruction features ([`vln_text::split_cache_file`]).
    text_cache: Option<PathBuf>,
    /// SHA-256 of `model.safetensors`, then of each ensemble member's file, read once (part of
    /// every variant's run id).
    weights_sha256: String,
    /// Episodes per lockstep batch in [`Self::run`] (1 = one episode per model call).
    pub batch: usize,
    /// The STOP critic and the SHA-256 of its file, when the `stop_head` rule is set
    /// ([`Self::load_stop_head`]).
    stop_head: Option<(vln_nav::StopHead, String)>,
}

impl Session {
    pub fn open(ctx: &Ctx, spec: &SessionSpec<'_>) -> anyhow::Result<Self> {
        let SessionSpec {
            task,
            split,
            model_dir,
            features,
            text_encoder,
            limit,
            shard,
        } = *spec;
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
        let model = package.load_model(model_dir, &Device::Cpu)?;
        let members = package.load_members(model_dir, &Device::Cpu)?;
        let setting = features
            .map(String::from)
            .or_else(|| package.features.clone())
            .unwrap_or_else(|| "synthetic".into());
        let mut needed: Vec<String> = episodes.iter().map(|e| e.scan.clone()).collect();
        needed.sort();
        needed.dedup();
        let observations = observations(ctx, &setting, &scans, &needed, &package.model)?;
        let enc = vln_data::locate_text_encoder(text_encoder)?;
        let tokenizer = InstructionTokenizer::from_file(&enc.join("tokenizer.json"))?;
        let (text_features, text_cache) = if package.model.text_feature_size > 0 {
            (
                Some(vln_text::MiniLmText::load(&enc)?),
                Some(vln_text::split_cache_file(task, split, &enc)?),
            )
        } else {
            (None, None)
        };
        let mut weights_sha256 = vln_data::io::sha256_file(&ModelPackage::weights_path(model_dir))?;
        for path in package.member_paths(model_dir)? {
            weights_sha256.push('+');
            weights_sha256.push_str(&vln_data::io::sha256_file(&path)?);
        }
        Ok(Session {
            text_features,
            text_cache,
            episodes,
            scans,
            model,
            members,
            package,
            observations,
            tokenizer,
            weights_sha256,
            batch: 1,
            stop_head: None,
        })
    }

    /// Loads the STOP critic of the package in `model_dir` when the package's (or the
    /// flags') `stop_head` rule is set; without the rule, none is used.
    pub fn load_stop_head(&mut self, model_dir: &Path) -> anyhow::Result<()> {
        self.stop_head = match self.package.load_stop_head(model_dir)? {
            Some(head) => {
                let file = model_dir.join(vln_nav::stop_head::STOP_HEAD_FILE);
                Some((head, vln_data::io::sha256_file(&file)?))
            }
            None => None,
        };
        Ok(())
    }

    pub fn navigator(&self, dart: dart::DartConfig) -> Navigator<'_> {
        Navigator {
            model: &self.model,
            members: &self.members,
            scans: &self.scans,
            observations: self.observations.as_ref(),
            tokenizer: &self.tokenizer,
            text_features: self
                .text_features
                .as_ref()
                .map(|t| t as &dyn vln_text::TextFeatures),
            cfg: self.package.nav_config(dart),
            stop_head: self.stop_head.as_ref().map(|(h, _)| h),
        }
    }

    /// The observation setting as reports print it: the source's own description, plus the
    /// instruction- and room-match columns when the package appends them (they change what the
    /// model sees).
    pub fn observations_summary(&self) -> String {
        let mut d = self.observations.setting();
        if !self.package.view_text_match.is_empty() {
            d.push_str("; plus per-view instruction-match columns (cosines of the caption and crop captions with each step of the instruction)");
        }
        if !self.package.view_room_match.is_empty() {
            d.push_str("; plus per-view room-match columns (whether the instruction names the view's room labels: anywhere, in its first step, in its last)");
        }
        if self.package.view_text_profile {
            d.push_str("; plus per-view instruction-profile columns (the same cosines at 1/4, 1/2 and 3/4 of the instruction's steps)");
        }
        d
    }

    /// The model folder as reports name it, with its decoding rule where that is not
    /// upstream's plain argmax.
    pub fn model_summary(&self, model_dir: &Path) -> String {
        let mut rules = Vec::new();
        if let Some(p) = self.package.stop_threshold {
            rules.push(format!("STOP wherever its probability reaches {p}"));
        }
        if let Some(k) = self.package.stop_patience {
            rules.push(format!(
                "end after {k} decisions without a new best STOP probability"
            ));
        }
        if let Some(g) = self.package.distance_penalty {
            rules.push(format!(
                "node probabilities lowered by {g} per metre of walk"
            ));
        }
        if let Some(p) = self.package.stop_head {
            rules.push(format!(
                "STOP wherever the STOP critic gives success at least {p}"
            ));
        }
        let upstream_limit = vln_nav::NavConfig::default().max_action_len;
        if self.package.max_action_len != upstream_limit {
            rules.push(format!(
                "at most {} decisions, upstream {upstream_limit}",
                self.package.max_action_len
            ));
        }
        let mut name = model_dir.display().to_string();
        if !self.members.is_empty() {
            name.push_str(&format!(
                " (an ensemble of {} weights, mean of their scores)",
                1 + self.members.len()
            ));
        }
        match rules.is_empty() {
            true => name,
            false => format!("{name} (decoding: {})", rules.join("; ")),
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
        h.update(nav.cfg.fingerprint().as_bytes());
        if let Some((_, sha)) = &self.stop_head {
            h.update(sha.as_bytes());
        }
        Ok(h.finalize()
            .iter()
            .take(8)
            .map(|b| format!("{b:02x}"))
            .collect())
    }

    /// Encodes every instruction once (in parallel), in split order. Features of a text
    /// encoder come from the split's disk cache where it has them; the ones it lacks are
    /// encoded and the cache saved, so a second run encodes nothing. The cache holds exactly
    /// what the encoder gives (f16, as kept in memory), so results do not depend on it.
    pub fn encode_all(&self, nav: &Navigator<'_>) -> anyhow::Result<Vec<EncodedText>> {
        let disk = self.text_features.as_ref().zip(self.text_cache.as_ref());
        let max_len = nav
            .cfg
            .max_instr_len
            .min(self.model.config().max_position_embeddings);
        if let Some((text, path)) = disk {
            // A model that matches views against the instruction's steps encodes those too.
            let mut steps: Vec<String> = if nav.cfg.view_text_match.is_empty() {
                Vec::new()
            } else {
                self.episodes
                    .iter()
                    .flat_map(|e| vln_text::sub_instructions(&e.instruction))
                    .collect()
            };
            steps.sort();
            steps.dedup();
            let texts: Vec<&str> = self
                .episodes
                .iter()
                .map(|e| e.instruction.as_str())
                .collect();
            let steps: Vec<&str> = steps.iter().map(String::as_str).collect();
            // One read of the file for both lists (a one-step instruction is in both).
            let wanted: Vec<&str> = texts.iter().chain(&steps).copied().collect();
            text.load_disk(path, &wanted, max_len)
                .with_context(|| format!("reading the text cache {}", path.display()))?;
            let found = |list: &[&str]| list.iter().filter(|t| text.contains(t, max_len)).count();
            tracing::info!(
                "text cache {}: {} of {} instructions found{}",
                path.display(),
                found(&texts),
                texts.len(),
                if steps.is_empty() {
                    String::new()
                } else {
                    format!(", {} of {} instruction steps", found(&steps), steps.len())
                }
            );
            let loaded = text.cached();
            let encoded = self.encode_episodes(nav)?;
            let new = text.cached() - loaded;
            if new > 0 {
                text.save_disk(path, max_len)
                    .with_context(|| format!("writing the text cache {}", path.display()))?;
                tracing::info!(
                    "text cache: {new} texts (instructions and their steps) encoded and saved"
                );
            }
            return Ok(encoded);
        }
        self.encode_episodes(nav)
    }

    fn encode_episodes(&self, nav: &Navigator<'_>) -> anyhow::Result<Vec<EncodedText>> {
        Ok(self
            .episodes
            .par_iter()
            .map(|ep| nav.encode_text(ep))
            .collect::<Result<Vec<_>, _>>()?)
    }

    /// Runs every episode with pre-encoded instructions (lockstep batches of [`Self::batch`],
    /// batches in parallel) and returns the results in split order.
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
        let bar = progress_bar(self.episodes.len(), label, quiet);
        bar.set_position(done.len() as u64);
        // Lockstep batches of one instruction length, run in parallel; batch 1 = one episode
        // per group. Each finished batch is journaled at once.
        let lens: Vec<usize> = todo
            .iter()
            .map(|&i| texts[i].ctx.txt_embeds.dim(1))
            .collect::<Result<_, _>>()?;
        let groups: Vec<Vec<usize>> = vln_nav::lockstep_groups(&lens, self.batch)
            .into_iter()
            .map(|g| g.into_iter().map(|k| todo[k]).collect())
            .collect();
        let new: Vec<Vec<EpisodeResult>> = groups
            .par_iter()
            .map(|g| -> anyhow::Result<Vec<EpisodeResult>> {
                let rs = if g.len() == 1 {
                    vec![nav.run(&self.episodes[g[0]], &texts[g[0]])?]
                } else {
                    let eps: Vec<&Episode> = g.iter().map(|&i| &self.episodes[i]).collect();
                    let ts: Vec<&EncodedText> = g.iter().map(|&i| &texts[i]).collect();
                    nav.run_batch(&eps, &ts)?
                };
                if let Some(w) = &writer {
                    for r in &rs {
                        w.append(r)?;
                    }
                }
                bar.inc(rs.len() as u64);
                Ok(rs)
            })
            .collect::<anyhow::Result<_>>()?;
        let new = new.into_iter().flatten();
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

    /// Runs every episode alone (batch 1) with its per-decision trace, in split order; with
    /// `keep_states`, each decision also keeps the STOP critic's input. No journal: a trace is
    /// for reading decisions, and a split's run takes minutes.
    pub fn run_traced(
        &self,
        nav: &Navigator<'_>,
        texts: &[EncodedText],
        label: &str,
        quiet: bool,
        keep_states: bool,
    ) -> anyhow::Result<Vec<(EpisodeResult, Vec<vln_nav::StepTrace>)>> {
        let bar = progress_bar(self.episodes.len(), label, quiet);
        let out = self
            .episodes
            .par_iter()
            .zip(texts)
            .map(|(e, t)| {
                let r = match keep_states {
                    true => nav.run_collecting(e, t)?,
                    false => nav.run_traced(e, t)?,
                };
                bar.inc(1);
                Ok(r)
            })
            .collect::<anyhow::Result<_>>();
        bar.finish_and_clear();
        out
    }
}

/// The progress bar of a run of `n` episodes labelled `label` (hidden when `quiet`).
fn progress_bar(n: usize, label: &str, quiet: bool) -> ProgressBar {
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(n as u64)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:>16} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_message(label.to_string());
    bar
}
