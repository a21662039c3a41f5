//! Next-hop anti-loop penalty (spec 1.5).
//!
//! A global-graph navigator can pick a distant frontier node whose shortest
//! path starts by walking back where the agent came from. The penalty looks
//! at that *first hop*, not at the target, and subtracts a fixed amount from
//! the candidate's softmax probability. STOP is exempt, so the rule can only
//! move mass between navigation targets or make STOP win.

use std::collections::HashMap;
use std::hash::Hash;
use std::iter::Sum;
use std::ops::{Add, AddAssign};

use serde::{Deserialize, Serialize};

use crate::{DartConfig, DartError, ExploredGraph};

/// First node of a path (the step the agent actually takes first).
pub fn next_hop<N>(path: &[N]) -> Option<&N> {
    path.first()
}

/// The node passed through just before arriving at the end of `path`
/// (`path` excludes `cur`): `cur` for a one-hop move, `path[len-2]`
/// otherwise, `None` for an empty path.
pub fn prev_hop<'a, N>(path: &'a [N], cur: &'a N) -> Option<&'a N> {
    match path.len() {
        0 => None,
        1 => Some(cur),
        n => Some(&path[n - 2]),
    }
}

/// Softmax over the finite logits; non-finite entries (visited or padded
/// nodes, masked with `-inf`) get probability 0 and are flagged not
/// selectable. All-masked input gives all zeros.
pub fn masked_softmax(logits: &[f32]) -> (Vec<f32>, Vec<bool>) {
    let selectable: Vec<bool> = logits.iter().map(|l| l.is_finite()).collect();
    let max = logits
        .iter()
        .filter(|l| l.is_finite())
        .fold(f32::NEG_INFINITY, |m, &l| m.max(l));
    let mut probs = vec![0.0f32; logits.len()];
    if max.is_finite() {
        let mut z = 0.0f64;
        for (p, (&l, &s)) in probs.iter_mut().zip(logits.iter().zip(&selectable)) {
            if s {
                let e = ((l - max) as f64).exp();
                *p = e as f32;
                z += e;
            }
        }
        let inv = (1.0 / z) as f32;
        probs.iter_mut().for_each(|p| *p *= inv);
    }
    (probs, selectable)
}

/// First index of the largest selectable, non-NaN probability (ties go to the
/// lower index, like `torch.argmax`); falls back to all entries if none is
/// selectable, and to 0 for empty input.
pub fn argmax_selectable(probs: &[f32], selectable: &[bool]) -> usize {
    let pick = |use_mask: bool| {
        let mut best: Option<(f32, usize)> = None;
        for (i, &p) in probs.iter().enumerate() {
            if p.is_nan() || (use_mask && !selectable.get(i).copied().unwrap_or(false)) {
                continue;
            }
            if best.is_none_or(|(b, _)| p > b) {
                best = Some((p, i));
            }
        }
        best.map(|(_, i)| i)
    };
    pick(true).or_else(|| pick(false)).unwrap_or(0)
}

/// Per-episode bookkeeping the penalty needs: the node the agent last passed
/// through and how often each decision node was stood on.
#[derive(Debug, Clone)]
pub struct AntiLoopState<N> {
    prev: Option<N>,
    visits: HashMap<N, u32>,
}

impl<N> Default for AntiLoopState<N> {
    fn default() -> Self {
        Self {
            prev: None,
            visits: HashMap::new(),
        }
    }
}

impl<N: Clone + Eq + Hash> AntiLoopState<N> {
    /// Fresh episode: no previous node, no visits.
    pub fn new() -> Self {
        Self::default()
    }

    /// A state taken from a navigator that keeps its own bookkeeping: the node passed through
    /// just before the current one and the decision-step visits of each node.
    pub fn from_counts(prev: Option<N>, visits: impl IntoIterator<Item = (N, u32)>) -> Self {
        Self {
            prev,
            visits: visits.into_iter().collect(),
        }
    }

