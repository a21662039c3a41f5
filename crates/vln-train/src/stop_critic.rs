//! Training of the STOP critic ([`vln_nav::StopHead`]) on a frozen navigator's own decisions.
//!
//! Each sample is one decision of an argmax rollout on the train split: the critic's input
//! ([`vln_nav::stop_head::stop_features`]) and whether ending the episode at that viewpoint
//! would succeed ([`vln_metrics::success_at`]). Binary cross-entropy, AdamW, mini-batches in a
//! seeded order; whole episodes are held out (by a seeded draw) to pick the epoch with the
//! lowest held-out loss. The navigator itself is not touched.

use crate::adamw::AdamW;
use crate::{Result, TrainError};
use candle_core::{DType, Device, Tensor, Var, D};
use vln_nav::StopHead;
use vln_rng::Rng;

/// One decision of a rollout.
#[derive(Debug, Clone)]
pub struct StopSample {
    pub features: Vec<f32>,
    /// Ending the episode here succeeds.
    pub success: bool,
    /// The episode it belongs to (samples of one episode are held out together).
    pub episode: usize,
}

/// Hyper-parameters of [`train_stop_critic`].
#[derive(Debug, Clone)]
pub struct StopCriticOptions {
    pub hidden: usize,
    pub epochs: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub batch_size: usize,
    /// Share of episodes held out for choosing the epoch.
    pub holdout: f64,
    pub seed: u64,
    /// An input column whose held-out AUC is reported beside the critic's (e.g. the
    /// navigator's own STOP probability), to say what the critic adds.
    pub reference_feature: Option<usize>,
}

impl Default for StopCriticOptions {
    fn default() -> Self {
        StopCriticOptions {
            hidden: 64,
            epochs: 20,
            lr: 1e-3,
            weight_decay: 0.01,
            batch_size: 256,
            holdout: 0.1,
            seed: 0,
            reference_feature: None,
        }
    }
}

/// One epoch's figures.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StopCriticEpoch {
    pub epoch: usize,
    pub train_loss: f64,
    pub holdout_loss: f64,
    /// Held-out accuracy at probability 0.5.
    pub holdout_accuracy: f64,
}

/// The critic of the epoch with the lowest held-out loss, and every epoch's figures.
pub struct StopCriticFit {
    pub head: StopHead,
    pub best_epoch: usize,
    pub epochs: Vec<StopCriticEpoch>,
    pub train_samples: usize,
    pub holdout_samples: usize,
    pub positive_share: f64,
    /// Held-out ROC AUC of the chosen critic, and of [`StopCriticOptions::reference_feature`].
    pub holdout_auc: f64,
    pub reference_auc: Option<f64>,
}

/// ROC AUC of `scores` for `labels` (the probability that a random positive outscores a random
/// negative, ties counted half); NaN without both classes.
pub fn auc(scores: &[f32], labels: &[bool]) -> f64 {
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    let (mut rank_sum, mut i) = (0.0f64, 0);
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && scores[idx[j + 1]] == scores[idx[i]] {
            j += 1;
        }
        let mid = (i + j) as f64 / 2.0 + 1.0;
        rank_sum += idx[i..=j].iter().filter(|&&k| labels[k]).count() as f64 * mid;
        i = j + 1;
    }
    let pos = labels.iter().filter(|&&l| l).count() as f64;
    let neg = labels.len() as f64 - pos;
    (rank_sum - pos * (pos + 1.0) / 2.0) / (pos * neg)
}

fn other(msg: String) -> TrainError {
    TrainError::Other(msg)
}

