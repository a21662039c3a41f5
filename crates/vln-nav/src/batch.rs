//! Lockstep batches: several episodes advance one decision step at a time together, their
//! panorama and navigation inputs padded into one model call each.
//!
//! Why: the small navigators spend most of a step in per-operation overhead (a 1.7 M-parameter
//! model at 3–4 ms per step), which a batch of B pays once for B episodes. Padding is masked
//! (panorama tokens by their lengths, graph nodes and local tokens by `gmap_masks`/`vp_masks`,
//! grid cells by the readout's own masks), and padded rows never reach a real row: attention
//! gives masked keys exact zero weight and every other op is row-wise. So each episode gets
//! the logits of batch 1 up to float summation order, and the same actions.

use super::*;
use step::{Pending, Prepared, Scores};

/// Groups the items of `lens` (each episode's encoded instruction length) into lockstep
/// batches of at most `batch` items of one length, in order of first appearance; each group
/// keeps split order. `batch` 0 is taken as 1.
pub fn lockstep_groups(lens: &[usize], batch: usize) -> Vec<Vec<usize>> {
    let batch = batch.max(1);
    let mut by_len: Vec<(usize, Vec<usize>)> = Vec::new();
    for (i, &l) in lens.iter().enumerate() {
        match by_len.iter_mut().find(|(k, _)| *k == l) {
            Some((_, v)) => v.push(i),
            None => by_len.push((l, vec![i])),
        }
    }
    by_len
        .into_iter()
        .flat_map(|(_, v)| v.chunks(batch).map(<[usize]>::to_vec).collect::<Vec<_>>())
        .collect()
}

/// `t` `(1, n, ..)` zero-padded along dim 1 to `to`.
fn pad1(t: &Tensor, to: usize) -> candle_core::Result<Tensor> {
    let n = t.dim(1)?;
    if n == to {
        Ok(t.clone())
    } else {
        t.pad_with_zeros(1, 0, to - n)
    }
}

/// Pads each `(1, n_i, ..)` to the longest and stacks them along the batch axis.
fn stack_padded(ts: &[&Tensor]) -> candle_core::Result<Tensor> {
    let to = ts
        .iter()
        .map(|t| t.dim(1))
        .collect::<candle_core::Result<Vec<_>>>()?;
    let to = to.into_iter().max().unwrap_or(0);
    let padded = ts
        .iter()
        .map(|t| pad1(t, to))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Tensor::cat(&padded, 0)
}

fn stack_opt(ts: Vec<Option<&Tensor>>, what: &str) -> Result<Option<Tensor>, String> {
    if ts.iter().all(Option::is_none) {
        return Ok(None);
    }
    let some: Option<Vec<&Tensor>> = ts.into_iter().collect();
    let some = some.ok_or_else(|| format!("{what} is given for some batch items only"))?;
    stack_padded(&some).map(Some).map_err(|e| e.to_string())
}

/// One panorama call's inputs for the batch-1 inputs of `preps`.
fn collate_panorama(preps: &[&Prepared]) -> Result<PanoramaInputs, String> {
    let p: Vec<&PanoramaInputs> = preps.iter().map(|p| &p.pano).collect();
    let e = |e: candle_core::Error| e.to_string();
    Ok(PanoramaInputs {
        view_img_fts: stack_padded(&p.iter().map(|x| &x.view_img_fts).collect::<Vec<_>>())
            .map_err(e)?,
        obj_img_fts: stack_opt(
            p.iter().map(|x| x.obj_img_fts.as_ref()).collect(),
            "obj_img_fts",
        )?,
        loc_fts: stack_padded(&p.iter().map(|x| &x.loc_fts).collect::<Vec<_>>()).map_err(e)?,
        nav_types: stack_padded(&p.iter().map(|x| &x.nav_types).collect::<Vec<_>>()).map_err(e)?,
        view_lens: p.iter().flat_map(|x| x.view_lens.iter().copied()).collect(),
        obj_lens: p.iter().flat_map(|x| x.obj_lens.iter().copied()).collect(),
    })
}

