//! A whole training run: inputs, text features, start or resume, then epochs of steps, each
//! followed by validation, a checkpoint and a log line.

use crate::error::io_err;
use crate::package::{has_checkpoint, keep_epoch};
use crate::progress::{batch_line, epoch_bar};
use crate::stream::Stream;
use crate::{
    fixed_subset, small_config, validate, zero_id_tokenizer, BatchStats, EpochLog, Hyper, Result,
    TrainCtx, TrainError, TrainOptions, TrainReport, TrainState, Trainer, ValScores,
};
use dart::{DartConfig, Variant};
use gridmm::GridMMConfig;
use std::time::Instant;
use vln_data::{DataDir, Task};
use vln_nav::ModelPackage;
use vln_observe::ObservationSource;
use vln_scans::ScanSet;
use vln_tasks::{tokenize::InstructionTokenizer, Episode};
use vln_text::MiniLmText;

/// Where progress lines go.
type Log<'l> = &'l mut (dyn FnMut(&str) + Send);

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

fn train_inner(opts: &TrainOptions, log: Log<'_>) -> Result<TrainReport> {
    let inputs = Inputs::load(opts)?;
    let text_secs = prepare_text(opts, &inputs, log)?;
    let (trainer, state) = start_or_resume(opts, &inputs.cfg, log)?;
    log(&format!(
        "model: {} parameters; {} training episodes, {} validation episodes",
        trainer.num_params(),
        inputs.train_eps.len(),
        inputs.val_eps.len()
    ));
    let epoch_size = opts.epoch_size.unwrap_or(inputs.train_eps.len()).max(1);
    let mut run = Run {
        opts,
        ctx: rollout_ctx(opts, &inputs),
        stream: Stream::new(&inputs.train_eps, opts.seed),
        trainer,
        state,
        epoch_size,
        total_steps: opts.epochs * epoch_size.div_ceil(opts.batch_size.max(1)),
    };
    let meta = trained_package(opts, run.trainer.cfg.clone());
    let log_path = opts.out_dir.join("train-log.jsonl");
    let mut logs = Vec::new();
    while run.state.epoch < opts.epochs {
        let epoch = run.state.epoch + 1;
        let (agg, secs) = run.train_epoch(epoch, log)?;
        let val = run.validate(&inputs)?;
        run.checkpoint(&meta, &inputs)?;
        let l = EpochLog::new(
            epoch,
            &agg,
            run.state.optimizer_steps,
            val,
            run.trainer.opt.lr,
            secs,
        );
        let line = l.append_to(&log_path)?;
        log(&format!("epoch {epoch} done: {line}"));
        logs.push(l);
    }
    Ok(TrainReport {
        epochs_done: run.state.epoch,
        logs,
        params: run.trainer.num_params(),
        out_dir: opts.out_dir.clone(),
        text_secs,
    })
}

/// Everything a run reads before its first step.
struct Inputs {
    /// The training split (its first `--limit` episodes).
    train_eps: Vec<Episode>,
    /// The fixed validation subset scored after every epoch.
    val_eps: Vec<Episode>,
    scans: ScanSet,
    obs: Box<dyn ObservationSource>,
    tok: InstructionTokenizer,
    text: MiniLmText,
    cfg: GridMMConfig,
    /// Instruction length the text features are computed (and cached) for.
    max_len: usize,
}

