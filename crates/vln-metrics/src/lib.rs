//! Scoring trajectories exactly as the R2R/REVERIE community does.
//!
//! [`trajectory`] reads submission files, [`measures`] holds the per-episode formulas, and
//! [`score`] validates a submission against a split (start viewpoint, connected hops, known
//! ids) and produces per-episode rows ([`EpisodeScore`], kept for paired tests) and the
//! means ([`Summary`], rates ×100, lengths in metres).

pub mod bootstrap;
pub mod measures;
pub mod trajectory;

pub use trajectory::{parse_trajectories, read_trajectories, Trajectory};

use serde::Serialize;
use std::collections::HashMap;
use std::path::PathBuf;
use vln_data::Task;
use vln_scans::{Scan, ScanError, ScanSet};
use vln_tasks::Episode;

#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    File(#[from] vln_data::io::FileError),
    #[error("{file}: {item}: {msg}")]
    Invalid {
        file: String,
        item: String,
        msg: String,
    },
    #[error("{file}: {missing} of {total} episodes have no trajectory (first: {first}); pass --allow-partial to score the others")]
    Missing {
        file: String,
        missing: usize,
        total: usize,
        first: String,
    },
    #[error("{0}")]
    Scan(#[from] ScanError),
    #[error("the split has no reference paths to score against (e.g. the test split)")]
    NoReference,
}

/// Metrics of one episode (lengths in metres, indicators as 0/1).
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct EpisodeScore {
    pub instr_id: String,
    pub scan: String,
    pub trajectory_length: f64,
    pub nav_error: f64,
    pub success: f64,
    pub oracle_success: f64,
    pub spl: f64,
    pub ndtw: f64,
    pub sdtw: f64,
    pub cls: f64,
    /// REVERIE only: grounding success and its length-weighted form.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rgs: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rgspl: Option<f64>,
    pub reference_length: f64,
    /// Single-hop moves.
    pub steps: usize,
    /// Moves that return to the viewpoint two hops earlier.
    pub backtracks: usize,
}

/// Means over episodes (rates ×100).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    #[serde(skip)]
    pub task: Task,
    pub episodes: usize,
    pub tl: f64,
    pub ne: f64,
    pub sr: f64,
    pub osr: f64,
    pub spl: f64,
    pub ndtw: f64,
    pub sdtw: f64,
    pub cls: f64,
    pub rgs: f64,
    pub rgspl: f64,
    /// Share (%) of all single-hop moves that are backtracks (pooled over episodes).
    pub backtrack_rate: f64,
    /// Single-hop moves per episode.
    pub steps: f64,
}

impl Summary {
    pub fn from_scores(task: Task, scores: &[EpisodeScore]) -> Summary {
        let n = scores.len().max(1) as f64;
        let mean = |f: &dyn Fn(&EpisodeScore) -> f64| scores.iter().map(f).sum::<f64>() / n;
        let moves: usize = scores.iter().map(|s| s.steps).sum();
        let backs: usize = scores.iter().map(|s| s.backtracks).sum();
        Summary {
            task,
            episodes: scores.len(),
            tl: mean(&|s| s.trajectory_length),
            ne: mean(&|s| s.nav_error),
            sr: 100.0 * mean(&|s| s.success),
            osr: 100.0 * mean(&|s| s.oracle_success),
            spl: 100.0 * mean(&|s| s.spl),
            ndtw: 100.0 * mean(&|s| s.ndtw),
            sdtw: 100.0 * mean(&|s| s.sdtw),
            cls: 100.0 * mean(&|s| s.cls),
            rgs: 100.0 * mean(&|s| s.rgs.unwrap_or(0.0)),
            rgspl: 100.0 * mean(&|s| s.rgspl.unwrap_or(0.0)),
            backtrack_rate: if moves == 0 {
                0.0
            } else {
                100.0 * backs as f64 / moves as f64
            },
            steps: mean(&|s| s.steps as f64),
        }
    }

