//! `dart-vln train`: imitation learning of the project's small GridMM on the semantic or the
//! caption observation setting.

use crate::args::Setting;
use crate::ctx::Ctx;
use crate::feature_cache;
use anyhow::Context;
use std::path::PathBuf;
use vln_data::Task;

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Benchmark: r2r or reverie (adds the grounding loss).
    #[arg(long, default_value = "r2r")]
    pub task: Task,
    /// Output folder: config.json, model.safetensors, optimizer.safetensors, train_state.json,
    /// train-log.jsonl (and epoch-NN/ with --keep-checkpoints).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Epochs to reach (counting those of a resumed run).
    #[arg(long, default_value_t = 3)]
    pub epochs: usize,
    /// Episodes per epoch (default: the whole training split).
    #[arg(long)]
    pub epoch_size: Option<usize>,
    #[arg(long, default_value_t = 5e-4)]
    pub lr: f64,
    /// Learning-rate schedule: constant, or linear warm-up over --warmup steps then linear
    /// decay to 10 % at the last step.
    #[arg(long, value_enum, default_value = "warmup-linear")]
    pub lr_schedule: Schedule,
    /// Warm-up optimizer steps of the warmup-linear schedule.
    #[arg(long, default_value_t = 100)]
    pub warmup: usize,
    /// Global gradient-norm clip (0 = off).
    #[arg(long, default_value_t = 10.0)]
    pub clip_norm: f64,
    /// Weight of REVERIE's object-grounding loss.
    #[arg(long, default_value_t = 1.0)]
    pub grounding_weight: f64,
    /// Weight of the navigation CE where the expert says STOP (1 = plain CE).
    #[arg(long, default_value_t = 1.0)]
    pub stop_weight: f64,
    /// Weight of the goal auxiliary (0 = off): a training-only linear head on every graph
    /// token learns whether stopping at that node would succeed (BCE at every step), a dense
    /// signal beside the imitation loss. Saved as goal-head.safetensors in the run folder,
    /// never in the model package.
    #[arg(long, default_value_t = 0.0)]
    pub goal_weight: f64,
    /// Share M of the navigation target moved to STOP where stopping already succeeds but the
    /// expert walks on to the goal (R2R: within 3 m of it; REVERIE's success is the goal
    /// viewpoint itself, so nothing changes there): the loss is (1 − M)·CE(expert) + M·CE(STOP)
    /// at such steps (0 = off, the expert alone).
    #[arg(long, default_value_t = 0.0, value_name = "M")]
    pub near_goal_stop: f64,
    /// Weight W of the path-cost policy gradient on the sampled (not teacher-forced) rollouts
    /// (0 = off): each sampled decision's log-probability is charged with the excess walk of
    /// the rest of its episode (metres walked beyond the distance gained toward the goal) plus
    /// 10 m if the episode ends where stopping fails, per 10 m, times W; a REINFORCE term beside
    /// the imitation loss that sees whole walks, as SPL does.
    #[arg(long, default_value_t = 0.0, value_name = "W")]
    pub path_cost_weight: f64,
    /// Weight W of the self-critical SPL term on the sampled (not teacher-forced) rollouts (0 =
    /// off): each sampled walk's SPL minus the SPL of the model's greedy walk of the same
    /// instruction weighs the sum of its decisions' log-probabilities, times W (a policy
    /// gradient with the greedy walk as baseline; one more forward-only rollout per sampled
    /// episode).
    #[arg(long, default_value_t = 0.0, value_name = "W")]
    pub scst_weight: f64,
    /// REVERIE: add the learned name-match term `og_match_scale · cos(object name, instruction)`
    /// to the object logits (config `og_text_match`); `false` trains the upstream `og_head` alone.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set, value_name = "BOOL")]
    pub og_text_match: bool,
    /// Embeds each column group of the view feature with its own linear map and LayerNorm
    /// (config `image_feat_groups`: object names, object scalars, navigable geometry,
    /// caption, crop captions, class bag, rooms) instead of one linear map over all columns.
    #[arg(long)]
    pub group_view_features: bool,
    /// Caption settings: append to every view, for its caption and its crop-caption mean, the
    /// cosine with each step of the instruction (best, first, last, whole, where the best lies),
    /// from MiniLM sentence embeddings of the instruction's sub-instructions (package field
    /// `view_text_match`; `eval` and `compare` apply it from the model's config).
    #[arg(long)]
    pub view_text_match: bool,
    /// Caption settings with room labels: append to every view, for the viewpoint's room and
    /// the room its nearest candidate leads into, whether the instruction names that room
    /// anywhere, in its first step, in its last (a fixed word list per region class; package
    /// field `view_room_match`; `eval` and `compare` apply it from the model's config). With
    /// `--init` from a model without them, the new input columns start at zero weight, so the
    /// fine-tune starts from exactly that model.
    #[arg(long)]
    pub view_room_match: bool,
    /// With `--view-text-match`: append as well, for the caption and the crop-caption mean, the
    /// cosine with the instruction at 1/4, 1/2 and 3/4 of its steps (interpolated between
    /// neighbouring steps), after any room-match columns (package field `view_text_profile`).
    /// With `--init` from a model without them, they start at zero weight.
    #[arg(long, requires = "view_text_match")]
    pub view_text_profile: bool,
    /// Disk cache of the frozen instruction features (default: train's, the file `eval` of
    /// train reads too, `text-<task>-train-<encoder sha256 prefix>.safetensors` in the cache
    /// folder); made on the first run, reused and added to after.
    #[arg(long, value_name = "FILE")]
    pub text_cache: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Share of teacher-forced episodes; the rest are sampled rollouts supervised by the expert.
    #[arg(long, default_value_t = 0.5)]
    pub teacher_ratio: f64,
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
    /// Fixed validation subset (evenly spaced episodes of --val-split) scored after every epoch.
    #[arg(long, default_value_t = 200)]
    pub val_episodes: usize,
    /// Split of the per-epoch validation (val_seen: val unseen stays for reporting only).
    #[arg(long, default_value = "val_seen")]
    pub val_split: String,
    /// Hold N training scans (evenly spaced in sorted order) out of training and validate on
    /// their episodes instead of --val-split: a generalisation check that reads no val split
    /// (the held-out episodes are the split train-heldout-N of eval, compare and score).
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub holdout_scans: usize,
    /// EnvDrop-style feature dropout: per episode, this share of the view and grid-slot feature
    /// columns is zeroed, the same columns at every view and step (0 = off).
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    pub feature_dropout: f64,
    /// Dropout on the model's hidden states while training, as upstream trains (0.1 there):
    /// after the panorama embedding and on every layer's attention and FFN outputs; never at
    /// evaluation (0 = off).
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    pub dropout: f64,
    /// Continue from the last checkpoint in --out. A checkpoint is saved as one unit (a save cut
    /// off part-way is completed or dropped); files from different saves are refused.
    #[arg(long)]
    pub resume: bool,
    /// Fine-tune: start from the weights of this model folder (its config.json must describe
    /// the model this run builds) with a fresh optimizer and schedule. A resumed run continues
    /// from its own checkpoint instead.
    #[arg(long, value_name = "DIR")]
    pub init: Option<PathBuf>,
    /// Also keep every epoch's weights in --out/epoch-NN/ (a model folder for `eval --model`).
    #[arg(long)]
    pub keep_checkpoints: bool,
    /// Observation setting: semantic, or captions (per-view captions, detections, rooms) or
    /// a caption setting without some of its parts: captions-norooms, captions-nocrops,
    /// captions-noobjects, ... (`-norooms`, `-nocrops`, `-noobjects` in that order).
    #[arg(long, default_value = "semantic")]
    pub setting: Setting,
    /// Semantic feature cache (default: the cache folder; built if missing).
    #[arg(long, value_name = "FILE")]
    pub features: Option<PathBuf>,
    /// Caption feature cache of `--setting captions` (default: the cache folder; built if missing).
    #[arg(long, value_name = "FILE")]
    pub caption_features: Option<PathBuf>,
    /// Only the first N training episodes.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Mix another task's training episodes into the stream as episodes of this task
    /// (instruction and path; success and the expert at the path's end): `reverie:0.25` makes
    /// a seeded subset of REVERIE train a quarter of an R2R run's stream. Train scans only.
    #[arg(long, value_name = "TASK:SHARE")]
    pub extra_train: Option<vln_train::ExtraTrain>,
    /// R2R: make this share of the stream template episodes — paths of 4–6 hops sampled in the
    /// training scans, each instruction written from the path's turns, the room labels along it
    /// (scene annotations) and the goal view's BLIP caption and most confident DETR class, e.g.
    /// "Turn right, go out of the bedroom then enter the hallway and stop next to the couch."
    /// Seeded; 0 = off.
    #[arg(long, default_value_t = 0.0, value_name = "SHARE")]
    pub template_train: f64,
    /// Model width: hidden size H of every layer (a multiple of 32), with H / 32 attention
    /// heads and a feed-forward width of 4·H. Default: the `--init` package's shape, else
    /// that of the shipped models (128).
    #[arg(long)]
    pub hidden_size: Option<usize>,
    /// Cross-modal layers. Default: the `--init` package's, else the shipped models' (2).
    #[arg(long)]
    pub x_layers: Option<usize>,
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Schedule {
    Constant,
    WarmupLinear,
}