impl Inputs {
    /// Opens the splits, scans, semantic features and text encoder up front, so a missing file
    /// fails the run before any training time is spent.
    fn load(opts: &TrainOptions) -> Result<Self> {
        let data = DataDir::locate(None)?;
        let mut train_eps = vln_tasks::load_split(&data, opts.task, "train")?;
        let (val_all, held) = if opts.holdout_scans > 0 {
            let vln_tasks::HeldOut {
                kept,
                held_out: out,
                scans: held,
            } = vln_tasks::hold_out_scans(train_eps, opts.holdout_scans)?;
            tracing::info!(
                "held out of training, validated on: {} scans, {} episodes ({})",
                held.len(),
                out.len(),
                held.join(" ")
            );
            train_eps = kept;
            (out, held)
        } else {
            let val = vln_tasks::load_split(&data, opts.task, &opts.val_split)?;
            (val, Vec::new())
        };
        if let Some(n) = opts.limit {
            train_eps.truncate(n);
        }
        let scans = ScanSet::new(data.connectivity_dir());
        let n_own = train_eps.len();
        if opts.template_share > 0.0 {
            let more = template_share_episodes(&data, &scans, opts, &train_eps)?;
            tracing::info!(
                "{} template episodes mixed in ({:.0} % of the stream)",
                more.len(),
                100.0 * more.len() as f64 / (more.len() + n_own).max(1) as f64
            );
            train_eps.extend(more);
        }
        if let Some(extra) = &opts.extra_train {
            let held: Vec<&str> = held.iter().map(String::as_str).collect();
            let more = extra_episodes(&data, opts.task, extra, n_own, &held, opts.seed)?;
            tracing::info!(
                "{} {} train episodes mixed in ({:.0} % of the stream)",
                more.len(),
                extra.task.name(),
                100.0 * more.len() as f64 / (more.len() + train_eps.len()).max(1) as f64
            );
            train_eps.extend(more);
        }
        let val_eps = fixed_subset(&val_all, opts.val_episodes);
        let obs = opts.features.open()?;
        let tok = zero_id_tokenizer()?;
        let enc_dir = vln_data::locate_text_encoder(opts.text_encoder.as_deref())?;
        let text = MiniLmText::load(&enc_dir)?;
        let cfg = opts
            .model
            .clone()
            .unwrap_or_else(|| small_config(opts.task, &opts.features));
        let max_len = opts.max_instr_len.min(cfg.max_position_embeddings);
        Ok(Inputs {
            train_eps,
            val_eps,
            scans,
            obs,
            tok,
            text,
            cfg,
            max_len,
        })
    }
}

/// The episodes `--extra-train` adds to `n_own` of the run's task: a seeded subset of the other
/// task's train split (none in `held_scans`), sized to make up `extra.share` of the stream, as
/// episodes of `task` (ids prefixed with the other task's name, so they never collide).
fn extra_episodes(
    data: &DataDir,
    task: Task,
    extra: &crate::ExtraTrain,
    n_own: usize,
    held_scans: &[&str],
    seed: u64,
) -> Result<Vec<Episode>> {
    extra.check().map_err(crate::TrainError::Other)?;
    if extra.task == task || task != Task::R2r {
        return Err(crate::TrainError::Other(format!(
            "--extra-train {}: only REVERIE episodes can be mixed into an R2R run (a REVERIE run \
             needs a target object in every episode)",
            extra.task.name()
        )));
    }
    let mut eps: Vec<Episode> = vln_tasks::load_split(data, extra.task, "train")?
        .into_iter()
        .filter(|e| e.has_reference() && !held_scans.contains(&e.scan.as_str()))
        .collect();
    vln_rng::Rng::derive(seed, 0x45_58_54_52, 1).shuffle(&mut eps);
    let want = crate::options::share_count(extra.share, n_own);
    eps.truncate(want);
    let prefix = extra.task.name();
    Ok(eps
        .into_iter()
        .map(|e| Episode {
            instr_id: format!("{prefix}:{}", e.instr_id),
            path_id: format!("{prefix}:{}", e.path_id),
            obj_id: None,
            goals: vec![e.path.last().cloned().unwrap_or_default()],
            ..e
        })
        .collect())
}

/// The `--template-train` episodes of an R2R run: `template_share` of a stream made with the
/// run's `own` episodes, sampled in their scans (so never a held-out or val scan).
fn template_share_episodes(
    data: &DataDir,
    scans: &ScanSet,
    opts: &TrainOptions,
    own: &[Episode],
) -> Result<Vec<Episode>> {
    crate::check_template_share(opts.task, opts.template_share).map_err(TrainError::Other)?;
    let want = crate::options::share_count(opts.template_share, own.len());
    crate::templates::template_episodes(data, scans, own, want, opts.seed)
}

