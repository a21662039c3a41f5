//! `dart-vln sweep`: a grid over DART hyper-parameters, scored on a tuning split (val seen),
//! the best setting then reported on another split (val unseen) against the paper's defaults
//! with paired-bootstrap intervals. Every setting is journalled under a name derived from its
//! configuration, so an interrupted or extended sweep reruns only what it lacks.

use crate::args::{BootstrapArgs, DartArgs, GridPoint, ModelArgs};
use crate::ctx::Ctx;
use crate::session::Session;
use anyhow::{bail, Context};
use dart::{DartConfig, Variant};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;
use vln_data::io::write_atomic;
use vln_data::Task;
use vln_metrics::bootstrap::{self, Delta};
use vln_metrics::{EpisodeScore, Summary};

#[derive(clap::Args)]
pub struct SweepArgs {
    /// Benchmark: r2r or reverie.
    #[arg(long, default_value = "r2r")]
    pub task: Task,
    /// The variant whose hyper-parameters are swept (its switches; the switch flags override them).
    #[arg(long, default_value = "decay+anti-loop")]
    pub variant: Variant,
    /// Split the grid is scored and the setting chosen on.
    #[arg(long, default_value = "val_seen")]
    pub tune_split: String,
    /// Split the chosen setting and the defaults are reported on (never used for the choice).
    #[arg(long, default_value = "val_unseen")]
    pub report_split: String,
    /// Metric the choice maximises (NE and TL: minimises): SR, SPL, OSR, NE, TL; R2R also
    /// nDTW, SDTW, CLS; REVERIE also RGS, RGSPL. Ties go to the paper's defaults when the grid
    /// holds them, else to the earlier setting.
    #[arg(long, default_value = "SPL")]
    pub metric: String,
    #[command(flatten)]
    pub m: ModelArgs,
    /// Results folder (default: results/sweep-<task>-<variant>).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Only the first N episodes of each split.
    #[arg(long)]
    pub limit: Option<usize>,
    #[command(flatten)]
    pub bootstrap: BootstrapArgs,
    /// The grid: any DART flag with comma-separated values, e.g. `--decay-lambda 0.05,0.12,0.3`.
    #[command(flatten)]
    pub dart: DartArgs,
}

/// The metrics a choice can be made on, per task, and whether lower is better.
fn metric_names(task: Task) -> &'static [&'static str] {
    match task {
        Task::R2r => &["SR", "SPL", "OSR", "NE", "TL", "nDTW", "SDTW", "CLS"],
        Task::Reverie => &["SR", "SPL", "OSR", "NE", "TL", "RGS", "RGSPL"],
    }
}

fn lower_is_better(metric: &str) -> bool {
    matches!(metric, "NE" | "TL")
}

/// `--metric` in the spelling of the summaries (case does not matter), or an error listing them.
fn resolve_metric(task: Task, given: &str) -> anyhow::Result<&'static str> {
    let names = metric_names(task);
    names
        .iter()
        .copied()
        .find(|n| n.eq_ignore_ascii_case(given.trim()))
        .with_context(|| {
            format!(
                "unknown --metric {given:?} for {task}; one of {}",
                names.join(", ")
            )
        })
}

/// A setting's file stem: a hash of its full configuration, so the same setting always maps to
/// the same journal (and a changed grid never resumes into another setting's episodes).
fn setting_id(c: &DartConfig) -> anyhow::Result<String> {
    use sha2::{Digest, Sha256};
    let h = Sha256::digest(serde_json::to_vec(c)?);
    Ok(h.iter().take(6).map(|b| format!("{b:02x}")).collect())
}

/// One setting scored on one split.
struct Scored {
    summary: Summary,
    per_episode: Vec<EpisodeScore>,
    /// Wall time of this call; episodes taken from the journal cost (nearly) nothing.
    runtime_s: f64,
    /// Episodes taken from the journal of an earlier run.
    resumed: usize,
}

/// A split's session with its encoded instructions; settings run on it through journals in `dir`.
struct SplitRun<'a> {
    ctx: &'a Ctx,
    task: Task,
    split: String,
    session: Session,
    texts: Vec<vln_nav::EncodedText>,
    dir: PathBuf,
    partial: bool,
}

impl<'a> SplitRun<'a> {
    fn open(ctx: &'a Ctx, a: &SweepArgs, split: &str, dir: PathBuf) -> anyhow::Result<Self> {
        let session = a.m.session(ctx, a.task, split, a.limit, None)?;
        let texts = session.encode_all(&session.navigator(DartConfig::default()))?;
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        Ok(SplitRun {
            ctx,
            task: a.task,
            split: split.to_string(),
            session,
            texts,
            dir,
            partial: a.limit.is_some(),
        })
    }

