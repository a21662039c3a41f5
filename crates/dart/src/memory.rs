//! Slot memory with DART metadata, the two write paths, and the read-side
//! decay weights.
//!
//! Slot indices are stable for an episode: slots are only ever appended or
//! rewritten in place, never removed or reordered. That is what makes the
//! incremental view ([`SlotMemory::take_delta`]) usable as a cache key.

use std::collections::HashMap;
use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::{DartConfig, DartError};

/// Below this L2 norm a feature counts as "no evidence" (upstream 1e-6).
const NORM_EPS: f64 = 1e-6;
/// Floor of the read-side repeat factor.
const REPEAT_FLOOR: f64 = 0.1;
/// Floor applied before the log so an underflowed weight is a large negative
/// prior rather than `-inf`.
const LOG_PRIOR_FLOOR: f32 = 1e-6;

/// `min(max(x, lo), hi)` like `np.clip`. Unlike `f64::clamp` it never panics
/// (swapped or NaN bounds from a hand-edited config just give a defined value).
#[inline]
fn clip(x: f64, lo: f64, hi: f64) -> f64 {
    x.max(lo).min(hi)
}

/// Write gate g of spec 1.4 for a patch merging into a slot:
/// `clip(g0 + λn·novelty + λa·min(age/T_max, 1) − λc·c/(c+1), gmin, gmax)`,
/// with `c` the slot's visit count *before* this merge and `age` the steps
/// since the slot was last written.
pub fn update_gate(novelty: f32, age_steps: u32, visit_count: u32, cfg: &DartConfig) -> f32 {
    update_gate_f64(novelty, age_steps, visit_count, cfg) as f32
}

fn update_gate_f64(novelty: f32, age_steps: u32, visit_count: u32, cfg: &DartConfig) -> f64 {
    let age_norm = if cfg.gate_age_horizon == 0 {
        // Degenerate horizon: any age is "fully old"; avoids 0/0.
        if age_steps > 0 {
            1.0
        } else {
            0.0
        }
    } else {
        (age_steps as f64 / cfg.gate_age_horizon as f64).min(1.0)
    };
    let c = visit_count as f64;
    let g = cfg.base_gate + cfg.novelty_weight * novelty as f64 + cfg.age_weight * age_norm
        - cfg.gate_repeat_weight * c / (c + 1.0);
    clip(g, cfg.min_gate, cfg.max_gate)
}

/// Read-side memory weight of spec 1.3:
/// `clamp(exp(−λ·age) · max(1 − α·c/(c+1), 0.1) · (0.5 + 0.5·clamp(n,0,1)), wmin, wmax)`
/// with `c = max(visit, 1)`. Old, often-merged, unsurprising slots get a
/// smaller say in their cell.
pub fn memory_weight(age: u32, visit_count: u32, novelty_ema: f32, cfg: &DartConfig) -> f32 {
    let recency = (-cfg.decay_lambda * age as f64).exp();
    let c = visit_count.max(1) as f64;
    let repeat = (1.0 - cfg.repeat_weight * c / (c + 1.0)).max(REPEAT_FLOOR);
    let nov = 0.5 + 0.5 * clip(novelty_ema as f64, 0.0, 1.0);
    clip(
        recency * repeat * nov,
        cfg.min_mem_weight,
        cfg.max_mem_weight,
    ) as f32
}

/// `ln(max(w, 1e-6))`: the value a model adds to the per-patch logits of the
/// **intra-cell** softmax (GridMM's instruction-relevance aggregation) before
/// normalising within the cell. It is an additive log-prior, not a feature
/// multiplier or an attention mask: softmax is shift-invariant, so a uniform
/// `w` within a cell (and any single-patch cell) has no effect.
pub fn log_prior(w: f32) -> f32 {
    // `f32::max` ignores NaN, so a NaN weight becomes the floor.
    w.max(LOG_PRIOR_FLOOR).ln()
}