/// One navigation call's inputs for the batch-1 inputs of `pends`: graph nodes and local
/// tokens padded (masks 0, ids `None`), grid items and cell positions side by side.
fn collate_navigation(pends: &[&Pending]) -> Result<NavigationInputs, String> {
    let n: Vec<&NavigationInputs> = pends.iter().map(|p| &p.inputs).collect();
    let e = |e: candle_core::Error| e.to_string();
    let st = |f: &dyn Fn(&NavigationInputs) -> &Tensor| -> Result<Tensor, String> {
        stack_padded(&n.iter().map(|x| f(x)).collect::<Vec<_>>()).map_err(e)
    };
    let pad_ids = |ids: Vec<&Vec<Option<String>>>| -> Vec<Vec<Option<String>>> {
        let to = ids.iter().map(|v| v.len()).max().unwrap_or(0);
        ids.into_iter()
            .map(|v| {
                let mut v = v.clone();
                v.resize(to, None);
                v
            })
            .collect()
    };
    Ok(NavigationInputs {
        gmap_img_embeds: st(&|x| &x.gmap_img_embeds)?,
        gmap_step_ids: st(&|x| &x.gmap_step_ids)?,
        gmap_pos_fts: st(&|x| &x.gmap_pos_fts)?,
        gmap_masks: st(&|x| &x.gmap_masks)?,
        gmap_visited_masks: st(&|x| &x.gmap_visited_masks)?,
        gmap_vpids: pad_ids(n.iter().flat_map(|x| x.gmap_vpids.iter()).collect()),
        vp_img_embeds: st(&|x| &x.vp_img_embeds)?,
        vp_pos_fts: st(&|x| &x.vp_pos_fts)?,
        vp_masks: st(&|x| &x.vp_masks)?,
        vp_nav_masks: st(&|x| &x.vp_nav_masks)?,
        vp_obj_masks: stack_opt(
            n.iter().map(|x| x.vp_obj_masks.as_ref()).collect(),
            "vp_obj_masks",
        )?,
        vp_obj_text_match: stack_opt(
            n.iter().map(|x| x.vp_obj_text_match.as_ref()).collect(),
            "vp_obj_text_match",
        )?,
        vp_cand_vpids: pad_ids(n.iter().flat_map(|x| x.vp_cand_vpids.iter()).collect()),
        grid: n.iter().flat_map(|x| x.grid.iter().cloned()).collect(),
        gridmap_pos_fts: Tensor::cat(&n.iter().map(|x| &x.gridmap_pos_fts).collect::<Vec<_>>(), 0)
            .map_err(e)?,
        grid_padding: gridmm::GridPadding::Masked,
    })
}

/// Where a lockstep episode stands.
struct Lane<'n, 'a, 'p> {
    rollout: Option<Rollout<'n, 'a, 'p>>,
    step_seconds: Vec<f64>,
    seconds: f64,
}

