//! The per-episode measures, as pure functions of a path and a distance function.
//!
//! `d` is the shortest-path distance on the scan graph (metres); paths are viewpoint
//! indices, already flattened to one viewpoint per hop. Definitions follow the
//! R2R/REVERIE evaluators used by DUET/GridMM (see `upstream-gridmm-dart.md` §5).

/// Success radius of R2R (`ERROR_MARGIN`), metres.
pub const SUCCESS_RADIUS: f64 = 3.0;

/// Trajectory length: the sum of hop distances.
pub fn path_length(path: &[usize], d: &impl Fn(usize, usize) -> f64) -> f64 {
    path.windows(2).map(|w| d(w[0], w[1])).sum()
}

/// SPL-style efficiency weight: `L / max(TL, L, 0.01)`.
pub fn efficiency(reference_len: f64, traj_len: f64) -> f64 {
    reference_len / traj_len.max(reference_len).max(0.01)
}

/// Normalised dynamic time warping, `exp(−DTW(P, R) / (3·|R|))`.
pub fn ndtw(pred: &[usize], reference: &[usize], d: &impl Fn(usize, usize) -> f64) -> f64 {
    let (n, m) = (pred.len(), reference.len());
    if n == 0 || m == 0 {
        return 0.0;
    }
    // Rolling rows of the (n+1)×(m+1) DP table.
    let mut prev = vec![f64::INFINITY; m + 1];
    prev[0] = 0.0;
    let mut cur = vec![f64::INFINITY; m + 1];
    for &p in pred {
        cur[0] = f64::INFINITY;
        for j in 1..=m {
            let best = prev[j].min(cur[j - 1]).min(prev[j - 1]);
            cur[j] = d(p, reference[j - 1]) + best;
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    (-prev[m] / (SUCCESS_RADIUS * m as f64)).exp()
}

/// Coverage weighted by length score: `CLS = PC · LS`.
pub fn cls(pred: &[usize], reference: &[usize], d: &impl Fn(usize, usize) -> f64) -> f64 {
    if pred.is_empty() || reference.is_empty() {
        return 0.0;
    }
    let pc = reference
        .iter()
        .map(|&r| {
            (-pred.iter().map(|&p| d(r, p)).fold(f64::INFINITY, f64::min) / SUCCESS_RADIUS).exp()
        })
        .sum::<f64>()
        / reference.len() as f64;
    let expected = pc * path_length(reference, d);
    let denom = expected + (expected - path_length(pred, d)).abs();
    if denom <= 0.0 {
        return 0.0;
    }
    pc * expected / denom
}

/// Moves that return to the viewpoint two hops earlier (`p[k] == p[k−2]`).
pub fn backtracks(path: &[usize]) -> usize {
    path.windows(3).filter(|w| w[2] == w[0]).count()
}

#[cfg(test)]
mod tests {
    //! A hand-made line graph 0—1—2—3—4 with 2 m hops, so d(i, j) = 2·|i − j|.
    //! Every expected value below is worked out by hand.
    use super::*;

    fn d(a: usize, b: usize) -> f64 {
        2.0 * (a as f64 - b as f64).abs()
    }

    #[test]
    fn length_and_efficiency() {
        assert_eq!(path_length(&[0, 1, 2, 1], &d), 6.0);
        assert_eq!(path_length(&[3], &d), 0.0);
        assert!((efficiency(4.0, 6.0) - 4.0 / 6.0).abs() < 1e-12);
        assert_eq!(efficiency(4.0, 2.0), 1.0);
        assert_eq!(efficiency(0.0, 0.0), 0.0);
    }

    #[test]
    fn ndtw_by_hand() {
        // Identical paths: DTW 0 → nDTW 1.
        assert!((ndtw(&[0, 1, 2], &[0, 1, 2], &d) - 1.0).abs() < 1e-12);
        // P = [0, 1], R = [0, 1, 2]: best warping 0-0 (0), 1-1 (0), 1-2 (2) → DTW = 2.
        assert!((ndtw(&[0, 1], &[0, 1, 2], &d) - (-2.0f64 / 9.0).exp()).abs() < 1e-12);
        // P = [0, 1, 0, 1, 2], R = [0, 1, 2]: the cheapest warping is
        // 0-R0, 1-R0 (2), 0-R0 (0), 1-R1 (0), 2-R2 (0), or equally 0-R0, 1-R1, 0-R1 (2), ...: DTW = 2.
        assert!((ndtw(&[0, 1, 0, 1, 2], &[0, 1, 2], &d) - (-2.0f64 / 9.0).exp()).abs() < 1e-12);
    }

    #[test]
    fn cls_by_hand() {
        // R = [0, 1, 2] (length 4), P = [0, 1] (length 2).
        // PC = mean(exp(0), exp(0), exp(−2/3)) ; expected = PC·4 ; LS = e/(e + |e − 2|).
        let pc = (2.0 + (-2.0f64 / 3.0).exp()) / 3.0;
        let e = pc * 4.0;
        let want = pc * e / (e + (e - 2.0).abs());
        assert!((cls(&[0, 1], &[0, 1, 2], &d) - want).abs() < 1e-12);
        assert!((cls(&[0, 1, 2], &[0, 1, 2], &d) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn backtrack_count() {
        assert_eq!(backtracks(&[0, 1, 0, 1, 2]), 2);
        assert_eq!(backtracks(&[0, 1, 2, 3]), 0);
        assert_eq!(backtracks(&[0]), 0);
    }
}