pub fn run(ctx: &Ctx, a: TrainArgs) -> anyhow::Result<()> {
    for (flag, w) in [
        ("--goal-weight", a.goal_weight),
        ("--path-cost-weight", a.path_cost_weight),
        ("--scst-weight", a.scst_weight),
    ] {
        if !(w >= 0.0 && w.is_finite()) {
            anyhow::bail!("{flag} {w}: a weight must be finite and ≥ 0");
        }
    }
    vln_train::check_template_share(a.task, a.template_train).map_err(anyhow::Error::msg)?;
    if !(0.0..=1.0).contains(&a.near_goal_stop) {
        anyhow::bail!(
            "--near-goal-stop {}: a share must lie in [0, 1]",
            a.near_goal_stop
        );
    }
    if let Some(h) = a.hidden_size.filter(|h| *h == 0 || !h.is_multiple_of(32)) {
        anyhow::bail!(
            "--hidden-size {h}: a positive multiple of 32 is expected (one head per 32 columns)"
        );
    }
    if a.x_layers == Some(0) {
        anyhow::bail!("--x-layers 0: at least one cross-modal layer is expected");
    }
    // A fine-tune keeps its package's shape unless told otherwise: a wider model's fine-tune
    // need not repeat the flags, and a missing one cannot silently build another model.
    let init_model = match &a.init {
        Some(dir) => Some(
            vln_nav::ModelPackage::open(dir)
                .with_context(|| format!("--init {}", dir.display()))?
                .model,
        ),
        None => None,
    };
    let semantic = match a.features {
        Some(f) => f,
        None => {
            let p = feature_cache::default_path();
            feature_cache::ensure(ctx, &p)?;
            p
        }
    };
    let features = match a.setting {
        Setting::Semantic => vln_train::Features::Semantic { cache: semantic },
        Setting::Captions(parts) => {
            let captions = match a.caption_features {
                Some(f) => f,
                None => {
                    // Every scan: an earlier `eval` may have built it for its split only.
                    let p = feature_cache::default_caption_path();
                    feature_cache::ensure_captions(ctx, &p, None)?;
                    p
                }
            };
            vln_train::Features::Captions {
                semantic,
                captions,
                parts,
            }
        }
    };
    let mut o = vln_train::TrainOptions::new(a.task, a.out, features.clone());
    o.epochs = a.epochs;
    o.epoch_size = a.epoch_size;
    o.lr = a.lr;
    o.lr_schedule = match a.lr_schedule {
        Schedule::Constant => vln_train::LrSchedule::Constant,
        Schedule::WarmupLinear => vln_train::LrSchedule::WarmupLinear { warmup: a.warmup },
    };
    o.clip_norm = a.clip_norm;
    o.grounding_weight = a.grounding_weight;
    o.stop_weight = a.stop_weight;
    o.goal_weight = a.goal_weight;
    o.near_goal_stop = a.near_goal_stop;
    o.path_cost_weight = a.path_cost_weight;
    o.scst_weight = a.scst_weight;
    let mut cfg = vln_train::small_config(a.task, &features);
    match (a.hidden_size, &init_model) {
        (Some(h), _) => {
            cfg.hidden_size = h;
            cfg.num_attention_heads = h / 32;
            cfg.intermediate_size = 4 * h;
        }
        (None, Some(m)) => {
            cfg.hidden_size = m.hidden_size;
            cfg.num_attention_heads = m.num_attention_heads;
            cfg.intermediate_size = m.intermediate_size;
        }
        (None, None) => {}
    }
    if let Some(n) = a.x_layers.or(init_model.as_ref().map(|m| m.num_x_layers)) {
        cfg.num_x_layers = n;
    }
    if a.task == Task::Reverie && !a.og_text_match {
        cfg.og_text_match = false;
    }
    if a.group_view_features {
        cfg.image_feat_groups = features.view_groups();
    }
    if a.view_text_match {
        features.add_text_match(&mut cfg)?;
    }
    if a.view_room_match {
        features.add_room_match(&mut cfg)?;
    }
    if a.view_text_profile {
        features.add_text_profile(&mut cfg)?;
    }
    o.view_text_match = a.view_text_match;
    o.view_room_match = a.view_room_match;
    o.view_text_profile = a.view_text_profile;
    o.model = Some(cfg);
    // Located once: the run loads this folder, and the cache is named by its weights.
    let encoder = vln_data::locate_text_encoder(None)?;
    o.text_cache = Some(match a.text_cache {
        Some(file) => file,
        None => vln_text::split_cache_file(a.task, "train", &encoder)?,
    });
    o.text_encoder = Some(encoder);
    o.seed = a.seed;
    o.teacher_ratio = a.teacher_ratio;
    o.batch_size = a.batch_size;
    o.val_episodes = a.val_episodes;
    o.val_split = a.val_split;
    if !(0.0..1.0).contains(&a.feature_dropout) {
        anyhow::bail!(
            "--feature-dropout {}: a rate in [0, 1) is expected",
            a.feature_dropout
        );
    }
    o.feature_dropout = a.feature_dropout;
    if !(0.0..1.0).contains(&a.dropout) {
        anyhow::bail!("--dropout {}: a rate in [0, 1) is expected", a.dropout);
    }
    o.dropout = a.dropout;
    o.holdout_scans = a.holdout_scans;
    o.resume = a.resume;
    o.init = a.init;
    o.keep_checkpoints = a.keep_checkpoints;
    o.extra_train = a.extra_train;
    o.template_share = a.template_train;
    o.limit = a.limit;
    o.threads = a.threads;
    o.progress_bar = !ctx.quiet;
    let mut log = |line: &str| {
        tracing::info!("{line}");
    };
    let r = vln_train::train(&o, &mut log)?;
    println!(
        "trained {} epochs ({} parameters) into {}",
        r.epochs_done,
        r.params,
        r.out_dir.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn extra_train_reads_task_and_share_and_names_what_is_wrong() {
        let x: vln_train::ExtraTrain = "reverie:0.25".parse().unwrap();
        assert_eq!((x.task, x.share), (vln_data::Task::Reverie, 0.25));
        for (bad, says) in [
            ("reverie", "expected TASK:SHARE"),
            ("reverie:a", "is not a number"),
            ("reverie:1", "(0, 1)"),
            ("rxr:0.2", "unknown task"),
        ] {
            let err = bad.parse::<vln_train::ExtraTrain>().unwrap_err();
            assert!(err.contains(says), "{bad}: {err}");
        }
    }
}