    fn score(&self, config: &DartConfig, label: &str) -> anyhow::Result<Scored> {
        let nav = self.session.navigator(config.clone());
        let journal = self.dir.join(format!("{}.jsonl", setting_id(config)?));
        let resumed = std::fs::read_to_string(&journal)
            .map(|t| t.lines().filter(|l| !crate::journal::is_header(l)).count())
            .unwrap_or(0)
            .min(self.session.episodes.len());
        let t0 = Instant::now();
        let results = self
            .session
            .run(&nav, &self.texts, label, self.ctx.quiet, Some(&journal))?;
        let runtime_s = t0.elapsed().as_secs_f64();
        let ev = crate::report::score_results(
            self.task,
            &self.session.episodes,
            &results,
            &self.session.scans,
            label,
            self.partial,
        )?;
        Ok(Scored {
            summary: ev.summary,
            per_episode: ev.per_episode,
            runtime_s,
            resumed,
        })
    }
}

fn metric_of(s: &Summary, metric: &str) -> f64 {
    s.to_json()[metric].as_f64().unwrap_or(f64::NAN)
}

#[derive(Serialize)]
struct PointReport {
    label: String,
    varied: Vec<(String, String)>,
    config: DartConfig,
    summary: serde_json::Value,
    runtime_s: f64,
    resumed_episodes: usize,
}

#[derive(Serialize)]
struct SplitReport {
    split: String,
    episodes: usize,
    defaults: serde_json::Value,
    chosen: serde_json::Value,
    /// chosen − defaults, paired over instructions.
    deltas: Vec<Delta>,
}

/// `sweep.json`.
#[derive(Serialize)]
struct SweepSummary {
    task: String,
    variant: String,
    model: String,
    observations: String,
    metric: String,
    tune_split: String,
    tune_episodes: usize,
    points: Vec<PointReport>,
    /// Index into `points`.
    chosen: usize,
    /// The variant with the paper's hyper-parameters.
    defaults: DartConfig,
    tune: SplitReport,
    report: SplitReport,
    bootstrap: serde_json::Value,
}

pub fn run(ctx: &Ctx, a: SweepArgs) -> anyhow::Result<()> {
    let metric = resolve_metric(a.task, &a.metric)?;
    if a.tune_split == a.report_split {
        bail!(
            "--tune-split and --report-split are both {:?}: a setting chosen on a split is not reported on it",
            a.tune_split
        );
    }
    let points = a.dart.grid(a.variant)?;
    let out = a.out.clone().unwrap_or_else(|| {
        PathBuf::from("results").join(format!("sweep-{}-{}", a.task, a.variant))
    });
    tracing::info!(
        "sweep: {} settings of {} on {} (choosing by {metric}), then {}",
        points.len(),
        a.variant,
        a.tune_split,
        a.report_split
    );
    let defaults = DartConfig::for_variant(a.variant);
    let stats = bootstrap::standard_stats(a.task);

    let tune = SplitRun::open(ctx, &a, &a.tune_split, out.join(&a.tune_split))?;
    let mut scored = Vec::with_capacity(points.len());
    for (i, p) in points.iter().enumerate() {
        let s = tune.score(&p.config, &format!("{}/{}", i + 1, points.len()))?;
        tracing::info!(
            "{}: {metric} {:.2} (SR {:.2}, SPL {:.2}) in {:.1} s",
            p.label(),
            metric_of(&s.summary, metric),
            s.summary.sr,
            s.summary.spl,
            s.runtime_s
        );
        scored.push(s);
    }
    let values: Vec<f64> = scored
        .iter()
        .map(|s| metric_of(&s.summary, metric))
        .collect();
    let configs: Vec<&DartConfig> = points.iter().map(|p| &p.config).collect();
    let chosen = choose(&values, &configs, &defaults, metric);
    tracing::info!("chosen on {}: {}", a.tune_split, points[chosen].label());
    let tune_defaults = tune.score(&defaults, "defaults")?;
    let tune_report = split_report(
        &tune,
        &tune_defaults,
        &scored[chosen],
        &stats,
        a.bootstrap.resampling(),
    )?;
    let model_dir = tune.session.model_summary(&a.m.model_dir(a.task));
    let observations = tune.session.observations_summary();
    let tune_episodes = tune.session.episodes.len();
    drop(tune);

    let report = SplitRun::open(ctx, &a, &a.report_split, out.join(&a.report_split))?;
    let rep_defaults = report.score(&defaults, "defaults")?;
    let rep_chosen = report.score(&points[chosen].config, "chosen")?;
    let report_report = split_report(
        &report,
        &rep_defaults,
        &rep_chosen,
        &stats,
        a.bootstrap.resampling(),
    )?;

    let summary = SweepSummary {
        task: a.task.to_string(),
        variant: a.variant.to_string(),
        model: model_dir,
        observations,
        metric: metric.to_string(),
        tune_split: a.tune_split.clone(),
        tune_episodes,
        points: points
            .iter()
            .zip(&scored)
            .map(|(p, s)| PointReport {
                label: p.label(),
                varied: p.varied.clone(),
                config: p.config.clone(),
                summary: s.summary.to_json(),
                runtime_s: s.runtime_s,
                resumed_episodes: s.resumed,
            })
            .collect(),
        chosen,
        defaults,
        tune: tune_report,
        report: report_report,
        bootstrap: a.bootstrap.resampling().to_json(),
    };
    write_outputs(&out, &summary, &points, &scored, metric)?;
    print!("{}", sweep_md(&summary));
    tracing::info!("results in {}", out.display());
    Ok(())
}

