//! The model under training and its mini-batch step (its `save` and `load` are with the
//! checkpoint format, in `package.rs`).

use crate::feature_dropout::episode_dropout;
use crate::{adamw, expert, self_critic, GoalHead, Hyper, PathCost, Result, TrainPolicy};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use gridmm::{GridMM, GridMMConfig};
use rayon::prelude::*;
use serde::Serialize;
use std::time::Instant;
use vln_nav::{NavConfig, Navigator};
use vln_observe::ObservationSource;
use vln_rng::Rng;
use vln_scans::ScanSet;
use vln_tasks::{tokenize::InstructionTokenizer, Episode};
use vln_text::TextFeatures;

/// What the training rollouts need besides the model.
pub struct TrainCtx<'a> {
    pub scans: &'a ScanSet,
    pub observations: &'a dyn ObservationSource,
    pub tokenizer: &'a InstructionTokenizer,
    pub text: &'a dyn TextFeatures,
    pub nav: NavConfig,
    pub hyper: Hyper,
}

/// Statistics of one mini-batch step.
#[derive(Debug, Clone, Default, Serialize)]
pub struct BatchStats {
    pub episodes: usize,
    /// Supervised decision steps.
    pub steps: usize,
    /// Sum of navigation CE over supervised steps.
    pub nav_loss_sum: f64,
    pub ground_loss_sum: f64,
    pub ground_steps: usize,
    /// Sum of the goal auxiliary's weighted BCE over its steps (every supervised step).
    pub goal_loss_sum: f64,
    pub goal_steps: usize,
    /// Sampled episodes under the path-cost term and their summed cost (metres of excess walk
    /// plus the failure charge, [`crate::PathCost`]).
    pub path_cost_episodes: usize,
    pub path_cost_sum: f64,
    /// Sampled episodes under the self-critical term, and their sampled and greedy walks'
    /// summed SPL (`crate::self_critic`).
    pub scst_episodes: usize,
    pub scst_sampled_spl: f64,
    pub scst_greedy_spl: f64,
    pub agree: usize,
    pub grad_norm: f64,
    /// Thread-seconds in rollouts (forward) and in backward.
    pub fwd_secs: f64,
    pub bwd_secs: f64,
}

impl BatchStats {
    /// Adds the counts and sums of `o` (not its gradient norm, which is per step).
    pub fn add(&mut self, o: &BatchStats) {
        self.episodes += o.episodes;
        self.steps += o.steps;
        self.nav_loss_sum += o.nav_loss_sum;
        self.ground_loss_sum += o.ground_loss_sum;
        self.ground_steps += o.ground_steps;
        self.goal_loss_sum += o.goal_loss_sum;
        self.goal_steps += o.goal_steps;
        self.path_cost_episodes += o.path_cost_episodes;
        self.path_cost_sum += o.path_cost_sum;
        self.scst_episodes += o.scst_episodes;
        self.scst_sampled_spl += o.scst_sampled_spl;
        self.scst_greedy_spl += o.scst_greedy_spl;
        self.agree += o.agree;
        self.fwd_secs += o.fwd_secs;
        self.bwd_secs += o.bwd_secs;
    }
}

fn task_of(h: &Hyper) -> vln_data::Task {
    match h.task_is_reverie {
        true => vln_data::Task::Reverie,
        false => vln_data::Task::R2r,
    }
}

/// The model being trained, its variables and optimizer.
pub struct Trainer {
    pub cfg: GridMMConfig,
    pub varmap: VarMap,
    pub model: GridMM,
    pub opt: adamw::AdamW,
    /// The goal auxiliary, when the run trains one ([`Self::add_goal_head`]).
    pub goal: Option<GoalHead>,
}

/// The variables of `varmap` with their names, in name order (the optimizer's order).
fn named_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let mut named: Vec<(String, Var)> = varmap
        .data()
        .lock()
        .expect("varmap lock")
        .iter()
        .map(|(n, v)| (n.clone(), v.clone()))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
}

