//! Per-epoch validation: argmax navigation of a fixed validation subset, scored.

use crate::Result;
use dart::{DartConfig, Variant};
use rayon::prelude::*;
use serde::Serialize;
use std::time::Instant;
use vln_data::Task;
use vln_nav::{NavConfig, NavError, Navigator};
use vln_tasks::Episode;

/// Validation scores of one epoch (validation subset, baseline variant, argmax).
#[derive(Debug, Clone, Serialize)]
pub struct ValScores {
    pub episodes: usize,
    pub sr: f64,
    pub spl: f64,
    pub ne: f64,
    pub osr: f64,
    pub rgs: f64,
    pub rgspl: f64,
    pub secs: f64,
}

/// Evenly spaced fixed subset of `n` episodes.
pub fn fixed_subset(eps: &[Episode], n: usize) -> Vec<Episode> {
    if n >= eps.len() {
        return eps.to_vec();
    }
    (0..n).map(|i| eps[i * eps.len() / n].clone()).collect()
}

/// Splits training episodes by scan: `n` scans evenly spaced in sorted order are held out.
/// Returns (kept episodes, held-out episodes, held-out scans). A generalisation check for
/// choices made during training that never reads val unseen (val seen shares its houses
/// with train, so it rewards memorising them).
pub fn hold_out_scans(
    eps: Vec<Episode>,
    n: usize,
) -> Result<(Vec<Episode>, Vec<Episode>, Vec<String>)> {
    let mut scans: Vec<String> = eps.iter().map(|e| e.scan.clone()).collect();
    scans.sort();
    scans.dedup();
    if n >= scans.len() {
        return Err(crate::TrainError::Other(format!(
            "--holdout-scans {n}: the training split has only {} scans",
            scans.len()
        )));
    }
    let held: Vec<String> = (0..n).map(|i| scans[i * scans.len() / n].clone()).collect();
    let (out, kept): (Vec<Episode>, Vec<Episode>) =
        eps.into_iter().partition(|e| held.contains(&e.scan));
    Ok((kept, out, held))
}

/// Argmax navigation of `eps` by `nav`'s model in `nav`'s world, scored with
/// `vln_metrics::score`. The DART variant is forced to the baseline and the STOP critic and
/// ensemble members are dropped, so per-epoch figures measure the weights alone.
pub fn validate(nav: &Navigator, task: Task, eps: &[Episode]) -> Result<ValScores> {
    let t0 = Instant::now();
    let nav = Navigator {
        stop_head: None,
        members: &[],
        cfg: NavConfig {
            dart: DartConfig::for_variant(Variant::Baseline),
            ..nav.cfg.clone()
        },
        ..*nav
    };
    let res: std::result::Result<Vec<_>, NavError> = eps
        .par_iter()
        .map(|ep| {
            let t = nav.encode_text(ep)?;
            nav.run(ep, &t)
        })
        .collect();
    let trajs: Vec<vln_metrics::trajectory::Trajectory> = res?
        .into_iter()
        .map(|r| vln_metrics::trajectory::Trajectory {
            instr_id: r.instr_id,
            path: r.path,
            pred_obj_id: r.pred_obj_id,
        })
        .collect();
    let ev = vln_metrics::score(
        task,
        eps,
        &trajs,
        nav.scans,
        "validation",
        &vln_metrics::ScoreOptions::default(),
    )?;
    let s = ev.summary;
    Ok(ValScores {
        episodes: s.episodes,
        sr: s.sr,
        spl: s.spl,
        ne: s.ne,
        osr: s.osr,
        rgs: s.rgs,
        rgspl: s.rgspl,
        secs: t0.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(scan: &str, k: usize) -> Episode {
        Episode {
            instr_id: format!("{scan}_{k}"),
            scan: scan.into(),
            path_id: k.to_string(),
            path: vec!["a".into()],
            heading: 0.0,
            instruction: String::new(),
            obj_id: None,
            goals: vec!["a".into()],
        }
    }

    #[test]
    fn held_out_scans_leave_training_entirely() {
        let eps: Vec<Episode> = ["d", "a", "c", "b", "a", "e", "f", "d"]
            .iter()
            .enumerate()
            .map(|(k, s)| ep(s, k))
            .collect();
        let (kept, out, held) = hold_out_scans(eps, 2).unwrap();
        assert_eq!(held, vec!["a".to_string(), "d".to_string()]);
        assert_eq!(out.len(), 4);
        assert!(out.iter().all(|e| held.contains(&e.scan)));
        assert!(kept.iter().all(|e| !held.contains(&e.scan)));
        assert_eq!(kept.len() + out.len(), 8);
        // Order within each part is the split's.
        assert_eq!(kept[0].instr_id, "c_2");
        let err = hold_out_scans(vec![ep("a", 0)], 1).unwrap_err().to_string();
        assert!(err.contains("--holdout-scans 1"), "{err}");
    }
}
