//! [`Hyper`]: the loss and rollout settings every training step reads (via [`crate::TrainCtx`]).

use serde::{Deserialize, Serialize};

/// Hyper-parameters of the loss and the rollouts.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Hyper {
    pub task_is_reverie: bool,
    /// Probability that an episode is teacher-forced (else sampled, still expert-supervised).
    pub teacher_ratio: f64,
    /// Weight of the REVERIE grounding CE.
    pub grounding_weight: f64,
    /// Weight of the navigation CE at steps whose expert action is STOP (1 = plain CE). STOP is
    /// one decision per episode against several moves, and a navigator that never stops loses
    /// most of its SPL.
    #[serde(default = "one")]
    pub stop_weight: f64,
    /// Weight of the goal auxiliary's BCE per step (0 = off; see `goal_head`).
    #[serde(default)]
    pub goal_weight: f64,
    /// Share of the navigation target moved to STOP at viewpoints where stopping already
    /// succeeds but the expert walks on to the goal (R2R: within 3 m; 0 = off). The expert says
    /// STOP only at the goal itself, so a navigator that passes through the success radius is
    /// taught to walk on; this teaches that stopping there is also right.
    #[serde(default)]
    pub near_goal_stop: f64,
    /// Weight of the path-cost policy gradient on sampled rollouts (0 = off; see
    /// `path_cost`): imitation supervises one step at a time, this charges each sampled
    /// decision with the excess walk and failure that follow it.
    #[serde(default)]
    pub path_cost_weight: f64,
    /// Weight of the self-critical SPL term on sampled rollouts (0 = off; see `self_critic`):
    /// the sampled walk's SPL minus the greedy walk's weighs its decisions' log-probabilities.
    #[serde(default)]
    pub scst_weight: f64,
    /// Global gradient-norm clip (0 = off).
    pub clip_norm: f64,
    /// Rate of the per-episode feature-column dropout of views and grid slots (0 = off; see
    /// `feature_dropout`).
    #[serde(default)]
    pub feature_dropout: f64,
    /// Dropout on the model's hidden states during each training episode's walk (0 = off; see
    /// `gridmm::with_dropout`).
    #[serde(default)]
    pub dropout: f64,
    pub seed: u64,
}

fn one() -> f64 {
    1.0
}