    /// Call at the start of every decision step with the node the agent
    /// stands on. Only decision nodes are counted, not the intermediate
    /// nodes of a multi-hop move (upstream `vp_visit_counts`).
    pub fn begin_step(&mut self, cur: &N) {
        *self.visits.entry(cur.clone()).or_insert(0) += 1;
    }

    /// Call when a move `cur → target` is executed, with the graph *as it was
    /// when the decision was made* (before the next observation updates it).
    /// An unknown or empty path clears the previous node, like upstream.
    pub fn record_move<G: ExploredGraph<N> + ?Sized>(&mut self, graph: &G, cur: &N, target: &N) {
        self.prev = graph
            .path(cur, target)
            .and_then(|p| prev_hop(&p, cur).cloned());
    }

    /// Sets the previous node directly (e.g. from a navigator that tracks
    /// paths itself).
    pub fn set_prev(&mut self, prev: Option<N>) {
        self.prev = prev;
    }

    /// Node passed through just before the current one.
    pub fn prev(&self) -> Option<&N> {
        self.prev.as_ref()
    }

    /// Decision-step visits of a node.
    pub fn visit_count(&self, n: &N) -> u32 {
        self.visits.get(n).copied().unwrap_or(0)
    }
}

/// What one application of the penalty did.
#[derive(Debug, Clone, PartialEq)]
pub struct AntiLoopOutcome {
    /// Probabilities after the penalty (may be negative; only their order
    /// matters). Equal to the input when the rule did not run.
    pub probs: Vec<f32>,
    /// Chosen action: argmax of `probs` over selectable entries.
    pub action: usize,
    /// Argmax of the unadjusted probabilities.
    pub original_action: usize,
    /// Whether the gate (`enabled`, `t ≥ min_step`) let the rule run.
    pub applied: bool,
    /// Whether any candidate received a positive penalty.
    pub triggered: bool,
    /// Candidates whose first hop was the previous node.
    pub backtrack_hits: u32,
    /// Candidates whose first hop had been visited ≥ k times.
    pub revisit_hits: u32,
}

impl AntiLoopOutcome {
    /// The penalty changed the decision.
    pub fn changed(&self) -> bool {
        self.triggered && self.action != self.original_action
    }
}

/// Episode/split totals, named as upstream prints them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct AntiLoopCounters {
    /// Decision steps where any candidate was penalised.
    pub anti_loop_trigger_count: u64,
    /// Candidate-level backtrack hits.
    pub backtrack_penalty_count: u64,
    /// Candidate-level revisit hits (counted even when β_rev = 0, as upstream).
    pub revisit_penalty_count: u64,
    /// Steps where the penalty changed the argmax.
    pub action_changed_count: u64,
}

impl AntiLoopCounters {
    /// Adds one step's outcome.
    pub fn record(&mut self, o: &AntiLoopOutcome) {
        self.anti_loop_trigger_count += o.triggered as u64;
        self.backtrack_penalty_count += o.backtrack_hits as u64;
        self.revisit_penalty_count += o.revisit_hits as u64;
        self.action_changed_count += o.changed() as u64;
    }
}

impl Add for AntiLoopCounters {
    type Output = Self;
    fn add(mut self, rhs: Self) -> Self {
        self += rhs;
        self
    }
}

impl AddAssign for AntiLoopCounters {
    fn add_assign(&mut self, rhs: Self) {
        self.anti_loop_trigger_count += rhs.anti_loop_trigger_count;
        self.backtrack_penalty_count += rhs.backtrack_penalty_count;
        self.revisit_penalty_count += rhs.revisit_penalty_count;
        self.action_changed_count += rhs.action_changed_count;
    }
}

impl Sum for AntiLoopCounters {
    fn sum<I: Iterator<Item = Self>>(iter: I) -> Self {
        iter.fold(Self::default(), Add::add)
    }
}