/// Instruction features: once, frozen, cached. The disk cache (if any) is loaded for all
/// instructions; then the validation instructions, and with `precompute_text` the training
/// ones too, are encoded if missing, and a grown cache is saved at once, so an interrupted run
/// keeps the encoder's work. Returns the seconds this took.
fn prepare_text(opts: &TrainOptions, inputs: &Inputs, log: Log<'_>) -> Result<f64> {
    let (text, max_len) = (&inputs.text, inputs.max_len);
    let t_text = Instant::now();
    // With `view_text_match` the instruction's steps are encoded (and cached) as well.
    let steps: Vec<String> = if opts.view_text_match {
        inputs
            .train_eps
            .iter()
            .chain(inputs.val_eps.iter())
            .flat_map(|e| vln_text::sub_instructions(&e.instruction))
            .collect()
    } else {
        Vec::new()
    };
    let all_texts: Vec<&str> = inputs
        .train_eps
        .iter()
        .chain(inputs.val_eps.iter())
        .map(|e| e.instruction.as_str())
        .chain(steps.iter().map(String::as_str))
        .collect();
    let texts: Vec<&str> = if opts.precompute_text {
        all_texts.clone()
    } else {
        inputs
            .val_eps
            .iter()
            .map(|e| e.instruction.as_str())
            .collect()
    };
    if let Some(p) = &opts.text_cache {
        let n = text.load_disk(p, &all_texts, max_len)?;
        log(&format!(
            "text cache {}: {n} instructions loaded",
            p.display()
        ));
    }
    let total = texts.len();
    let computed = text.precompute(&texts, max_len, &|k| {
        if k % 2000 == 0 {
            tracing::info!("MiniLM: {k} instructions encoded");
        }
    })?;
    if computed > 0 {
        if let Some(p) = &opts.text_cache {
            text.save_disk(p, max_len)?;
        }
    }
    let text_secs = t_text.elapsed().as_secs_f64();
    log(&format!(
        "text features: {} instructions ({computed} encoded) in {text_secs:.1} s",
        total
    ));
    Ok(text_secs)
}

/// The model and run state to start from. The model is always initialised from the seed first
/// (that builds its variables); with `resume` and a checkpoint in the output folder, the
/// checkpoint's weights, AdamW moments, step count and stream position replace the fresh ones,
/// keeping this run's options. A fresh run without `resume` starts a new `train-log.jsonl`.
fn start_or_resume(
    opts: &TrainOptions,
    cfg: &GridMMConfig,
    log: Log<'_>,
) -> Result<(Trainer, TrainState)> {
    let mut trainer = Trainer::new(cfg, opts.seed, opts.lr, opts.weight_decay)?;
    if opts.goal_weight > 0.0 {
        trainer.add_goal_head()?;
    }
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
    if opts.resume && has_checkpoint(&opts.out_dir) {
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
    } else {
        if !opts.resume {
            let _ = std::fs::remove_file(&log_path);
        }
        if let Some(dir) = &opts.init {
            init_from(&mut trainer, dir, cfg, opts)?;
            log(&format!(
                "initialised from the weights of {} (fresh optimizer and schedule)",
                dir.display()
            ));
        }
    }
    Ok((trainer, state))
}

/// The view weight of a model with one `img_linear` over all view columns.
const VIEW_WEIGHT: &str = "img_embeddings.img_linear.weight";

