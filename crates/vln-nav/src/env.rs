//! Environment-side input features of GridMM, as pure functions of geometry.
//!
//! These are the parts upstream computes in `env.py`/`graph_utils.py` rather than in the
//! model: angle features, relative position features of graph nodes, the simulator's
//! discretised view index, and the egocentric 14×14 grid (cell of each memory slot and the
//! cells' position features). Conventions follow DUET/GridMM exactly, quirks included
//! (the ×13 cell multiplier, clamping to border cells).

use std::f64::consts::PI;

/// Normalisers of the 7-d position features (DUET `MAX_DIST`, `MAX_STEP`).
pub const MAX_DIST: f64 = 30.0;
pub const MAX_STEP: f64 = 10.0;
/// The egocentric grid is `GRID × GRID` cells.
pub const GRID: usize = 14;
pub const GRID_CELLS: usize = GRID * GRID;
const VIEW_STEP: f64 = PI / 6.0;

/// `[sin h, cos h, sin e, cos e]` repeated to `size` (DUET `angle_feature`).
pub fn angle_feature(heading: f64, elevation: f64, size: usize) -> Vec<f32> {
    let base = [
        heading.sin() as f32,
        heading.cos() as f32,
        elevation.sin() as f32,
        elevation.cos() as f32,
    ];
    (0..size).map(|i| base[i % 4]).collect()
}

/// Relative heading, elevation and 3-D distance of `b` seen from `a` (DUET
/// `calculate_vp_rel_pos_fts`; heading clockwise from +y, then minus `base_heading`).
pub fn rel_pos(
    a: [f64; 3],
    b: [f64; 3],
    base_heading: f64,
    base_elevation: f64,
) -> (f64, f64, f64) {
    let (dx, dy, dz) = (b[0] - a[0], b[1] - a[1], b[2] - a[2]);
    let xy = (dx * dx + dy * dy).sqrt().max(1e-8);
    let xyz = (dx * dx + dy * dy + dz * dz).sqrt().max(1e-8);
    let mut heading = (dx / xy).clamp(-1.0, 1.0).asin();
    if b[1] < a[1] {
        heading = PI - heading;
    }
    let elevation = (dz / xyz).clamp(-1.0, 1.0).asin();
    (heading - base_heading, elevation - base_elevation, xyz)
}

/// The 7-d position feature of a node: `[sin Δh, cos Δh, sin Δe, cos Δe, euclid/30,
/// graph_dist/30, hops/10]`.
pub fn pos_feature(rel: (f64, f64, f64), graph_dist: f64, hops: usize) -> [f32; 7] {
    let (h, e, d) = rel;
    [
        h.sin() as f32,
        h.cos() as f32,
        e.sin() as f32,
        e.cos() as f32,
        (d / MAX_DIST) as f32,
        (graph_dist / MAX_DIST) as f32,
        (hops as f64 / MAX_STEP) as f32,
    ]
}

/// The simulator's discretised view for a heading/elevation: nearest 30° column and row.
pub fn view_index(heading: f64, elevation: f64) -> usize {
    let col = ((heading / VIEW_STEP).round() as i64).rem_euclid(12) as usize;
    let row = ((elevation / VIEW_STEP).round() as i64 + 1).clamp(0, 2) as usize;
    row * 12 + col
}

/// Heading and elevation of the centre of view `ix`.
pub fn view_angles(ix: usize) -> (f64, f64) {
    (
        (ix % 12) as f64 * VIEW_STEP,
        ((ix / 12) as f64 - 1.0) * VIEW_STEP,
    )
}

/// How the [STOP] row of the graph-node position features (`gmap_pos_fts[0]`) is filled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopPosFeature {
    /// Upstream's `GraphMap.get_pos_fts`: the angle features of a zero direction and zero
    /// distances, `[0, 1, 0, 1, 0, 0, 0]` (found by the rollout parity check).
    #[default]
    Upstream,
    /// All zeros: what this project's loop gave before 2026-12-17, so what the navigators
    /// trained before then saw (their packages say so).
    Zeros,
}

impl StopPosFeature {
    pub fn row(self) -> [f32; 7] {
        match self {
            StopPosFeature::Upstream => [0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0],
            StopPosFeature::Zeros => [0.0; 7],
        }
    }
}

/// Running extremes of the memory's positions (`max_x`, `min_x`, … in upstream).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Extent {
    pub min: [f64; 2],
    pub max: [f64; 2],
}

impl Default for Extent {
    fn default() -> Self {
        Extent {
            min: [f64::INFINITY; 2],
            max: [f64::NEG_INFINITY; 2],
        }
    }
}

