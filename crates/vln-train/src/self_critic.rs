//! Self-critical SPL (`train --scst-weight W`): a policy gradient on the sampled rollouts whose
//! reward is the episode's SPL and whose baseline is the SPL of the model's own greedy walk of
//! the same instruction (self-critical sequence training, Rennie et al. 2017).
//!
//! Why: imitation supervises one hop at a time and never sees what a whole walk scores; SPL,
//! the figure the navigator is judged by, depends on where the walk ends and how long it is.
//! A sampled walk that beats the greedy one (reaches the goal where greedy does not, or by a
//! shorter path) has its decisions made more likely, one that loses less likely; where the two
//! score alike nothing moves. The greedy baseline is per episode, so no value model is needed
//! and the advantage is 0 on average where sampling adds nothing.

use candle_core::Tensor;
use vln_data::Task;
use vln_scans::Scan;
use vln_tasks::Episode;

/// SPL of a walk `walked` (viewpoint ids, one per hop, as [`vln_nav::EpisodeResult::path`])
/// of `ep` (0 when it fails), by the scoring rule; `reference` and `goals` are the episode's
/// viewpoint indices, computed once by the caller for both walks.
pub(crate) fn spl_of(
    task: Task,
    scan: &Scan,
    ep: &Episode,
    walked: &[String],
    reference: &[usize],
    goals: &[usize],
) -> f64 {
    let path: Vec<usize> = walked
        .iter()
        .filter_map(|v| scan.index_of(v).ok())
        .collect();
    if path.is_empty() || reference.is_empty() {
        return 0.0;
    }
    vln_metrics::score_episode(task, scan, ep, &path, reference, goals, None).spl
}

/// `−weight · (sampled − greedy) · Σ_t log π(a_t)` over the sampled decisions' log-probabilities
/// `logps`; `None` when the advantage is 0 or nothing was sampled.
pub(crate) fn loss(
    logps: &[Tensor],
    sampled: f64,
    greedy: f64,
    weight: f64,
) -> candle_core::Result<Option<Tensor>> {
    let adv = sampled - greedy;
    if adv == 0.0 || logps.is_empty() {
        return Ok(None);
    }
    Ok(Some(
        (Tensor::stack(logps, 0)?.sum_all()? * (-weight * adv))?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn spl_of_scores_walks_by_the_scoring_rule() {
        let d = vln_data::DataDir::locate(None).expect("data folder");
        let scans = vln_scans::ScanSet::new(d.connectivity_dir());
        let eps = vln_tasks::load_split(&d, Task::R2r, "val_seen").expect("split");
        let ep = &eps[0];
        let scan = scans.get(&ep.scan).unwrap();
        let reference: Vec<usize> = ep.path.iter().map(|v| scan.index_of(v).unwrap()).collect();
        let goals = crate::expert::goal_indices(&scan, ep);
        let spl_of = |walk: &[String]| spl_of(Task::R2r, &scan, ep, walk, &reference, &goals);
        assert_eq!(spl_of(&ep.path), 1.0, "the reference path");
        assert_eq!(spl_of(&ep.path[..1]), 0.0, "standing still");
        // There and back again, then on to the goal: the same end, a longer walk.
        let mut detour = ep.path.clone();
        detour.splice(3..3, [ep.path[1].clone(), ep.path[2].clone()]);
        let spl = spl_of(&detour);
        assert!(0.0 < spl && spl < 1.0, "{spl}");
    }

    #[test]
    fn a_sample_better_than_greedy_is_made_more_likely_and_a_tie_moves_nothing() {
        let lp: Vec<Tensor> = [-0.5f32, -1.5]
            .iter()
            .map(|&x| Tensor::new(x, &Device::Cpu).unwrap())
            .collect();
        let l = loss(&lp, 0.8, 0.3, 2.0).unwrap().unwrap();
        // −2 · 0.5 · (−2): minimising it raises Σ log π.
        assert!((l.to_scalar::<f32>().unwrap() - 2.0).abs() < 1e-6);
        let worse = loss(&lp, 0.0, 0.6, 1.0).unwrap().unwrap();
        assert!((worse.to_scalar::<f32>().unwrap() + 1.2).abs() < 1e-6);
        assert!(loss(&lp, 0.4, 0.4, 1.0).unwrap().is_none());
        assert!(loss(&[], 1.0, 0.0, 1.0).unwrap().is_none());
    }
}