impl Trainer {
    /// A freshly initialised model: BERT-style init (N(0, 0.02) weights, zero biases, unit
    /// LayerNorm), drawn from [`Rng`] with `seed` so that it is reproducible.
    pub fn new(cfg: &GridMMConfig, seed: u64, lr: f64, weight_decay: f64) -> Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let model = GridMM::new(cfg, vb)?;
        let named = named_vars(&varmap);
        let mut rng = Rng::new(seed);
        for (_, v) in &named {
            let flat: Vec<f32> = v.as_tensor().flatten_all()?.to_vec1()?;
            let constant = flat.iter().all(|&x| x == flat[0]);
            if !constant {
                let data: Vec<f32> = (0..flat.len())
                    .map(|_| (rng.normal() * 0.02) as f32)
                    .collect();
                v.set(&Tensor::from_vec(data, v.shape(), &Device::Cpu)?)?;
            }
        }
        let opt = adamw::AdamW::new(named, lr, weight_decay)?;
        Ok(Trainer {
            cfg: cfg.clone(),
            varmap,
            model,
            opt,
            goal: None,
        })
    }

    /// Adds the goal auxiliary's head (zero-initialised) to the model and optimizer; call
    /// before the first step and before [`Self::load`] of a run that trained one.
    pub fn add_goal_head(&mut self) -> Result<()> {
        let head = GoalHead::new(self.cfg.hidden_size)?;
        self.opt.add(named_vars(&head.varmap))?;
        self.goal = Some(head);
        Ok(())
    }

    /// The model's parameters (not the training-only goal head's).
    pub fn num_params(&self) -> usize {
        named_vars(&self.varmap)
            .iter()
            .map(|(_, v)| v.elem_count())
            .sum()
    }

    pub fn navigator<'a>(&'a self, ctx: &TrainCtx<'a>) -> Navigator<'a> {
        Navigator {
            stop_head: None,
            model: &self.model,
            members: &[],
            scans: ctx.scans,
            observations: ctx.observations,
            tokenizer: ctx.tokenizer,
            text_features: Some(ctx.text),
            cfg: ctx.nav.clone(),
        }
    }

    /// Loss and per-parameter gradients of one episode. `key` (the episode's position in the
    /// training stream) seeds its teacher/sample draw and sampling.
    fn episode_grads(
        &self,
        ctx: &TrainCtx<'_>,
        ep: &Episode,
        key: u64,
    ) -> Result<(Vec<Option<Tensor>>, BatchStats)> {
        let dropped;
        let mut nav = self.navigator(ctx);
        if ctx.hyper.feature_dropout > 0.0 {
            let mut r = Rng::derive(ctx.hyper.seed, key, 3);
            dropped = episode_dropout(ctx.observations, ctx.hyper.feature_dropout, &mut r);
            nav.observations = &dropped;
        }
        let scan = ctx.scans.get(&ep.scan)?;
        let goals = expert::goal_indices(&scan, ep);
        // The reference path's viewpoints (success rule and SPL); a handful of lookups.
        let reference: Vec<usize> = ep
            .path
            .iter()
            .filter_map(|v| scan.index_of(v).ok())
            .collect();
        let mut mode = Rng::derive(ctx.hyper.seed, key, 1);
        let teacher = mode.uniform() < ctx.hyper.teacher_ratio;
        let mut pol = TrainPolicy {
            teacher,
            rng: Rng::derive(ctx.hyper.seed, key, 2),
            goals: &goals,
            obj_id: if ctx.hyper.task_is_reverie {
                ep.obj_id.as_deref()
            } else {
                None
            },
            grounding_weight: ctx.hyper.grounding_weight,
            stop_weight: ctx.hyper.stop_weight,
            nav_losses: Vec::new(),
            ground_losses: Vec::new(),
            goal: self
                .goal
                .as_ref()
                .filter(|_| ctx.hyper.goal_weight > 0.0)
                .map(|head| (head, ctx.hyper.goal_weight)),
            near_goal_stop: ctx.hyper.near_goal_stop,
            success: if ctx.hyper.goal_weight > 0.0
                || ctx.hyper.near_goal_stop > 0.0
                || ctx.hyper.path_cost_weight > 0.0
            {
                let task = task_of(&ctx.hyper);
                (0..scan.len())
                    .map(|v| vln_metrics::success_at(task, &scan, v, &reference, &goals))
                    .collect()
            } else {
                Vec::new()
            },
            goal_losses: Vec::new(),
            path_cost: (ctx.hyper.path_cost_weight > 0.0 && !teacher).then(PathCost::default),
            sampled_logps: (ctx.hyper.scst_weight > 0.0 && !teacher).then(Vec::new),
            agree: 0,
        };
        let t0 = Instant::now();
        let text = nav.encode_text(ep)?;
        // Dropout only on the walk that is trained: the text was encoded above without it, and
        // the self-critical baseline below is the greedy model's.
        let masks = Rng::derive(ctx.hyper.seed, key, 4);
        let walked = gridmm::with_dropout(ctx.hyper.dropout as f32, masks, || {
            nav.run_with(ep, &text, Some(&mut pol))
        })?;
        // The self-critical baseline: the same model's greedy walk of this instruction.
        let scst = match &pol.sampled_logps {
            Some(logps) => {
                let greedy = nav.run(ep, &text)?;
                let task = task_of(&ctx.hyper);
                let spl = |walk: &[String]| {
                    self_critic::spl_of(task, &scan, ep, walk, &reference, &goals)
                };
                let (s, g) = (spl(&walked.path), spl(&greedy.path));
                Some((self_critic::loss(logps, s, g, ctx.hyper.scst_weight)?, s, g))
            }
            None => None,
        };
        let fwd_secs = t0.elapsed().as_secs_f64();
        let mut st = BatchStats {
            episodes: 1,
            steps: pol.nav_losses.len(),
            ground_steps: pol.ground_losses.len(),
            goal_steps: pol.goal_losses.len(),
            agree: pol.agree,
            fwd_secs,
            ..Default::default()
        };
        let mut all: Vec<Tensor> = pol
            .nav_losses
            .iter()
            .chain(pol.ground_losses.iter())
            .chain(pol.goal_losses.iter())
            .cloned()
            .collect();
        if let Some((l, s, g)) = scst {
            all.extend(l);
            st.scst_episodes = 1;
            st.scst_sampled_spl = s;
            st.scst_greedy_spl = g;
        }
        if let Some(pc) = &pol.path_cost {
            if let Some((l, cost)) = pc.loss(ctx.hyper.path_cost_weight)? {
                all.push(l);
                st.path_cost_episodes = 1;
                st.path_cost_sum = cost;
            }
        }
        if all.is_empty() {
            return Ok((vec![None; self.opt.len()], st));
        }
        if !pol.nav_losses.is_empty() {
            st.nav_loss_sum = Tensor::stack(&pol.nav_losses, 0)?
                .sum_all()?
                .to_scalar::<f32>()? as f64;
        }
        if !pol.goal_losses.is_empty() {
            st.goal_loss_sum = Tensor::stack(&pol.goal_losses, 0)?
                .sum_all()?
                .to_scalar::<f32>()? as f64;
        }
        if !pol.ground_losses.is_empty() {
            st.ground_loss_sum = Tensor::stack(&pol.ground_losses, 0)?
                .sum_all()?
                .to_scalar::<f32>()? as f64;
        }
        let total = Tensor::stack(&all, 0)?.sum_all()?;
        let t1 = Instant::now();
        let grads = total.backward()?;
        st.bwd_secs = t1.elapsed().as_secs_f64();
        Ok((
            self.opt
                .vars()
                .map(|(_, v)| grads.get(v.as_tensor()).cloned())
                .collect(),
            st,
        ))
    }

    /// One mini-batch: every episode's summed loss, averaged over the batch, one AdamW step.
    /// `batch` pairs each episode with its key (see [`Self::episode_grads`]).
    pub fn batch_step(
        &mut self,
        ctx: &TrainCtx<'_>,
        batch: &[(u64, &Episode)],
    ) -> Result<BatchStats> {
        let per: Vec<Result<(Vec<Option<Tensor>>, BatchStats)>> = batch
            .par_iter()
            .map(|(k, ep)| self.episode_grads(ctx, ep, *k))
            .collect();
        let b = batch.len().max(1) as f64;
        let mut sum: Vec<Option<Tensor>> = vec![None; self.opt.len()];
        let mut st = BatchStats::default();
        for r in per {
            let (g, s) = r?;
            for (acc, gi) in sum.iter_mut().zip(g) {
                if let Some(gi) = gi {
                    *acc = Some(match acc.take() {
                        Some(a) => (a + gi)?,
                        None => gi,
                    });
                }
            }
            st.add(&s);
        }
        let mut sq = 0f64;
        for g in sum.iter_mut().flatten() {
            *g = (&*g / b)?;
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
        st.grad_norm = sq.sqrt();
        if ctx.hyper.clip_norm > 0.0 && st.grad_norm > ctx.hyper.clip_norm {
            let s = ctx.hyper.clip_norm / st.grad_norm;
            for g in sum.iter_mut().flatten() {
                *g = (&*g * s)?;
            }
        }
        if st.grad_norm.is_finite() {
            self.opt.step(&sum)?;
        }
        Ok(st)
    }
}
