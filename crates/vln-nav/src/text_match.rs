//! Instruction–view match columns, appended to every view feature when a model asks for them
//! ([`crate::NavConfig::view_text_match`]).
//!
//! Why: a model trained from scratch on 14 k instructions learns little grounding through
//! cross-attention alone (with shuffled instructions the semantic and caption models keep most
//! of their SR). When a view's feature holds sentence embeddings of what it shows (a caption),
//! their cosine with the instruction's steps is a direct signal: which view the instruction
//! talks about, and whether it is the goal the last step describes.

use vln_observe::Observation;
use vln_text::SubInstructionEmbeddings;

/// Columns appended per matched range: the best cosine over the sub-instructions, the cosine
/// with the first and with the last sub-instruction, with the whole instruction, and where in
/// the instruction the best match lies (0 = first step, 1 = last).
pub const MATCH_COLS: usize = 5;

fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let (mut ab, mut aa) = (0f32, 0f32);
    for (x, y) in a.iter().zip(b) {
        ab += x * y;
        aa += x * x;
    }
    // `b` is a unit embedding; an all-zero range (no caption) matches nothing.
    if aa > 1e-12 {
        ab / aa.sqrt()
    } else {
        0.0
    }
}

/// The [`MATCH_COLS`] columns of one embedding `e` against the instruction.
pub fn match_columns(e: &[f32], sub: &SubInstructionEmbeddings) -> [f32; MATCH_COLS] {
    let sims: Vec<f32> = sub.parts.iter().map(|p| cosine(e, p)).collect();
    let (best_k, best) =
        sims.iter()
            .copied()
            .enumerate()
            .fold(
                (0, f32::NEG_INFINITY),
                |b, (k, s)| if s > b.1 { (k, s) } else { b },
            );
    if sims.is_empty() {
        return [0.0; MATCH_COLS];
    }
    let n = sims.len();
    [
        best,
        sims[0],
        sims[n - 1],
        cosine(e, &sub.whole),
        if n > 1 {
            best_k as f32 / (n - 1) as f32
        } else {
            0.0
        },
    ]
}

/// Appends the match columns of each range of `ranges` to every view row of `obs` (the view
/// width grows by `ranges.len() · MATCH_COLS`). Ranges lie inside the view feature (checked by
/// the caller against the model).
pub fn append_match_columns(
    obs: &mut Observation,
    ranges: &[[usize; 2]],
    sub: &SubInstructionEmbeddings,
) {
    append_per_range(obs, ranges, sub, match_columns);
}

/// Appends `columns` of each range of `ranges` (inside the observed view feature) to every
/// view row of `obs`.
fn append_per_range<const N: usize>(
    obs: &mut Observation,
    ranges: &[[usize; 2]],
    sub: &SubInstructionEmbeddings,
    columns: fn(&[f32], &SubInstructionEmbeddings) -> [f32; N],
) {
    obs.append_view_columns(ranges.len() * N, |row| {
        ranges
            .iter()
            .flat_map(|&[a, b]| columns(&row[a..b], sub))
            .collect::<Vec<f32>>()
    });
}

/// Columns appended per matched range by [`append_profile_columns`]: the cosine with the
/// instruction at 1/4, 1/2 and 3/4 of its steps.
pub const PROFILE_COLS: usize = 3;

/// Where in the instruction [`profile_columns`] reads the similarity (0 = first step, 1 = last).
const PROFILE_AT: [f32; PROFILE_COLS] = [0.25, 0.5, 0.75];

/// The similarity profile of one embedding `e` over the instruction's steps, read at
/// [`PROFILE_AT`] by linear interpolation between neighbouring steps (one step: its cosine
/// everywhere; none: zeros).
///
/// Why: [`match_columns`] gives the first, the last and the best step; a view that matches a
/// middle step well, and another step better, says so nowhere. At fixed fractions of the
/// instruction the columns mean the same for instructions of any number of steps.
pub fn profile_columns(e: &[f32], sub: &SubInstructionEmbeddings) -> [f32; PROFILE_COLS] {
    let sims: Vec<f32> = sub.parts.iter().map(|p| cosine(e, p)).collect();
    let n = sims.len();
    if n == 0 {
        return [0.0; PROFILE_COLS];
    }
    PROFILE_AT.map(|q| {
        let x = q * (n - 1) as f32;
        let i = (x.floor() as usize).min(n - 1);
        let f = x - i as f32;
        let j = (i + 1).min(n - 1);
        sims[i] * (1.0 - f) + sims[j] * f
    })
}

/// Appends the profile columns of each range of `ranges` to every view row of `obs` (the view
/// width grows by `ranges.len() · PROFILE_COLS`); the ranges are those of
/// [`append_match_columns`], inside the observed view feature.
pub fn append_profile_columns(
    obs: &mut Observation,
    ranges: &[[usize; 2]],
    sub: &SubInstructionEmbeddings,
) {
    append_per_range(obs, ranges, sub, profile_columns);
}

/// Match ranges [`here_columns`] summarises (the caption and the crop captions).
pub const HERE_RANGES: usize = 2;

/// Columns of [`here_columns`]: per summarised range, the best over the viewpoint's views.
pub const HERE_COLS: usize = 3 * HERE_RANGES;