/// Loads the weights of the package in `dir` into `trainer`, whose model it must describe, or
/// describe with room-match and/or instruction-profile columns added (`--view-room-match`,
/// `--view-text-profile` from a package without them; both are appended last, in that order):
/// then the view weight gets zero columns for them, so the run starts from exactly that model.
fn init_from(
    trainer: &mut Trainer,
    dir: &std::path::Path,
    cfg: &GridMMConfig,
    opts: &TrainOptions,
) -> Result<()> {
    let pkg = ModelPackage::open(dir)?;
    // The columns this run appends that the package lacks: its model as this run widens it
    // (the one widening path), and how many columns that adds.
    let add_rooms = opts.view_room_match && pkg.view_room_match.is_empty();
    let add_profile = opts.view_text_profile && !pkg.view_text_profile;
    let widen = add_rooms || add_profile;
    let mut theirs = pkg.model.clone();
    if widen {
        if !theirs.image_feat_groups.is_empty() {
            return Err(crate::TrainError::Other(format!(
                "--init {} with new view columns: its model embeds view column groups apart; \
                 only a single view embedding can be widened",
                dir.display()
            )));
        }
        if add_rooms && pkg.view_text_profile {
            return Err(crate::TrainError::Other(format!(
                "--init {} with --view-room-match: its instruction-profile columns would have \
                 to move; only columns appended last can be added",
                dir.display()
            )));
        }
        if add_rooms {
            opts.features.add_room_match(&mut theirs)?;
        }
        if add_profile {
            opts.features.add_text_profile(&mut theirs)?;
        }
    }
    let extra = theirs.image_feat_size - pkg.model.image_feat_size;
    let (want, got) = (
        serde_json::to_value(cfg).expect("json"),
        serde_json::to_value(&theirs).expect("json"),
    );
    let differ = crate::package::differing_fields(&want, &got, &"this run", &"the package");
    if !differ.is_empty() {
        return Err(crate::TrainError::Other(format!(
            "--init {}: its config.json describes another model: {}",
            dir.display(),
            differ.join(", ")
        )));
    }
    let path = ModelPackage::weights_path(dir);
    if !widen {
        return trainer
            .load_weights(&path)
            .map_err(|e| io_err(&path, format!("loading the --init weights: {e}")));
    }
    let bad = |e: candle_core::Error| io_err(&path, format!("loading the --init weights: {e}"));
    let mut weights =
        candle_core::safetensors::load(&path, &candle_core::Device::Cpu).map_err(bad)?;
    let w = weights
        .remove(VIEW_WEIGHT)
        .ok_or_else(|| io_err(&path, format!("no tensor {VIEW_WEIGHT} to widen")))?;
    let (h, _) = w.dims2().map_err(bad)?;
    let zeros = candle_core::Tensor::zeros((h, extra), w.dtype(), w.device()).map_err(bad)?;
    weights.insert(
        VIEW_WEIGHT.to_string(),
        candle_core::Tensor::cat(&[&w, &zeros], 1).map_err(bad)?,
    );
    trainer
        .set_weights(&weights)
        .map_err(|e| io_err(&path, format!("loading the widened --init weights: {e}")))
}

/// The package a run writes for model `model`: its observation setting and navigation limits,
/// with upstream's plain decoding (no decoding rule, no critic, no ensemble).
fn trained_package(opts: &TrainOptions, model: GridMMConfig) -> ModelPackage {
    ModelPackage {
        model,
        max_action_len: opts.max_action_len,
        max_instr_len: opts.max_instr_len,
        features: Some(opts.features.name().into()),
        stop_pos: vln_nav::env::StopPosFeature::Upstream,
        view_text_match: opts.features.text_match_ranges(opts.view_text_match),
        view_room_match: opts.features.room_match_ranges(opts.view_room_match),
        view_text_profile: opts.view_text_profile,
        stop_threshold: None,
        stop_patience: None,
        distance_penalty: None,
        stop_head: None,
        ensemble: Vec::new(),
    }
}

