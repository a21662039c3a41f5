//! The path-cost policy gradient (`train --path-cost-weight W`): a REINFORCE term on the
//! sampled rollouts that charges each sampled decision with what the rest of its walk costs.
//!
//! Why: the imitation loss asks for the expert's next hop at every step, one step at a time;
//! it never says that a detour, a far jump back to an old frontier node or a missed STOP costs
//! the whole episode's SPL. Here a sampled move to node `v` from `cur` costs its excess walk,
//! `d_graph(cur, v) − (d(cur, goal) − d(v, goal))` metres (0 when it walks straight at the
//! goal; `d_graph` is the explored graph's path, what the agent walks), and an episode that
//! ends where stopping fails costs [`FAIL_METRES`] more. Decision `t`'s cost-to-go `C_t` (its
//! own and every later step's cost) weighs `log π(a_t)`: the loss `W · Σ_t (C_t / 10) · log π(a_t)`
//! lowers the probability of costly choices. All costs are ≥ 0, so a walk straight to the goal
//! that stops there adds nothing; a constant baseline of 0 keeps the estimate unbiased.

use candle_core::Tensor;

/// What ending an episode where stopping fails costs, in metres of walk (about one R2R path).
pub const FAIL_METRES: f64 = 10.0;

/// Metres per unit of loss weight (R2R paths are about 10 m).
const SCALE: f64 = 10.0;

/// The sampled decisions of one episode, recorded as the rollout runs.
#[derive(Default)]
pub struct PathCost {
    /// Per decision: `log π(a_t)` (differentiable) and the decision's own cost in metres.
    steps: Vec<(Tensor, f64)>,
    /// Whether the episode ended where stopping succeeds (set by the last decision).
    succeeded: bool,
}

impl PathCost {
    /// A move from `cur` to a node, walking `walk` metres on the explored graph, with
    /// `before`/`after` the metres from `cur`/the node to the nearest goal.
    pub fn record_move(
        &mut self,
        logp: Tensor,
        walk: f64,
        before: f64,
        after: f64,
        succeeds: bool,
    ) {
        let excess = (walk - (before - after)).max(0.0);
        self.steps
            .push((logp, if excess.is_finite() { excess } else { 0.0 }));
        self.succeeded = succeeds;
    }

    /// STOP where stopping `succeeds` or not.
    pub fn record_stop(&mut self, logp: Tensor, succeeds: bool) {
        self.steps.push((logp, 0.0));
        self.succeeded = succeeds;
    }

    /// Cost-to-go per decision in metres: the step's own cost, every later one's, and
    /// [`FAIL_METRES`] if the episode ended where stopping fails.
    pub fn costs_to_go(&self) -> Vec<f64> {
        let fail = if self.succeeded { 0.0 } else { FAIL_METRES };
        let mut acc = fail;
        let mut out = vec![0.0; self.steps.len()];
        for (k, (_, c)) in self.steps.iter().enumerate().rev() {
            acc += c;
            out[k] = acc;
        }
        out
    }

    /// `weight · Σ_t (C_t / 10) · log π(a_t)` and the episode's cost (metres: excess walk plus
    /// the failure charge); `None` when nothing was sampled.
    pub fn loss(&self, weight: f64) -> candle_core::Result<Option<(Tensor, f64)>> {
        let costs = self.costs_to_go();
        let Some(&total) = costs.first() else {
            return Ok(None);
        };
        let terms = self
            .steps
            .iter()
            .zip(&costs)
            .map(|((lp, _), c)| lp * (weight * c / SCALE))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Some((Tensor::stack(&terms, 0)?.sum_all()?, total)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn lp(x: f32) -> Tensor {
        Tensor::new(x, &Device::Cpu).unwrap()
    }

    #[test]
    fn a_straight_walk_that_stops_at_the_goal_costs_nothing() {
        let mut p = PathCost::default();
        p.record_move(lp(-0.1), 4.0, 9.0, 5.0, false);
        p.record_move(lp(-0.2), 5.0, 5.0, 0.0, true);
        p.record_stop(lp(-0.3), true);
        assert_eq!(p.costs_to_go(), vec![0.0, 0.0, 0.0]);
        let (l, c) = p.loss(1.0).unwrap().unwrap();
        assert_eq!((l.to_scalar::<f32>().unwrap(), c), (0.0, 0.0));
    }

    #[test]
    fn detours_and_failure_charge_every_decision_before_them() {
        let mut p = PathCost::default();
        // 6 m walked to come 2 m closer: 4 m of excess; then a straight 3 m; then STOP where
        // stopping fails (10 m more on every decision).
        p.record_move(lp(-1.0), 6.0, 8.0, 6.0, false);
        p.record_move(lp(-0.5), 3.0, 6.0, 3.0, false);
        p.record_stop(lp(-0.25), false);
        assert_eq!(p.costs_to_go(), vec![14.0, 10.0, 10.0]);
        let (l, c) = p.loss(0.5).unwrap().unwrap();
        // Σ log π · C / 10: −1 · 1.4 − 0.5 · 1.0 − 0.25 · 1.0, times W = 0.5.
        let want = -0.5 * (1.4 + 0.5 + 0.25);
        assert!((l.to_scalar::<f32>().unwrap() as f64 - want).abs() < 1e-6);
        assert_eq!(c, 14.0);
        assert!(PathCost::default().loss(1.0).unwrap().is_none());
    }

    #[test]
    fn an_unreachable_goal_adds_no_infinite_cost() {
        let mut p = PathCost::default();
        p.record_move(lp(-1.0), 3.0, f64::INFINITY, f64::INFINITY, false);
        assert_eq!(p.costs_to_go(), vec![FAIL_METRES]);
    }
}
