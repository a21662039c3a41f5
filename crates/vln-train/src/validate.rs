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