/// `clip(1 − cos(old, new), 0, 1)`, or 1.0 when either vector is (near) zero:
/// a slot with no evidence is treated as fully novel.
pub fn feature_novelty(old: &[f32], new: &[f32]) -> f32 {
    let (mut dot, mut n_old, mut n_new) = (0.0f64, 0.0f64, 0.0f64);
    for (&a, &b) in old.iter().zip(new) {
        let (a, b) = (a as f64, b as f64);
        dot += a * b;
        n_old += a * a;
        n_new += b * b;
    }
    let (n_old, n_new) = (n_old.sqrt(), n_new.sqrt());
    if !(n_old >= NORM_EPS && n_new >= NORM_EPS) {
        return 1.0;
    }
    let cos = clip(dot / (n_old * n_new), -1.0, 1.0);
    clip(1.0 - cos, 0.0, 1.0) as f32
}

/// What one [`SlotMemory::observe`] call did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObserveStats {
    /// The memory step this observation was recorded at (1-based).
    pub step: u32,
    /// Slots created.
    pub appended: usize,
    /// Patches merged into an existing slot.
    pub merged: usize,
    /// Invalid patches dropped (update mode only).
    pub dropped: usize,
}

/// Slots that a model must (re)project since the previous readout.
///
/// Rule for a per-slot cache: `cache.truncate(delta.new.start)`, recompute
/// every index in `changed`, then push the slots in `new`. After a
/// [`SlotMemory::reset`] `new.start` is 0, so the same rule clears the cache.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct MemoryDelta {
    /// Slots created since the last readout (always the tail).
    pub new: Range<usize>,
    /// Older slots whose feature or position was rewritten by a merge,
    /// ascending, all `< new.start`.
    pub changed: Vec<usize>,
}

impl MemoryDelta {
    /// Nothing to recompute.
    pub fn is_empty(&self) -> bool {
        self.new.is_empty() && self.changed.is_empty()
    }
}

/// Per-episode patch memory with DART metadata.
///
/// Step semantics follow upstream `EnvBatch.getGlobalMap`: every
/// [`observe`](Self::observe) advances the step counter first, so the
/// observation at episode reset is step 1, and a slot's age is
/// `step − last_update_step`.
#[derive(Debug, Clone)]
pub struct SlotMemory {
    cfg: DartConfig,
    dim: usize,
    step: u32,
    feats: Vec<f32>,
    pos: Vec<[f32; 2]>,
    valid: Vec<bool>,
    last_update: Vec<u32>,
    visits: Vec<u32>,
    novelty: Vec<f32>,
    // Incremental readout bookkeeping.
    readout_len: usize,
    changed: Vec<usize>,
    changed_flag: Vec<bool>,
    // Spatial hash for matching (update mode only).
    grid: SpatialHash,
}

impl SlotMemory {
    /// Empty memory for `dim`-dimensional patch features. The write path is
    /// fixed by `cfg.write_update`; decay weights use `cfg`'s read-side knobs.
    pub fn new(dim: usize, cfg: &DartConfig) -> Result<Self, DartError> {
        if dim == 0 {
            return Err(DartError::InvalidConfig("feature dim must be > 0".into()));
        }
        Ok(Self {
            cfg: cfg.clone(),
            dim,
            step: 0,
            feats: Vec::new(),
            pos: Vec::new(),
            valid: Vec::new(),
            last_update: Vec::new(),
            visits: Vec::new(),
            novelty: Vec::new(),
            readout_len: 0,
            changed: Vec::new(),
            changed_flag: Vec::new(),
            grid: SpatialHash::new(cfg.match_radius),
        })
    }

    /// Starts a new episode (upstream `newEpisodes`).
    pub fn reset(&mut self) {
        self.step = 0;
        self.feats.clear();
        self.pos.clear();
        self.valid.clear();
        self.last_update.clear();
        self.visits.clear();
        self.novelty.clear();
        self.readout_len = 0;
        self.changed.clear();
        self.changed_flag.clear();
        self.grid.clear();
    }

