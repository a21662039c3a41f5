//! DART read-side memory decay: the per-patch weight `w` that the grid readout adds as
//! `log(max(w, 1e-6))` to the relevance logits inside each cell's softmax.
//!
//! The model never computes `w` itself (the navigator passes it in, so a backbone-agnostic
//! DART crate can own the policy); this module holds upstream's formula so the parity check can
//! verify it, and so callers without a DART crate have a reference implementation.

use crate::GridMMConfig;

/// Parameters of `GlocalTextPathNavCMT._compute_grid_memory_weights` (DART fork).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MemoryDecayParams {
    /// λ in `exp(−λ·age)` (`dynamic_memory_decay_lambda`, 0.12).
    pub decay_lambda: f32,
    /// α in `max(1 − α·c/(c+1), 0.1)` (`dynamic_memory_repeat_weight`, 0.15).
    pub repeat_weight: f32,
    pub min_weight: f32,
    pub max_weight: f32,
}

impl Default for MemoryDecayParams {
    fn default() -> Self {
        Self { decay_lambda: 0.12, repeat_weight: 0.15, min_weight: 0.35, max_weight: 1.0 }
    }
}

impl MemoryDecayParams {
    pub fn from_config(cfg: &GridMMConfig) -> Self {
        Self {
            decay_lambda: cfg.dynamic_memory_decay_lambda as f32,
            repeat_weight: cfg.dynamic_memory_repeat_weight as f32,
            min_weight: cfg.dynamic_memory_min_mem_weight as f32,
            max_weight: cfg.dynamic_memory_max_mem_weight as f32,
        }
    }
}

/// Upstream's per-slot decay weight, in f32 like PyTorch:
/// `clamp(exp(−λ·age) · max(1 − α·c/(c+1), 0.1) · (0.5 + 0.5·clamp(n,0,1)), wmin, wmax)` with
/// `c = max(visit_count, 1)`. All three slices have one entry per memory slot (patch).
///
/// This is the single place to swap in the DART crate's implementation.
pub fn dart_memory_weights(
    age: &[f32],
    visit_count: &[f32],
    novelty_ema: &[f32],
    p: &MemoryDecayParams,
) -> crate::Result<Vec<f32>> {
    if age.len() != visit_count.len() || age.len() != novelty_ema.len() {
        return Err(crate::GridMMError::Input(format!(
            "memory metadata lengths differ: age {}, visit_count {}, novelty_ema {}",
            age.len(),
            visit_count.len(),
            novelty_ema.len()
        )));
    }
    Ok(age
        .iter()
        .zip(visit_count)
        .zip(novelty_ema)
        .map(|((&a, &c), &n)| {
            let c = c.max(1.0);
            let n = n.clamp(0.0, 1.0);
            let recency = (-p.decay_lambda * a).exp();
            let repeat = (1.0 - p.repeat_weight * (c / (c + 1.0))).max(0.1);
            let novelty = 0.5 + 0.5 * n;
            (recency * repeat * novelty).clamp(p.min_weight, p.max_weight)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The `decay_only` table of the design spec (c = 1, n = 1): w = clamp(0.925·e^(−0.12a)).
    #[test]
    fn decay_only_table() {
        let ages: Vec<f32> = (0..11).map(|a| a as f32).collect();
        let ones = vec![1.0f32; ages.len()];
        let w = dart_memory_weights(&ages, &ones, &ones, &MemoryDecayParams::default()).unwrap();
        let want = [0.925, 0.820, 0.728, 0.645, 0.572, 0.508, 0.450, 0.399, 0.354, 0.35, 0.35];
        for (a, (g, e)) in w.iter().zip(want).enumerate() {
            assert!((g - e).abs() < 1.5e-3, "age {a}: got {g}, want {e}");
        }
    }

    #[test]
    fn repeat_floor_and_novelty_clamp() {
        let p = MemoryDecayParams { repeat_weight: 3.0, min_weight: 0.0, ..Default::default() };
        // repeat factor would be 1 − 3·0.5 < 0.1 → floored at 0.1; novelty 7 clamps to 1.
        let w = dart_memory_weights(&[0.0], &[0.0], &[7.0], &p).unwrap();
        assert!((w[0] - 0.1).abs() < 1e-6, "{w:?}");
        assert!(dart_memory_weights(&[0.0], &[], &[1.0], &p).is_err());
    }
}
