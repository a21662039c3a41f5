//! What a run reports: the per-epoch `train-log.jsonl` lines and the final [`TrainReport`].

use crate::error::io_err;
use crate::{BatchStats, Result, ValScores};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One line of `train-log.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct EpochLog {
    pub epoch: usize,
    pub episodes: usize,
    pub optimizer_steps: usize,
    /// Mean navigation CE per supervised step.
    pub loss: f64,
    pub ground_loss: f64,
    /// Mean weighted BCE of the goal auxiliary per step (`--goal-weight`; absent when off).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub goal_loss: Option<f64>,
    /// Mean cost of the sampled episodes under the path-cost term, metres of excess walk plus
    /// the failure charge (`--path-cost-weight`; absent when off).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub path_cost: Option<f64>,
    /// Mean SPL of the sampled and of the greedy walks of the sampled episodes under the
    /// self-critical term (`--scst-weight`; absent when off).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scst_spl: Option<[f64; 2]>,
    /// Share of supervised steps where the model's argmax equals the expert.
    pub expert_agreement: f64,
    pub val: Option<ValScores>,
    /// Learning rate of the epoch's last optimizer step.
    pub lr: f64,
    /// Training seconds of this epoch (validation excluded).
    pub secs: f64,
    /// Wall milliseconds per supervised decision step (forward + backward, all threads).
    pub ms_per_step: f64,
}

impl EpochLog {
    /// The line of `epoch` from its summed batch statistics `agg` and `secs` of training.
    pub(crate) fn new(
        epoch: usize,
        agg: &BatchStats,
        optimizer_steps: usize,
        val: Option<ValScores>,
        lr: f64,
        secs: f64,
    ) -> Self {
        EpochLog {
            epoch,
            episodes: agg.episodes,
            optimizer_steps,
            loss: agg.nav_loss_sum / agg.steps.max(1) as f64,
            ground_loss: agg.ground_loss_sum / agg.ground_steps.max(1) as f64,
            goal_loss: (agg.goal_steps > 0).then(|| agg.goal_loss_sum / agg.goal_steps as f64),
            path_cost: (agg.path_cost_episodes > 0)
                .then(|| agg.path_cost_sum / agg.path_cost_episodes as f64),
            scst_spl: (agg.scst_episodes > 0).then(|| {
                let n = agg.scst_episodes as f64;
                [agg.scst_sampled_spl / n, agg.scst_greedy_spl / n]
            }),
            expert_agreement: agg.agree as f64 / agg.steps.max(1) as f64,
            val,
            lr,
            secs,
            ms_per_step: 1e3 * secs / agg.steps.max(1) as f64,
        }
    }

    /// Appends this as one JSON line to `path` (created if missing) and returns the line.
    pub(crate) fn append_to(&self, path: &Path) -> Result<String> {
        use std::io::Write;
        let line = serde_json::to_string(self).expect("json");
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| io_err(path, e))?;
        writeln!(f, "{line}").map_err(|e| io_err(path, e))?;
        Ok(line)
    }
}

/// What [`crate::train`] returns.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub epochs_done: usize,
    pub logs: Vec<EpochLog>,
    pub params: usize,
    pub out_dir: PathBuf,
    pub text_secs: f64,
}
