//! Whole rollouts against the upstream agent: a fixture made by `tools/upstream-rollout`
//! (upstream `GMapNavAgent.rollout`, batch 1, argmax, per DART variant), replayed through our
//! loop with the same weights, features, connectivity and token ids.
//!
//! Per variant it reports the episodes whose trajectories are identical, the largest
//! differences of the fused logits, probabilities and anti-loop penalties over steps where
//! both loops stood at the same place with the same graph, and the first divergence.

use crate::Ctx;
use anyhow::{bail, Context};
use candle_core::Device;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;
use vln_nav::{NavConfig, Navigator, StepTrace};
use vln_scans::ScanSet;
use vln_tasks::Episode;

/// The file that marks a rollout fixture.
pub const ROLLOUTS_FILE: &str = "rollouts.json";

#[derive(serde::Deserialize)]
struct Meta {
    /// `r2r` (default) or `reverie` (objects, and a predicted object per episode).
    #[serde(default)]
    task: Option<String>,
    /// The feature folder, relative to the fixture (default `features`; tasks share one).
    #[serde(default)]
    features: Option<String>,
    config: serde_json::Value,
    max_action_len: usize,
    checkpoint_sha256: String,
    episodes: Vec<FixtureEpisode>,
    anti_loop: FixtureAntiLoop,
}

#[derive(serde::Deserialize)]
struct FixtureEpisode {
    instr_id: String,
    path_id: serde_json::Value,
    scan: String,
    path: Vec<String>,
    heading: f64,
    instruction: String,
    instr_encoding: Vec<u32>,
}

#[derive(serde::Deserialize)]
struct FixtureAntiLoop {
    backtrack_penalty: f64,
    revisit_thresh: u32,
    min_step: usize,
}

#[derive(serde::Deserialize)]
struct Run {
    variant: String,
    revisit_penalty: f64,
    episodes: BTreeMap<String, Record>,
}

#[derive(serde::Deserialize)]
struct Record {
    steps: Vec<RefStep>,
    trajectory: Vec<String>,
    /// REVERIE: the object upstream grounds (at its best-stop node).
    #[serde(default)]
    pred_objid: Option<String>,
}

#[derive(serde::Deserialize)]
struct RefStep {
    viewpoint: String,
    nodes: Vec<String>,
    /// `null` where upstream's score is −inf.
    fused_logits: Vec<Option<f64>>,
    probs: Vec<f64>,
    penalties: Vec<f64>,
    action: usize,
}

/// One variant's agreement with upstream.
struct Row {
    run: String,
    episodes: usize,
    identical: usize,
    /// REVERIE: episodes whose predicted object is upstream's.
    objects: Option<usize>,
    max_logit: f32,
    max_prob: f32,
    max_penalty: f32,
    first_divergence: Option<String>,
}

pub struct RolloutReport {
    rows: Vec<Row>,
    tolerance: f32,
}

impl RolloutReport {
    pub fn passed(&self) -> bool {
        self.rows.iter().all(|r| {
            r.identical == r.episodes
                && r.objects.is_none_or(|k| k == r.episodes)
                && r.first_divergence.is_none()
                && r.max_logit <= self.tolerance
                && r.max_prob <= self.tolerance
                && r.max_penalty <= self.tolerance
        })
    }

    pub fn table(&self) -> String {
        let mut s = String::from(
            "| run | identical trajectories | same predicted object | max |Δ logit| | max |Δ prob| | max |Δ penalty| | first divergence |\n|---|---|---|---|---|---|---|\n",
        );
        for r in &self.rows {
            let objects = r
                .objects
                .map_or("—".to_string(), |k| format!("{k}/{}", r.episodes));
            let _ = writeln!(
                s,
                "| {} | {}/{} | {objects} | {:.2e} | {:.2e} | {:.2e} | {} |",
                r.run,
                r.identical,
                r.episodes,
                r.max_logit,
                r.max_prob,
                r.max_penalty,
                r.first_divergence.as_deref().unwrap_or("none")
            );
        }
        let _ = writeln!(
            s,
            "\n{}: tolerance {:e}",
            if self.passed() { "PASS" } else { "FAIL" },
            self.tolerance
        );
        s
    }
}

