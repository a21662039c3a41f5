//! Environmental feature dropout (EnvDrop, Tan et al. 2019): during training every episode
//! sees its views and grid slots with one random set of feature columns zeroed (the rest
//! scaled by `1/(1-p)`), the same set at every view and step of the episode.
//!
//! Why: the caption setting's 1,685-wide view features let a small model recognise the
//! training houses; dropping the same columns everywhere in an episode makes it look like an
//! "environment" with other features, which EnvDrop found closes much of the seen/unseen gap.
//! Per-episode masks (rather than independent per element) keep a view's re-observations
//! consistent within the episode, as the memory expects. REVERIE object candidates are left
//! whole: their name embeddings are matched against the instruction for grounding.

use vln_observe::{Observation, ObservationSource, ObserveError, Rewrite};
use vln_rng::Rng;

/// `dim` inverted-dropout factors: 0 with probability `p`, else `1/(1-p)`.
fn mask(dim: usize, p: f64, rng: &mut Rng) -> Vec<f32> {
    let keep = (1.0 / (1.0 - p)) as f32;
    (0..dim)
        .map(|_| if rng.uniform() < p { 0.0 } else { keep })
        .collect()
}

/// `inner` with one episode's column masks, drawn from `rng`; `p` in `[0, 1)` (0 leaves
/// features unchanged).
pub fn episode_dropout<'a>(
    inner: &'a dyn ObservationSource,
    p: f64,
    rng: &mut Rng,
) -> Rewrite<'a, impl Fn(&str, &str, &mut Observation) -> Result<(), ObserveError> + Send + Sync> {
    let view_mask = mask(inner.view_dim(), p, rng);
    let grid_mask = mask(inner.grid_dim(), p, rng);
    Rewrite::new(inner, move |_: &str, _: &str, o: &mut Observation| {
        apply(&mut o.views, &view_mask);
        apply(&mut o.patches.feats, &grid_mask);
        Ok(())
    })
}

fn apply(rows: &mut [f32], m: &[f32]) {
    if m.is_empty() {
        return;
    }
    for row in rows.chunks_mut(m.len()) {
        for (x, k) in row.iter_mut().zip(m) {
            *x *= k;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vln_observe::Patches;

    /// Views of value `1 + column`, two patches of value 1, at any viewpoint.
    struct Ones;
    impl ObservationSource for Ones {
        fn setting(&self) -> String {
            "ones".into()
        }
        fn view_dim(&self) -> usize {
            50
        }
        fn grid_dim(&self) -> usize {
            20
        }
        fn obj_dim(&self) -> Option<usize> {
            None
        }
        fn observe(&self, _: &str, _: &str) -> Result<Observation, ObserveError> {
            Ok(Observation {
                views: (0..36 * 50).map(|i| 1.0 + (i % 50) as f32).collect(),
                view_dim: 50,
                patches: Patches {
                    feats: vec![1.0; 2 * 20],
                    dim: 20,
                    xy: vec![[0.0, 0.0]; 2],
                    valid: vec![true; 2],
                },
                objects: None,
                origin: None,
            })
        }
    }

    #[test]
    fn one_column_set_per_episode_scaled_to_keep_the_mean() {
        let d = episode_dropout(&Ones, 0.4, &mut Rng::derive(0, 7, 3));
        let a = d.observe("s", "a").unwrap();
        let b = d.observe("s", "b").unwrap();
        assert_eq!(
            a.views, b.views,
            "the same mask at every viewpoint of the episode"
        );
        let dropped: Vec<usize> = (0..50).filter(|&c| a.views[c] == 0.0).collect();
        assert!(!dropped.is_empty() && dropped.len() < 50, "{dropped:?}");
        for v in 0..36 {
            for c in 0..50 {
                let x = a.views[v * 50 + c];
                let want = if dropped.contains(&c) {
                    0.0
                } else {
                    (1.0 + c as f32) / 0.6
                };
                assert!((x - want).abs() < 1e-5, "view {v} col {c}: {x} vs {want}");
            }
        }
        assert!(a
            .patches
            .feats
            .iter()
            .all(|&x| x == 0.0 || (x - 1.0 / 0.6).abs() < 1e-6));
        assert_eq!(
            &a.patches.feats[..20],
            &a.patches.feats[20..],
            "same mask per slot"
        );
        // Another episode draws another mask.
        let e = episode_dropout(&Ones, 0.4, &mut Rng::derive(0, 8, 3));
        assert_ne!(e.observe("s", "a").unwrap().views, a.views);
    }

    #[test]
    fn zero_rate_is_the_identity() {
        let d = episode_dropout(&Ones, 0.0, &mut Rng::derive(0, 1, 3));
        assert_eq!(
            d.observe("s", "a").unwrap(),
            Ones.observe("s", "a").unwrap()
        );
    }
}
