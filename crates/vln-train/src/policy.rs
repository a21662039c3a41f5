//! The training policy: imitation loss at every step, then teacher forcing or sampling.

use crate::{expert, GoalHead, PathCost};
use candle_core::{IndexOp, Tensor};
use vln_nav::{NavError, Policy, StepView};
use vln_rng::Rng;

/// Per-episode accumulation of the imitation loss while the navigator runs.
pub struct TrainPolicy<'g> {
    pub teacher: bool,
    pub rng: Rng,
    pub goals: &'g [usize],
    pub obj_id: Option<&'g str>,
    pub grounding_weight: f64,
    pub stop_weight: f64,
    pub nav_losses: Vec<Tensor>,
    pub ground_losses: Vec<Tensor>,
    /// The goal auxiliary: its head and weight.
    pub goal: Option<(&'g GoalHead, f64)>,
    /// [`crate::Hyper::near_goal_stop`].
    pub near_goal_stop: f64,
    /// Whether stopping at each viewpoint of the scan succeeds (`vln_metrics::success_at`, by
    /// viewpoint index); filled only when the goal auxiliary, `near_goal_stop` or the path-cost
    /// term reads it.
    pub success: Vec<bool>,
    pub goal_losses: Vec<Tensor>,
    /// The path-cost term's record of a sampled episode ([`crate::Hyper::path_cost_weight`]);
    /// `None` when off or teacher-forced.
    pub path_cost: Option<PathCost>,
    /// `log π(a_t)` of each sampled decision, for the self-critical term
    /// ([`crate::Hyper::scst_weight`]); `None` when off or teacher-forced.
    pub sampled_logps: Option<Vec<Tensor>>,
    /// Steps where the expert agreed with the model's argmax.
    pub agree: usize,
}

fn ce_at(logits: &Tensor, target: usize) -> candle_core::Result<Tensor> {
    let lp = candle_nn::ops::log_softmax(logits, 1)?;
    lp.i((0, target))?.neg()
}

impl Policy for TrainPolicy<'_> {
    fn choose(&mut self, s: &StepView<'_>) -> std::result::Result<usize, NavError> {
        let terr = |source| NavError::Tensor {
            instr_id: s.episode.instr_id.clone(),
            source: Box::new(source),
        };
        let expert = expert::expert_action(s.scan, s.cur, s.nodes, s.visited, self.goals);
        let logits: Vec<f32> = s
            .fused_logits
            .i(0)
            .and_then(|x| x.to_vec1())
            .map_err(terr)?;
        let selectable = |a: usize| a < logits.len() && logits[a].is_finite();
        let argmax = (0..logits.len())
            .filter(|&a| selectable(a))
            .fold(0, |b, a| {
                if logits[a] > logits[b] || !selectable(b) {
                    a
                } else {
                    b
                }
            });
        let succeeds = |v: usize| self.success.get(v).copied().unwrap_or(false);
        if let Some(e) = expert.filter(|&e| selectable(e)) {
            let ce = ce_at(s.fused_logits, e).map_err(terr)?;
            // Where stopping already succeeds and the expert walks on: a target of
            // (1 − m) on the expert's move and m on STOP.
            let m = self.near_goal_stop;
            let ce = if m > 0.0 && e != 0 && selectable(0) && succeeds(s.cur) {
                let stop = ce_at(s.fused_logits, 0).map_err(terr)?;
                ((ce * (1.0 - m)).and_then(|c| c + (stop * m)?)).map_err(terr)?
            } else {
                ce
            };
            // A weight of exactly 1 leaves the graph (and the shipped runs) bit for bit as before.
            let ce = if e == 0 && self.stop_weight != 1.0 {
                (ce * self.stop_weight).map_err(terr)?
            } else {
                ce
            };
            self.nav_losses.push(ce);
            self.agree += (e == argmax) as usize;
        }
        if let Some((head, w)) = &self.goal {
            let at = |v: usize| succeeds(v) as u8 as f32;
            let targets: Vec<f32> = std::iter::once(at(s.cur))
                .chain(s.nodes.iter().map(|&v| at(v)))
                .collect();
            let l = head
                .loss(s.gmap_embeds, &targets)
                .and_then(|x| x * *w)
                .map_err(terr)?;
            self.goal_losses.push(l);
        }
        // REVERIE grounding: at a goal viewpoint where the target object is a candidate.
        if let (Some(ol), Some(obj)) = (s.obj_logits, self.obj_id) {
            if self.goals.contains(&s.cur) {
                if let Some(k) = s.obj_ids.iter().position(|o| o == obj) {
                    let l = ce_at(ol, s.obj_token_start + k)
                        .and_then(|x| x * self.grounding_weight)
                        .map_err(terr)?;
                    self.ground_losses.push(l);
                }
            }
        }
        if self.teacher {
            return Ok(expert.filter(|&e| selectable(e)).unwrap_or(argmax));
        }
        let m = logits
            .iter()
            .filter(|x| x.is_finite())
            .fold(f32::NEG_INFINITY, |a, &b| a.max(b));
        let w: Vec<f64> = logits
            .iter()
            .map(|&x| {
                if x.is_finite() {
                    ((x - m) as f64).exp()
                } else {
                    0.0
                }
            })
            .collect();
        let a = self.rng.categorical(&w).unwrap_or(argmax);
        if self.path_cost.is_none() && self.sampled_logps.is_none() {
            return Ok(a);
        }
        let logp = candle_nn::ops::log_softmax(s.fused_logits, 1)
            .and_then(|lp| lp.i((0, a)))
            .map_err(terr)?;
        if let Some(v) = self.sampled_logps.as_mut() {
            v.push(logp.clone());
        }
        if let Some(pc) = self.path_cost.as_mut() {
            if a == 0 {
                pc.record_stop(logp, succeeds(s.cur));
            } else {
                let v = s.nodes[a - 1];
                let to_goal = |x: usize| s.scan.distance_to_nearest(x, self.goals);
                let walk = s.graph.distance(s.cur, v);
                pc.record_move(logp, walk, to_goal(s.cur), to_goal(v), succeeds(v));
            }
        }
        Ok(a)
    }
}
