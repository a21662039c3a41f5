//! `dart-vln score`: a trajectory file against a split, as the community evaluators do.

use crate::ctx::Ctx;
use std::path::PathBuf;
use std::time::Instant;
use vln_data::Task;
use vln_metrics::bootstrap::Resampling;
use vln_metrics::{ScoreOptions, Summary};
use vln_scans::ScanSet;

#[derive(clap::Args)]
pub struct ScoreArgs {
    /// Benchmark: r2r or reverie.
    #[arg(long, default_value = "r2r")]
    task: Task,
    /// Split to score against (val_seen, val_unseen, train).
    #[arg(long, default_value = "val_unseen")]
    split: String,
    /// Trajectory file (JSON array of {instr_id, trajectory[, predObjId]}).
    traj: PathBuf,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Write per-episode rows here (CSV, or JSON lines if the name ends in .jsonl).
    #[arg(long, value_name = "FILE")]
    per_episode: Option<PathBuf>,
    /// Score the episodes present instead of failing on missing ones.
    #[arg(long)]
    allow_partial: bool,
    /// Another trajectory file of the same episodes (e.g. another model or decoding rule):
    /// also print this file's paired Δ against it (SR, SPL, TL, NE, backtrack rate; RGSPL on
    /// REVERIE) with 95 % paired-bootstrap intervals, as `compare` does between variants.
    #[arg(long, value_name = "FILE")]
    against: Option<PathBuf>,
}

/// Bootstrap of `--against`: `compare`'s default.
const RESAMPLING: Resampling = Resampling::DEFAULT;

pub fn run(ctx: &Ctx, a: ScoreArgs) -> anyhow::Result<()> {
    let data = ctx.data_dir()?;
    let t0 = Instant::now();
    let episodes = vln_tasks::load_split(&data, a.task, &a.split)?;
    let trajs = vln_metrics::read_trajectories(&a.traj)?;
    let scans = ScanSet::new(data.connectivity_dir());
    let t_load = t0.elapsed();
    let t1 = Instant::now();
    let file = a.traj.display().to_string();
    let ev = vln_metrics::score(
        a.task,
        &episodes,
        &trajs,
        &scans,
        &file,
        &ScoreOptions {
            allow_partial: a.allow_partial,
        },
    )?;
    let t_score = t1.elapsed();
    if let Some(p) = &a.per_episode {
        write_per_episode(p, &ev.per_episode)?;
    }
    let deltas = match &a.against {
        None => None,
        Some(other) => {
            let base = vln_metrics::score(
                a.task,
                &episodes,
                &vln_metrics::read_trajectories(other)?,
                &scans,
                &other.display().to_string(),
                &ScoreOptions {
                    allow_partial: a.allow_partial,
                },
            )?;
            let stats = vln_metrics::bootstrap::standard_stats(a.task);
            let d = vln_metrics::bootstrap::paired_bootstrap(
                &base.per_episode,
                &ev.per_episode,
                &stats,
                RESAMPLING,
            )
            .map_err(|e| anyhow::anyhow!("{file} against {}: {e}", other.display()))?;
            Some((other, d))
        }
    };
    match (&deltas, a.json) {
        (None, _) => print_summary(&ev.summary, a.json, &a.split),
        (Some((_, d)), true) => {
            let mut v = ev.summary.to_json();
            v["paired"] = serde_json::to_value(d)?;
            println!("{v}");
        }
        (Some((other, d)), false) => {
            print_summary(&ev.summary, false, &a.split);
            println!(
                "Δ vs {} (95 % paired-bootstrap CI, {} resamples, seed {}; * = excludes 0):",
                other.display(),
                RESAMPLING.resamples,
                RESAMPLING.seed
            );
            for x in d {
                println!(
                    "  {:<15} {:+.2} [{:+.2}, {:+.2}]{}",
                    x.metric,
                    x.delta,
                    x.ci_low,
                    x.ci_high,
                    if x.significant { "*" } else { "" }
                );
            }
        }
    }
    tracing::info!(
        "scored {} episodes of {} {} in {:.1} ms (loading {:.1} ms)",
        ev.summary.episodes,
        a.task,
        a.split,
        t_score.as_secs_f64() * 1e3,
        t_load.as_secs_f64() * 1e3
    );
    Ok(())
}

pub fn print_summary(s: &Summary, json: bool, split: &str) {
    if json {
        println!("{}", s.to_json());
    } else {
        println!("{} {split}", s.task.name().to_uppercase());
        print!("{}", s.to_table());
    }
}

/// Writes per-episode rows through a temporary file so a failure leaves nothing partial.
pub fn write_per_episode(
    path: &std::path::Path,
    rows: &[vln_metrics::EpisodeScore],
) -> anyhow::Result<()> {
    let text = if path.extension().is_some_and(|e| e == "jsonl") {
        rows.iter()
            .map(|r| serde_json::to_string(r).map(|s| s + "\n"))
            .collect::<Result<String, _>>()?
    } else {
        vln_metrics::per_episode_csv(rows)
    };
    Ok(vln_data::io::write_atomic(path, text.as_bytes())?)
}