    /// The `--json` object: exactly the keys of the task's table.
    pub fn to_json(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        m.insert("episodes".into(), self.episodes.into());
        for (k, v) in [
            ("TL", self.tl),
            ("NE", self.ne),
            ("SR", self.sr),
            ("OSR", self.osr),
            ("SPL", self.spl),
        ] {
            m.insert(k.into(), v.into());
        }
        let extra: [(&str, f64); 3] = match self.task {
            Task::R2r => [("nDTW", self.ndtw), ("SDTW", self.sdtw), ("CLS", self.cls)],
            Task::Reverie => [("RGS", self.rgs), ("RGSPL", self.rgspl), ("", 0.0)],
        };
        for (k, v) in extra.into_iter().filter(|(k, _)| !k.is_empty()) {
            m.insert(k.into(), v.into());
        }
        m.insert("backtrack_rate".into(), self.backtrack_rate.into());
        m.insert("steps".into(), self.steps.into());
        serde_json::Value::Object(m)
    }

    /// A table for people.
    pub fn to_table(&self) -> String {
        let j = self.to_json();
        let obj = j.as_object().expect("summary is an object");
        let (mut head, mut row) = (String::new(), String::new());
        for (k, v) in obj {
            let cell = if k == "episodes" {
                format!("{}", v)
            } else {
                format!("{:.2}", v.as_f64().unwrap_or(f64::NAN))
            };
            let w = k.len().max(cell.len());
            head.push_str(&format!("{k:>w$}  "));
            row.push_str(&format!("{cell:>w$}  "));
        }
        format!("{}\n{}\n", head.trim_end(), row.trim_end())
    }
}

/// Whether an episode that ends at viewpoint `vp` succeeds ([`score_episode`]'s rule):
/// R2R within [`measures::SUCCESS_RADIUS`] of the reference path's end, REVERIE at one of
/// `goals`. `reference` and `goals` hold viewpoint indices of `scan`.
pub fn success_at(
    task: Task,
    scan: &Scan,
    vp: usize,
    reference: &[usize],
    goals: &[usize],
) -> bool {
    match task {
        Task::R2r => reference
            .last()
            .is_some_and(|&g| scan.distance(vp, g) < measures::SUCCESS_RADIUS),
        Task::Reverie => goals.contains(&vp),
    }
}

/// Scores one validated episode; `path` holds viewpoint indices, one per hop.
pub fn score_episode(
    task: Task,
    scan: &Scan,
    ep: &Episode,
    path: &[usize],
    reference: &[usize],
    goals: &[usize],
    pred_obj: Option<&str>,
) -> EpisodeScore {
    let d = |a: usize, b: usize| scan.distance(a, b);
    let tl = measures::path_length(path, &d);
    let ref_len = measures::path_length(reference, &d);
    let last = *path.last().expect("validated path is non-empty");
    let goal_end = *reference.last().expect("reference is non-empty");
    let ne = d(last, goal_end);
    let at = |vp: usize| success_at(task, scan, vp, reference, goals);
    let (success, oracle) = (at(last), path.iter().any(|&p| at(p)));
    let success = success as u8 as f64;
    let eff = measures::efficiency(ref_len, tl);
    let ndtw = measures::ndtw(path, reference, &d);
    let (rgs, rgspl) = match task {
        Task::R2r => (None, None),
        Task::Reverie => {
            let g = (pred_obj.is_some() && pred_obj == ep.obj_id.as_deref()) as u8 as f64;
            (Some(g), Some(g * eff))
        }
    };
    EpisodeScore {
        instr_id: ep.instr_id.clone(),
        scan: ep.scan.clone(),
        trajectory_length: tl,
        nav_error: ne,
        success,
        oracle_success: oracle as u8 as f64,
        spl: success * eff,
        ndtw,
        sdtw: success * ndtw,
        cls: measures::cls(path, reference, &d),
        rgs,
        rgspl,
        reference_length: ref_len,
        steps: path.len().saturating_sub(1),
        backtracks: measures::backtracks(path),
    }
}

/// Options of [`score`].
#[derive(Debug, Clone, Default)]
pub struct ScoreOptions {
    /// Score the episodes present instead of failing on missing ones.
    pub allow_partial: bool,
}

/// A scored submission: per-episode rows in split order, and their means.
#[derive(Debug, Clone)]
pub struct Evaluation {
    pub per_episode: Vec<EpisodeScore>,
    pub summary: Summary,
}

