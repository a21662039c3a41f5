//! The goal auxiliary (`train --goal-weight W`): a linear head on every graph token after the
//! fusion encoder predicts whether stopping at that node would succeed (the [STOP] token: at
//! the current viewpoint), trained by binary cross-entropy beside the imitation loss.
//!
//! Why: the imitation loss supervises STOP once per episode (at the path's end, under teacher
//! forcing) and says nothing about the other nodes beyond "not the expert's". A dense signal
//! at every node and step that says where the goal region is (the success rule of the metrics,
//! `vln_metrics::success_at`) is what a progress monitor gives, and what the navigator's own
//! STOP score lacked on val seen (a critic fitted to it afterwards gained ~1 SPL). The head is
//! training-only: it lives in its own `VarMap`, is saved beside the checkpoint as
//! `goal-head.safetensors` (never in `model.safetensors`, so packages stay GridMM's keys) and
//! is not used at inference.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder, VarMap};

/// File of the head's weights in a run directory (beside `optimizer.safetensors`).
pub(crate) const FILE: &str = "goal-head.safetensors";

/// Name prefix of the head's variables (in the optimizer state too).
pub(crate) const PREFIX: &str = "goal_head";

/// The head and its variables.
pub struct GoalHead {
    pub(crate) varmap: VarMap,
    linear: Linear,
}

impl GoalHead {
    /// A head for `hidden`-wide tokens, zero-initialised: its first logits are 0 (p = 0.5), and
    /// it sends no gradient into the model until its own weights have moved, so the first
    /// steps of a fine-tune see the imitation loss alone.
    pub fn new(hidden: usize) -> candle_core::Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu).pp(PREFIX);
        let linear = candle_nn::linear(hidden, 1, vb)?;
        for v in varmap.all_vars() {
            v.set(&v.as_tensor().zeros_like()?)?;
        }
        Ok(GoalHead { varmap, linear })
    }

    /// Mean BCE of the head's logits on `gmap_embeds` `(1, 1 + nodes, hidden)` against
    /// `targets` (1 + nodes values in {0, 1}, [STOP] first).
    pub fn loss(&self, gmap_embeds: &Tensor, targets: &[f32]) -> candle_core::Result<Tensor> {
        let logits = self.linear.forward(gmap_embeds)?.squeeze(2)?.squeeze(0)?;
        let y = Tensor::from_slice(targets, targets.len(), logits.device())?;
        bce_with_logits(&logits, &y)
    }
}

/// `mean(softplus(x) − y·x)`, written as `max(x, 0) + ln(1 + e^{−|x|}) − y·x` so that no
/// exponential overflows.
pub(crate) fn bce_with_logits(x: &Tensor, y: &Tensor) -> candle_core::Result<Tensor> {
    let softplus = (x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    (softplus - (y * x)?)?.mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bce_matches_the_formula_and_stays_finite_for_large_logits() {
        let x = Tensor::new(&[0.0f32, 2.0, -3.0, 80.0, -80.0], &Device::Cpu).unwrap();
        let y = Tensor::new(&[1.0f32, 0.0, 1.0, 0.0, 0.0], &Device::Cpu).unwrap();
        let got = bce_with_logits(&x, &y).unwrap().to_scalar::<f32>().unwrap() as f64;
        let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
        let want = [
            -(sig(0.0)).ln(),
            -(1.0 - sig(2.0)).ln(),
            -(sig(-3.0)).ln(),
            80.0,
            0.0,
        ]
        .iter()
        .sum::<f64>()
            / 5.0;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }

    #[test]
    fn a_new_head_predicts_one_half_and_learns_a_separable_target() {
        let h = GoalHead::new(4).unwrap();
        let e = Tensor::new(
            &[[
                [1.0f32, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [1.0, 0.0, 0.0, 0.0],
            ]],
            &Device::Cpu,
        )
        .unwrap();
        let y = [1.0, 0.0, 1.0];
        let l0 = h.loss(&e, &y).unwrap().to_scalar::<f32>().unwrap();
        assert!((l0 - std::f32::consts::LN_2).abs() < 1e-6, "{l0}");
        use candle_nn::Optimizer;
        let mut opt = candle_nn::SGD::new(h.varmap.all_vars(), 0.5).unwrap();
        for _ in 0..200 {
            opt.backward_step(&h.loss(&e, &y).unwrap()).unwrap();
        }
        let l1 = h.loss(&e, &y).unwrap().to_scalar::<f32>().unwrap();
        assert!(l1 < 0.05, "{l1}");
    }
}