/// Index of the best setting by `metric`. Among equals the paper's defaults win when the grid
/// holds them (no change from the paper without evidence), else the earliest.
fn choose(values: &[f64], configs: &[&DartConfig], defaults: &DartConfig, metric: &str) -> usize {
    let key = |v: f64| if lower_is_better(metric) { -v } else { v };
    let mut best = 0;
    for (i, &v) in values.iter().enumerate() {
        if key(v) > key(values[best]) {
            best = i;
        }
    }
    let top = values[best];
    values
        .iter()
        .zip(configs)
        .position(|(&v, c)| v == top && *c == defaults)
        .unwrap_or(best)
}

fn split_report(
    run: &SplitRun<'_>,
    defaults: &Scored,
    chosen: &Scored,
    stats: &[(&str, bootstrap::Statistic)],
    resampling: bootstrap::Resampling,
) -> anyhow::Result<SplitReport> {
    let deltas = bootstrap::paired_bootstrap(
        &defaults.per_episode,
        &chosen.per_episode,
        stats,
        resampling,
    )
    .map_err(anyhow::Error::msg)?;
    Ok(SplitReport {
        split: run.split.clone(),
        episodes: run.session.episodes.len(),
        defaults: defaults.summary.to_json(),
        chosen: chosen.summary.to_json(),
        deltas,
    })
}

fn write_outputs(
    out: &Path,
    s: &SweepSummary,
    points: &[GridPoint],
    scored: &[Scored],
    metric: &str,
) -> anyhow::Result<()> {
    write_atomic(
        &out.join("sweep.json"),
        serde_json::to_string_pretty(s)?.as_bytes(),
    )?;
    write_atomic(&out.join("sweep.md"), sweep_md(s).as_bytes())?;
    write_atomic(&out.join("sweep.csv"), sweep_csv(s, points).as_bytes())?;
    let bars: Vec<(String, f64)> = points
        .iter()
        .zip(scored)
        .map(|(p, r)| (p.label(), metric_of(&r.summary, metric)))
        .collect();
    let default_value = s.tune.defaults[metric].as_f64().unwrap_or(f64::NAN);
    write_atomic(
        &out.join(SWEEP_SVG),
        crate::figures::sweep_svg(
            &format!(
                "{} {} — {} episodes: {metric} of each {} setting",
                s.task.to_uppercase(),
                s.tune_split,
                s.tune_episodes,
                s.variant
            ),
            metric,
            &bars,
            s.chosen,
            default_value,
        )
        .as_bytes(),
    )?;
    Ok(())
}

const SWEEP_SVG: &str = "sweep.svg";

/// The summary columns of a table row, in the summaries' order.
fn metric_columns(task: &str) -> &'static [&'static str] {
    if task == "reverie" {
        &["TL", "NE", "SR", "OSR", "SPL", "RGS", "RGSPL"]
    } else {
        &["TL", "NE", "SR", "OSR", "SPL", "nDTW", "SDTW", "CLS"]
    }
}

fn sweep_csv(s: &SweepSummary, points: &[GridPoint]) -> String {
    let flags: Vec<&str> = points
        .first()
        .map(|p| p.varied.iter().map(|(f, _)| f.as_str()).collect())
        .unwrap_or_default();
    let cols = metric_columns(&s.task);
    let mut o = String::new();
    let head: Vec<String> = std::iter::once("setting".to_string())
        .chain(flags.iter().map(|f| f.trim_start_matches("--").to_string()))
        .chain(cols.iter().map(|c| c.to_string()))
        .chain(["backtrack_rate", "steps", "runtime_s", "chosen"].map(String::from))
        .collect();
    let _ = writeln!(o, "{}", head.join(","));
    for (i, p) in s.points.iter().enumerate() {
        let mut row = vec![(i + 1).to_string()];
        row.extend(p.varied.iter().map(|(_, v)| v.clone()));
        for c in cols.iter().copied().chain(["backtrack_rate", "steps"]) {
            row.push(format!("{:.4}", p.summary[c].as_f64().unwrap_or(f64::NAN)));
        }
        row.push(format!("{:.2}", p.runtime_s));
        row.push(((i == s.chosen) as u8).to_string());
        let _ = writeln!(o, "{}", row.join(","));
    }
    o
}