/// What the rollouts of this run see: its inputs, the loop settings of the package it writes
/// with the DART baseline variant (training learns the plain navigator), and the loss
/// hyper-parameters.
fn rollout_ctx<'a>(opts: &TrainOptions, inputs: &'a Inputs) -> TrainCtx<'a> {
    TrainCtx {
        scans: &inputs.scans,
        observations: inputs.obs.as_ref(),
        tokenizer: &inputs.tok,
        text: &inputs.text,
        nav: trained_package(opts, inputs.cfg.clone())
            .nav_config(DartConfig::for_variant(Variant::Baseline)),
        hyper: Hyper {
            task_is_reverie: opts.task == Task::Reverie,
            teacher_ratio: opts.teacher_ratio,
            grounding_weight: opts.grounding_weight,
            stop_weight: opts.stop_weight,
            goal_weight: opts.goal_weight,
            near_goal_stop: opts.near_goal_stop,
            path_cost_weight: opts.path_cost_weight,
            scst_weight: opts.scst_weight,
            clip_norm: opts.clip_norm,
            feature_dropout: opts.feature_dropout,
            dropout: opts.dropout,
            seed: opts.seed,
        },
    }
}

/// A run between its steps: the model, where it stands, and what it reads.
struct Run<'a> {
    opts: &'a TrainOptions,
    ctx: TrainCtx<'a>,
    stream: Stream<'a>,
    trainer: Trainer,
    state: TrainState,
    /// Episodes per epoch.
    epoch_size: usize,
    /// Optimizer steps of all `opts.epochs` epochs: the span of the lr schedule, so a resumed
    /// run continues the schedule of its own `--epochs`.
    total_steps: usize,
}

