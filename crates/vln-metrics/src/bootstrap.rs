//! Paired bootstrap over instructions: how sure is a difference between two variants?
//!
//! Both variants ran on the same episodes, so each resample draws instruction indices with
//! replacement once and evaluates both variants on that same draw; the 2.5 % and 97.5 %
//! quantiles of the difference give a 95 % interval. A seeded [`vln_rng::Rng`] (raw state =
//! seed, Lemire multiply-shift indices) makes the result reproducible and independent of
//! thread count.

use crate::EpisodeScore;
use serde::Serialize;
use vln_data::Task;
use vln_rng::Rng;

/// A statistic of a set of episodes, evaluated on a resample (`idx` into the rows).
pub type Statistic = fn(&[EpisodeScore], &[usize]) -> f64;

/// Means ×100 of an indicator, or plain means of a length, as the summary reports them.
pub fn stat_sr(r: &[EpisodeScore], idx: &[usize]) -> f64 {
    100.0 * mean(idx.iter().map(|&i| r[i].success))
}
pub fn stat_spl(r: &[EpisodeScore], idx: &[usize]) -> f64 {
    100.0 * mean(idx.iter().map(|&i| r[i].spl))
}
pub fn stat_tl(r: &[EpisodeScore], idx: &[usize]) -> f64 {
    mean(idx.iter().map(|&i| r[i].trajectory_length))
}
pub fn stat_ne(r: &[EpisodeScore], idx: &[usize]) -> f64 {
    mean(idx.iter().map(|&i| r[i].nav_error))
}
pub fn stat_rgspl(r: &[EpisodeScore], idx: &[usize]) -> f64 {
    100.0 * mean(idx.iter().map(|&i| r[i].rgspl.unwrap_or(0.0)))
}
/// Pooled share of backtracking moves, as in [`crate::Summary::backtrack_rate`].
pub fn stat_backtrack(r: &[EpisodeScore], idx: &[usize]) -> f64 {
    let (b, m) = idx.iter().fold((0usize, 0usize), |(b, m), &i| {
        (b + r[i].backtracks, m + r[i].steps)
    });
    if m == 0 {
        0.0
    } else {
        100.0 * b as f64 / m as f64
    }
}

/// The statistics `compare` bootstraps for `task`: SR, SPL, TL, NE, backtrack rate, and RGSPL
/// on REVERIE.
pub fn standard_stats(task: Task) -> Vec<(&'static str, Statistic)> {
    let mut s: Vec<(&str, Statistic)> = vec![
        ("SR", stat_sr),
        ("SPL", stat_spl),
        ("TL", stat_tl),
        ("NE", stat_ne),
        ("backtrack_rate", stat_backtrack),
    ];
    if task == Task::Reverie {
        s.push(("RGSPL", stat_rgspl));
    }
    s
}

fn mean(it: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = it.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        0.0
    } else {
        s / n as f64
    }
}

/// How a paired bootstrap resamples: what every report (`compare`, `sweep`, `score --against`,
/// `merge`) states beside its intervals and reads back from a summary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Resampling {
    pub resamples: usize,
    pub seed: u64,
}

impl Resampling {
    /// The project's default: 10,000 resamples, seed 0.
    pub const DEFAULT: Resampling = Resampling {
        resamples: 10_000,
        seed: 0,
    };

    /// The `bootstrap` object of a summary: these settings and the kind of interval.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "resamples": self.resamples,
            "seed": self.seed,
            "interval": "95% percentile, paired over instructions",
        })
    }

    /// The settings a summary's `bootstrap` object names ([`Self::DEFAULT`]'s where it names
    /// none, as in summaries written before they were recorded).
    pub fn from_json(v: &serde_json::Value) -> Resampling {
        Resampling {
            resamples: v["resamples"]
                .as_u64()
                .map_or(Self::DEFAULT.resamples, |n| n as usize),
            seed: v["seed"].as_u64().unwrap_or(Self::DEFAULT.seed),
        }
    }
}

impl Default for Resampling {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// The difference `variant − baseline` of one statistic with its 95 % interval.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct Delta {
    pub metric: String,
    pub delta: f64,
    pub ci_low: f64,
    pub ci_high: f64,
    /// The interval excludes 0.
    pub significant: bool,
}