fn delta_cell(deltas: &[Delta], metric: &str) -> String {
    deltas
        .iter()
        .find(|d| d.metric == metric)
        .map(|d| {
            format!(
                "{:+.2} [{:+.2}, {:+.2}]{}",
                d.delta,
                d.ci_low,
                d.ci_high,
                if d.significant { "*" } else { "" }
            )
        })
        .unwrap_or_default()
}

fn sweep_md(s: &SweepSummary) -> String {
    let cols = metric_columns(&s.task);
    let mut t = String::new();
    let _ = writeln!(
        t,
        "# Sweep of {} on {} — chosen by {} on {}, reported on {}\n",
        s.variant,
        s.task.to_uppercase(),
        s.metric,
        s.tune_split,
        s.report.split
    );
    let _ = writeln!(
        t,
        "Model: {}. Observations: {}. Δ = chosen − the paper's defaults, 95% paired-bootstrap CI ({} resamples, seed {}); * = CI excludes 0.\n",
        s.model, s.observations, s.bootstrap["resamples"], s.bootstrap["seed"]
    );
    let _ = writeln!(
        t,
        "## The grid on {} ({} episodes)\n",
        s.tune_split, s.tune_episodes
    );
    let _ = writeln!(
        t,
        "| # | setting | {} | runtime (s) |\n|---|---|{}---|",
        cols.join(" | "),
        "---|".repeat(cols.len())
    );
    for (i, p) in s.points.iter().enumerate() {
        let mark = if i == s.chosen { " **(chosen)**" } else { "" };
        let cells: Vec<String> = cols
            .iter()
            .map(|c| format!("{:.2}", p.summary[*c].as_f64().unwrap_or(f64::NAN)))
            .collect();
        let runtime = if p.resumed_episodes > 0 {
            format!(
                "{:.1} (resumed {} episodes)",
                p.runtime_s, p.resumed_episodes
            )
        } else {
            format!("{:.1}", p.runtime_s)
        };
        let _ = writeln!(
            t,
            "| {} | {}{mark} | {} | {runtime} |",
            i + 1,
            p.label,
            cells.join(" | "),
        );
    }
    let _ = writeln!(t, "\n![{} of each setting]({SWEEP_SVG})", s.metric);
    for (title, r) in [("Tuning split", &s.tune), ("Reported", &s.report)] {
        let _ = writeln!(
            t,
            "\n## {title}: {} ({} episodes)\n\n| setting | {} |\n|---|{}",
            r.split,
            r.episodes,
            cols.join(" | "),
            "---|".repeat(cols.len())
        );
        for (name, v) in [("defaults", &r.defaults), ("chosen", &r.chosen)] {
            let cells: Vec<String> = cols
                .iter()
                .map(|c| {
                    let x = format!("{:.2}", v[*c].as_f64().unwrap_or(f64::NAN));
                    if name == "chosen" {
                        let d = delta_cell(&r.deltas, c);
                        if d.is_empty() {
                            x
                        } else {
                            format!("{x} ({d})")
                        }
                    } else {
                        x
                    }
                })
                .collect();
            let _ = writeln!(t, "| {name} | {} |", cells.join(" | "));
        }
    }
    let _ = writeln!(
        t,
        "\nChosen: {} (setting {} of {}).",
        s.points[s.chosen].label,
        s.chosen + 1,
        s.points.len()
    );
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_best_wins_and_ties_go_to_the_defaults_else_the_earliest() {
        let d = DartConfig::for_variant(Variant::DecayAntiLoop);
        let mut other = d.clone();
        other.revisit_penalty = 0.0;
        let mut third = d.clone();
        third.backtrack_penalty = 0.4;
        let cfgs = [&other, &d, &third];
        assert_eq!(choose(&[1.0, 2.0, 3.0], &cfgs, &d, "SPL"), 2);
        assert_eq!(
            choose(&[3.0, 3.0, 1.0], &cfgs, &d, "SPL"),
            1,
            "tie: defaults"
        );
        assert_eq!(
            choose(&[3.0, 1.0, 3.0], &cfgs, &d, "SPL"),
            0,
            "tie: earliest"
        );
        assert_eq!(
            choose(&[5.0, 6.0, 4.0], &cfgs, &d, "NE"),
            2,
            "NE is minimised"
        );
        assert_eq!(resolve_metric(Task::R2r, "ndtw").unwrap(), "nDTW");
        assert!(resolve_metric(Task::Reverie, "nDTW").is_err());
    }
}