impl Extent {
    pub fn include(&mut self, xy: [f32; 2]) {
        for ((lo, hi), v) in self.min.iter_mut().zip(&mut self.max).zip(xy) {
            let v = v as f64;
            if v.is_finite() {
                *lo = lo.min(v);
                *hi = hi.max(v);
            }
        }
    }

    /// Widens the running extent by this step's written positions: in update mode every slot
    /// after merging, otherwise the new patches. It never shrinks (upstream keeps `max_x`, … over
    /// the episode, `if tmp_max_x > self.max_x`), so a merge that pulls an extreme slot inward
    /// keeps the grid's size.
    pub fn widen(&mut self, written: &[[f32; 2]]) {
        for &xy in written {
            self.include(xy);
        }
    }

    /// Half side of the egocentric square: ⅔ of the largest distance from `cur` to an extreme.
    pub fn half_len(&self, cur: [f64; 2]) -> f64 {
        let mut m: f64 = 0.0;
        for ((lo, hi), c) in self.min.iter().zip(&self.max).zip(cur) {
            if lo.is_finite() {
                m = m.max((hi - c).abs()).max((lo - c).abs());
            }
        }
        (2.0 / 3.0) * m
    }
}

/// Cell id (0..196) of each slot in the egocentric grid, −1 for invalid slots.
///
/// Upstream quirks copied on purpose: the index multiplier is 13 (not 14) with truncation,
/// and slots outside the square are clamped onto border cells rather than dropped.
pub fn grid_cells(
    xy: &[[f32; 2]],
    valid: &[bool],
    cur: [f64; 2],
    heading: f64,
    half: f64,
) -> Vec<i64> {
    let (c, s) = ((-heading).cos(), (-heading).sin());
    let span = (2.0 * half).max(1e-12);
    xy.iter()
        .zip(valid)
        .map(|(p, &ok)| {
            if !ok {
                return -1;
            }
            let (dx, dy) = (p[0] as f64 - cur[0], p[1] as f64 - cur[1]);
            let mx = dx * c + dy * s;
            let my = dy * c - dx * s;
            let idx = |m: f64| -> i64 {
                let v = (m + half) / span * 13.0;
                // `int()` truncates toward zero; then clamp to the grid.
                (v.trunc() as i64).clamp(0, GRID as i64 - 1)
            };
            idx(mx) * GRID as i64 + idx(my)
        })
        .collect()
}

