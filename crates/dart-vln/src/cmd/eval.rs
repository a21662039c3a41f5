//! `dart-vln eval`: run one DART variant of a navigator over a split and write its trajectories.

use crate::args::{DartArgs, ModelArgs};
use crate::ctx::Ctx;
use crate::report::leaderboard_json;
use crate::session::Shard;
use dart::Variant;
use std::path::PathBuf;
use vln_data::Task;

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Benchmark: r2r or reverie.
    #[arg(long, default_value = "r2r")]
    pub task: Task,
    /// Split: val_seen, val_unseen, train, or a part of train by scan: train-heldout-N (the N
    /// scans `train --holdout-scans N` holds out) or train-kept-N (the rest).
    #[arg(long, default_value = "val_unseen")]
    pub split: String,
    /// DART variant: baseline, update-only, decay-only, full-mode, decay+anti-loop, anti-loop,
    /// decay-prune.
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
    /// Also write every decision as JSON lines, one episode per line: where the agent stood,
    /// the graph nodes, fused scores (null where a node cannot be chosen), probabilities,
    /// anti-loop penalties, the STOP critic's probability where its rule is on (`stop_head`)
    /// and the action taken (0 = STOP, k = node k). Runs the episodes one at a time (same
    /// results as batches) and without a journal.
    #[arg(long, value_name = "FILE")]
    pub trace: Option<PathBuf>,
}

pub fn run(ctx: &Ctx, a: EvalArgs) -> anyhow::Result<()> {
    let session = a.m.session(ctx, a.task, &a.split, a.limit, a.shard)?;
    let cfg = a.dart.config(a.variant)?;
    let nav = session.navigator(cfg);
    let t0 = std::time::Instant::now();
    let texts = session.encode_all(&nav)?;
    let label = a.variant.to_string();
    let results = match &a.trace {
        None => session.run(
            &nav,
            &texts,
            &label,
            ctx.quiet,
            Some(&a.out.with_extension("jsonl")),
        )?,
        Some(path) => {
            if *path == a.out {
                anyhow::bail!("--trace {}: the same file as --out", path.display());
            }
            let traced = session.run_traced(&nav, &texts, &label, ctx.quiet, false)?;
            let mut lines = Vec::new();
            for (r, steps) in &traced {
                serde_json::to_writer(
                    &mut lines,
                    &serde_json::json!({"instr_id": r.instr_id, "steps": steps}),
                )?;
                lines.push(b'\n');
            }
            vln_data::io::write_atomic(path, &lines)?;
            traced.into_iter().map(|(r, _)| r).collect()
        }
    };
    let secs = t0.elapsed().as_secs_f64();
    let text = serde_json::to_vec(&leaderboard_json(&results))?;
    vln_data::io::write_atomic(&a.out, &text)?;
    tracing::info!(
        "{} episodes of {} {} with variant {} of {} ({}) in {:.1} s; trajectories in {}",
        results.len(),
        a.task,
        a.split,
        a.variant,
        session.model_summary(&a.m.model_dir(a.task)),
        session.observations_summary(),
        secs,
        a.out.display()
    );
    Ok(())
}
