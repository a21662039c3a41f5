//! One decision step of the rollout: observation → inputs → GridMM → DART → action.
//!
//! A step has three phases around the model's two calls, so that [`crate::batch`] can run
//! the calls of several episodes at once: [`Rollout::prepare`] (observation, graph update,
//! panorama inputs), [`Rollout::after_panorama`] (node embeddings, grid memory, navigation
//! inputs) and [`Rollout::decide`] (DART and the action). [`Rollout::step`] is batch 1.

use super::*;

/// Inputs of one step that the model does not compute.
pub(crate) struct Local {
    /// Candidate viewpoints in token order.
    cands: Vec<vln_scans::Candidate>,
    view_len: usize,
    obj_ids: Vec<String>,
}

/// A step up to the panorama call.
pub(crate) struct Prepared {
    obs: Observation,
    local: Local,
    pub(crate) pano: PanoramaInputs,
}

impl Prepared {
    /// Panorama tokens of this step (views then objects): the rows of its panorama output.
    pub(crate) fn tokens(&self) -> usize {
        self.pano.view_lens[0] + self.pano.obj_lens[0]
    }
}

/// The model states the STOP critic reads ([`crate::stop_head::stop_features`]).
pub(crate) struct StopStates {
    stop_token: Vec<f32>,
    cur_token: Vec<f32>,
}

/// One batch row of the navigation call's outputs, cut to this step's lengths.
pub(crate) struct Scores<'o> {
    /// `(1, 1 + nodes)`.
    pub(crate) fused_logits: &'o Tensor,
    /// REVERIE `(1, local tokens)`.
    pub(crate) obj_logits: Option<&'o Tensor>,
    /// `(1, 1 + nodes, hidden)`, for a policy to read: batch-1 steps only (lockstep batches
    /// decode without a policy and leave it out rather than cut it per row).
    pub(crate) gmap_embeds: Option<&'o Tensor>,
}

/// A step up to the navigation call.
pub(crate) struct Pending {
    local: Local,
    nodes: Vec<usize>,
    visited: Vec<usize>,
    no_vp_left: bool,
    pub(crate) inputs: NavigationInputs,
    /// The navigation inputs of each ensemble member ([`Navigator::members`]): `inputs` with
    /// that member's own node, panorama and object-match tokens.
    member_inputs: Vec<NavigationInputs>,
}

impl Pending {
    /// Score entries of this step ([STOP] + graph nodes) and local tokens.
    pub(crate) fn lens(&self) -> (usize, usize) {
        (self.nodes.len() + 1, self.inputs.vp_cand_vpids[0].len())
    }
}