    /// Records one observation: `feats` is `P × dim` row-major, one row per
    /// patch, `positions` the patches' world xy, `valid` the depth mask.
    pub fn observe(
        &mut self,
        feats: &[f32],
        positions: &[[f32; 2]],
        valid: &[bool],
    ) -> Result<ObserveStats, DartError> {
        let p = positions.len();
        if valid.len() != p {
            return Err(DartError::DimensionMismatch {
                what: "valid mask length",
                expected: p,
                got: valid.len(),
            });
        }
        if feats.len() != p * self.dim {
            return Err(DartError::DimensionMismatch {
                what: "patch features (patches × dim)",
                expected: p * self.dim,
                got: feats.len(),
            });
        }
        self.step = self.step.saturating_add(1);
        let mut stats = ObserveStats {
            step: self.step,
            ..Default::default()
        };
        if self.cfg.write_update {
            self.observe_gated(feats, positions, valid, &mut stats);
        } else {
            for i in 0..p {
                self.push_slot(self.row(feats, i), positions[i], valid[i]);
            }
            stats.appended = p;
        }
        Ok(stats)
    }

    fn row<'a>(&self, feats: &'a [f32], i: usize) -> &'a [f32] {
        &feats[i * self.dim..(i + 1) * self.dim]
    }

    fn push_slot(&mut self, feat: &[f32], pos: [f32; 2], valid: bool) {
        let idx = self.pos.len();
        self.feats.extend_from_slice(feat);
        self.pos.push(pos);
        self.valid.push(valid);
        self.last_update.push(self.step);
        self.visits.push(1);
        self.novelty.push(1.0);
        self.changed_flag.push(false);
        if self.cfg.write_update {
            self.grid.insert(idx, pos);
        }
    }

    fn observe_gated(
        &mut self,
        feats: &[f32],
        positions: &[[f32; 2]],
        valid: &[bool],
        stats: &mut ObserveStats,
    ) {
        let p = positions.len();
        if self.pos.is_empty() {
            // First evidence: no matching. If depth gave nothing valid keep
            // everything rather than start from an empty map (upstream).
            let any_valid = valid.iter().any(|&v| v);
            for i in 0..p {
                if valid[i] || !any_valid {
                    self.push_slot(self.row(feats, i), positions[i], true);
                    stats.appended += 1;
                } else {
                    stats.dropped += 1;
                }
            }
            return;
        }
        // Squared radius as upstream: r² in f64, compared against f32 distances.
        let r2 = (self.cfg.match_radius as f64 * self.cfg.match_radius as f64) as f32;
        for i in 0..p {
            if !valid[i] {
                stats.dropped += 1;
                continue;
            }
            let new_pos = positions[i];
            let new_feat = self.row(feats, i);
            // Slots appended earlier in this same step are candidates too.
            let nearest = if self.grid.usable() {
                self.grid.nearest(&self.pos, new_pos, r2)
            } else {
                nearest_linear(&self.pos, new_pos, r2)
            };
            match nearest {
                None => {
                    self.push_slot(new_feat, new_pos, true);
                    stats.appended += 1;
                }
                Some(j) => {
                    self.merge(j, new_feat, new_pos);
                    stats.merged += 1;
                }
            }
        }
    }

    fn merge(&mut self, j: usize, new_feat: &[f32], new_pos: [f32; 2]) {
        let d = self.dim;
        let old = &mut self.feats[j * d..(j + 1) * d];
        let novelty = feature_novelty(old, new_feat);
        let age = self.step.saturating_sub(self.last_update[j]);
        let g64 = update_gate_f64(novelty, age, self.visits[j], &self.cfg);
        // As upstream's numpy: the Python-float gate meets f32 arrays as f32(g) and f32(1 − g).
        let (g, keep) = (g64 as f32, (1.0 - g64) as f32);
        let mut sq = 0.0f64;
        for (o, &n) in old.iter_mut().zip(new_feat) {
            *o = keep * *o + g * n;
            sq += (*o as f64) * (*o as f64);
        }
        let norm = sq.sqrt();
        // Merged slots become unit-norm (fresh ones keep raw magnitude): an
        // upstream quirk that changes the relevance dot-product scale.
        if norm >= NORM_EPS {
            let inv = (1.0 / norm) as f32;
            old.iter_mut().for_each(|o| *o *= inv);
        }
        let old_pos = self.pos[j];
        let moved = [
            keep * old_pos[0] + g * new_pos[0],
            keep * old_pos[1] + g * new_pos[1],
        ];
        self.grid.relocate(j, old_pos, moved);
        self.pos[j] = moved;
        self.last_update[j] = self.step;
        self.visits[j] = self.visits[j].saturating_add(1);
        let rho = self.cfg.novelty_ema_rho;
        self.novelty[j] = (rho * self.novelty[j] as f64 + (1.0 - rho) * novelty as f64) as f32;
        if j < self.readout_len && !self.changed_flag[j] {
            self.changed_flag[j] = true;
            self.changed.push(j);
        }
    }

    /// What changed since the previous call (or since reset), and marks the
    /// current contents as read out.
    pub fn take_delta(&mut self) -> MemoryDelta {
        let mut changed = std::mem::take(&mut self.changed);
        changed.sort_unstable();
        for &j in &changed {
            self.changed_flag[j] = false;
        }
        let delta = MemoryDelta {
            new: self.readout_len..self.len(),
            changed,
        };
        self.readout_len = self.len();
        delta
    }

    /// Same as [`take_delta`](Self::take_delta) without marking anything read.
    pub fn peek_delta(&self) -> MemoryDelta {
        let mut changed = self.changed.clone();
        changed.sort_unstable();
        MemoryDelta {
            new: self.readout_len..self.len(),
            changed,
        }
    }

    /// The configuration this memory was built with.
    pub fn config(&self) -> &DartConfig {
        &self.cfg
    }
    /// Feature dimension D.
    pub fn dim(&self) -> usize {
        self.dim
    }
    /// Current step (number of observations this episode; 0 before the first).
    pub fn step(&self) -> u32 {
        self.step
    }
    /// Number of slots.
    pub fn len(&self) -> usize {
        self.pos.len()
    }
    /// No slots yet.
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }
    /// All slot features, `len × dim` row-major.
    pub fn features(&self) -> &[f32] {
        &self.feats
    }
    /// One slot's feature.
    pub fn feature(&self, i: usize) -> Option<&[f32]> {
        self.feats.get(i * self.dim..(i + 1) * self.dim)
    }
    /// Slot world xy positions.
    pub fn positions(&self) -> &[[f32; 2]] {
        &self.pos
    }
    /// Validity (false only for depth-invalid patches in append mode; such
    /// slots take no grid cell).
    pub fn valid(&self) -> &[bool] {
        &self.valid
    }
    /// Step at which each slot was last written.
    pub fn last_update_steps(&self) -> &[u32] {
        &self.last_update
    }
    /// Writes per slot (1 when created).
    pub fn visit_counts(&self) -> &[u32] {
        &self.visits
    }
    /// Per-slot novelty EMA (1 when created).
    pub fn novelty_ema(&self) -> &[f32] {
        &self.novelty
    }
    /// Per-slot age `step − last_update_step`.
    pub fn ages(&self) -> Vec<u32> {
        self.last_update
            .iter()
            .map(|&l| self.step.saturating_sub(l))
            .collect()
    }

    /// Per-slot read weights [`memory_weight`], whether or not decay is on.
    /// Ages change every step, so these are recomputed in full (one scalar
    /// formula per slot).
    pub fn decay_weights(&self) -> Vec<f32> {
        (0..self.len())
            .map(|i| {
                memory_weight(
                    self.step.saturating_sub(self.last_update[i]),
                    self.visits[i],
                    self.novelty[i],
                    &self.cfg,
                )
            })
            .collect()
    }

    /// Slots the readout leaves out under `read_prune`: those whose read weight has reached
    /// the floor `min_mem_weight` (an old, unsurprising slot whose weight can only stay there
    /// or be re-raised by a merge). `None` when pruning is off. A cell whose slots are all
    /// pruned drops out of the readout, which is where the work is saved.
    pub fn read_pruned(&self) -> Option<Vec<bool>> {
        self.readout().pruned
    }

    /// Per-slot [`log_prior`] of the decay weights to add to the intra-cell
    /// softmax logits, or `None` when read decay is off (add nothing).
    pub fn read_log_priors(&self) -> Option<Vec<f32>> {
        self.readout().log_priors
    }

    /// [`Self::read_log_priors`] and [`Self::read_pruned`] from one pass over the decay
    /// weights (what the navigator reads every step).
    pub fn readout(&self) -> Readout {
        if !self.cfg.read_decay && !self.cfg.read_prune {
            return Readout::default();
        }
        let w = self.decay_weights();
        let floor = self.cfg.min_mem_weight as f32;
        Readout {
            pruned: self
                .cfg
                .read_prune
                .then(|| w.iter().map(|&x| x <= floor).collect()),
            log_priors: self
                .cfg
                .read_decay
                .then(|| w.into_iter().map(log_prior).collect()),
        }
    }
}

