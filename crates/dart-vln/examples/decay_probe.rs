//! Why read-side decay barely moves a navigator on semantic observations: the composition of
//! the grid-memory cells along reference paths, and how much the decay prior can change a
//! cell's readout at all.
//!
//! Decay is an additive log-prior inside each cell's softmax (upstream semantics), so it can
//! only re-mix the slots that share a cell. Here a slot is one object seen from one viewpoint;
//! re-observing an object from the next viewpoint writes a near-copy (same name embedding,
//! only height/distance differ) into the same cell. The probe replays each episode's reference
//! path (one observation per viewpoint, decay-only weights w(age), c = 1, n = 1), and at every
//! step reports, over cells holding ≥ 2 slots, the share holding one object only, and the
//! relative change ‖Σ w̃ F − F̄‖ / ‖F̄‖ of the cell feature between uniform and decay weights
//! (relevance 0: the model-free size of what decay can do).
//!
//! With the caption setting a cell also holds detections and view captions, placed from the
//! view direction, so re-observations of a place from other viewpoints differ.
//!
//! It also counts what the `decay-prune` variant would leave out of these readouts: slots whose
//! weight is at the floor `min_mem_weight`, and cells all of whose slots are.
//!
//! `cargo run --release -p dart-vln --example decay_probe -- [EPISODES=300] [semantic|captions|captions-nocrops|...]`
//! (the caches at their default places, `dart-vln features build [--setting captions]`)

use dart::{memory_weight, DartConfig, Variant};
use std::collections::{BTreeMap, HashSet};
use vln_data::{DataDir, Task};
use vln_observe::ObservationSource;

fn main() -> anyhow::Result<()> {
    let n: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(300);
    let data = DataDir::locate(None)?;
    let eps = vln_tasks::load_split(&data, Task::R2r, "val_unseen")?;
    let scans = vln_scans::ScanSet::new(data.connectivity_dir());
    let sem_path = vln_data::cache_dir().join(vln_semantic::CACHE_FILE);
    let obs: Box<dyn ObservationSource> = match std::env::args().nth(2).as_deref() {
        None | Some("semantic") => Box::new(vln_semantic::SemanticFeatures::open(&sem_path)?),
        Some(name) => match vln_semantic::CaptionParts::from_name(name) {
            Some(parts) => Box::new(
                vln_semantic::CaptionFeatures::open(
                    &sem_path,
                    &vln_data::cache_dir().join(vln_semantic::CAPTION_CACHE_FILE),
                )?
                .with_parts(parts),
            ),
            None => anyhow::bail!("unknown setting {name:?}: semantic or a caption setting"),
        },
    };
    let cfg = DartConfig::for_variant(Variant::DecayOnly);
    let name_dim = vln_text::MINILM_DIM;
    let (mut readouts, mut kept, mut multi, mut one_object, mut slots_in_multi) =
        (0usize, 0usize, 0usize, 0usize, 0usize);
    let mut changes: Vec<f64> = Vec::new();
    let floor = cfg.min_mem_weight as f32;
    let (mut slots_read, mut slots_floored, mut cells_floored) = (0usize, 0usize, 0usize);
    for ep in eps.iter().step_by((eps.len() / n.max(1)).max(1)).take(n) {
        let scan = scans.get(&ep.scan)?;
        // The episode's memory so far, one entry per slot: content, place, validity, birth step.
        let mut feats: Vec<Vec<f32>> = Vec::new();
        let mut xys: Vec<[f32; 2]> = Vec::new();
        let mut valid: Vec<bool> = Vec::new();
        let mut born: Vec<u32> = Vec::new();
        let mut extent = vln_nav::env::Extent::default();
        for (t, vp) in ep.path.iter().enumerate() {
            let o = obs.observe(&ep.scan, vp)?;
            let p = &o.patches;
            for k in 0..p.xy.len() {
                feats.push(p.feats[k * p.dim..(k + 1) * p.dim].to_vec());
                xys.push(p.xy[k]);
                valid.push(p.valid[k]);
                born.push(t as u32);
                extent.include(p.xy[k]);
            }
            let pos = scan.viewpoint(scan.index_of(vp)?).pos;
            let half = extent.half_len([pos.x, pos.y]);
            let cells = vln_nav::env::grid_cells(&xys, &valid, [pos.x, pos.y], ep.heading, half);
            readouts += 1;
            let mut by_cell: BTreeMap<i64, Vec<usize>> = BTreeMap::new();
            for (i, &c) in cells.iter().enumerate() {
                if c >= 0 {
                    by_cell.entry(c).or_default().push(i);
                }
            }
            kept += by_cell.len();
            for members in by_cell.values() {
                let floored = members
                    .iter()
                    .filter(|&&i| memory_weight(t as u32 - born[i], 1, 1.0, &cfg) <= floor)
                    .count();
                slots_read += members.len();
                slots_floored += floored;
                cells_floored += (floored == members.len()) as usize;
            }
            for members in by_cell.values().filter(|m| m.len() >= 2) {
                multi += 1;
                slots_in_multi += members.len();
                let names: HashSet<Vec<u32>> = members
                    .iter()
                    .map(|&i| feats[i][..name_dim].iter().map(|x| x.to_bits()).collect())
                    .collect();
                one_object += (names.len() == 1) as usize;
                let w: Vec<f64> = members
                    .iter()
                    .map(|&i| memory_weight(t as u32 - born[i], 1, 1.0, &cfg) as f64)
                    .collect();
                let z: f64 = w.iter().sum();
                // Plain mean of the cell's slots vs the decay-weighted mean, per dimension.
                let d = feats[members[0]].len();
                let (mut mean, mut dec) = (vec![0f64; d], vec![0f64; d]);
                for (&i, wi) in members.iter().zip(&w) {
                    for ((m, dd), &x) in mean.iter_mut().zip(dec.iter_mut()).zip(&feats[i]) {
                        *m += x as f64 / members.len() as f64;
                        *dd += wi / z * x as f64;
                    }
                }
                let num: f64 = mean.iter().zip(&dec).map(|(m, d)| (d - m).powi(2)).sum();
                let den: f64 = mean.iter().map(|m| m * m).sum();
                changes.push((num / den.max(1e-30)).sqrt());
            }
        }
    }
    changes.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let q = |f: f64| {
        changes
            .get(((changes.len() as f64 - 1.0) * f).round() as usize)
            .copied()
            .unwrap_or(0.0)
    };
    println!("setting: {}", obs.setting());
    println!(
        "episodes {n}, readouts {readouts}, kept cells {kept} ({:.1} per readout)",
        kept as f64 / readouts.max(1) as f64
    );
    println!(
        "cells with >= 2 slots: {multi} ({:.1} % of kept cells, {:.1} slots each)",
        100.0 * multi as f64 / kept.max(1) as f64,
        slots_in_multi as f64 / multi.max(1) as f64
    );
    println!(
        "  of these, holding copies of one object (or sentence) only: {:.1} %",
        100.0 * one_object as f64 / multi.max(1) as f64
    );
    println!("  relative change of the cell feature, decay vs uniform: median {:.4}, p90 {:.4}, max {:.4}", q(0.5), q(0.9), q(1.0));
    println!(
        "decay-prune would leave out {slots_floored} of {slots_read} slots read ({:.2} %) and {cells_floored} of {kept} cells ({:.2} %)",
        100.0 * slots_floored as f64 / slots_read.max(1) as f64,
        100.0 * cells_floored as f64 / kept.max(1) as f64
    );
    Ok(())
}