impl<'a> Navigator<'a> {
    /// Navigates `eps` in lockstep (DART argmax decoding), with their encoded instructions
    /// `texts`, which must all have one length (see [`lockstep_groups`]). Results are in input
    /// order and equal [`Self::run`]'s, except the timings: each step's wall time is shared
    /// equally by the episodes in it. An error of any episode ends the batch with that error.
    /// An ensemble ([`Self::members`]) runs the episodes one by one.
    pub fn run_batch(
        &self,
        eps: &[&Episode],
        texts: &[&EncodedText],
    ) -> Result<Vec<EpisodeResult>, NavError> {
        let Some(first) = eps.first() else {
            return Ok(Vec::new());
        };
        let batch_err = |msg: String| NavError::Input {
            instr_id: first.instr_id.clone(),
            msg: format!("lockstep batch of {} episodes: {msg}", eps.len()),
        };
        if texts.len() != eps.len() {
            return Err(batch_err(format!("{} encoded instructions", texts.len())));
        }
        if !self.members.is_empty() {
            // An ensemble's members each make their own calls: one episode at a time.
            return eps
                .iter()
                .zip(texts)
                .map(|(ep, text)| self.run(ep, text))
                .collect();
        }
        let model_err = NavError::model(&first.instr_id);
        let tensor_err = NavError::tensor(&first.instr_id);
        let text_all = TextContext::stack(&texts.iter().map(|t| &t.ctx).collect::<Vec<_>>())
            .map_err(model_err)?;
        let scans = eps
            .iter()
            .map(|ep| {
                self.scans.get(&ep.scan).map_err(|source| NavError::Scan {
                    instr_id: ep.instr_id.clone(),
                    source: Box::new(source),
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut lanes = Vec::with_capacity(eps.len());
        for ((&ep, scan), &text) in eps.iter().zip(&scans).zip(texts) {
            lanes.push(Lane {
                rollout: Some(Rollout::new(self, ep, scan, text)?),
                step_seconds: Vec::new(),
                seconds: 0.0,
            });
        }
        let mut results: Vec<Option<EpisodeResult>> = (0..eps.len()).map(|_| None).collect();
        let mut active: Vec<usize> = (0..eps.len()).collect();
        for t in 0..self.cfg.max_action_len {
            if active.is_empty() {
                break;
            }
            let t0 = Instant::now();
            let mut preps = Vec::with_capacity(active.len());
            for &i in &active {
                let r = lanes[i].rollout.as_mut().expect("active lane");
                preps.push(r.prepare(t)?);
            }
            let pano_in = collate_panorama(&preps.iter().collect::<Vec<_>>()).map_err(batch_err)?;
            let (pano, _) = self.model.forward_panorama(&pano_in).map_err(model_err)?;
            let mut pends = Vec::with_capacity(active.len());
            for (k, (prep, &i)) in preps.into_iter().zip(&active).enumerate() {
                let rows = prep.tokens();
                let mine = pano
                    .narrow(0, k, 1)
                    .and_then(|x| x.narrow(1, 0, rows))
                    .map_err(tensor_err)?;
                let r = lanes[i].rollout.as_mut().expect("active lane");
                pends.push(r.after_panorama(prep, &mine, &[])?);
            }
            let nav_in =
                collate_navigation(&pends.iter().collect::<Vec<_>>()).map_err(batch_err)?;
            let text = if active.len() == eps.len() {
                text_all.clone()
            } else {
                text_all.select(&active).map_err(model_err)?
            };
            let out = self
                .model
                .forward_navigation(&text, &nav_in)
                .map_err(model_err)?;
            let mut ended = Vec::new();
            for (k, (pend, &i)) in pends.into_iter().zip(&active).enumerate() {
                let (n, m) = pend.lens();
                let row =
                    |x: &Tensor, len: usize| x.narrow(0, k, 1).and_then(|x| x.narrow(1, 0, len));
                let fused = row(&out.fused_logits, n).map_err(tensor_err)?;
                let obj = out
                    .obj_logits
                    .as_ref()
                    .map(|o| row(o, m))
                    .transpose()
                    .map_err(tensor_err)?;
                let r = lanes[i].rollout.as_mut().expect("active lane");
                let states = r.stop_states(&out, k)?;
                let scores = Scores {
                    fused_logits: &fused,
                    obj_logits: obj.as_ref(),
                    gmap_embeds: None,
                };
                match r.decide(t, pend, scores, states)? {
                    Step::Move(target) => r.move_to(target),
                    Step::End(reason) => ended.push((i, reason)),
                }
            }
            let share = t0.elapsed().as_secs_f64() / active.len() as f64;
            for &i in &active {
                lanes[i].step_seconds.push(share);
                lanes[i].seconds += share;
            }
            for (i, reason) in ended {
                let lane = &mut lanes[i];
                let r = lane.rollout.take().expect("active lane");
                results[i] =
                    Some(r.finish(reason, std::mem::take(&mut lane.step_seconds), lane.seconds));
            }
            active.retain(|&i| lanes[i].rollout.is_some());
        }
        // Only with max_action_len 0 (a step at the limit ends its episode itself).
        for (lane, res) in lanes.iter_mut().zip(results.iter_mut()) {
            if let Some(r) = lane.rollout.take() {
                *res = Some(r.finish(StopReason::MaxSteps, Vec::new(), 0.0));
            }
        }
        Ok(results.into_iter().flatten().collect())
    }
}

#[cfg(test)]
mod tests {
    use super::lockstep_groups;

    #[test]
    fn groups_share_a_length_and_keep_order() {
        let g = lockstep_groups(&[5, 7, 5, 5, 7, 9, 5], 2);
        assert_eq!(g, vec![vec![0, 2], vec![3, 6], vec![1, 4], vec![5]]);
        assert_eq!(lockstep_groups(&[3, 3], 0), vec![vec![0], vec![1]]);
        assert!(lockstep_groups(&[], 4).is_empty());
    }
}