/// What the views at this viewpoint say about stopping here, read off the match columns that
/// [`append_match_columns`] appended (`ranges` of them, the last columns of each row but
/// `after`): for each of the first [`HERE_RANGES`] ranges, the best over the 36 views of the
/// cosine with the last step, with the best-matching step and with the whole instruction;
/// zeros where a model has fewer ranges.
///
/// Why: they say whether the goal the instruction's last step describes is in sight, from
/// sentence similarities alone, which do not depend on the houses a model was trained in (the
/// STOP critic's token states do).
pub fn here_columns(obs: &Observation, ranges: usize, after: usize) -> [f32; HERE_COLS] {
    let mut out = [0f32; HERE_COLS];
    let dv = obs.view_dim;
    let Some(first) = dv.checked_sub(after + ranges * MATCH_COLS) else {
        return out;
    };
    for k in 0..ranges.min(HERE_RANGES) {
        let c = first + k * MATCH_COLS;
        let best = |j: usize| {
            obs.views
                .chunks_exact(dv)
                .map(|row| row[c + j])
                .fold(f32::NEG_INFINITY, f32::max)
        };
        // Columns: best step 0, first 1, last 2, whole 3.
        out[3 * k] = best(2);
        out[3 * k + 1] = best(0);
        out[3 * k + 2] = best(3);
    }
    out.map(|v| if v.is_finite() { v } else { 0.0 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_view_that_shows_the_last_step_matches_it() {
        let sub = SubInstructionEmbeddings {
            whole: vec![0.6, 0.8, 0.0],
            parts: vec![vec![1.0, 0.0, 0.0], vec![0.0, 1.0, 0.0]],
        };
        let c = match_columns(&[0.0, 2.0, 0.0], &sub);
        assert_eq!(c, [1.0, 0.0, 1.0, 0.8, 1.0]);
        assert_eq!(match_columns(&[0.0; 3], &sub), [0.0, 0.0, 0.0, 0.0, 0.0]);
        let mut obs = Observation {
            views: vec![1.0, 0.0, 0.0, 9.0, 0.0, 1.0, 0.0, 9.0],
            view_dim: 4,
            ..Default::default()
        };
        append_match_columns(&mut obs, &[[0, 3]], &sub);
        assert_eq!(obs.view_dim, 9);
        assert_eq!(
            obs.views,
            [
                1.0, 0.0, 0.0, 9.0, 1.0, 1.0, 0.0, 0.6, 0.0, //
                0.0, 1.0, 0.0, 9.0, 1.0, 0.0, 1.0, 0.8, 1.0
            ]
        );
        // The second view shows the last step (cosine 1), the first the whole best (0.6).
        assert_eq!(here_columns(&obs, 1, 0), [1.0, 1.0, 0.8, 0.0, 0.0, 0.0]);
        // Two more columns after the match columns (a room match) are skipped.
        obs.append_view_columns(2, |_| [5.0, 5.0]);
        assert_eq!(here_columns(&obs, 1, 2), [1.0, 1.0, 0.8, 0.0, 0.0, 0.0]);
        assert_eq!(here_columns(&obs, 0, 2), [0.0; HERE_COLS]);
    }

    #[test]
    fn the_profile_reads_the_middle_steps_at_fixed_fractions() {
        let unit = |k: usize| {
            let mut v = vec![0.0; 5];
            v[k] = 1.0;
            v
        };
        // Five steps: the fractions 1/4, 1/2, 3/4 fall on steps 1, 2 and 3.
        let sub = SubInstructionEmbeddings {
            whole: unit(4),
            parts: (0..5).map(unit).collect(),
        };
        assert_eq!(profile_columns(&unit(2), &sub), [0.0, 1.0, 0.0]);
        assert_eq!(profile_columns(&unit(3), &sub), [0.0, 0.0, 1.0]);
        // Three steps: 1/4 lies halfway between the first and the middle one.
        let three = SubInstructionEmbeddings {
            whole: unit(4),
            parts: (0..3).map(unit).collect(),
        };
        assert_eq!(profile_columns(&unit(1), &three), [0.5, 1.0, 0.5]);
        assert_eq!(profile_columns(&unit(0), &three), [0.5, 0.0, 0.0]);
        // One step: its cosine everywhere; none: zeros.
        let one = SubInstructionEmbeddings {
            whole: unit(0),
            parts: vec![unit(0)],
        };
        assert_eq!(profile_columns(&unit(0), &one), [1.0; 3]);
        let none = SubInstructionEmbeddings {
            whole: unit(0),
            parts: Vec::new(),
        };
        assert_eq!(profile_columns(&unit(0), &none), [0.0; 3]);
        let mut obs = Observation {
            views: [unit(1), unit(2)].concat(),
            view_dim: 5,
            ..Default::default()
        };
        append_profile_columns(&mut obs, &[[0, 5]], &three);
        assert_eq!(obs.view_dim, 8);
        assert_eq!(&obs.views[5..8], &[0.5, 1.0, 0.5]);
        assert_eq!(&obs.views[13..16], &[0.0, 0.0, 0.5]);
    }
}
