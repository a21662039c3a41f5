//! `dart-vln merge`: combine shard result folders of `compare --shard K/N` into the results of
//! one run — the same scoring, bootstrap and tables code as `compare` (see `compare::finish`).

use crate::ctx::Ctx;
use crate::report::{finish, RunMeta, VariantRun};
use crate::summary::CompareSummary;
use anyhow::{bail, Context};
use dart::Variant;
use std::collections::{HashMap, HashSet};
use std::path::PathBuf;
use vln_data::Task;
use vln_scans::ScanSet;

#[derive(clap::Args)]
pub struct MergeArgs {
    /// Merged results folder.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Shard result folders (each written by `compare --shard K/N`).
    #[arg(required = true)]
    pub shards: Vec<PathBuf>,
}

/// The run id that every shard's journal of `variant` carries: shards of one run were made by
/// the same weights, config, observations and DART settings, which the summaries alone do not show.
fn shared_run_id(shards: &[PathBuf], variant: &str) -> anyhow::Result<String> {
    let mut first: Option<(String, PathBuf)> = None;
    for d in shards {
        let j = d.join(format!("{variant}.jsonl"));
        let id = crate::journal::run_of(&j)?.with_context(|| {
            format!("{}: has no run header (written by an older dart-vln), so it cannot be checked against the other shards", j.display())
        })?;
        match &first {
            None => first = Some((id, j)),
            Some((want, p)) if *want != id => bail!(
                "{} (run {id}) and {} (run {want}) were made by different runs (another model, weights or setting): they are not shards of one run",
                j.display(),
                p.display()
            ),
            _ => {}
        }
    }
    first.map(|(id, _)| id).context("no shards given")
}

pub fn run(ctx: &Ctx, a: MergeArgs) -> anyhow::Result<()> {
    let sums: Vec<CompareSummary> = a
        .shards
        .iter()
        .map(|d| CompareSummary::read(d))
        .collect::<anyhow::Result<_>>()?;
    let first = &sums[0];
    let variants: Vec<String> = first.variants.iter().map(|v| v.variant.clone()).collect();
    for (s, d) in sums.iter().zip(&a.shards).skip(1) {
        let vs: Vec<String> = s.variants.iter().map(|v| v.variant.clone()).collect();
        if s.task != first.task
            || s.split != first.split
            || vs != variants
            || s.model != first.model
            || s.observations != first.observations
        {
            bail!("{} is not a shard of the same run as {} (task, split, variants, model and observations must match)", d.display(), a.shards[0].display());
        }
    }
    let task: Task = first.task.parse().map_err(anyhow::Error::msg)?;
    let data = ctx.data_dir()?;
    let all = vln_tasks::load_split(&data, task, &first.split)?;
    let scans = ScanSet::new(data.connectivity_dir());
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;

    let mut runs = Vec::new();
    let mut covered: Option<HashSet<String>> = None;
    for (vi, name) in variants.iter().enumerate() {
        let variant: Variant = name.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
        let run_id = shared_run_id(&a.shards, name)?;
        let mut by_id = HashMap::new();
        for d in &a.shards {
            let j = d.join(format!("{name}.jsonl"));
            for r in crate::journal::resume(&j, &all, Some(&run_id))
                .with_context(|| format!("reading {}", j.display()))?
                .into_values()
            {
                let id = r.instr_id.clone();
                if by_id.insert(id.clone(), r).is_some() {
                    bail!("episode {id} of variant {name} appears in more than one shard");
                }
            }
        }
        let ids: HashSet<String> = by_id.keys().cloned().collect();
        match &covered {
            None => covered = Some(ids),
            Some(c) if *c != ids => {
                bail!("variant {name} covers other episodes than {}", variants[0])
            }
            _ => {}
        }
        let results: Vec<_> = all
            .iter()
            .filter_map(|e| by_id.remove(&e.instr_id))
            .collect();
        // The merged folder is a complete results folder: its journal too, under the shards' run
        // id, so that `compare` can resume into it.
        let mut lines = crate::journal::header_line(&run_id);
        for r in &results {
            lines.push_str(&serde_json::to_string(r)?);
            lines.push('\n');
        }
        vln_data::io::write_atomic(&a.out.join(format!("{name}.jsonl")), lines.as_bytes())?;
        let runtime_s = sums.iter().map(|s| s.variants[vi].runtime_s).sum();
        let resumed = sums.iter().map(|s| s.variants[vi].resumed_episodes).sum();
        runs.push(VariantRun {
            variant,
            results,
            runtime_s,
            resumed,
        });
    }
    let covered = covered.unwrap_or_default();
    let episodes: Vec<_> = all
        .iter()
        .filter(|e| covered.contains(&e.instr_id))
        .cloned()
        .collect();
    let meta = RunMeta {
        task,
        split: first.split.clone(),
        model: first.model.clone(),
        observations: first.observations.clone(),
        text_encoding_s: sums.iter().map(|s| s.text_encoding_s).sum(),
        resampling: vln_metrics::bootstrap::Resampling::from_json(&first.bootstrap),
        shard: None,
    };
    let partial = episodes.len() != all.iter().filter(|e| e.has_reference()).count();
    let f = finish(&meta, &episodes, &scans, &runs, &a.out, partial)?;
    print!("{}", f.tables);
    tracing::info!(
        "merged {} shards ({} episodes) into {}",
        a.shards.len(),
        episodes.len(),
        a.out.display()
    );
    Ok(())
}
