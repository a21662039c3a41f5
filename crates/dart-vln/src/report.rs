//! A results folder: each variant's trajectories scored, the paired-bootstrap deltas, and the
//! files `compare` writes (`<variant>.json`, `summary.json`, `tables.md`, `per_episode.csv`).
//! `compare` and `merge` both end here, so a merged run is computed exactly as a single one;
//! `eval` and `export` write the leaderboard format from here.

use crate::summary::{CompareSummary, Endings, VariantReport, SUMMARY_FILE};
use dart::Variant;
use serde_json::json;
use std::fmt::Write as _;
use std::path::Path;
use vln_data::io::write_atomic;
use vln_data::Task;
use vln_metrics::bootstrap;
use vln_metrics::{EpisodeScore, ScoreOptions, Summary, Trajectory};
use vln_nav::EpisodeResult;

/// One variant's finished episodes, in split order.
pub struct VariantRun {
    pub variant: Variant,
    pub results: Vec<EpisodeResult>,
    pub runtime_s: f64,
    pub resumed: usize,
}

/// What describes a run besides its episodes.
pub struct RunMeta {
    pub task: Task,
    pub split: String,
    pub model: String,
    pub observations: String,
    pub text_encoding_s: f64,
    pub resampling: bootstrap::Resampling,
    pub shard: Option<String>,
}

/// The figures of a results folder (linked from `tables.md`).
pub const DELTAS_SVG: &str = "deltas.svg";
pub const MS_PER_STEP_SVG: &str = "ms_per_step.svg";

/// What [`finish`] computed and wrote.
pub struct Finished {
    pub summary: CompareSummary,
    pub tables: String,
    /// Each variant's per-episode scores, in split order.
    pub per_episode: Vec<(String, Vec<EpisodeScore>)>,
}

