//! `summary.json`: what a results folder says about its run and each variant (scores,
//! bootstrap deltas, runtimes, anti-loop counters). Written by `report`, read by `merge`,
//! drawn by `figures`, returned by [`crate::compare`].

use anyhow::Context;
use dart::AntiLoopCounters;
use serde::Serialize;
use std::path::Path;
use vln_metrics::bootstrap::Delta;

/// The file's name inside a results folder.
pub const SUMMARY_FILE: &str = "summary.json";

#[derive(Serialize, serde::Deserialize)]
pub struct VariantReport {
    pub variant: String,
    pub summary: serde_json::Value,
    /// Wall time of the model loop over all episodes, text encoding excluded.
    pub runtime_s: f64,
    /// Sum of per-episode model-loop times (independent of threads; survives resumes).
    pub episode_seconds_sum: f64,
    /// Episodes taken from the journal of an interrupted run (their wall time is not in runtime_s).
    pub resumed_episodes: usize,
    pub anti_loop: AntiLoopCounters,
    /// How the episodes ended (absent in folders written before it existed).
    #[serde(default)]
    pub endings: Endings,
    pub deltas: Vec<Delta>,
    /// Mean ms per decision step, by 0-based step index.
    pub ms_per_step: Vec<f64>,
}

/// How a variant's episodes ended. An episode that never chooses STOP runs to the decision
/// limit and then moves to the visited node with the highest STOP probability (upstream's rule),
/// so `max_steps` counts the walks that did not know where to stop.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct Endings {
    pub stop: usize,
    pub max_steps: usize,
    pub no_node_left: usize,
    /// Ended by `stop_patience` (absent in folders written before it existed).
    #[serde(default)]
    pub patience: usize,
    /// Ended by the STOP critic's `stop_head` rule (absent in folders written before it).
    #[serde(default)]
    pub critic: usize,
}

impl Endings {
    pub fn of(results: &[vln_nav::EpisodeResult]) -> Self {
        let mut e = Endings::default();
        for r in results {
            match r.stop_reason {
                vln_nav::StopReason::Stop => e.stop += 1,
                vln_nav::StopReason::MaxSteps => e.max_steps += 1,
                vln_nav::StopReason::NoNodeLeft => e.no_node_left += 1,
                vln_nav::StopReason::Patience => e.patience += 1,
                vln_nav::StopReason::Critic => e.critic += 1,
            }
        }
        e
    }

    /// Share (%) of episodes that ended at the decision limit.
    pub fn at_limit_pct(&self) -> f64 {
        let n = self.stop + self.max_steps + self.no_node_left + self.patience + self.critic;
        if n == 0 {
            0.0
        } else {
            100.0 * self.max_steps as f64 / n as f64
        }
    }
}

#[derive(Serialize, serde::Deserialize)]
pub struct CompareSummary {
    pub task: String,
    pub split: String,
    pub episodes: usize,
    pub observations: String,
    pub model: String,
    pub text_encoding_s: f64,
    pub reference: String,
    /// `K/N` when this folder holds one shard of a run.
    #[serde(default)]
    pub shard: Option<String>,
    pub bootstrap: serde_json::Value,
    pub variants: Vec<VariantReport>,
}

impl CompareSummary {
    /// Reads `dir/summary.json` of a finished `compare` or `merge` folder.
    pub fn read(dir: &Path) -> anyhow::Result<Self> {
        vln_data::io::read_json(&dir.join(SUMMARY_FILE))
            .with_context(|| format!("is {} a finished compare folder?", dir.display()))
    }
}