/// The penalty rule with its parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AntiLoop {
    pub enabled: bool,
    pub backtrack_penalty: f64,
    pub revisit_penalty: f64,
    pub revisit_thresh: u32,
    pub min_step: usize,
}

impl AntiLoop {
    /// Takes `anti_loop` and the `β_back`, `β_rev`, `k`, `min_step` knobs.
    pub fn from_config(cfg: &DartConfig) -> Self {
        Self {
            enabled: cfg.anti_loop,
            backtrack_penalty: cfg.backtrack_penalty,
            revisit_penalty: cfg.revisit_penalty,
            revisit_thresh: cfg.revisit_thresh,
            min_step: cfg.min_step,
        }
    }

    /// Applies the penalty at 0-based decision step `t`.
    ///
    /// `probs`, `selectable` and `candidates` are aligned: index 0 is STOP
    /// (its candidate entry is ignored), the rest are graph nodes; a `None`
    /// candidate (padding) is skipped like a non-selectable one. A candidate
    /// with no path from `cur` is left alone.
    #[allow(clippy::too_many_arguments)]
    pub fn apply<N, G>(
        &self,
        probs: &[f32],
        selectable: &[bool],
        candidates: &[Option<N>],
        graph: &G,
        cur: &N,
        state: &AntiLoopState<N>,
        t: usize,
    ) -> Result<AntiLoopOutcome, DartError>
    where
        N: Clone + Eq + Hash,
        G: ExploredGraph<N> + ?Sized,
    {
        if selectable.len() != probs.len() {
            return Err(DartError::DimensionMismatch {
                what: "selectable mask length",
                expected: probs.len(),
                got: selectable.len(),
            });
        }
        if candidates.len() != probs.len() {
            return Err(DartError::DimensionMismatch {
                what: "candidate list length",
                expected: probs.len(),
                got: candidates.len(),
            });
        }
        let original_action = argmax_selectable(probs, selectable);
        let mut out = AntiLoopOutcome {
            probs: probs.to_vec(),
            action: original_action,
            original_action,
            applied: false,
            triggered: false,
            backtrack_hits: 0,
            revisit_hits: 0,
        };
        if !self.enabled || t < self.min_step {
            return Ok(out);
        }
        out.applied = true;
        for j in 1..probs.len() {
            if !selectable[j] {
                continue;
            }
            let Some(target) = candidates[j].as_ref() else {
                continue;
            };
            let Some(path) = graph.path(cur, target) else {
                continue;
            };
            let Some(hop) = next_hop(&path) else { continue };
            let mut penalty = 0.0f64;
            if state.prev() == Some(hop) {
                penalty += self.backtrack_penalty;
                out.backtrack_hits += 1;
            }
            if state.visit_count(hop) >= self.revisit_thresh {
                penalty += self.revisit_penalty;
                out.revisit_hits += 1;
            }
            // Upstream skips non-positive totals, so a zero β only counts.
            if penalty > 0.0 {
                out.probs[j] -= penalty as f32;
                out.triggered = true;
            }
        }
        if out.triggered {
            out.action = argmax_selectable(&out.probs, selectable);
        }
        Ok(out)
    }

    /// [`apply`](Self::apply) on raw logits: softmax over the finite entries,
    /// non-finite ones not selectable.
    #[allow(clippy::too_many_arguments)]
    pub fn apply_logits<N, G>(
        &self,
        logits: &[f32],
        candidates: &[Option<N>],
        graph: &G,
        cur: &N,
        state: &AntiLoopState<N>,
        t: usize,
    ) -> Result<AntiLoopOutcome, DartError>
    where
        N: Clone + Eq + Hash,
        G: ExploredGraph<N> + ?Sized,
    {
        let (probs, selectable) = masked_softmax(logits);
        self.apply(&probs, &selectable, candidates, graph, cur, state, t)
    }
}