/// Scores every variant, bootstraps the deltas and writes the results folder (trajectories,
/// summary.json, tables.md, per_episode.csv). Shared by `compare` and `merge`, so a merged run
/// is computed exactly as a single one.
pub fn finish(
    meta: &RunMeta,
    episodes: &[vln_tasks::Episode],
    scans: &vln_scans::ScanSet,
    runs: &[VariantRun],
    out_dir: &Path,
    partial: bool,
) -> anyhow::Result<Finished> {
    let mut scored = Vec::new();
    for run in runs {
        let v = run.variant;
        write_atomic(
            &out_dir.join(format!("{v}.json")),
            &serde_json::to_vec(&leaderboard_json(&run.results))?,
        )?;
        let ev = score_results(
            meta.task,
            episodes,
            &run.results,
            scans,
            &v.to_string(),
            partial,
        )?;
        tracing::info!(
            "{v}: SR {:.2} SPL {:.2} TL {:.2} in {:.1} s",
            ev.summary.sr,
            ev.summary.spl,
            ev.summary.tl,
            run.runtime_s
        );
        scored.push(ev);
    }
    let reference = runs
        .iter()
        .position(|r| r.variant == Variant::Baseline)
        .unwrap_or(0);
    let stats = bootstrap::standard_stats(meta.task);
    let mut reports = Vec::new();
    for (k, (run, ev)) in runs.iter().zip(&scored).enumerate() {
        let deltas = if k == reference {
            Vec::new()
        } else {
            bootstrap::paired_bootstrap(
                &scored[reference].per_episode,
                &ev.per_episode,
                &stats,
                meta.resampling,
            )
            .map_err(anyhow::Error::msg)?
        };
        let mut per_step: Vec<(f64, usize)> = Vec::new();
        for r in &run.results {
            for (i, s) in r.step_seconds.iter().enumerate() {
                if per_step.len() <= i {
                    per_step.push((0.0, 0));
                }
                per_step[i].0 += s * 1e3;
                per_step[i].1 += 1;
            }
        }
        reports.push(VariantReport {
            variant: run.variant.to_string(),
            summary: ev.summary.to_json(),
            runtime_s: run.runtime_s,
            episode_seconds_sum: run.results.iter().map(|r| r.seconds).sum(),
            resumed_episodes: run.resumed,
            anti_loop: run.results.iter().map(|r| r.anti_loop).sum(),
            endings: Endings::of(&run.results),
            deltas,
            ms_per_step: per_step.iter().map(|(s, n)| s / *n as f64).collect(),
        });
    }
    let summary = CompareSummary {
        task: meta.task.to_string(),
        split: meta.split.clone(),
        episodes: scored.first().map(|e| e.summary.episodes).unwrap_or(0),
        observations: meta.observations.clone(),
        model: meta.model.clone(),
        text_encoding_s: meta.text_encoding_s,
        reference: runs[reference].variant.to_string(),
        shard: meta.shard.clone(),
        bootstrap: meta.resampling.to_json(),
        variants: reports,
    };
    let summaries: Vec<&Summary> = scored.iter().map(|e| &e.summary).collect();
    let tables = tables_md(&summary, &summaries);
    write_atomic(
        &out_dir.join(SUMMARY_FILE),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    write_atomic(&out_dir.join("tables.md"), tables.as_bytes())?;
    write_atomic(
        &out_dir.join(DELTAS_SVG),
        crate::figures::deltas_svg(&summary).as_bytes(),
    )?;
    write_atomic(
        &out_dir.join(MS_PER_STEP_SVG),
        crate::figures::ms_per_step_svg(&summary).as_bytes(),
    )?;
    let rows: Vec<(String, &[EpisodeScore])> = runs
        .iter()
        .zip(&scored)
        .map(|(r, e)| (r.variant.to_string(), e.per_episode.as_slice()))
        .collect();
    write_atomic(
        &out_dir.join("per_episode.csv"),
        per_episode_csv(&rows).as_bytes(),
    )?;
    Ok(Finished {
        summary,
        tables,
        per_episode: runs
            .iter()
            .zip(scored)
            .map(|(r, e)| (r.variant.to_string(), e.per_episode))
            .collect(),
    })
}

fn runtime_cell(r: &VariantReport) -> String {
    if r.resumed_episodes > 0 {
        format!(
            "{:.1} (resumed {} episodes)",
            r.runtime_s, r.resumed_episodes
        )
    } else {
        format!("{:.1}", r.runtime_s)
    }
}

fn delta_cell(r: &VariantReport, metric: &str) -> String {
    match r.deltas.iter().find(|d| d.metric == metric) {
        None => String::new(),
        Some(d) => format!(
            " ({:+.2} [{:+.2}, {:+.2}]{})",
            d.delta,
            d.ci_low,
            d.ci_high,
            if d.significant { "*" } else { "" }
        ),
    }
}

fn tables_md(s: &CompareSummary, sums: &[&Summary]) -> String {
    let mut t = String::new();
    let _ = writeln!(
        t,
        "# {} {} — {} episodes\n",
        s.task.to_uppercase(),
        s.split,
        s.episodes
    );
    let _ = writeln!(
        t,
        "Observations: {}. Model: {}. Text encoding (shared): {:.1} s.",
        s.observations, s.model, s.text_encoding_s
    );
    let _ = writeln!(
        t,
        "Δ vs {} with 95% paired-bootstrap CI ({} resamples, seed {}); * = CI excludes 0.\n",
        s.reference, s.bootstrap["resamples"], s.bootstrap["seed"]
    );
    let is_r2r = s.task == "r2r";
    if is_r2r {
        let _ = writeln!(t, "## Table I — R2R\n\n| variant | TL | NE | SR | SPL | runtime (s) |\n|---|---|---|---|---|---|");
        for (r, m) in s.variants.iter().zip(sums) {
            let _ = writeln!(
                t,
                "| {} | {:.2}{} | {:.2}{} | {:.2}{} | {:.2}{} | {} |",
                r.variant,
                m.tl,
                delta_cell(r, "TL"),
                m.ne,
                delta_cell(r, "NE"),
                m.sr,
                delta_cell(r, "SR"),
                m.spl,
                delta_cell(r, "SPL"),
                runtime_cell(r)
            );
        }
        let _ = writeln!(t, "\n## Table I (extended)\n\n| variant | OSR | nDTW | SDTW | CLS |\n|---|---|---|---|---|");
        for (r, m) in s.variants.iter().zip(sums) {
            let _ = writeln!(
                t,
                "| {} | {:.2} | {:.2} | {:.2} | {:.2} |",
                r.variant, m.osr, m.ndtw, m.sdtw, m.cls
            );
        }
    } else {
        let _ = writeln!(t, "## Table II — REVERIE\n\n| variant | TL | OSR | SR | SPL | RGS | RGSPL | runtime (s) |\n|---|---|---|---|---|---|---|---|");
        for (r, m) in s.variants.iter().zip(sums) {
            let _ = writeln!(
                t,
                "| {} | {:.2}{} | {:.2} | {:.2}{} | {:.2}{} | {:.2} | {:.2}{} | {} |",
                r.variant,
                m.tl,
                delta_cell(r, "TL"),
                m.osr,
                m.sr,
                delta_cell(r, "SR"),
                m.spl,
                delta_cell(r, "SPL"),
                m.rgs,
                m.rgspl,
                delta_cell(r, "RGSPL"),
                runtime_cell(r)
            );
        }
    }
    let _ = writeln!(t, "\n## Table III — behaviour\n\n| variant | backtrack rate (%) | avg steps | avg TL | at the decision limit (%) | anti-loop triggers | backtrack penalties | revisit penalties | actions changed |\n|---|---|---|---|---|---|---|---|---|");
    for (r, m) in s.variants.iter().zip(sums) {
        let c = &r.anti_loop;
        let _ = writeln!(
            t,
            "| {} | {:.2}{} | {:.2} | {:.2} | {:.2} | {} | {} | {} | {} |",
            r.variant,
            m.backtrack_rate,
            delta_cell(r, "backtrack_rate"),
            m.steps,
            m.tl,
            r.endings.at_limit_pct(),
            c.anti_loop_trigger_count,
            c.backtrack_penalty_count,
            c.revisit_penalty_count,
            c.action_changed_count
        );
    }
    let _ = writeln!(
        t,
        "\n## Figures\n\n![Δ vs {} with 95% CI, per metric]({DELTAS_SVG})\n\n![ms per decision step by step index]({MS_PER_STEP_SVG})",
        s.reference
    );
    t
}

fn per_episode_csv(runs: &[(String, &[EpisodeScore])]) -> String {
    let mut out = String::new();
    for (k, (v, rows)) in runs.iter().enumerate() {
        let csv = vln_metrics::per_episode_csv(rows);
        for (i, line) in csv.lines().enumerate() {
            if i == 0 {
                if k == 0 {
                    let _ = writeln!(out, "variant,{line}");
                }
            } else {
                let _ = writeln!(out, "{v},{line}");
            }
        }
    }
    out
}

/// Scores finished episodes against `episodes` (the one way a results folder is scored; `sweep`
/// uses it too). `partial`: a subset of the split (`--limit`, a shard).
pub fn score_results(
    task: Task,
    episodes: &[vln_tasks::Episode],
    results: &[EpisodeResult],
    scans: &vln_scans::ScanSet,
    label: &str,
    partial: bool,
) -> anyhow::Result<vln_metrics::Evaluation> {
    let trajs: Vec<Trajectory> = results
        .iter()
        .map(|r| Trajectory {
            instr_id: r.instr_id.clone(),
            path: r.path.clone(),
            pred_obj_id: r.pred_obj_id.clone(),
        })
        .collect();
    Ok(vln_metrics::score(
        task,
        episodes,
        &trajs,
        scans,
        label,
        &ScoreOptions {
            allow_partial: partial,
        },
    )?)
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
