//! `dart-vln export`: a leaderboard submission from a variant's episode journal.
//!
//! R2R: `[{instr_id, trajectory: [[vp, heading, elevation], …]}]`; REVERIE adds `predObjId`.
//! Headings are those the simulator would face on arrival at each viewpoint.

use crate::report::leaderboard_json;
use anyhow::{bail, Context};
use std::path::PathBuf;
use vln_data::io::write_atomic;

#[derive(clap::Args)]
pub struct ExportArgs {
    /// A results folder of `compare` (or the folder of an `eval --out` file).
    #[arg(long, value_name = "DIR")]
    pub results: PathBuf,
    /// Variant whose journal to export.
    #[arg(long, default_value = "decay+anti-loop")]
    pub variant: dart::Variant,
    /// Submission file to write.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

pub fn run(a: ExportArgs) -> anyhow::Result<()> {
    let journal = a.results.join(format!("{}.jsonl", a.variant));
    let text = std::fs::read_to_string(&journal)
        .with_context(|| format!("cannot read {}", journal.display()))?;
    let mut results = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for (k, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        if k == 0 && crate::journal::is_header(line) {
            continue;
        }
        let r: vln_nav::EpisodeResult = serde_json::from_str(line).with_context(|| {
            format!(
                "{}: line {}: not an episode result",
                journal.display(),
                k + 1
            )
        })?;
        if !seen.insert(r.instr_id.clone()) {
            bail!(
                "{}: line {}: duplicate instr_id {}",
                journal.display(),
                k + 1,
                r.instr_id
            );
        }
        results.push(r);
    }
    if results.is_empty() {
        bail!("{}: no finished episodes", journal.display());
    }
    results.sort_by(|a, b| a.instr_id.cmp(&b.instr_id));
    write_atomic(&a.out, &serde_json::to_vec(&leaderboard_json(&results))?)?;
    println!(
        "wrote {} trajectories of {} to {}",
        results.len(),
        a.variant,
        a.out.display()
    );
    Ok(())
}