/// Replays every run of the fixture through our loop.
pub fn check(
    ctx: &Ctx,
    fixture: &Path,
    weights: &Path,
    tolerance: f32,
) -> anyhow::Result<RolloutReport> {
    let meta: Meta = vln_data::io::read_json(&fixture.join("meta.json"))?;
    let runs: BTreeMap<String, Run> = vln_data::io::read_json(&fixture.join(ROLLOUTS_FILE))?;
    let sha = vln_data::io::sha256_file(weights)?;
    if sha != meta.checkpoint_sha256 {
        bail!(
            "{}: SHA-256 {sha} is not the fixture's checkpoint ({})",
            weights.display(),
            meta.checkpoint_sha256
        );
    }
    let reverie = match meta.task.as_deref() {
        None | Some("r2r") => false,
        Some("reverie") => true,
        Some(other) => bail!("meta.json: unknown task {other:?} (expected r2r or reverie)"),
    };
    let cfg = gridmm::GridMMConfig::from_json_value(&meta.config)?;
    let model = gridmm::load_model(&cfg, weights, &Device::Cpu)?;
    let scans = Arc::new(ScanSet::new(ctx.data_dir()?.connectivity_dir()));
    let opts = vln_observe::hdf5::UpstreamOptions {
        view_dim: cfg.image_feat_size,
        grid_dim: cfg.grid_feat_size,
        obj_dim: cfg.obj_feat_size.max(1),
        scans: Some(scans.clone()),
        object_file: reverie.then(|| vln_observe::hdf5::DEFAULT_OBJECT_FILE.into()),
        ..Default::default()
    };
    let feature_dir = fixture.join(meta.features.as_deref().unwrap_or("features"));
    let observations = vln_observe::hdf5::UpstreamFeatures::open(&feature_dir, opts)?;
    // The fixture carries its own token ids; the tokenizer is only part of the navigator.
    let enc = vln_data::locate_text_encoder(None)?;
    let tokenizer =
        vln_tasks::tokenize::InstructionTokenizer::from_file(&enc.join("tokenizer.json"))?;

    let episodes: Vec<(Episode, &[u32])> = meta
        .episodes
        .iter()
        .map(|e| {
            let path_id = match &e.path_id {
                serde_json::Value::String(s) => s.clone(),
                other => other.to_string(),
            };
            let ep = Episode {
                instr_id: e.instr_id.clone(),
                scan: e.scan.clone(),
                path_id,
                path: e.path.clone(),
                heading: e.heading,
                instruction: e.instruction.clone(),
                obj_id: None,
                goals: e.path.last().cloned().into_iter().collect(),
            };
            (ep, e.instr_encoding.as_slice())
        })
        .collect();

    let mut rows = Vec::new();
    for (name, run) in &runs {
        let variant: dart::Variant = run.variant.parse().with_context(|| format!("run {name}"))?;
        let mut dart_cfg = dart::DartConfig::for_variant(variant);
        dart_cfg.backtrack_penalty = meta.anti_loop.backtrack_penalty;
        dart_cfg.revisit_penalty = run.revisit_penalty;
        dart_cfg.revisit_thresh = meta.anti_loop.revisit_thresh;
        dart_cfg.min_step = meta.anti_loop.min_step;
        let nav = Navigator {
            stop_head: None,
            model: &model,
            members: &[],
            scans: &scans,
            observations: &observations,
            tokenizer: &tokenizer,
            text_features: None,
            cfg: NavConfig {
                max_action_len: meta.max_action_len,
                max_instr_len: cfg.max_position_embeddings,
                dart: dart_cfg,
                stop_pos: vln_nav::env::StopPosFeature::Upstream,
                view_text_match: Vec::new(),
                view_room_match: Vec::new(),
                view_text_profile: false,
                stop_threshold: None,
                stop_patience: None,
                distance_penalty: None,
                stop_head: None,
            },
        };
        let mut row = Row {
            run: name.clone(),
            episodes: 0,
            identical: 0,
            objects: reverie.then_some(0),
            max_logit: 0.0,
            max_prob: 0.0,
            max_penalty: 0.0,
            first_divergence: None,
        };
        for (ep, ids) in &episodes {
            let Some(reference) = run.episodes.get(&ep.instr_id) else {
                bail!(
                    "run {name}: no reference rollout for episode {}",
                    ep.instr_id
                );
            };
            let text = nav.encode_ids(ep, ids)?;
            let (result, trace) = nav.run_traced(ep, &text)?;
            row.episodes += 1;
            let why = compare_steps(&trace, &reference.steps, &mut row, tolerance);
            let same_path = result.path == reference.trajectory;
            if same_path && why.is_none() {
                row.identical += 1;
            }
            let same_object = result.pred_obj_id == reference.pred_objid;
            if let (Some(k), true) = (row.objects.as_mut(), same_object) {
                *k += 1;
            }
            if row.first_divergence.is_none() {
                row.first_divergence = why
                    .map(|w| format!("{}: {w}", ep.instr_id))
                    .or_else(|| {
                        (!same_path).then(|| {
                            format!(
                                "{}: trajectory {:?} vs upstream {:?}",
                                ep.instr_id, result.path, reference.trajectory
                            )
                        })
                    })
                    .or_else(|| {
                        (reverie && !same_object).then(|| {
                            format!(
                                "{}: predicted object {:?} vs upstream {:?}",
                                ep.instr_id, result.pred_obj_id, reference.pred_objid
                            )
                        })
                    });
            }
        }
        rows.push(row);
    }
    Ok(RolloutReport { rows, tolerance })
}

