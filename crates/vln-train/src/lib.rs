//! # vln-train — imitation learning of small GridMM navigators (DUET/GridMM fine-tune style)
//!
//! * [`expert`]: DUET's `_teacher_action` on the explored graph (STOP at a goal, else the
//!   non-visited node minimising `d(cur, v) + d(v, goal)` on the full scan graph);
//! * [`TrainPolicy`]: a [`vln_nav::Policy`] that adds `CE(log_softmax(fused_logits), expert)`
//!   at every step (and REVERIE's grounding CE on `obj_logits` at goal viewpoints) and then
//!   follows the expert (teacher forcing) or samples from `softmax(fused_logits)` (sampled
//!   rollouts, still supervised by the expert); the mode is drawn per episode;
//! * [`Trainer`]: the model in a `VarMap`, a saveable [`adamw::AdamW`], mini-batch steps with
//!   episodes in parallel (each thread backpropagates its episode; gradients are summed per
//!   parameter in episode order, so results do not depend on scheduling), checkpoints;
//! * [`GoalHead`]: the goal auxiliary (`--goal-weight`), a training-only head on the graph
//!   tokens that learns where stopping would succeed;
//! * [`PathCost`]: the path-cost policy gradient on sampled rollouts (`--path-cost-weight`);
//! * `self_critic`: the self-critical SPL policy gradient on sampled rollouts, greedy walk as
//!   baseline (`--scst-weight`);
//! * `templates`: template episodes on sampled training-scan paths (`--template-train`);
//! * `feature_dropout`: EnvDrop-style per-episode dropout of feature columns (`--feature-dropout`);
//! * [`train_stop_critic`]: the STOP critic ([`vln_nav::StopHead`]) fitted to a frozen
//!   navigator's own decisions;
//! * [`average_packages`]: checkpoint weight averaging (SWA) into a new package;
//!   [`ensemble_packages`]: packages of one model gathered into an ensemble package;
//! * [`train`]: the whole run (text features once, epochs, validation, log, checkpoints, resume);
//!
//! Resume restores the weights, the AdamW moments and step count, and the epoch counter; the
//! data order and sampling are functions of (seed, epoch, episode), so a resumed run continues
//! exactly where an uninterrupted one would be (up to float summation order, which is fixed).

pub mod adamw;
pub mod expert;

mod average;
mod error;
mod feature_dropout;
mod goal_head;
mod hyper;
mod options;
mod package;
mod path_cost;
mod policy;
mod progress;
mod report;
mod run;
mod schedule;
mod self_critic;
mod stop_critic;
mod stream;
mod templates;
mod tokenizer;
mod trainer;
mod validate;

pub use average::{average_packages, ensemble_packages};
pub use error::{Result, TrainError};
pub use goal_head::GoalHead;
pub use hyper::Hyper;
pub use options::{check_template_share, small_config, ExtraTrain, Features, TrainOptions};
pub use package::TrainState;
pub use path_cost::PathCost;
pub use policy::TrainPolicy;
pub use report::{EpochLog, TrainReport};
pub use run::train;
pub use schedule::LrSchedule;
pub use stop_critic::{
    auc, train_stop_critic, StopCriticEpoch, StopCriticFit, StopCriticOptions, StopSample,
};
pub use tokenizer::zero_id_tokenizer;
pub use trainer::{BatchStats, TrainCtx, Trainer};
pub use validate::{fixed_subset, validate, ValScores};