impl Run<'_> {
    /// The mini-batch steps of `epoch`: the next `epoch_size` episodes of the stream, the lr
    /// set from the schedule before each step. Marks the epoch done in the state and returns
    /// the epoch's summed statistics and its training seconds.
    fn train_epoch(&mut self, epoch: usize, log: Log<'_>) -> Result<(BatchStats, f64)> {
        let opts = self.opts;
        let epoch_size = self.epoch_size;
        let t0 = Instant::now();
        let bar = epoch_bar(opts.progress_bar, epoch_size, epoch);
        let mut agg = BatchStats::default();
        let mut done = 0usize;
        let mut batches = 0usize;
        while done < epoch_size {
            let b = opts.batch_size.min(epoch_size - done);
            let batch = self.stream.batch(self.state.stream_pos, b);
            self.trainer.opt.lr = opts.lr
                * opts
                    .lr_schedule
                    .factor(self.trainer.opt.step_t, self.total_steps);
            let st = self.trainer.batch_step(&self.ctx, &batch)?;
            self.state.stream_pos += b as u64;
            self.state.optimizer_steps = self.trainer.opt.step_t;
            done += b;
            batches += 1;
            agg.add(&st);
            bar.inc(b as u64);
            if opts.log_every > 0 && batches.is_multiple_of(opts.log_every) {
                let el = t0.elapsed().as_secs_f64();
                log(&batch_line(epoch, done, epoch_size, &agg, &st, el));
            }
        }
        bar.finish_and_clear();
        let secs = t0.elapsed().as_secs_f64();
        self.state.train_secs += secs;
        self.state.epoch = epoch;
        Ok((agg, secs))
    }

    /// Scores of the current weights on the fixed validation subset (`None` without one).
    fn validate(&self, inputs: &Inputs) -> Result<Option<ValScores>> {
        if inputs.val_eps.is_empty() {
            return Ok(None);
        }
        let nav = self.trainer.navigator(&self.ctx);
        Ok(Some(validate(&nav, self.opts.task, &inputs.val_eps)?))
    }

    /// Saves the checkpoint (and, with `keep_checkpoints`, the epoch's own copy). Without
    /// `precompute_text` the text cache grows during the epoch, so it is saved here too.
    fn checkpoint(&self, meta: &ModelPackage, inputs: &Inputs) -> Result<()> {
        let opts = self.opts;
        self.trainer.save(&opts.out_dir, meta, &self.state)?;
        if opts.keep_checkpoints {
            keep_epoch(&opts.out_dir, self.state.epoch)?;
        }
        if let (Some(p), false) = (&opts.text_cache, opts.precompute_text) {
            inputs.text.save_disk(p, inputs.max_len)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ExtraTrain;

    fn reverie(share: f64) -> ExtraTrain {
        ExtraTrain {
            task: Task::Reverie,
            share,
        }
    }

    #[test]
    fn extra_episodes_are_a_seeded_share_of_reverie_as_r2r_episodes() {
        let data = DataDir::locate(None).expect("data folder");
        let all = vln_tasks::load_split(&data, Task::Reverie, "train").unwrap();
        let got = extra_episodes(&data, Task::R2r, &reverie(0.25), 300, &[], 1).unwrap();
        assert_eq!(got.len(), 100, "a quarter of 300 + 100");
        for e in &got {
            let id = e.instr_id.strip_prefix("reverie:").expect("prefixed id");
            let orig = all
                .iter()
                .find(|o| o.instr_id == id)
                .expect("from REVERIE train");
            assert_eq!(e.path, orig.path);
            assert_eq!(e.instruction, orig.instruction);
            assert_eq!(e.goals, vec![orig.path.last().unwrap().clone()]);
            assert!(e.obj_id.is_none() && e.path_id.starts_with("reverie:"));
        }
        let again = extra_episodes(&data, Task::R2r, &reverie(0.25), 300, &[], 1).unwrap();
        let ids = |v: &[Episode]| v.iter().map(|e| e.instr_id.clone()).collect::<Vec<_>>();
        assert_eq!(ids(&got), ids(&again), "same seed, same subset");
        let other = extra_episodes(&data, Task::R2r, &reverie(0.25), 300, &[], 2).unwrap();
        assert_ne!(ids(&got), ids(&other), "another seed, another subset");
        // Held-out scans stay out; a share beyond what the split has gives all of it.
        let held = got[0].scan.clone();
        let kept = extra_episodes(&data, Task::R2r, &reverie(0.5), 300, &[&held], 1).unwrap();
        assert!(kept.iter().all(|e| e.scan != held));
        let big = extra_episodes(&data, Task::R2r, &reverie(0.9), 1_000_000, &[], 1).unwrap();
        assert_eq!(big.len(), all.iter().filter(|e| e.has_reference()).count());
    }

    #[test]
    fn extra_episodes_refuse_what_they_cannot_mix() {
        let data = DataDir::locate(None).expect("data folder");
        for (task, extra) in [
            (Task::Reverie, reverie(0.25)),
            (Task::R2r, reverie(0.0)),
            (Task::R2r, reverie(1.0)),
        ] {
            let err = extra_episodes(&data, task, &extra, 10, &[], 0)
                .unwrap_err()
                .to_string();
            assert!(err.contains("--extra-train reverie"), "{err}");
        }
    }

    #[test]
    fn room_match_and_profile_init_widens_the_view_weight_with_zero_columns() {
        let root = std::env::temp_dir().join(format!("vln-train-widen-{}", std::process::id()));
        let (narrow_dir, out) = (root.join("narrow"), root.join("out"));
        std::fs::create_dir_all(&narrow_dir).unwrap();
        let narrow = GridMMConfig::tiny();
        let t0 = Trainer::new(&narrow, 5, 1e-3, 0.0).unwrap();
        let pkg: ModelPackage =
            serde_json::from_value(serde_json::json!({"model": narrow, "features": "captions"}))
                .unwrap();
        pkg.write_config(&narrow_dir).unwrap();
        t0.varmap
            .save(ModelPackage::weights_path(&narrow_dir))
            .unwrap();

        // The caches are not read by the init.
        let features = crate::Features::Captions {
            semantic: "unused".into(),
            captions: "unused".into(),
            parts: vln_semantic::CaptionParts::ALL,
        };
        let mut opts = TrainOptions::new(Task::R2r, out, features.clone());
        opts.view_room_match = true;
        let mut wide = narrow.clone();
        features.add_room_match(&mut wide).unwrap();
        let extra = wide.image_feat_size - narrow.image_feat_size;
        assert_eq!(extra, 2 * vln_nav::room_match::ROOM_MATCH_COLS);
        let mut t1 = Trainer::new(&wide, 9, 1e-3, 0.0).unwrap();
        init_from(&mut t1, &narrow_dir, &wide, &opts).unwrap();
        let before: std::collections::HashMap<&str, candle_core::Tensor> = t0
            .opt
            .vars()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect();
        let mut widened = 0;
        for (name, v) in t1.opt.vars() {
            let (old, new) = (&before[name], v.as_tensor());
            let new = match name == VIEW_WEIGHT {
                true => {
                    widened += 1;
                    let d = old.dim(1).unwrap();
                    let tail = new.narrow(1, d, extra).unwrap();
                    assert_eq!(
                        tail.abs()
                            .unwrap()
                            .sum_all()
                            .unwrap()
                            .to_scalar::<f32>()
                            .unwrap(),
                        0.0
                    );
                    new.narrow(1, 0, d).unwrap()
                }
                false => new.clone(),
            };
            let diff = (old - &new).unwrap().abs().unwrap().sum_all().unwrap();
            assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0, "{name}");
        }
        assert_eq!(widened, 1);

        // A setting without room labels has nothing to match.
        let no_rooms = crate::Features::Captions {
            semantic: "unused".into(),
            captions: "unused".into(),
            parts: vln_semantic::CaptionParts {
                rooms: false,
                ..vln_semantic::CaptionParts::ALL
            },
        };
        let err = no_rooms
            .add_room_match(&mut wide.clone())
            .unwrap_err()
            .to_string();
        assert!(err.contains("--view-room-match needs"), "{err}");

        // Room-match and instruction-profile columns at once: both start at zero weight.
        opts.view_text_profile = true;
        let mut both = wide.clone();
        features.add_text_profile(&mut both).unwrap();
        let both_extra = both.image_feat_size - narrow.image_feat_size;
        assert_eq!(both_extra, extra + 2 * vln_nav::text_match::PROFILE_COLS);
        let mut t2 = Trainer::new(&both, 9, 1e-3, 0.0).unwrap();
        init_from(&mut t2, &narrow_dir, &both, &opts).unwrap();
        let view = |t: &Trainer| {
            t.opt
                .vars()
                .find(|(n, _)| *n == VIEW_WEIGHT)
                .map(|(_, v)| v.as_tensor().clone())
                .unwrap()
        };
        let (old, new) = (view(&t0), view(&t2));
        let d = old.dim(1).unwrap();
        let sum = |t: candle_core::Tensor| {
            t.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert_eq!(sum(new.narrow(1, d, both_extra).unwrap()), 0.0);
        assert_eq!(sum((&old - &new.narrow(1, 0, d).unwrap()).unwrap()), 0.0);

        // A package with profile columns cannot get room-match columns: they would go before.
        let profiled_dir = root.join("profiled");
        std::fs::create_dir_all(&profiled_dir).unwrap();
        let mut profiled = narrow.clone();
        features.add_text_profile(&mut profiled).unwrap();
        let pkg: ModelPackage = serde_json::from_value(serde_json::json!(
            {"model": profiled, "features": "captions", "view_text_profile": true}
        ))
        .unwrap();
        pkg.write_config(&profiled_dir).unwrap();
        let err = init_from(&mut t2, &profiled_dir, &both, &opts)
            .unwrap_err()
            .to_string();
        assert!(err.contains("would have to move"), "{err}");

        // Without the flags the narrower package describes another model.
        opts.view_room_match = false;
        opts.view_text_profile = false;
        let err = init_from(&mut t1, &narrow_dir, &wide, &opts)
            .unwrap_err()
            .to_string();
        assert!(err.contains("image_feat_size"), "{err}");
        std::fs::remove_dir_all(&root).ok();
    }
}
