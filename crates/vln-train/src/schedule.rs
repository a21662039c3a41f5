//! The learning-rate schedule.

use serde::{Deserialize, Serialize};

/// How the learning rate moves over a run of `total` optimizer steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    Constant,
    /// Linear warm-up over the first `warmup` steps, then linear decay to 10 % of the peak at
    /// the last step (from-scratch transformers are unstable at full rate on the first steps,
    /// and a decaying rate settles the final weights).
    WarmupLinear {
        warmup: usize,
    },
}

impl LrSchedule {
    /// Factor on the peak rate at optimizer step `t` (0-based) of `total`.
    pub fn factor(&self, t: usize, total: usize) -> f64 {
        match *self {
            LrSchedule::Constant => 1.0,
            LrSchedule::WarmupLinear { warmup } => {
                let up = if warmup == 0 {
                    1.0
                } else {
                    ((t + 1) as f64 / warmup as f64).min(1.0)
                };
                let span = total.saturating_sub(warmup).max(1) as f64;
                let down = 1.0 - 0.9 * (t.saturating_sub(warmup) as f64 / span).min(1.0);
                up * down
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::LrSchedule;

    #[test]
    fn warmup_linear_rises_then_decays_to_a_tenth() {
        let s = LrSchedule::WarmupLinear { warmup: 10 };
        assert!((s.factor(0, 110) - 0.1).abs() < 1e-12);
        assert!((s.factor(9, 110) - 1.0).abs() < 1e-12);
        assert!((s.factor(60, 110) - 0.55).abs() < 1e-12);
        assert!((s.factor(110, 110) - 0.1).abs() < 1e-12);
        assert!((s.factor(500, 110) - 0.1).abs() < 1e-12);
        assert_eq!(LrSchedule::Constant.factor(7, 10), 1.0);
    }
}