impl<'n, 'a, 'p> Rollout<'n, 'a, 'p> {
    /// One decision step at batch 1.
    pub(crate) fn step(&mut self, t: usize) -> Result<Step, NavError> {
        let model = self.nav.model;
        let members = self.nav.members;
        let prep = self.prepare(t)?;
        let (pano, _masks) = model
            .forward_panorama(&prep.pano)
            .map_err(|e| self.m_err(e))?;
        let member_panos = members
            .iter()
            .map(|m| m.forward_panorama(&prep.pano).map(|(p, _)| p))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| self.m_err(e))?;
        let pend = self.after_panorama(prep, &pano, &member_panos)?;
        let out = model
            .forward_navigation(&self.text.ctx, &pend.inputs)
            .map_err(|e| self.m_err(e))?;
        let states = self.stop_states(&out, 0)?;
        let (fused_logits, obj_logits) = if members.is_empty() {
            (out.fused_logits.clone(), out.obj_logits.clone())
        } else {
            self.ensemble_scores(&out, &pend)?
        };
        let scores = Scores {
            fused_logits: &fused_logits,
            obj_logits: obj_logits.as_ref(),
            gmap_embeds: Some(&out.gmap_embeds),
        };
        self.decide(t, pend, scores, states)
    }

    /// The mean of the fused (and REVERIE object) scores of `model`'s output `out` and of each
    /// ensemble member's, run here on its own inputs. Every member masks the same entries
    /// (−inf), so the mean keeps them masked.
    fn ensemble_scores(
        &self,
        out: &gridmm::NavigationOutputs,
        pend: &Pending,
    ) -> Result<(Tensor, Option<Tensor>), NavError> {
        let mut fused = out.fused_logits.clone();
        let mut obj = out.obj_logits.clone();
        for ((m, ctx), inputs) in self
            .nav
            .members
            .iter()
            .zip(&self.text.members)
            .zip(&pend.member_inputs)
        {
            let o = m
                .forward_navigation(ctx, inputs)
                .map_err(|e| self.m_err(e))?;
            fused = (&fused + &o.fused_logits).map_err(|e| self.t_err(e))?;
            obj = match (obj, o.obj_logits) {
                (Some(a), Some(b)) => Some((&a + &b).map_err(|e| self.t_err(e))?),
                _ => None,
            };
        }
        let k = 1.0 / (1 + self.nav.members.len()) as f64;
        let mean = |x: Tensor| x.affine(k, 0.0);
        Ok((
            mean(fused).map_err(|e| self.t_err(e))?,
            obj.map(mean).transpose().map_err(|e| self.t_err(e))?,
        ))
    }

    /// Batch row `k`'s [STOP] and current-viewpoint tokens, when the STOP critic is used or
    /// its input is collected.
    pub(crate) fn stop_states(
        &self,
        out: &gridmm::NavigationOutputs,
        k: usize,
    ) -> Result<Option<StopStates>, NavError> {
        if self.nav.cfg.stop_head.is_none() && !self.collect_states {
            return Ok(None);
        }
        let first = |x: &Tensor| x.i((k, 0)).and_then(|r| r.to_vec1::<f32>());
        Ok(Some(StopStates {
            stop_token: first(&out.gmap_embeds).map_err(|e| self.t_err(e))?,
            cur_token: first(&out.vp_embeds).map_err(|e| self.t_err(e))?,
        }))
    }

    /// Observation, graph-map update and the panorama inputs of step `t`.
    pub(crate) fn prepare(&mut self, t: usize) -> Result<Prepared, NavError> {
        let nav = self.nav;
        let cur = self.cur;
        let cur_id = self.scan.viewpoint(cur).id.clone();
        let mut obs = nav
            .observations
            .observe(&self.ep.scan, &cur_id)
            .map_err(|source| NavError::Observe {
                instr_id: self.ep.instr_id.clone(),
                source: Box::new(source),
            })?;
        self.here_match = self.match_text(&mut obs)?;
        self.check_obs(&obs)?;
        self.loop_state.begin_step(&cur);
        self.gmap.step_ids.insert(cur, t + 1);

        // Candidates, in the order the upstream agent lists them (first view that shows each).
        let mut cands = self.scan.candidates(cur);
        vln_scans::sort_by_discovery(&mut cands);
        let cand_pos: Vec<(usize, [f64; 3])> = cands
            .iter()
            .map(|c| (c.viewpoint, self.pos(c.viewpoint)))
            .collect();
        self.gmap.update_graph(cur, self.pos(cur), &cand_pos);

        // Panorama: candidates first (their closest view), then the other views, then objects.
        let (local, pano) = self.panorama_inputs(&obs, cands)?;
        Ok(Prepared { obs, local, pano })
    }

    /// Given this step's panorama output `pano_embeds` `(1, tokens, H)` (and each ensemble
    /// member's, `member_panos`): node embeddings, grid memory and the navigation inputs.
    pub(crate) fn after_panorama(
        &mut self,
        prep: Prepared,
        pano_embeds: &Tensor,
        member_panos: &[Tensor],
    ) -> Result<Pending, NavError> {
        let nav = self.nav;
        let cfg = nav.model.config();
        let dev = nav.device().clone();
        let Prepared {
            obs,
            local,
            pano: pano_inputs,
        } = prep;
        // Grid memory: write the observation, then read it out egocentrically.
        let grid = self.grid_item(&obs)?;
        let half = self.extent.half_len(self.grid_centre(&obs));
        let gpos: Vec<f32> = env::gridmap_pos_fts(half).into_iter().flatten().collect();
        let gridmap_pos_fts =
            Tensor::from_vec(gpos, (1, GRID_CELLS, 5), &dev).map_err(|e| self.t_err(e))?;

        // Graph nodes: [STOP] + visited + unvisited.
        let (visited, unvisited) = self.gmap.split_nodes();
        let no_vp_left = unvisited.is_empty();
        let nodes: Vec<usize> = visited.iter().chain(unvisited.iter()).copied().collect();
        let n = nodes.len() + 1;
        let gmap_img_embeds = self.node_tokens(0, &local, &nodes, pano_embeds)?;
        let max_step = cfg.max_action_steps as i64 - 1;
        let step_ids: Vec<i64> = std::iter::once(0)
            .chain(
                nodes
                    .iter()
                    .map(|v| self.gmap.step_ids.get(v).copied().unwrap_or(0) as i64),
            )
            .map(|s| s.min(max_step))
            .collect();
        let mut pos_fts = nav.cfg.stop_pos.row().to_vec();
        for &v in &nodes {
            pos_fts.extend_from_slice(&self.node_pos_feature(v));
        }
        let visited_mask: Vec<u8> = std::iter::once(0)
            .chain(visited.iter().map(|_| 1))
            .chain(unvisited.iter().map(|_| 0))
            .collect();
        let vp_str = |v: &usize| Some(self.scan.viewpoint(*v).id.clone());
        let gmap_vpids: Vec<Option<String>> = std::iter::once(None)
            .chain(nodes.iter().map(vp_str))
            .collect();

        // Local (viewpoint) tokens: [STOP] + panorama tokens.
        let m = 1 + pano_inputs.nav_types.dim(1).map_err(|e| self.t_err(e))?;
        let vp_img_embeds = self.local_tokens(pano_embeds)?;
        let start_ft = self.node_pos_feature(self.gmap.start);
        let mut vp_pos = vec![0f32; m * 14];
        for r in 0..m {
            vp_pos[r * 14..r * 14 + 7].copy_from_slice(&start_ft);
        }
        for (j, c) in local.cands.iter().enumerate() {
            let r = j + 1;
            vp_pos[r * 14 + 7..r * 14 + 14].copy_from_slice(&self.node_pos_feature(c.viewpoint));
        }
        let nav_types: Vec<i64> = pano_inputs
            .nav_types
            .i(0)
            .and_then(|x| x.to_vec1::<i64>())
            .map_err(|e| self.t_err(e))?;
        let vp_nav: Vec<u8> = std::iter::once(1)
            .chain(nav_types.iter().map(|&k| (k == 1) as u8))
            .collect();
        let vp_obj: Vec<u8> = std::iter::once(0)
            .chain(nav_types.iter().map(|&k| (k == 2) as u8))
            .collect();
        // The name-match term of `og_text_match` models: 0 at [STOP] and the views.
        let vp_obj_text_match =
            self.object_match(nav.model, &self.text.ctx, &pano_inputs, &local)?;
        let mut vp_cand_vpids: Vec<Option<String>> = vec![None; m];
        for (j, c) in local.cands.iter().enumerate() {
            vp_cand_vpids[j + 1] = vp_str(&c.viewpoint);
        }

        let tf = |v: Vec<f32>, s: (usize, usize, usize)| Tensor::from_vec(v, s, &dev);
        let tu = |v: Vec<u8>| {
            let l = v.len();
            Tensor::from_vec(v, (1, l), &dev)
        };
        let inputs = (|| -> candle_core::Result<NavigationInputs> {
            Ok(NavigationInputs {
                gmap_img_embeds,
                gmap_step_ids: Tensor::from_vec(step_ids, (1, n), &dev)?,
                gmap_pos_fts: tf(pos_fts, (1, n, 7))?,
                gmap_masks: Tensor::ones((1, n), DType::U8, &dev)?,
                gmap_visited_masks: tu(visited_mask)?,
                gmap_vpids: vec![gmap_vpids],
                vp_img_embeds,
                vp_pos_fts: tf(vp_pos, (1, m, 14))?,
                vp_masks: Tensor::ones((1, m), DType::U8, &dev)?,
                vp_nav_masks: tu(vp_nav)?,
                vp_obj_masks: if cfg.obj_feat_size > 0 {
                    Some(tu(vp_obj)?)
                } else {
                    None
                },
                vp_obj_text_match,
                vp_cand_vpids: vec![vp_cand_vpids],
                grid: vec![grid],
                gridmap_pos_fts,
                grid_padding: gridmm::GridPadding::Upstream,
            })
        })()
        .map_err(|e| self.t_err(e))?;
        let mut member_inputs = Vec::with_capacity(member_panos.len());
        for (k, (pano_k, model)) in member_panos.iter().zip(nav.members).enumerate() {
            let mut mine = inputs.clone();
            mine.gmap_img_embeds = self.node_tokens(k + 1, &local, &nodes, pano_k)?;
            mine.vp_img_embeds = self.local_tokens(pano_k)?;
            mine.vp_obj_text_match =
                self.object_match(model, &self.text.members[k], &pano_inputs, &local)?;
            member_inputs.push(mine);
        }
        Ok(Pending {
            local,
            nodes,
            visited,
            no_vp_left,
            inputs,
            member_inputs,
        })
    }

    /// Model `k`'s (0: `model`, then the ensemble members) node embeddings updated with its
    /// panorama output `pano_embeds` `(1, tokens, H)` (upstream: the current node gets the
    /// views' mean, rewritten; unvisited candidates a running mean of their views), then its
    /// graph tokens `(1, 1 + nodes, H)`: zeros for [STOP], then `nodes`.
    fn node_tokens(
        &mut self,
        k: usize,
        local: &Local,
        nodes: &[usize],
        pano_embeds: &Tensor,
    ) -> Result<Tensor, NavError> {
        let te = |e| NavError::Tensor {
            instr_id: self.ep.instr_id.clone(),
            source: Box::new(e),
        };
        let pano = pano_embeds.i(0).map_err(te)?;
        let avg = pano.mean(0).map_err(te)?;
        let store = &mut self.embeds[k];
        store.update_node_embed(self.cur, avg, true).map_err(te)?;
        for (j, c) in local.cands.iter().enumerate() {
            if !self.gmap.visited(c.viewpoint) {
                let e = pano.i(j).map_err(te)?;
                store.update_node_embed(c.viewpoint, e, false).map_err(te)?;
            }
        }
        let h = pano.dim(1).map_err(te)?;
        let mut rows = vec![Tensor::zeros(h, DType::F32, pano.device()).map_err(te)?];
        for &v in nodes {
            rows.push(store.node_embed(v).map_err(te)?);
        }
        Tensor::stack(&rows, 0)
            .and_then(|x| x.unsqueeze(0))
            .map_err(te)
    }

    /// The local tokens' embeddings `(1, 1 + tokens, H)`: zeros for [STOP], then the panorama.
    fn local_tokens(&self, pano_embeds: &Tensor) -> Result<Tensor, NavError> {
        let (_, _, h) = pano_embeds.dims3().map_err(|e| self.t_err(e))?;
        let zeros = Tensor::zeros((1, 1, h), DType::F32, pano_embeds.device())
            .map_err(|e| self.t_err(e))?;
        Tensor::cat(&[&zeros, pano_embeds], 1).map_err(|e| self.t_err(e))
    }

    /// The name-match term of `og_text_match` models for `model` with its text `ctx`: 0 at
    /// [STOP] and the views; `None` for other models or without objects.
    fn object_match(
        &self,
        model: &GridMM,
        ctx: &TextContext,
        pano_inputs: &PanoramaInputs,
        local: &Local,
    ) -> Result<Option<Tensor>, NavError> {
        match (&pano_inputs.obj_img_fts, model.config().og_text_match) {
            (Some(objs), true) => {
                let matched = model
                    .object_text_match(ctx, objs)
                    .map_err(|e| self.m_err(e))?;
                let pad = Tensor::zeros((1, 1 + local.view_len), DType::F32, objs.device())
                    .map_err(|e| self.t_err(e))?;
                Ok(Some(
                    Tensor::cat(&[&pad, &matched], 1).map_err(|e| self.t_err(e))?,
                ))
            }
            _ => Ok(None),
        }
    }

    /// DART and the action of step `t`, given this step's scores.
    pub(crate) fn decide(
        &mut self,
        t: usize,
        pend: Pending,
        scores: Scores<'_>,
        states: Option<StopStates>,
    ) -> Result<Step, NavError> {
        let Scores {
            fused_logits,
            obj_logits,
            gmap_embeds,
        } = scores;
        let nav = self.nav;
        let cur = self.cur;
        let Pending {
            local,
            nodes,
            visited,
            no_vp_left,
            ..
        } = pend;
        let logits: Vec<f32> = fused_logits
            .i(0)
            .and_then(|x| x.to_vec1::<f32>())
            .map_err(|e| self.t_err(e))?;
        let (probs, selectable) = dart::masked_softmax(&logits);

        // REVERIE grounding: the best object token at this node.
        let og = match (obj_logits, local.obj_ids.is_empty()) {
            (Some(ol), false) => {
                let ol: Vec<f32> = ol
                    .i(0)
                    .and_then(|x| x.to_vec1::<f32>())
                    .map_err(|e| self.t_err(e))?;
                let first = 1 + local.view_len;
                let scores = &ol[first..first + local.obj_ids.len()];
                let best = scores
                    .iter()
                    .enumerate()
                    .fold(0, |b, (k, &s)| if s > scores[b] { k } else { b });
                Some(local.obj_ids[best].clone())
            }
            _ => None,
        };
        let features = states.map(|s| {
            let ctx = stop_head::StopContext {
                stop_prob: probs[0],
                best_stop_prob_before: self.best_stop_prob,
                t,
                max_len: nav.cfg.max_action_len,
                walked: self.walked,
                from_start: self.scan.euclidean(self.path[0], cur),
                visited: visited.len(),
                instr_words: self.instr_words,
                here_match: self.here_match,
            };
            stop_head::stop_features(&s.stop_token, &s.cur_token, &ctx)
        });
        self.best_stop_prob = self.best_stop_prob.max(probs[0]);
        let critic = match (nav.cfg.stop_head, nav.stop_head, &features) {
            (Some(_), Some(head), Some(x)) => {
                let Some(x) = head.input_of(x) else {
                    return Err(NavError::Input {
                        instr_id: self.ep.instr_id.clone(),
                        msg: format!(
                            "the STOP critic takes {} inputs, which are none of the parts of \
                             the {} this model gives",
                            head.inputs(),
                            x.len()
                        ),
                    });
                };
                Some(head.prob(x))
            }
            _ => None,
        };
        self.gmap.record_stop(cur, t, probs[0], og);
        let decoding = self.policy.is_none();
        let mut by_critic = false;

        let a = match self.policy.as_deref_mut() {
            Some(policy) => {
                let Some(gmap_embeds) = gmap_embeds else {
                    return Err(NavError::Input {
                        instr_id: self.ep.instr_id.clone(),
                        msg: "a policy runs at batch 1 (its step keeps the graph tokens)".into(),
                    });
                };
                let view = StepView {
                    t,
                    cur,
                    scan: self.scan,
                    episode: self.ep,
                    nodes: &nodes,
                    visited: &visited,
                    fused_logits,
                    obj_logits,
                    obj_token_start: 1 + local.view_len,
                    obj_ids: &local.obj_ids,
                    graph: &self.gmap,
                    gmap_embeds,
                };
                let a = policy.choose(&view)?;
                if a >= probs.len() || (a > 0 && !selectable[a]) {
                    return Err(NavError::Input {
                        instr_id: self.ep.instr_id.clone(),
                        msg: format!("policy chose {a}, not a selectable node"),
                    });
                }
                a
            }
            None => {
                let candidates: Vec<Option<usize>> = std::iter::once(None)
                    .chain(nodes.iter().map(|&v| Some(v)))
                    .collect();
                let outcome = self
                    .anti_loop
                    .apply(
                        &probs,
                        &selectable,
                        &candidates,
                        &self.gmap.graph,
                        &cur,
                        &self.loop_state,
                        t,
                    )
                    .map_err(|source| NavError::Dart {
                        instr_id: self.ep.instr_id.clone(),
                        source: Box::new(source),
                    })?;
                self.counters.record(&outcome);
                let chosen = match nav.cfg.distance_penalty {
                    Some(g) => {
                        let mut q = outcome.probs.clone();
                        for (qv, &v) in q[1..].iter_mut().zip(&nodes) {
                            *qv -= g * self.gmap.distance(cur, v) as f32;
                        }
                        dart::argmax_selectable(&q, &selectable)
                    }
                    None => outcome.action,
                };
                let action = match nav.cfg.stop_threshold {
                    Some(tau) if chosen != 0 && probs[0] >= tau => 0,
                    _ => chosen,
                };
                let action = match (nav.cfg.stop_head, critic) {
                    (Some(tau), Some(p)) if action != 0 && p >= tau => {
                        by_critic = true;
                        0
                    }
                    _ => action,
                };
                if let Some(trace) = self.trace.as_mut() {
                    trace.push(StepTrace {
                        viewpoint: self.scan.viewpoint(cur).id.clone(),
                        nodes: nodes
                            .iter()
                            .map(|&v| self.scan.viewpoint(v).id.clone())
                            .collect(),
                        penalties: probs
                            .iter()
                            .zip(&outcome.probs)
                            .map(|(p, q)| p - q)
                            .collect(),
                        fused_logits: logits.clone(),
                        probs: probs.clone(),
                        action,
                        stop_head: critic,
                        stop_features: features.filter(|_| self.collect_states),
                    });
                }
                action
            }
        };
        Ok(if a == 0 && by_critic {
            Step::End(StopReason::Critic)
        } else if a == 0 {
            Step::End(StopReason::Stop)
        } else if no_vp_left {
            Step::End(StopReason::NoNodeLeft)
        } else if t + 1 == nav.cfg.max_action_len {
            Step::End(StopReason::MaxSteps)
        } else if decoding
            && nav
                .cfg
                .stop_patience
                .is_some_and(|k| t >= self.gmap.best_stop_decision() + k)
        {
            Step::End(StopReason::Patience)
        } else {
            Step::Move(nodes[a - 1])
        })
    }

    /// Appends the instruction-match, the room-match and then the instruction-profile columns
    /// the model was trained with (if any); gives the STOP critic's summary of the instruction-match columns
    /// ([`text_match::here_columns`]).
    fn match_text(&self, obs: &mut Observation) -> Result<[f32; text_match::HERE_COLS], NavError> {
        let bad = |msg: String| NavError::Input {
            instr_id: self.ep.instr_id.clone(),
            msg,
        };
        // Both read the observed columns: check the room ranges before the text columns widen
        // the row.
        let rooms = &self.nav.cfg.view_room_match;
        if let Some([a, b]) = rooms.iter().find(|[a, b]| a >= b || *b > obs.view_dim) {
            return Err(bad(format!(
                "view_room_match range {a}..{b} is not inside the {}-wide view feature",
                obs.view_dim
            )));
        }
        self.match_sentences(obs, &bad)?;
        let here = text_match::here_columns(obs, self.nav.cfg.view_text_match.len(), 0);
        if let Some(m) = &self.rooms {
            room_match::append_room_columns(obs, rooms, m);
        }
        if self.nav.cfg.view_text_profile {
            // `match_sentences` checked the ranges and the sentence embeddings.
            if let Some(sub) = &self.text.sub {
                text_match::append_profile_columns(obs, &self.nav.cfg.view_text_match, sub);
            }
        }
        Ok(here)
    }

    /// The instruction-match columns ([`text_match`]).
    fn match_sentences(
        &self,
        obs: &mut Observation,
        bad: &dyn Fn(String) -> NavError,
    ) -> Result<(), NavError> {
        let ranges = &self.nav.cfg.view_text_match;
        if ranges.is_empty() {
            return Ok(());
        }
        let Some(sub) = &self.text.sub else {
            return Err(bad(
                "the model matches views against the instruction's sentence embeddings, \
                 which need a text encoder"
                    .into(),
            ));
        };
        if let Some([a, b]) = ranges.iter().find(|[a, b]| a >= b || *b > obs.view_dim) {
            return Err(bad(format!(
                "view_text_match range {a}..{b} is not inside the {}-wide view feature",
                obs.view_dim
            )));
        }
        text_match::append_match_columns(obs, ranges, sub);
        Ok(())
    }

    fn check_obs(&self, obs: &Observation) -> Result<(), NavError> {
        let want = self.nav.model.config().image_feat_size;
        let bad = |msg: String| {
            Err(NavError::Input {
                instr_id: self.ep.instr_id.clone(),
                msg,
            })
        };
        if obs.view_dim != want || obs.views.len() != 36 * want {
            return bad(format!(
                "view features are {}×{} but the model takes 36×{want}",
                obs.views.len() / obs.view_dim.max(1),
                obs.view_dim
            ));
        }
        let g = self.nav.model.config().grid_feat_size;
        if obs.patches.dim != g
            || obs.patches.feats.len() != obs.patches.len() * g
            || obs.patches.valid.len() != obs.patches.len()
        {
            return bad(format!(
                "grid patches have width {} (model: {g}) or inconsistent lengths",
                obs.patches.dim
            ));
        }
        Ok(())
    }

    /// The 7-d position feature of graph node `v` seen from the agent.
    fn node_pos_feature(&self, v: usize) -> [f32; 7] {
        let cur = self.cur;
        let rel = env::rel_pos(
            self.gmap.position(cur),
            self.gmap.position(v),
            self.heading,
            self.elevation,
        );
        env::pos_feature(
            rel,
            self.gmap.distance(cur, v),
            self.gmap.path(cur, v).len(),
        )
    }

    fn panorama_inputs(
        &self,
        obs: &Observation,
        cands: Vec<vln_scans::Candidate>,
    ) -> Result<(Local, PanoramaInputs), NavError> {
        let cfg = self.nav.model.config();
        let dev = self.nav.device();
        let (dv, na) = (obs.view_dim, cfg.angle_feat_size);
        let (bh, be) = env::view_angles(env::view_index(self.heading, self.elevation));
        let mut img = Vec::with_capacity(40 * dv);
        let mut loc = Vec::new();
        let mut types = Vec::new();
        let mut used = [false; 36];
        for c in &cands {
            img.extend_from_slice(&obs.views[c.view * dv..(c.view + 1) * dv]);
            loc.extend(env::angle_feature(c.heading - bh, c.elevation - be, na));
            loc.extend([1.0, 1.0, 1.0]);
            types.push(1i64);
            used[c.view] = true;
        }
        for k in (0..36).filter(|&k| !used[k]) {
            img.extend_from_slice(&obs.views[k * dv..(k + 1) * dv]);
            let (vh, ve) = env::view_angles(k);
            loc.extend(env::angle_feature(vh - bh, ve - be, na));
            loc.extend([1.0, 1.0, 1.0]);
            types.push(0);
        }
        let view_len = types.len();
        let mut obj_ids = Vec::new();
        let mut obj_img = None;
        if cfg.obj_feat_size > 0 {
            let objs = obs.objects.clone().unwrap_or_default();
            let no = objs.len();
            if no > 0 && objs.dim != cfg.obj_feat_size {
                return Err(NavError::Input {
                    instr_id: self.ep.instr_id.clone(),
                    msg: format!(
                        "object features have width {} (model: {})",
                        objs.dim, cfg.obj_feat_size
                    ),
                });
            }
            for k in 0..no {
                let [oh, oe] = objs.directions[k];
                let [w, h] = objs.sizes[k];
                loc.extend(env::angle_feature(oh as f64 - bh, oe as f64 - be, na));
                loc.extend([h / 480.0, w / 640.0, w * h / (480.0 * 640.0)]);
                types.push(2);
            }
            obj_ids = objs.ids.clone();
            let t = if no > 0 {
                Tensor::from_vec(objs.feats, (1, no, cfg.obj_feat_size), dev)
            } else {
                Tensor::zeros((1, 0, cfg.obj_feat_size), DType::F32, dev)
            };
            obj_img = Some(t.map_err(|e| self.t_err(e))?);
        }
        let l = types.len();
        let obj_len = l - view_len;
        let inputs = (|| -> candle_core::Result<PanoramaInputs> {
            Ok(PanoramaInputs {
                view_img_fts: Tensor::from_vec(img, (1, view_len, dv), dev)?,
                obj_img_fts: obj_img,
                loc_fts: Tensor::from_vec(loc, (1, l, na + 3), dev)?,
                nav_types: Tensor::from_vec(types, (1, l), dev)?,
                view_lens: vec![view_len],
                obj_lens: vec![obj_len],
            })
        })()
        .map_err(|e| self.t_err(e))?;
        Ok((
            Local {
                cands,
                view_len,
                obj_ids,
            },
            inputs,
        ))
    }

    /// Centre of the egocentric grid: the position the observation's patches were placed from
    /// (upstream features: `viewpoint_info.json`), else the connectivity pose.
    fn grid_centre(&self, obs: &Observation) -> [f64; 2] {
        let p = obs.origin.unwrap_or_else(|| self.pos(self.cur));
        [p[0], p[1]]
    }

    /// Writes the observation's patches into the slot memory and returns this step's grid input,
    /// re-projecting only new or changed slots.
    fn grid_item(&mut self, obs: &Observation) -> Result<GridItem, NavError> {
        let p = &obs.patches;
        self.memory
            .observe(&p.feats, &p.xy, &p.valid)
            .map_err(|source| NavError::Dart {
                instr_id: self.ep.instr_id.clone(),
                source: Box::new(source),
            })?;
        let written: &[[f32; 2]] = if self.nav.cfg.dart.write_update {
            self.memory.positions()
        } else {
            &p.xy
        };
        self.extent.widen(written);
        let delta = self.memory.take_delta();
        let dev = self.nav.device().clone();
        let mut cache = match self.patches.take() {
            Some(c) => c,
            None => GridPatches::empty(self.nav.model.config().hidden_size, &dev)
                .map_err(|e| self.m_err(e))?,
        };
        let g = self.memory.dim();
        let rows = |idx: &mut dyn Iterator<Item = usize>| -> Vec<f32> {
            let mut v = Vec::new();
            for i in idx {
                v.extend_from_slice(self.memory.feature(i).expect("slot index from delta"));
            }
            v
        };
        let changed = rows(&mut delta.changed.iter().copied());
        let new = rows(&mut delta.new.clone());
        let project = |v: Vec<f32>, n: usize| -> Result<GridPatches, NavError> {
            let t = Tensor::from_vec(v, (n, g), &dev).map_err(|e| self.t_err(e))?;
            self.nav
                .model
                .project_grid_patches(&self.text.ctx, 0, &t)
                .map_err(|e| self.m_err(e))
        };
        if !delta.changed.is_empty() {
            let upd = project(changed, delta.changed.len())?;
            cache
                .replace_rows(&delta.changed, &upd)
                .map_err(|e| self.m_err(e))?;
        }
        if !delta.new.is_empty() {
            let add = project(new, delta.new.len())?;
            cache.append(&add).map_err(|e| self.m_err(e))?;
        }
        let centre = self.grid_centre(obs);
        let half = self.extent.half_len(centre);
        // A pruned slot is read like a patch without depth: it lies in no cell.
        let readout = self.memory.readout();
        let readable: std::borrow::Cow<'_, [bool]> = match &readout.pruned {
            Some(pruned) => self
                .memory
                .valid()
                .iter()
                .zip(pruned.iter())
                .map(|(&v, &p)| v && !p)
                .collect::<Vec<bool>>()
                .into(),
            None => self.memory.valid().into(),
        };
        let cell_ids = env::grid_cells(
            self.memory.positions(),
            &readable,
            centre,
            self.heading,
            half,
        );
        self.patches = Some(cache.clone());
        Ok(GridItem {
            features: GridFeatures::Projected(cache),
            cell_ids,
            log_priors: readout.log_priors,
        })
    }
}