/// Folds the differences of matching steps into `row`; the first step where the two loops
/// part (place, graph, action, selectable set or a value beyond tolerance), or a different
/// number of steps, explains why.
fn compare_steps(
    ours: &[StepTrace],
    theirs: &[RefStep],
    row: &mut Row,
    tol: f32,
) -> Option<String> {
    compare_prefix(ours, theirs, row, tol).or_else(|| {
        (ours.len() != theirs.len())
            .then(|| format!("{} decision steps vs upstream {}", ours.len(), theirs.len()))
    })
}

/// [`compare_steps`] over the steps both loops took.
fn compare_prefix(
    ours: &[StepTrace],
    theirs: &[RefStep],
    row: &mut Row,
    tol: f32,
) -> Option<String> {
    for (t, (a, b)) in ours.iter().zip(theirs).enumerate() {
        let worst_before = row.max_logit;
        if a.viewpoint != b.viewpoint {
            return Some(format!(
                "step {t}: at {} vs upstream {}",
                a.viewpoint, b.viewpoint
            ));
        }
        if a.nodes != b.nodes {
            return Some(format!(
                "step {t}: graph nodes {:?} vs upstream {:?}",
                a.nodes, b.nodes
            ));
        }
        if a.fused_logits.len() != b.fused_logits.len() {
            return Some(format!("step {t}: score count differs"));
        }
        for (j, (x, y)) in a.fused_logits.iter().zip(&b.fused_logits).enumerate() {
            match (x.is_finite(), y) {
                (true, Some(y)) => row.max_logit = row.max_logit.max((*x as f64 - y).abs() as f32),
                (false, None) => {}
                _ => {
                    return Some(format!(
                        "step {t}: score {j} is {x} vs upstream {}",
                        y.map_or("-inf".to_string(), |v| v.to_string())
                    ))
                }
            }
        }
        if row.max_logit > tol && worst_before <= tol {
            return Some(format!(
                "step {t}: fused logits differ by {:.2e} (ours {:?}, upstream {:?})",
                row.max_logit, a.fused_logits, b.fused_logits
            ));
        }
        for (x, y) in a.probs.iter().zip(&b.probs) {
            row.max_prob = row.max_prob.max((*x as f64 - y).abs() as f32);
        }
        for (x, y) in a.penalties.iter().zip(&b.penalties) {
            row.max_penalty = row.max_penalty.max((*x as f64 - y).abs() as f32);
        }
        if a.action != b.action {
            return Some(format!(
                "step {t}: action {} vs upstream {}",
                a.action, b.action
            ));
        }
    }
    None
}