/// Validates `trajs` against `episodes` and scores them. `file` names the submission in errors.
pub fn score(
    task: Task,
    episodes: &[Episode],
    trajs: &[Trajectory],
    scans: &ScanSet,
    file: &str,
    opts: &ScoreOptions,
) -> Result<Evaluation, MetricsError> {
    let invalid = |item: String, msg: String| MetricsError::Invalid {
        file: file.to_string(),
        item,
        msg,
    };
    // Episodes without a reference path cannot be scored (R2R's evaluator skips them too).
    let scorable: HashMap<&str, &Episode> = episodes
        .iter()
        .filter(|e| e.has_reference())
        .map(|e| (e.instr_id.as_str(), e))
        .collect();
    if scorable.is_empty() {
        return Err(MetricsError::NoReference);
    }
    let mut by_id: HashMap<&str, &Trajectory> = HashMap::with_capacity(trajs.len());
    for (i, t) in trajs.iter().enumerate() {
        if !scorable.contains_key(t.instr_id.as_str()) {
            return Err(invalid(
                format!("item {i}"),
                format!("unknown instr_id {} (not in this split)", t.instr_id),
            ));
        }
        if by_id.insert(t.instr_id.as_str(), t).is_some() {
            return Err(invalid(
                format!("item {i}"),
                format!("duplicate instr_id {}", t.instr_id),
            ));
        }
    }
    let missing: Vec<&Episode> = episodes
        .iter()
        .filter(|e| e.has_reference() && !by_id.contains_key(e.instr_id.as_str()))
        .collect();
    if !missing.is_empty() && !opts.allow_partial {
        return Err(MetricsError::Missing {
            file: file.to_string(),
            missing: missing.len(),
            total: scorable.len(),
            first: missing[0].instr_id.clone(),
        });
    }
    let mut per_episode = Vec::with_capacity(by_id.len());
    for ep in episodes.iter().filter(|e| e.has_reference()) {
        let Some(t) = by_id.get(ep.instr_id.as_str()) else {
            continue;
        };
        let what = || format!("instr_id {}", ep.instr_id);
        let scan = scans.get(&ep.scan)?;
        let mut path = Vec::with_capacity(t.path.len());
        for vp in &t.path {
            let i = scan.index_of(vp).map_err(|_| {
                invalid(
                    what(),
                    format!("unknown viewpoint {vp} in scan {}", ep.scan),
                )
            })?;
            path.push(i);
        }
        if t.path[0] != ep.start() {
            return Err(invalid(
                what(),
                format!(
                    "trajectory starts at {} but the episode starts at {}",
                    t.path[0],
                    ep.start()
                ),
            ));
        }
        for (k, w) in path.windows(2).enumerate() {
            if !scan.connected(w[0], w[1]) {
                return Err(invalid(
                    what(),
                    format!(
                        "hop {k} from {} to {} is not a navigable edge of scan {}",
                        t.path[k],
                        t.path[k + 1],
                        ep.scan
                    ),
                ));
            }
        }
        let reference: Vec<usize> = ep
            .path
            .iter()
            .map(|v| scan.index_of(v))
            .collect::<Result<_, _>>()?;
        let goals: Vec<usize> = ep
            .goals
            .iter()
            .filter_map(|v| scan.index_of(v).ok())
            .collect();
        per_episode.push(score_episode(
            task,
            &scan,
            ep,
            &path,
            &reference,
            &goals,
            t.pred_obj_id.as_deref(),
        ));
    }
    let summary = Summary::from_scores(task, &per_episode);
    Ok(Evaluation {
        per_episode,
        summary,
    })
}

/// Per-episode rows as CSV (header first).
pub fn per_episode_csv(rows: &[EpisodeScore]) -> String {
    let mut s = String::from("instr_id,scan,TL,NE,SR,OSR,SPL,nDTW,SDTW,CLS,RGS,RGSPL,reference_length,steps,backtracks\n");
    let opt = |v: Option<f64>| v.map(|x| format!("{x}")).unwrap_or_default();
    for r in rows {
        s.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.instr_id,
            r.scan,
            r.trajectory_length,
            r.nav_error,
            r.success,
            r.oracle_success,
            r.spl,
            r.ndtw,
            r.sdtw,
            r.cls,
            opt(r.rgs),
            opt(r.rgspl),
            r.reference_length,
            r.steps,
            r.backtracks
        ));
    }
    s
}