/// Position features of the 196 cells (`get_gridmap_pos_fts`): for each cell centre,
/// `[sin θ, cos θ, sin 0, cos 0, dist/30]`.
pub fn gridmap_pos_fts(half: f64) -> Vec<[f32; 5]> {
    let cl = 2.0 * half / GRID as f64;
    let mut out = Vec::with_capacity(GRID_CELLS);
    for i in 0..GRID {
        for j in 0..GRID {
            let cx = i as f64 * cl - half + cl / 2.0;
            let cy = j as f64 * cl - half + cl / 2.0;
            let (h, e, d) = rel_pos([0.0, 0.0, 0.0], [cx, cy, 0.0], 0.0, 0.0);
            out.push([
                h.sin() as f32,
                h.cos() as f32,
                e.sin() as f32,
                e.cos() as f32,
                (d / MAX_DIST) as f32,
            ]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_extent_never_shrinks_when_a_merge_pulls_a_slot_inward() {
        let mut e = Extent::default();
        // Step 1: slots at the extremes.
        e.widen(&[[-4.0, 0.0], [6.0, 2.0], [0.0, -3.0]]);
        let cur = [0.0, 0.0];
        let before = e.half_len(cur);
        assert!((before - (2.0 / 3.0) * 6.0).abs() < 1e-12);
        // Step 2: the update gate merged the x = 6 slot inward to x = 1 (and nothing is new).
        e.widen(&[[-4.0, 0.0], [1.0, 2.0], [0.0, -3.0]]);
        assert_eq!(e.max, [6.0, 2.0]);
        assert_eq!(e.min, [-4.0, -3.0]);
        assert_eq!(e.half_len(cur), before);
        // Non-finite positions are ignored.
        e.widen(&[[f32::NAN, 9.0]]);
        assert_eq!(e.max, [6.0, 9.0]);
    }

    #[test]
    fn angle_feature_repeats() {
        let f = angle_feature(PI / 2.0, 0.0, 8);
        assert_eq!(f.len(), 8);
        assert!((f[0] - 1.0).abs() < 1e-6 && f[1].abs() < 1e-6 && (f[3] - 1.0).abs() < 1e-6);
        assert_eq!(f[0..4], f[4..8]);
    }

    #[test]
    fn rel_pos_matches_matterport_heading() {
        // East of a is heading 90°, south 180°, west −90° (only sin/cos are used downstream).
        let (h, e, d) = rel_pos([0.0; 3], [2.0, 0.0, 0.0], 0.0, 0.0);
        assert!((h - PI / 2.0).abs() < 1e-9 && e.abs() < 1e-9 && (d - 2.0).abs() < 1e-9);
        let (h, _, _) = rel_pos([0.0; 3], [0.0, -1.0, 0.0], 0.0, 0.0);
        assert!((h - PI).abs() < 1e-9);
        let (h, _, _) = rel_pos([0.0; 3], [-1.0, 0.0, 0.0], PI / 2.0, 0.0);
        assert!(
            (h.cos() + 1.0).abs() < 1e-9 && h.sin().abs() < 1e-9,
            "west seen facing east is behind, got {h}"
        );
        let (_, e, _) = rel_pos([0.0; 3], [1.0, 0.0, 1.0], 0.0, 0.1);
        assert!((e - (PI / 4.0 - 0.1)).abs() < 1e-9);
    }

    #[test]
    fn view_index_snaps_to_nearest_view() {
        assert_eq!(view_index(0.0, 0.0), 12);
        assert_eq!(view_index(4.055, 0.0), 12 + 8, "232° snaps to 240°");
        assert_eq!(view_index(6.2, 0.0), 12, "355° wraps to 0°");
        assert_eq!(view_index(PI / 6.0, -PI / 6.0), 1);
        assert_eq!(view_index(PI, PI / 6.0), 30);
        let (h, e) = view_angles(27);
        assert!((h - PI / 2.0).abs() < 1e-12 && (e - PI / 6.0).abs() < 1e-12);
    }

    #[test]
    fn grid_cell_formula_uses_13_and_clamps() {
        // Agent at the origin facing +y (heading 0), half side 7 m: span 14 m.
        let half = 7.0;
        let pts = [
            [0.0f32, 0.0],
            [-7.0, -7.0],
            [6.99, 6.99],
            [100.0, 0.0],
            [0.0, -100.0],
            [3.0, 1.0],
        ];
        let valid = [true, true, true, true, true, false];
        let cells = grid_cells(&pts, &valid, [0.0, 0.0], 0.0, half);
        // Centre: (0+7)/14·13 = 6.5 → 6 → cell 6·14 + 6.
        assert_eq!(cells[0], 6 * 14 + 6);
        assert_eq!(cells[1], 0);
        // (6.99+7)/14·13 = 12.99 → 12: the ×13 multiplier never reaches index 13 inside the square.
        assert_eq!(cells[2], 12 * 14 + 12);
        // Far outside: clamped to the border, not dropped.
        assert_eq!(cells[3], 13 * 14 + 6);
        assert_eq!(cells[4], 6 * 14);
        assert_eq!(cells[5], -1);
        // Facing east (heading 90°): a point 3 m east is straight ahead → my = +3, mx = 0.
        let cells = grid_cells(&[[3.0, 0.0]], &[true], [0.0, 0.0], PI / 2.0, half);
        let iy = ((3.0 + 7.0) / 14.0 * 13.0) as i64;
        assert_eq!(cells[0], 6 * 14 + iy);
    }

    #[test]
    fn extent_half_len() {
        let mut e = Extent::default();
        assert_eq!(e.half_len([0.0, 0.0]), 0.0);
        e.include([1.0, -2.0]);
        e.include([4.0, 3.0]);
        // From (1, 1): distances 0, 3 (x) and 3, 2 (y) → max 3 → half 2.
        assert!((e.half_len([1.0, 1.0]) - 2.0).abs() < 1e-12);
    }

    #[test]
    fn gridmap_pos_fts_shape_and_values() {
        let f = gridmap_pos_fts(7.0);
        assert_eq!(f.len(), 196);
        // Cell (0,0): centre (−6.5, −6.5): behind-left; distance 6.5·√2.
        let d = (6.5f64 * 6.5 * 2.0).sqrt() / 30.0;
        assert!((f[0][4] as f64 - d).abs() < 1e-6);
        assert_eq!((f[0][2], f[0][3]), (0.0, 1.0));
        // heading: asin(−6.5/9.19) = −45°, y < 0 → π + 45° = 225°: sin −0.707, cos −0.707.
        assert!((f[0][0] + 0.70710677).abs() < 1e-5 && (f[0][1] + 0.70710677).abs() < 1e-5);
    }
}
