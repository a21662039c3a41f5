//! `dart-vln train`: imitation learning of the project's small GridMM on semantic observations.

use crate::Ctx;
use std::path::PathBuf;
use vln_data::Task;

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Benchmark: r2r or reverie (adds the grounding loss).
    #[arg(long, default_value = "r2r")]
    pub task: Task,
    /// Output folder: config.json, model.safetensors, train_state.json, train_log.jsonl.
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
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Share of teacher-forced episodes; the rest are sampled rollouts supervised by the expert.
    #[arg(long, default_value_t = 0.5)]
    pub teacher_ratio: f64,
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
    /// Fixed val_unseen subset scored after every epoch.
    #[arg(long, default_value_t = 200)]
    pub val_episodes: usize,
    /// Continue from the last checkpoint in --out.
    #[arg(long)]
    pub resume: bool,
    /// Semantic feature cache (default: the cache folder; built if missing).
    #[arg(long, value_name = "FILE")]
    pub features: Option<PathBuf>,
    /// Only the first N training episodes.
    #[arg(long)]
    pub limit: Option<usize>,
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
}

pub fn run(ctx: &Ctx, a: TrainArgs) -> anyhow::Result<()> {
    let features = match a.features {
        Some(f) => f,
        None => {
            let p = crate::features::default_semantic_cache();
            if !p.exists() {
                crate::features::build(ctx, &p, None, None)?;
            }
            p
        }
    };
    let mut o = vln_train::TrainOptions::new(a.task, a.out, features);
    o.epochs = a.epochs;
    o.epoch_size = a.epoch_size;
    o.lr = a.lr;
    o.seed = a.seed;
    o.teacher_ratio = a.teacher_ratio;
    o.batch_size = a.batch_size;
    o.val_episodes = a.val_episodes;
    o.resume = a.resume;
    o.limit = a.limit;
    o.threads = a.threads;
    o.progress_bar = !ctx.quiet;
    let quiet = ctx.quiet;
    let mut log = |line: &str| {
        if !quiet {
            eprintln!("{line}");
        }
    };
    let r = vln_train::train(&o, &mut log)?;
    println!("trained {} epochs ({} parameters) into {}", r.epochs_done, r.params, r.out_dir.display());
    Ok(())
}