/// Paired bootstrap of `stats` between `base` and `variant`, whose rows must be the same
/// episodes in the same order.
pub fn paired_bootstrap(
    base: &[EpisodeScore],
    variant: &[EpisodeScore],
    stats: &[(&str, Statistic)],
    resampling: Resampling,
) -> Result<Vec<Delta>, String> {
    let Resampling { resamples, seed } = resampling;
    if base.len() != variant.len() {
        return Err(format!(
            "paired bootstrap needs the same episodes: {} vs {} rows",
            base.len(),
            variant.len()
        ));
    }
    if let Some((a, b)) = base
        .iter()
        .zip(variant)
        .find(|(a, b)| a.instr_id != b.instr_id)
    {
        return Err(format!(
            "paired bootstrap rows differ: {} vs {}",
            a.instr_id, b.instr_id
        ));
    }
    let n = base.len();
    let all: Vec<usize> = (0..n).collect();
    let mut samples: Vec<Vec<f64>> = vec![Vec::with_capacity(resamples); stats.len()];
    let mut rng = Rng::from_state(seed);
    let mut idx = vec![0usize; n];
    for _ in 0..resamples {
        for slot in idx.iter_mut() {
            *slot = rng.below_mul_shift(n);
        }
        for (k, (_, f)) in stats.iter().enumerate() {
            samples[k].push(f(variant, &idx) - f(base, &idx));
        }
    }
    Ok(stats
        .iter()
        .zip(samples)
        .map(|((name, f), mut s)| {
            s.sort_by(f64::total_cmp);
            let q = |p: f64| {
                if s.is_empty() {
                    0.0
                } else {
                    s[((p * (s.len() - 1) as f64).round() as usize).min(s.len() - 1)]
                }
            };
            let (lo, hi) = (q(0.025), q(0.975));
            Delta {
                metric: name.to_string(),
                delta: f(variant, &all) - f(base, &all),
                ci_low: lo,
                ci_high: hi,
                significant: lo > 0.0 || hi < 0.0,
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(id: usize, success: f64, tl: f64) -> EpisodeScore {
        EpisodeScore {
            instr_id: format!("{id}_0"),
            scan: "s".into(),
            trajectory_length: tl,
            nav_error: 0.0,
            success,
            oracle_success: success,
            spl: success,
            ndtw: 0.0,
            sdtw: 0.0,
            cls: 0.0,
            rgs: None,
            rgspl: None,
            reference_length: 1.0,
            steps: 2,
            backtracks: 0,
        }
    }

    #[test]
    fn a_clear_improvement_is_significant_and_identical_runs_are_not() {
        let base: Vec<_> = (0..200)
            .map(|i| row(i, (i % 4 == 0) as u8 as f64, 10.0))
            .collect();
        let better: Vec<_> = (0..200)
            .map(|i| row(i, (i % 4 != 3) as u8 as f64, 9.0))
            .collect();
        let stats: [(&str, Statistic); 2] = [("SR", stat_sr), ("TL", stat_tl)];
        let d = paired_bootstrap(&base, &better, &stats, rs(2000, 1)).unwrap();
        assert!((d[0].delta - 50.0).abs() < 1e-9 && d[0].significant && d[0].ci_low > 0.0);
        assert!(
            (d[1].delta + 1.0).abs() < 1e-9,
            "TL differs by exactly −1 on every episode"
        );
        assert!(
            (d[1].ci_low + 1.0).abs() < 1e-9
                && (d[1].ci_high + 1.0).abs() < 1e-9
                && d[1].significant
        );
        let same = paired_bootstrap(&base, &base, &stats, rs(500, 1)).unwrap();
        assert!(same.iter().all(|x| x.delta == 0.0 && !x.significant));
        // Deterministic for a seed.
        assert_eq!(
            paired_bootstrap(&base, &better, &stats, rs(300, 9)).unwrap(),
            paired_bootstrap(&base, &better, &stats, rs(300, 9)).unwrap()
        );
    }

    #[test]
    fn mismatched_rows_are_refused() {
        let a = vec![row(1, 1.0, 1.0)];
        let b = vec![row(2, 1.0, 1.0)];
        assert!(paired_bootstrap(&a, &b, &[("SR", stat_sr)], rs(10, 0))
            .unwrap_err()
            .contains("1_0 vs 2_0"));
    }

    fn rs(resamples: usize, seed: u64) -> Resampling {
        Resampling { resamples, seed }
    }

    #[test]
    fn resampling_reads_back_what_it_writes() {
        let r = Resampling {
            resamples: 123,
            seed: 7,
        };
        assert_eq!(Resampling::from_json(&r.to_json()), r);
        // A summary without the object: the defaults.
        assert_eq!(
            Resampling::from_json(&serde_json::Value::Null),
            Resampling::DEFAULT
        );
    }
}