/// Fits the critic to `samples` (all with one feature length).
pub fn train_stop_critic(
    samples: &[StopSample],
    opts: &StopCriticOptions,
) -> Result<StopCriticFit> {
    let d = samples
        .first()
        .map(|s| s.features.len())
        .ok_or_else(|| other("no decisions to train the STOP critic on".into()))?;
    if let Some(bad) = samples.iter().find(|s| s.features.len() != d) {
        return Err(other(format!(
            "episode {}: {} critic inputs, others have {d}",
            bad.episode,
            bad.features.len()
        )));
    }
    if opts.hidden == 0 || opts.batch_size == 0 || opts.epochs == 0 {
        return Err(other(
            "hidden, batch size and epochs must be at least 1".into(),
        ));
    }
    let held = |ep: usize| Rng::derive(opts.seed, 0x5709, ep as u64).uniform() < opts.holdout;
    let (hold, train): (Vec<&StopSample>, Vec<&StopSample>) =
        samples.iter().partition(|s| held(s.episode));
    if train.is_empty() || hold.is_empty() {
        return Err(other(format!(
            "{} train and {} held-out decisions: both sides need some",
            train.len(),
            hold.len()
        )));
    }

    // Standardisation from the train side (population std, floored so constant columns pass).
    let n = train.len() as f64;
    let mut mean = vec![0f64; d];
    for s in &train {
        for (m, &v) in mean.iter_mut().zip(&s.features) {
            *m += v as f64 / n;
        }
    }
    let mut var = vec![0f64; d];
    for s in &train {
        for ((q, &v), m) in var.iter_mut().zip(&s.features).zip(&mean) {
            *q += (v as f64 - m).powi(2) / n;
        }
    }
    let norm = StopHead {
        mean: mean.iter().map(|&m| m as f32).collect(),
        std: var.iter().map(|&v| (v.sqrt() as f32).max(1e-4)).collect(),
        w1: Vec::new(),
        b1: Vec::new(),
        w2: Vec::new(),
        b2: 0.0,
    };
    let dev = Device::Cpu;
    let to_xy = |set: &[&StopSample]| -> Result<(Tensor, Tensor)> {
        let x: Vec<f32> = set
            .iter()
            .flat_map(|s| norm.standardise(&s.features))
            .collect();
        let y: Vec<f32> = set.iter().map(|s| s.success as u8 as f32).collect();
        Ok((
            Tensor::from_vec(x, (set.len(), d), &dev)?,
            Tensor::from_vec(y, set.len(), &dev)?,
        ))
    };
    let (x_train, y_train) = to_xy(&train)?;
    let (x_hold, y_hold) = to_xy(&hold)?;

    let h = opts.hidden;
    let mut rng = Rng::derive(opts.seed, 0x5710, 0);
    let mut uniform = |len: usize, bound: f32| -> Vec<f32> {
        (0..len)
            .map(|_| (rng.uniform_f32() * 2.0 - 1.0) * bound)
            .collect()
    };
    let w1 = Var::from_tensor(&Tensor::from_vec(
        uniform(h * d, 1.0 / (d as f32).sqrt()),
        (h, d),
        &dev,
    )?)?;
    let b1 = Var::from_tensor(&Tensor::zeros(h, DType::F32, &dev)?)?;
    let w2 = Var::from_tensor(&Tensor::from_vec(
        uniform(h, 1.0 / (h as f32).sqrt()),
        (1, h),
        &dev,
    )?)?;
    let b2 = Var::from_tensor(&Tensor::zeros(1, DType::F32, &dev)?)?;
    let params = [
        ("fc1.bias", &b1),
        ("fc1.weight", &w1),
        ("fc2.bias", &b2),
        ("fc2.weight", &w2),
    ];
    let mut opt = AdamW::new(
        params
            .iter()
            .map(|(n, v)| (n.to_string(), (*v).clone()))
            .collect(),
        opts.lr,
        opts.weight_decay,
    )?;

    let logits = |x: &Tensor| -> candle_core::Result<Tensor> {
        x.matmul(&w1.as_tensor().t()?)?
            .broadcast_add(b1.as_tensor())?
            .relu()?
            .matmul(&w2.as_tensor().t()?)?
            .squeeze(D::Minus1)?
            .broadcast_add(b2.as_tensor())
    };
    // Mean BCE with logits: softplus(z) − y·z, softplus written stably.
    let bce = |z: &Tensor, y: &Tensor| -> candle_core::Result<Tensor> {
        let sp = (z.relu()? + ((z.abs()?.neg()?.exp()? + 1.0)?.log()?))?;
        (sp - (y * z)?)?.mean_all()
    };
    let snapshot = || -> Result<StopHead> {
        let flat = |v: &Var| v.as_tensor().flatten_all()?.to_vec1::<f32>();
        Ok(StopHead {
            w1: flat(&w1)?,
            b1: flat(&b1)?,
            w2: flat(&w2)?,
            b2: flat(&b2)?[0],
            ..norm.clone()
        })
    };

    let mut order: Vec<u32> = (0..train.len() as u32).collect();
    let mut epochs = Vec::new();
    let mut best: Option<(f64, usize, StopHead)> = None;
    for epoch in 1..=opts.epochs {
        Rng::derive(opts.seed, 0x5711, epoch as u64).shuffle(&mut order);
        let mut sum = 0.0;
        let mut batches = 0usize;
        for chunk in order.chunks(opts.batch_size) {
            let idx = Tensor::from_slice(chunk, chunk.len(), &dev)?;
            let (x, y) = (
                x_train.index_select(&idx, 0)?,
                y_train.index_select(&idx, 0)?,
            );
            let loss = bce(&logits(&x)?, &y)?;
            let grads = loss.backward()?;
            let g: Vec<Option<Tensor>> = opt.vars().map(|(_, v)| grads.get(v).cloned()).collect();
            opt.step(&g)?;
            sum += loss.to_scalar::<f32>()? as f64;
            batches += 1;
        }
        let z = logits(&x_hold)?;
        let holdout_loss = bce(&z, &y_hold)?.to_scalar::<f32>()? as f64;
        let correct = z
            .ge(0.0)?
            .to_dtype(DType::F32)?
            .eq(&y_hold)?
            .to_dtype(DType::F32)?
            .mean_all()?
            .to_scalar::<f32>()? as f64;
        epochs.push(StopCriticEpoch {
            epoch,
            train_loss: sum / batches as f64,
            holdout_loss,
            holdout_accuracy: correct,
        });
        if best.as_ref().is_none_or(|b| holdout_loss < b.0) {
            best = Some((holdout_loss, epoch, snapshot()?));
        }
    }
    let (_, best_epoch, head) = best.expect("at least one epoch");
    let labels: Vec<bool> = hold.iter().map(|s| s.success).collect();
    let probs: Vec<f32> = hold.iter().map(|s| head.prob(&s.features)).collect();
    let reference_auc = match opts.reference_feature {
        Some(k) if k < d => Some(auc(
            &hold.iter().map(|s| s.features[k]).collect::<Vec<_>>(),
            &labels,
        )),
        Some(k) => return Err(other(format!("reference feature {k} of {d} inputs"))),
        None => None,
    };
    Ok(StopCriticFit {
        holdout_auc: auc(&probs, &labels),
        reference_auc,
        head,
        best_epoch,
        epochs,
        train_samples: train.len(),
        holdout_samples: hold.len(),
        positive_share: samples.iter().filter(|s| s.success).count() as f64 / samples.len() as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A label that is a known function of the input: the fit must find it, and the saved
    /// critic's own arithmetic must give the training side's probabilities.
    #[test]
    fn learns_a_separable_rule_on_held_out_episodes() {
        let mut rng = Rng::derive(3, 1, 1);
        let samples: Vec<StopSample> = (0..3000)
            .map(|i| {
                let features: Vec<f32> = (0..5).map(|_| rng.uniform_f32() * 4.0 - 1.0).collect();
                StopSample {
                    success: features[0] + 0.5 * features[3] > 1.0,
                    features,
                    episode: i / 3,
                }
            })
            .collect();
        let fit = train_stop_critic(
            &samples,
            &StopCriticOptions {
                epochs: 30,
                lr: 3e-3,
                ..StopCriticOptions::default()
            },
        )
        .unwrap();
        let last = &fit.epochs[fit.best_epoch - 1];
        assert!(last.holdout_accuracy > 0.95, "{:?}", fit.epochs);
        assert!(fit.epochs[0].holdout_loss > last.holdout_loss);
        assert!(fit.holdout_samples > 150 && fit.train_samples > 2400);
        let right = samples
            .iter()
            .filter(|s| (fit.head.prob(&s.features) >= 0.5) == s.success)
            .count();
        assert!(right as f64 > 0.95 * samples.len() as f64, "{right}");
    }

    #[test]
    fn auc_counts_ordered_pairs_and_ties_half() {
        assert_eq!(auc(&[0.1, 0.9], &[false, true]), 1.0);
        assert_eq!(auc(&[0.9, 0.1], &[false, true]), 0.0);
        // Pairs (pos, neg): (0.5 vs 0.2) win, (0.5 vs 0.5) tie, (0.8 vs both) win → 3.5 / 4.
        assert_eq!(
            auc(&[0.2, 0.5, 0.5, 0.8], &[false, false, true, true]),
            0.875
        );
        assert!(auc(&[0.3], &[true]).is_nan());
    }

    #[test]
    fn refuses_mixed_lengths_and_nothing_to_learn() {
        let s = |episode, n| StopSample {
            features: vec![0.0; n],
            success: false,
            episode,
        };
        let e = train_stop_critic(&[s(0, 3), s(1, 4)], &StopCriticOptions::default());
        assert!(e.is_err_and(|e| e.to_string().contains("episode 1")));
        assert!(train_stop_critic(&[], &StopCriticOptions::default()).is_err());
    }
}