/// What the read side applies at one step (see [`SlotMemory::readout`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Readout {
    /// Per-slot additive log-priors (read decay on), else `None`.
    pub log_priors: Option<Vec<f32>>,
    /// Per slot, whether it is left out of the readout (prune on), else `None`.
    pub pruned: Option<Vec<bool>>,
}

/// Nearest slot within `r2` (squared), lowest index on ties, like `np.argmin`
/// over the candidate set.
fn nearest_linear(pos: &[[f32; 2]], p: [f32; 2], r2: f32) -> Option<usize> {
    let mut best: Option<(f32, usize)> = None;
    for (j, q) in pos.iter().enumerate() {
        let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
        let d2 = dx * dx + dy * dy;
        if d2 <= r2 && best.is_none_or(|(bd, _)| d2 < bd) {
            best = Some((d2, j));
        }
    }
    best.map(|(_, j)| j)
}

/// Uniform-grid hash with cells slightly larger than the match radius, so
/// every candidate lies in the 3×3 block around the query cell. Keeps the
/// gated write O(P) per step instead of O(P × slots).
#[derive(Debug, Clone)]
struct SpatialHash {
    cell: f64,
    cells: HashMap<(i64, i64), Vec<usize>>,
}

impl SpatialHash {
    fn new(radius: f32) -> Self {
        // Margin so f32 rounding in d² can never admit a point two cells away.
        let cell = (radius as f64).abs() * 1.001;
        Self {
            cell,
            cells: HashMap::new(),
        }
    }

