//! `dart-vln compare`: every DART variant on the same episodes, the paper's tables, and paired
//! bootstrap intervals of each variant's difference from the baseline.

use crate::args::{BootstrapArgs, DartArgs, ModelArgs};
use crate::ctx::Ctx;
use crate::report::{finish, RunMeta, VariantRun};
use crate::session::Shard;
use crate::summary::CompareSummary;
use anyhow::{bail, Context};
use dart::Variant;
use std::path::PathBuf;
use std::time::Instant;
use vln_data::Task;
use vln_metrics::EpisodeScore;

#[derive(clap::Args)]
pub struct CompareArgs {
    /// Benchmark: r2r or reverie.
    #[arg(long, default_value = "r2r")]
    pub task: Task,
    /// Split: val_seen, val_unseen, train, or a part of train by scan: train-heldout-N (the N
    /// scans `train --holdout-scans N` holds out) or train-kept-N (the rest).
    #[arg(long, default_value = "val_unseen")]
    pub split: String,
    /// Variants to run (comma-separated); the first is the reference of the deltas unless
    /// `baseline` is among them.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "baseline,update-only,decay-only,full-mode,decay+anti-loop"
    )]
    pub variants: Vec<Variant>,
    #[command(flatten)]
    pub m: ModelArgs,
    /// Results folder (default: results/<task>-<split>).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Only the first N episodes.
    #[arg(long)]
    pub limit: Option<usize>,
    #[command(flatten)]
    pub bootstrap: BootstrapArgs,
    /// Run only shard K of N (0 ≤ K < N): episodes whose split index ≡ K mod N. Combine with `merge`.
    #[arg(long, value_name = "K/N")]
    pub shard: Option<Shard>,
    /// Print summary.json to stdout.
    #[arg(long)]
    pub json: bool,
    /// Print mean ms per decision step by step index for each variant.
    #[arg(long)]
    pub profile: bool,
    #[command(flatten)]
    pub dart: DartArgs,
}

/// What one `compare` run produced (also written to its results folder).
pub struct Compared {
    /// `summary.json`.
    pub summary: CompareSummary,
    /// `tables.md`.
    pub tables: String,
    pub out_dir: PathBuf,
    /// Each variant's per-episode scores, in split order (`per_episode.csv`).
    pub per_episode: Vec<(String, Vec<EpisodeScore>)>,
}

pub fn run(ctx: &Ctx, a: CompareArgs) -> anyhow::Result<()> {
    let c = execute(ctx, &a)?;
    if a.json {
        println!("{}", serde_json::to_string(&c.summary)?);
    } else {
        print!("{}", c.tables);
    }
    if a.profile {
        for r in &c.summary.variants {
            let cells: Vec<String> = r
                .ms_per_step
                .iter()
                .enumerate()
                .map(|(k, ms)| format!("t{k}: {ms:.1}"))
                .collect();
            eprintln!("{} ms/step: {}", r.variant, cells.join("  "));
        }
    }
    tracing::info!("results in {}", c.out_dir.display());
    Ok(())
}

/// Runs every variant (resuming from the journals), scores them and writes the results folder.
pub fn execute(ctx: &Ctx, a: &CompareArgs) -> anyhow::Result<Compared> {
    if a.variants.is_empty() {
        bail!("--variants is empty");
    }
    let model_dir = a.m.model_dir(a.task);
    let session = a.m.session(ctx, a.task, &a.split, a.limit, a.shard)?;
    let out_dir = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("results").join(format!("{}-{}", a.task, a.split)));
    std::fs::create_dir_all(&out_dir)
        .with_context(|| format!("cannot create {}", out_dir.display()))?;

    // Text is encoded once and shared, so variants are compared on the model loop alone.
    let t_text = Instant::now();
    let texts = session.encode_all(&session.navigator(dart::DartConfig::default()))?;
    let text_encoding_s = t_text.elapsed().as_secs_f64();

    let mut runs = Vec::new();
    for &v in &a.variants {
        let nav = session.navigator(a.dart.config(v)?);
        let t0 = Instant::now();
        let journal = out_dir.join(format!("{v}.jsonl"));
        let resumed = std::fs::read_to_string(&journal)
            .map(|t| t.lines().filter(|l| !l.trim().is_empty()).count())
            .unwrap_or(0);
        let results = session.run(&nav, &texts, &v.to_string(), ctx.quiet, Some(&journal))?;
        let runtime = t0.elapsed().as_secs_f64();
        runs.push(VariantRun {
            variant: v,
            results,
            runtime_s: runtime,
            resumed: resumed.min(session.episodes.len()),
        });
    }
    let meta = RunMeta {
        task: a.task,
        split: a.split.clone(),
        model: session.model_summary(&model_dir),
        observations: session.observations_summary(),
        text_encoding_s,
        resampling: a.bootstrap.resampling(),
        shard: a.shard.map(|s| s.to_string()),
    };
    let full = a.limit.is_none() && a.shard.is_none();
    let f = finish(
        &meta,
        &session.episodes,
        &session.scans,
        &runs,
        &out_dir,
        !full,
    )?;
    Ok(Compared {
        summary: f.summary,
        tables: f.tables,
        out_dir,
        per_episode: f.per_episode,
    })
}
