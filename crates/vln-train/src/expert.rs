//! The shortest-path expert on the explored graph (DUET `_teacher_action`).

use vln_scans::Scan;

/// Goal viewpoint indices of an episode: the path end (R2R) or the object's viewpoints
/// (REVERIE, `Episode::goals`), falling back to the path end.
pub fn goal_indices(scan: &Scan, ep: &vln_tasks::Episode) -> Vec<usize> {
    let mut g: Vec<usize> = ep
        .goals
        .iter()
        .filter_map(|v| scan.index_of(v).ok())
        .collect();
    if g.is_empty() {
        if let Some(end) = ep.path.last().and_then(|v| scan.index_of(v).ok()) {
            g.push(end);
        }
    }
    g
}

/// The expert's score index at `cur`: 0 (STOP) at a goal; otherwise `j + 1` for the
/// non-visited node `nodes[j]` minimising `d(cur, v) + min_g d(v, g)` on the full scan graph
/// (first minimum wins); `None` when no non-visited node is reachable.
pub fn expert_action(
    scan: &Scan,
    cur: usize,
    nodes: &[usize],
    visited: &[usize],
    goals: &[usize],
) -> Option<usize> {
    if goals.contains(&cur) {
        return Some(0);
    }
    let to_goal = |v: usize| scan.distance_to_nearest(v, goals);
    let mut best: Option<(usize, f64)> = None;
    for (j, &v) in nodes.iter().enumerate() {
        if visited.contains(&v) {
            continue;
        }
        let d = scan.distance(cur, v) + to_goal(v);
        if d.is_finite() && best.is_none_or(|(_, b)| d < b) {
            best = Some((j + 1, d));
        }
    }
    best.map(|(j, _)| j)
}