    /// Falls back to the linear scan for radii the grid cannot represent.
    fn usable(&self) -> bool {
        self.cell.is_finite() && self.cell > 1e-4
    }

    fn key(&self, p: [f32; 2]) -> Option<(i64, i64)> {
        let (x, y) = (p[0] as f64 / self.cell, p[1] as f64 / self.cell);
        // Non-finite positions can never be within the radius of anything.
        if !(x.is_finite() && y.is_finite()) || x.abs() > 1e15 || y.abs() > 1e15 {
            return None;
        }
        Some((x.floor() as i64, y.floor() as i64))
    }

    fn clear(&mut self) {
        self.cells.clear();
    }

    fn insert(&mut self, idx: usize, p: [f32; 2]) {
        if !self.usable() {
            return;
        }
        if let Some(k) = self.key(p) {
            self.cells.entry(k).or_default().push(idx);
        }
    }

    fn relocate(&mut self, idx: usize, from: [f32; 2], to: [f32; 2]) {
        if !self.usable() {
            return;
        }
        let (a, b) = (self.key(from), self.key(to));
        if a == b {
            return;
        }
        if let Some(k) = a {
            if let Some(v) = self.cells.get_mut(&k) {
                if let Some(at) = v.iter().position(|&i| i == idx) {
                    v.swap_remove(at);
                }
                if v.is_empty() {
                    self.cells.remove(&k);
                }
            }
        }
        if let Some(k) = b {
            self.cells.entry(k).or_default().push(idx);
        }
    }

    fn nearest(&self, pos: &[[f32; 2]], p: [f32; 2], r2: f32) -> Option<usize> {
        let (cx, cy) = self.key(p)?;
        let mut best: Option<(f32, usize)> = None;
        for gx in cx - 1..=cx + 1 {
            for gy in cy - 1..=cy + 1 {
                let Some(ids) = self.cells.get(&(gx, gy)) else {
                    continue;
                };
                for &j in ids {
                    let q = pos[j];
                    let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
                    let d2 = dx * dx + dy * dy;
                    if d2 <= r2 && best.is_none_or(|(bd, bj)| d2 < bd || (d2 == bd && j < bj)) {
                        best = Some((d2, j));
                    }
                }
            }
        }
        best.map(|(_, j)| j)
    }
}
