//! Unit tests; the worked examples come from the spec (sections 1.3-1.5, 6).

use crate::*;

fn close(a: f32, b: f32, tol: f32) -> bool {
    (a - b).abs() <= tol
}

// ---------------------------------------------------------------- config ---

#[test]
fn default_config_is_paper_values_with_switches_off() {
    let c = DartConfig::default();
    assert_eq!(c.decay_lambda, 0.12);
    assert_eq!(c.repeat_weight, 0.15);
    assert_eq!((c.min_mem_weight, c.max_mem_weight), (0.35, 1.0));
    assert_eq!((c.backtrack_penalty, c.revisit_penalty), (0.22, 0.06));
    assert_eq!((c.revisit_thresh, c.min_step), (2, 1));
    assert_eq!(
        (c.base_gate, c.novelty_weight, c.age_weight),
        (0.15, 0.35, 0.20)
    );
    assert_eq!(
        (c.gate_repeat_weight, c.min_gate, c.max_gate),
        (0.15, 0.05, 0.85)
    );
    assert_eq!(
        (c.gate_age_horizon, c.match_radius, c.novelty_ema_rho),
        (20, 0.75, 0.5)
    );
    assert!(!c.write_update && !c.read_decay && !c.anti_loop);
    assert_eq!(c.variant(), Some(Variant::Baseline));
    c.validate().unwrap();
}

#[test]
fn variant_names_round_trip_and_switches() {
    for v in Variant::ALL {
        assert_eq!(v.to_string().parse::<Variant>().unwrap(), v);
        assert_eq!(DartConfig::for_variant(v).variant(), Some(v));
    }
    let sw = |v: Variant| {
        let s = v.switches();
        (s.write_update, s.read_decay, s.anti_loop)
    };
    assert_eq!(sw(Variant::Baseline), (false, false, false));
    assert_eq!(sw(Variant::UpdateOnly), (true, false, false));
    assert_eq!(sw(Variant::DecayOnly), (false, true, false));
    assert_eq!(sw(Variant::FullMode), (true, true, false));
    assert_eq!(sw(Variant::DecayAntiLoop), (false, true, true));
    assert_eq!(sw(Variant::AntiLoop), (false, false, true));
    assert_eq!(sw(Variant::DecayPrune), (false, true, false));
    assert!(Variant::DecayPrune.switches().read_prune);
    assert!(Variant::ALL
        .iter()
        .all(|&v| v.switches().read_prune == (v == Variant::DecayPrune)));
    assert_eq!(
        Variant::all_default(),
        vec![
            Variant::Baseline,
            Variant::UpdateOnly,
            Variant::DecayOnly,
            Variant::FullMode,
            Variant::DecayAntiLoop
        ]
    );
    let names: Vec<String> = Variant::all_default()
        .iter()
        .map(|v| v.to_string())
        .collect();
    assert_eq!(
        names,
        [
            "baseline",
            "update-only",
            "decay-only",
            "full-mode",
            "decay+anti-loop"
        ]
    );
}

#[test]
fn variant_aliases_and_error_message() {
    assert_eq!("off".parse::<Variant>().unwrap(), Variant::Baseline);
    assert_eq!(
        "update_only".parse::<Variant>().unwrap(),
        Variant::UpdateOnly
    );
    assert_eq!("decay_only".parse::<Variant>().unwrap(), Variant::DecayOnly);
    assert_eq!("full".parse::<Variant>().unwrap(), Variant::FullMode);
    let err = "decay-anti-loop"
        .parse::<Variant>()
        .unwrap_err()
        .to_string();
    for name in [
        "baseline",
        "update-only",
        "decay-only",
        "full-mode",
        "decay+anti-loop",
        "anti-loop",
        "decay-prune",
    ] {
        assert!(err.contains(name), "{err}");
    }
    assert!(err.contains("decay-anti-loop"));
    // Unnamed combination.
    let mut c = DartConfig::for_variant(Variant::FullMode);
    c.anti_loop = true;
    assert_eq!(c.variant(), None);
}

#[test]
fn serde_round_trip_and_partial_config() {
    let c = DartConfig::for_variant(Variant::DecayAntiLoop);
    let s = serde_json::to_string(&c).unwrap();
    assert_eq!(serde_json::from_str::<DartConfig>(&s).unwrap(), c);
    let partial: DartConfig =
        serde_json::from_str(r#"{"revisit_penalty": 0.0, "read_decay": true}"#).unwrap();
    assert_eq!(partial.revisit_penalty, 0.0);
    assert!(partial.read_decay);
    assert_eq!(partial.backtrack_penalty, 0.22);
    assert_eq!(
        serde_json::to_string(&Variant::DecayAntiLoop).unwrap(),
        "\"decay+anti-loop\""
    );
    assert_eq!(
        serde_json::from_str::<Variant>("\"full\"").unwrap(),
        Variant::FullMode
    );
}

#[test]
fn validate_rejects_nonsense() {
    let c = DartConfig {
        min_gate: 0.9,
        ..Default::default()
    };
    assert!(c.validate().is_err());
    let c = DartConfig {
        decay_lambda: f64::NAN,
        ..Default::default()
    };
    assert!(c.validate().is_err());
    let mut c = DartConfig::default();
    c.set_repeat_weight(0.3);
    assert_eq!((c.repeat_weight, c.gate_repeat_weight), (0.3, 0.3));
}

// ------------------------------------------------------------ write gate ---

#[test]
fn update_gate_spec_examples() {
    let c = DartConfig::default();
    // (novelty, age, visits) -> g, spec section 6. Arithmetic:
    // 0.15 + 0      + 0.2·0.05 − 0.15·1/2 = 0.085
    // 0.15 + 0.175  + 0.2·0.15 − 0.15·2/3 = 0.255
    // 0.15 + 0.35   + 0.2·1    − 0.15·1/2 = 0.625
    // 0.15 + 0.0175 + 0.2·0.05 − 0.15·5/6 = 0.0525
    assert!(close(update_gate(0.0, 1, 1, &c), 0.085, 1e-6));
    assert!(close(update_gate(0.5, 3, 2, &c), 0.255, 1e-6));
    assert!(close(update_gate(1.0, 20, 1, &c), 0.625, 1e-6));
    assert!(close(update_gate(0.05, 1, 5, &c), 0.0525, 1e-6));
}

#[test]
fn update_gate_clamps_and_saturates() {
    let c = DartConfig::default();
    // Below gmin.
    assert!(close(update_gate(0.0, 0, 100, &c), 0.05, 1e-7));
    // Age saturates at T_max.
    assert_eq!(update_gate(0.3, 20, 2, &c), update_gate(0.3, 500, 2, &c));
    // Above gmax with a larger base gate.
    let mut hi = c.clone();
    hi.base_gate = 0.6;
    assert!(close(update_gate(1.0, 20, 0, &hi), 0.85, 1e-7));
    // Degenerate horizon / NaN input do not panic.
    let mut z = c.clone();
    z.gate_age_horizon = 0;
    assert!(update_gate(0.0, 3, 1, &z).is_finite());
    let mut swapped = c.clone();
    swapped.min_gate = 0.9;
    let _ = update_gate(f32::NAN, 1, 1, &swapped);
}

#[test]
fn novelty_edge_cases() {
    assert_eq!(feature_novelty(&[1.0, 0.0], &[2.0, 0.0]), 0.0);
    assert!(close(feature_novelty(&[1.0, 0.0], &[0.0, 3.0]), 1.0, 1e-7));
    // Opposite directions: 1 − (−1) = 2, clipped to 1.
    assert_eq!(feature_novelty(&[1.0, 0.0], &[-1.0, 0.0]), 1.0);
    assert_eq!(feature_novelty(&[0.0, 0.0], &[1.0, 0.0]), 1.0);
}

// ------------------------------------------------------------ read decay ---

#[test]
fn decay_only_table() {
    let c = DartConfig::default();
    let table = [
        0.925, 0.820, 0.728, 0.645, 0.572, 0.508, 0.450, 0.399, 0.354, 0.35,
    ];
    for (age, &w) in table.iter().enumerate() {
        let got = memory_weight(age as u32, 1, 1.0, &c);
        assert!(close(got, w, 1e-3), "age {age}: {got} vs {w}");
    }
    assert_eq!(memory_weight(40, 1, 1.0, &c), 0.35);
}

#[test]
fn memory_weight_factors() {
    let c = DartConfig::default();
    // c = 0 is treated as 1.
    assert_eq!(memory_weight(0, 0, 1.0, &c), memory_weight(0, 1, 1.0, &c));
    // c = 3, n = 0.5: (1 − 0.15·0.75)·0.75 = 0.665625.
    assert!(close(memory_weight(0, 3, 0.5, &c), 0.665625, 1e-6));
    // Novelty is clamped to [0, 1].
    assert_eq!(memory_weight(0, 1, 7.0, &c), memory_weight(0, 1, 1.0, &c));
    // Repeat factor floor 0.1: α = 10 → 0.1·1 = 0.1, clamped up to wmin.
    let mut a = c.clone();
    a.repeat_weight = 10.0;
    a.min_mem_weight = 0.0;
    assert!(close(memory_weight(0, 1, 1.0, &a), 0.1, 1e-7));
}

#[test]
fn log_prior_is_shift_invariant_in_a_cell() {
    assert_eq!(log_prior(1.0), 0.0);
    assert!(close(log_prior(0.0), (1e-6f32).ln(), 1e-6));
    assert!(log_prior(f32::NAN).is_finite());
    let softmax = |v: &[f32]| {
        let m = v.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = v.iter().map(|x| (x - m).exp()).collect();
        let s: f32 = e.iter().sum();
        e.into_iter().map(|x| x / s).collect::<Vec<f32>>()
    };
    let rel = [0.3f32, -1.2, 2.0];
    let uniform: Vec<f32> = rel.iter().map(|r| r + log_prior(0.5)).collect();
    for (a, b) in softmax(&rel).iter().zip(softmax(&uniform)) {
        assert!(close(*a, b, 1e-6));
    }
    let skewed: Vec<f32> = rel
        .iter()
        .zip([1.0, 0.35, 0.35])
        .map(|(r, w)| r + log_prior(w))
        .collect();
    assert!(softmax(&skewed)[0] > softmax(&rel)[0]);
}

// ---------------------------------------------------------------- memory ---

fn obs(feats: &[[f32; 2]]) -> Vec<f32> {
    feats.iter().flatten().copied().collect()
}

#[test]
fn append_mode_keeps_everything_and_ages() {
    let cfg = DartConfig::for_variant(Variant::DecayOnly);
    let mut m = SlotMemory::new(2, &cfg).unwrap();
    assert_eq!(m.step(), 0);
    let s = m
        .observe(
            &obs(&[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]),
            &[[0.0, 0.0]; 3],
            &[true, false, true],
        )
        .unwrap();
    assert_eq!(
        s,
        ObserveStats {
            step: 1,
            appended: 3,
            merged: 0,
            dropped: 0
        }
    );
    assert_eq!(m.valid(), &[true, false, true]);
    assert_eq!(m.last_update_steps(), &[1, 1, 1]);
    assert_eq!(m.visit_counts(), &[1, 1, 1]);
    assert_eq!(m.novelty_ema(), &[1.0, 1.0, 1.0]);
    assert_eq!(m.ages(), vec![0, 0, 0]);
    let d = m.take_delta();
    assert_eq!((d.new, d.changed.len()), (0..3, 0));

    // Revisiting the same place appends again (no matching in append mode).
    m.observe(
        &obs(&[[1.0, 0.0], [0.0, 1.0]]),
        &[[0.0, 0.0]; 2],
        &[true, true],
    )
    .unwrap();
    assert_eq!(m.len(), 5);
    assert_eq!(m.ages(), vec![1, 1, 1, 0, 0]);
    assert_eq!(m.feature(3), Some(&[1.0, 0.0][..]));
    let w = m.decay_weights();
    assert!(close(w[0], 0.820, 1e-3) && close(w[4], 0.925, 1e-3));
    let lp = m.read_log_priors().unwrap();
    assert!(close(lp[0], w[0].ln(), 1e-6));
    assert_eq!(
        m.take_delta(),
        MemoryDelta {
            new: 3..5,
            changed: vec![]
        }
    );
    assert!(m.take_delta().is_empty());

    // Baseline: same memory, no log-priors.
    let base = SlotMemory::new(2, &DartConfig::default()).unwrap();
    assert!(base.read_log_priors().is_none());

    m.reset();
    assert_eq!((m.len(), m.step()), (0, 0));
    m.observe(&obs(&[[1.0, 0.0]]), &[[0.0, 0.0]], &[true])
        .unwrap();
    assert_eq!(m.step(), 1);
    assert_eq!(m.take_delta().new, 0..1);
}

#[test]
fn dimension_mismatch_is_an_error() {
    let mut m = SlotMemory::new(2, &DartConfig::default()).unwrap();
    assert!(matches!(
        m.observe(&[1.0, 2.0, 3.0], &[[0.0, 0.0]; 2], &[true; 2]),
        Err(DartError::DimensionMismatch {
            expected: 4,
            got: 3,
            ..
        })
    ));
    assert!(m
        .observe(&[1.0, 2.0], &[[0.0, 0.0]], &[true, true])
        .is_err());
    // A rejected observation does not advance the step.
    assert_eq!(m.step(), 0);
    assert!(SlotMemory::new(0, &DartConfig::default()).is_err());
}

#[test]
fn gated_first_observation_inserts_valid_only_or_all() {
    let cfg = DartConfig::for_variant(Variant::UpdateOnly);
    let mut m = SlotMemory::new(2, &cfg).unwrap();
    let s = m
        .observe(
            &obs(&[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]),
            &[[0.0, 0.0]; 3],
            &[true, false, true],
        )
        .unwrap();
    assert_eq!((s.appended, s.merged, s.dropped), (2, 0, 1));
    // No matching on the first write, even though all share one position.
    assert_eq!(m.len(), 2);
    assert_eq!(m.valid(), &[true, true]);
    assert_eq!(m.feature(1), Some(&[1.0, 1.0][..]));

    let mut m = SlotMemory::new(2, &cfg).unwrap();
    let s = m
        .observe(
            &obs(&[[1.0, 0.0], [0.0, 1.0]]),
            &[[0.0, 0.0]; 2],
            &[false, false],
        )
        .unwrap();
    assert_eq!((s.appended, s.dropped), (2, 0));
    assert_eq!(m.valid(), &[true, true]);
}

#[test]
fn gated_merge_matches_hand_computation() {
    let cfg = DartConfig::for_variant(Variant::FullMode);
    let mut m = SlotMemory::new(2, &cfg).unwrap();
    // Step 1: two slots far apart, raw magnitude kept.
    m.observe(
        &obs(&[[3.0, 0.0], [0.0, 2.0]]),
        &[[0.0, 0.0], [5.0, 0.0]],
        &[true, true],
    )
    .unwrap();
    m.take_delta();
    // Step 2: an orthogonal patch 0.5 m from slot 0; an invalid patch; a far one.
    let s = m
        .observe(
            &obs(&[[0.0, 1.0], [9.0, 9.0], [1.0, 0.0]]),
            &[[0.5, 0.0], [0.1, 0.0], [20.0, 0.0]],
            &[true, false, true],
        )
        .unwrap();
    assert_eq!((s.appended, s.merged, s.dropped), (1, 1, 1));
    // novelty 1, age 1, c 1 → g = 0.15 + 0.35 + 0.01 − 0.075 = 0.435.
    let g = 0.435f32;
    let blend = [(1.0 - g) * 3.0, g];
    let n = (blend[0] * blend[0] + blend[1] * blend[1]).sqrt();
    let f = m.feature(0).unwrap();
    assert!(close(f[0], blend[0] / n, 1e-6) && close(f[1], blend[1] / n, 1e-6));
    assert!(close(m.positions()[0][0], g * 0.5, 1e-6));
    assert_eq!(m.last_update_steps()[0], 2);
    assert_eq!(m.visit_counts()[0], 2);
    assert!(close(m.novelty_ema()[0], 1.0, 1e-7)); // 0.5·1 + 0.5·1
                                                   // The untouched slot keeps raw magnitude and ages.
    assert_eq!(m.feature(1), Some(&[0.0, 2.0][..]));
    assert_eq!(m.ages(), vec![0, 1, 0]);
    assert_eq!(
        m.take_delta(),
        MemoryDelta {
            new: 2..3,
            changed: vec![0]
        }
    );

    // Step 3: an identical-direction patch: novelty 0, age 1, c 2.
    let f0 = m.feature(0).unwrap().to_vec();
    m.observe(&f0, &[m.positions()[0]], &[true]).unwrap();
    assert!(close(m.novelty_ema()[0], 0.5, 1e-6));
    assert_eq!(m.visit_counts()[0], 3);
    // Weight reflects c = 3, n = 0.5, age 0.
    assert!(close(m.decay_weights()[0], 0.665625, 1e-6));
}

#[test]
fn prune_marks_exactly_the_slots_at_the_weight_floor() {
    // Append-only, novelty 1, c = 1: w = 0.925·exp(−0.12·age), at the 0.35 floor from age 9
    // (0.925·e^−0.96 = 0.354 at age 8, 0.314 at age 9).
    let cfg = DartConfig::for_variant(Variant::DecayPrune);
    let mut m = SlotMemory::new(1, &cfg).unwrap();
    m.observe(&[1.0], &[[0.0, 0.0]], &[true]).unwrap();
    for k in 1..=8 {
        m.observe(&[1.0], &[[k as f32, 0.0]], &[true]).unwrap();
    }
    // Step 9: slot 0 is 8 steps old.
    assert_eq!(m.ages()[0], 8);
    assert_eq!(m.read_pruned().unwrap(), vec![false; 9]);
    m.observe(&[1.0], &[[9.0, 0.0]], &[true]).unwrap();
    let pruned = m.read_pruned().unwrap();
    assert!(pruned[0], "age 9 reaches the floor");
    assert!(pruned[1..].iter().all(|&p| !p));
    assert!(close(m.decay_weights()[0], 0.35, 1e-6));
    // The log-priors are those of decay-only: pruning only removes slots.
    let decay = DartConfig::for_variant(Variant::DecayOnly);
    let mut d = SlotMemory::new(1, &decay).unwrap();
    for k in 0..=9 {
        d.observe(&[1.0], &[[k as f32, 0.0]], &[true]).unwrap();
    }
    assert_eq!(d.read_pruned(), None);
    assert_eq!(d.read_log_priors(), m.read_log_priors());
    // One pass gives both, as the separate reads do.
    let r = m.readout();
    assert_eq!(r.pruned, m.read_pruned());
    assert_eq!(r.log_priors, m.read_log_priors());
    assert_eq!(d.readout().pruned, None);
    let base = SlotMemory::new(1, &DartConfig::for_variant(Variant::Baseline)).unwrap();
    assert_eq!(base.readout(), Readout::default());
    // A higher floor prunes earlier; the knob is the same `min_mem_weight`.
    let mut high = cfg.clone();
    high.min_mem_weight = 0.9;
    let mut h = SlotMemory::new(1, &high).unwrap();
    h.observe(&[1.0], &[[0.0, 0.0]], &[true]).unwrap();
    h.observe(&[1.0], &[[1.0, 0.0]], &[true]).unwrap();
    // Age 1: 0.925·e^−0.12 = 0.82 < 0.9; age 0: 0.925.
    assert_eq!(h.read_pruned().unwrap(), vec![true, false]);
}

#[test]
fn gated_matches_slots_created_in_same_step_and_nearest_wins() {
    let cfg = DartConfig::for_variant(Variant::UpdateOnly);
    let mut m = SlotMemory::new(1, &cfg).unwrap();
    m.observe(&[1.0], &[[100.0, 100.0]], &[true]).unwrap();
    // Patch 0 creates a slot at the origin; patch 1 (0.3 m away) merges into
    // that brand-new slot.
    let s = m
        .observe(&[1.0, 1.0], &[[0.0, 0.0], [0.3, 0.0]], &[true, true])
        .unwrap();
    assert_eq!((s.appended, s.merged), (1, 1));
    assert_eq!(m.visit_counts(), &[1, 2]);
    // Two equidistant slots: the lower index wins.
    let mut m = SlotMemory::new(1, &cfg).unwrap();
    m.observe(&[1.0, 1.0], &[[-0.5, 0.0], [0.5, 0.0]], &[true, true])
        .unwrap();
    m.observe(&[1.0], &[[0.0, 0.0]], &[true]).unwrap();
    assert_eq!(m.visit_counts(), &[2, 1]);
    // Exactly on the radius counts (≤).
    let mut m = SlotMemory::new(1, &cfg).unwrap();
    m.observe(&[1.0], &[[0.0, 0.0]], &[true]).unwrap();
    m.observe(&[1.0], &[[0.75, 0.0]], &[true]).unwrap();
    assert_eq!(m.len(), 1);
}

/// Straightforward O(P × slots) transcription of spec 1.4, to check the
/// spatial-hash implementation against.
struct NaiveGated {
    cfg: DartConfig,
    feats: Vec<Vec<f32>>,
    pos: Vec<[f32; 2]>,
    last: Vec<u32>,
    visits: Vec<u32>,
    nov: Vec<f32>,
    step: u32,
}

impl NaiveGated {
    fn observe(&mut self, feats: &[Vec<f32>], pos: &[[f32; 2]], valid: &[bool]) {
        self.step += 1;
        let push = |s: &mut Self, f: &Vec<f32>, p: [f32; 2]| {
            s.feats.push(f.clone());
            s.pos.push(p);
            s.last.push(s.step);
            s.visits.push(1);
            s.nov.push(1.0);
        };
        if self.pos.is_empty() {
            let any = valid.iter().any(|&v| v);
            for i in 0..feats.len() {
                if valid[i] || !any {
                    push(self, &feats[i], pos[i]);
                }
            }
            return;
        }
        let r2 = (self.cfg.match_radius as f64).powi(2) as f32;
        for i in 0..feats.len() {
            if !valid[i] {
                continue;
            }
            let mut best: Option<(f32, usize)> = None;
            for (j, q) in self.pos.iter().enumerate() {
                let (dx, dy) = (q[0] - pos[i][0], q[1] - pos[i][1]);
                let d2 = dx * dx + dy * dy;
                if d2 <= r2 && best.is_none_or(|(b, _)| d2 < b) {
                    best = Some((d2, j));
                }
            }
            let Some((_, j)) = best else {
                push(self, &feats[i], pos[i]);
                continue;
            };
            let nov = feature_novelty(&self.feats[j], &feats[i]);
            let g = update_gate(nov, self.step - self.last[j], self.visits[j], &self.cfg);
            let mut b: Vec<f32> = self.feats[j]
                .iter()
                .zip(&feats[i])
                .map(|(o, n)| (1.0 - g) * o + g * n)
                .collect();
            let norm = b.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
            if norm >= 1e-6 {
                b.iter_mut().for_each(|x| *x /= norm as f32);
            }
            self.feats[j] = b;
            self.pos[j] = [
                (1.0 - g) * self.pos[j][0] + g * pos[i][0],
                (1.0 - g) * self.pos[j][1] + g * pos[i][1],
            ];
            self.last[j] = self.step;
            self.visits[j] += 1;
            self.nov[j] = 0.5 * self.nov[j] + 0.5 * nov;
        }
    }
}

#[test]
fn gated_write_agrees_with_naive_reference() {
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64
    };
    for radius in [0.75f32, 0.3, 2.0] {
        let mut cfg = DartConfig::for_variant(Variant::FullMode);
        cfg.match_radius = radius;
        let dim = 4;
        let mut m = SlotMemory::new(dim, &cfg).unwrap();
        let mut naive = NaiveGated {
            cfg: cfg.clone(),
            feats: vec![],
            pos: vec![],
            last: vec![],
            visits: vec![],
            nov: vec![],
            step: 0,
        };
        let mut cached: Vec<Vec<f32>> = Vec::new();
        for _step in 0..8 {
            let p = 40;
            let feats: Vec<Vec<f32>> = (0..p)
                .map(|_| (0..dim).map(|_| (next() * 2.0 - 1.0) as f32).collect())
                .collect();
            let pos: Vec<[f32; 2]> = (0..p)
                .map(|_| [(next() * 6.0 - 3.0) as f32, (next() * 6.0 - 3.0) as f32])
                .collect();
            let valid: Vec<bool> = (0..p).map(|_| next() > 0.2).collect();
            let flat: Vec<f32> = feats.iter().flatten().copied().collect();
            m.observe(&flat, &pos, &valid).unwrap();
            naive.observe(&feats, &pos, &valid);

            assert_eq!(m.len(), naive.pos.len());
            assert_eq!(m.visit_counts(), &naive.visits[..]);
            assert_eq!(m.last_update_steps(), &naive.last[..]);
            for j in 0..m.len() {
                assert!(close(m.positions()[j][0], naive.pos[j][0], 1e-5));
                assert!(close(m.positions()[j][1], naive.pos[j][1], 1e-5));
                assert!(close(m.novelty_ema()[j], naive.nov[j], 1e-5));
                for (a, b) in m.feature(j).unwrap().iter().zip(&naive.feats[j]) {
                    assert!(close(*a, *b, 1e-5));
                }
            }
            // A cache maintained through the delta equals a full recompute.
            let d = m.take_delta();
            cached.truncate(d.new.start);
            for &j in &d.changed {
                cached[j] = m.feature(j).unwrap().to_vec();
            }
            for j in d.new.clone() {
                cached.push(m.feature(j).unwrap().to_vec());
            }
            let full: Vec<Vec<f32>> = (0..m.len())
                .map(|j| m.feature(j).unwrap().to_vec())
                .collect();
            assert_eq!(cached, full);
        }
    }
}

#[test]
fn gated_write_survives_nonfinite_positions_and_zero_radius() {
    let mut cfg = DartConfig::for_variant(Variant::UpdateOnly);
    let mut m = SlotMemory::new(1, &cfg).unwrap();
    m.observe(&[1.0, 1.0], &[[0.0, 0.0], [f32::NAN, 1.0]], &[true, true])
        .unwrap();
    m.observe(
        &[1.0, 1.0],
        &[[f32::INFINITY, 0.0], [f32::NAN, 1.0]],
        &[true, true],
    )
    .unwrap();
    assert_eq!(m.len(), 4);
    cfg.match_radius = 0.0;
    let mut m = SlotMemory::new(1, &cfg).unwrap();
    m.observe(&[1.0], &[[1.0, 1.0]], &[true]).unwrap();
    m.observe(&[1.0, 1.0], &[[1.0, 1.0], [1.0, 1.001]], &[true, true])
        .unwrap();
    assert_eq!((m.len(), m.visit_counts()[0]), (2, 2));
}

// ------------------------------------------------------------- anti-loop ---

#[test]
fn hop_helpers() {
    let cur = "C";
    assert_eq!(next_hop::<&str>(&[]), None);
    assert_eq!(prev_hop::<&str>(&[], &cur), None);
    assert_eq!(prev_hop(&["D"], &cur), Some(&"C"));
    assert_eq!(prev_hop(&["B", "E"], &cur), Some(&"B"));
    assert_eq!(next_hop(&["B", "E"]), Some(&"B"));
}

/// Toy explored graph, built the way the agent builds it:
///
/// ```text
///   A(0,0) — B(1,0) — C(2,0) — D(3,0)
///              |
///            E(1,1.5)
/// ```
/// The agent starts at A, moves A→B→C. At each decision node the edges to
/// its neighbours are added and the graph is relaxed through it.
fn toy_graph_at_c() -> (FloydGraph<&'static str>, AntiLoopState<&'static str>) {
    let mut g = FloydGraph::new();
    let mut st = AntiLoopState::new();
    // t = 0 at A.
    st.begin_step(&"A");
    g.add_edge(&"A", &"B", 1.0);
    g.update(&"A");
    st.record_move(&g, &"A", &"B");
    assert_eq!(st.prev(), Some(&"A"));
    // t = 1 at B.
    st.begin_step(&"B");
    g.add_edge(&"B", &"A", 1.0);
    g.add_edge(&"B", &"C", 1.0);
    g.add_edge(&"B", &"E", 1.5);
    g.update(&"B");
    st.record_move(&g, &"B", &"C");
    assert_eq!(st.prev(), Some(&"B"));
    // t = 2 at C.
    st.begin_step(&"C");
    g.add_edge(&"C", &"B", 1.0);
    g.add_edge(&"C", &"D", 1.0);
    g.update(&"C");
    (g, st)
}

#[test]
fn floyd_paths_on_toy_graph() {
    let (g, _) = toy_graph_at_c();
    assert_eq!(g.nodes(), &["A", "B", "C", "E", "D"]);
    assert!(g.visited(&"A") && g.visited(&"C") && !g.visited(&"D"));
    assert_eq!(g.path(&"C", &"C"), Some(vec![]));
    assert_eq!(g.path(&"C", &"D"), Some(vec!["D"]));
    assert_eq!(g.path(&"C", &"E"), Some(vec!["B", "E"]));
    assert_eq!(g.path(&"C", &"A"), Some(vec!["B", "A"]));
    assert_eq!(g.path(&"A", &"D"), Some(vec!["B", "C", "D"]));
    assert_eq!(g.path(&"E", &"D"), Some(vec!["B", "C", "D"]));
    assert_eq!(g.path(&"C", &"Z"), None);
    assert_eq!(g.distance(&"A", &"D"), Some(3.0));
    assert_eq!(g.distance(&"E", &"D"), Some(3.5));
    // First hops from C: D→D, E→B, A→B. Prev hops: D→C, E→B, A→B.
    let first: Vec<_> = ["D", "E", "A"]
        .iter()
        .map(|t| g.path(&"C", t).unwrap()[0])
        .collect();
    assert_eq!(first, ["D", "B", "B"]);
    let prev: Vec<_> = ["D", "E", "A"]
        .iter()
        .map(|t| *prev_hop(&g.path(&"C", t).unwrap(), &"C").unwrap())
        .collect();
    assert_eq!(prev, ["C", "B", "B"]);
    // A shorter edge found later replaces the old one.
    let mut g2 = g.clone();
    g2.add_edge(&"E", &"D", 0.5);
    assert_eq!(g2.path(&"E", &"D"), Some(vec!["D"]));
    g2.add_edge(&"E", &"D", f64::NAN);
    assert_eq!(g2.distance(&"E", &"D"), Some(0.5));
}

/// Candidate list as the navigator orders it: [STOP] + visited + unvisited.
/// Visited nodes carry `-inf` logits, so they are not selectable.
const CANDS: [Option<&str>; 6] = [None, Some("A"), Some("B"), Some("C"), Some("D"), Some("E")];
const SELECTABLE: [bool; 6] = [true, false, false, false, true, true];

#[test]
fn backtrack_penalty_changes_action() {
    let (g, st) = toy_graph_at_c();
    let al = AntiLoop::from_config(&DartConfig::for_variant(Variant::DecayAntiLoop));
    // E is preferred but reaching it means walking back through B.
    let probs = [0.20, 0.0, 0.0, 0.0, 0.35, 0.45];
    let o = al
        .apply(&probs, &SELECTABLE, &CANDS, &g, &"C", &st, 2)
        .unwrap();
    assert!(o.applied && o.triggered && o.changed());
    assert_eq!((o.original_action, o.action), (5, 4));
    assert_eq!((o.backtrack_hits, o.revisit_hits), (1, 0));
    assert!(close(o.probs[5], 0.45 - 0.22, 1e-6));
    assert_eq!(&o.probs[..5], &probs[..5]);

    let mut ctr = AntiLoopCounters::default();
    ctr.record(&o);
    assert_eq!(
        ctr,
        AntiLoopCounters {
            anti_loop_trigger_count: 1,
            backtrack_penalty_count: 1,
            revisit_penalty_count: 0,
            action_changed_count: 1
        }
    );
    let total: AntiLoopCounters = [ctr, ctr].into_iter().sum();
    assert_eq!(total, ctr + ctr);
    assert_eq!(total.backtrack_penalty_count, 2);
}

#[test]
fn stop_is_exempt_and_can_win() {
    let (g, st) = toy_graph_at_c();
    let al = AntiLoop::from_config(&DartConfig::for_variant(Variant::AntiLoop));
    // Even a STOP slot that names the previous node is not penalised.
    let mut cands = CANDS;
    cands[0] = Some("B");
    let probs = [0.30, 0.0, 0.0, 0.0, 0.05, 0.40];
    let o = al
        .apply(&probs, &SELECTABLE, &cands, &g, &"C", &st, 2)
        .unwrap();
    assert_eq!(o.probs[0], 0.30);
    // E drops to 0.18, below the untouched STOP.
    assert_eq!((o.original_action, o.action), (5, 0));
    assert!(o.changed());
}

#[test]
fn penalties_skip_nonselectable_and_unreachable() {
    let (g, st) = toy_graph_at_c();
    let al = AntiLoop::from_config(&DartConfig::for_variant(Variant::AntiLoop));
    // A and B are visited (masked): their first hop is B = prev, but they are skipped.
    let mut cands = CANDS;
    cands[4] = Some("unknown");
    let probs = [0.1, 0.3, 0.3, 0.0, 0.2, 0.1];
    let o = al
        .apply(&probs, &SELECTABLE, &cands, &g, &"C", &st, 2)
        .unwrap();
    assert_eq!(o.backtrack_hits, 1); // only E
    assert_eq!(&o.probs[..5], &probs[..5]);
    // Masked entries never become the action even with higher probability.
    assert_eq!(o.original_action, 4);
}

#[test]
fn revisit_penalty_and_zero_beta_counts() {
    let (g, mut st) = toy_graph_at_c();
    // B has been a decision node twice.
    st.begin_step(&"B");
    assert_eq!(st.visit_count(&"B"), 2);
    let cfg = DartConfig::for_variant(Variant::AntiLoop);
    let al = AntiLoop::from_config(&cfg);
    let probs = [0.2, 0.0, 0.0, 0.0, 0.3, 0.5];
    let o = al
        .apply(&probs, &SELECTABLE, &CANDS, &g, &"C", &st, 2)
        .unwrap();
    assert_eq!((o.backtrack_hits, o.revisit_hits), (1, 1));
    assert!(close(o.probs[5], 0.5 - 0.22 - 0.06, 1e-6));
    assert_eq!(o.action, 4);

    // β_rev = 0 (upstream default): hits are counted, nothing is applied.
    let mut c0 = cfg.clone();
    c0.backtrack_penalty = 0.0;
    c0.revisit_penalty = 0.0;
    let o = AntiLoop::from_config(&c0)
        .apply(&probs, &SELECTABLE, &CANDS, &g, &"C", &st, 2)
        .unwrap();
    assert_eq!(
        (o.backtrack_hits, o.revisit_hits, o.triggered),
        (1, 1, false)
    );
    assert_eq!(o.probs, probs.to_vec());
    let mut ctr = AntiLoopCounters::default();
    ctr.record(&o);
    assert_eq!(
        (ctr.anti_loop_trigger_count, ctr.revisit_penalty_count),
        (0, 1)
    );
}

#[test]
fn min_step_and_switch_gate_the_rule() {
    let (g, st) = toy_graph_at_c();
    let probs = [0.20, 0.0, 0.0, 0.0, 0.35, 0.45];
    let on = AntiLoop::from_config(&DartConfig::for_variant(Variant::DecayAntiLoop));
    let o = on
        .apply(&probs, &SELECTABLE, &CANDS, &g, &"C", &st, 0)
        .unwrap();
    assert!(!o.applied && !o.triggered && !o.changed());
    assert_eq!((o.action, o.probs.clone()), (5, probs.to_vec()));
    assert!(on
        .apply(&probs, &SELECTABLE, &CANDS, &g, &"C", &st, 1)
        .unwrap()
        .changed());
    let mut late = on;
    late.min_step = 2;
    assert!(
        !late
            .apply(&probs, &SELECTABLE, &CANDS, &g, &"C", &st, 1)
            .unwrap()
            .applied
    );
    let off = AntiLoop::from_config(&DartConfig::for_variant(Variant::DecayOnly));
    let o = off
        .apply(&probs, &SELECTABLE, &CANDS, &g, &"C", &st, 5)
        .unwrap();
    assert!(!o.applied);
    assert_eq!(o.action, 5);
}

#[test]
fn multi_hop_move_sets_prev_to_penultimate_node() {
    let (mut g, mut st) = toy_graph_at_c();
    // From C the agent jumps to frontier E via B.
    st.record_move(&g, &"C", &"E");
    assert_eq!(st.prev(), Some(&"B"));
    st.begin_step(&"E");
    assert_eq!(st.visit_count(&"B"), 1); // intermediate nodes are not counted
    g.add_edge(&"E", &"B", 1.5);
    g.update(&"E");
    // Now D's first hop is B again: a backtrack.
    let probs = [0.1, 0.0, 0.0, 0.0, 0.9, 0.0];
    let sel = [true, false, false, false, true, false];
    let al = AntiLoop::from_config(&DartConfig::for_variant(Variant::AntiLoop));
    let o = al.apply(&probs, &sel, &CANDS, &g, &"E", &st, 3).unwrap();
    assert_eq!(o.backtrack_hits, 1);
    assert!(close(o.probs[4], 0.68, 1e-6));
    assert_eq!(o.action, 4);
    assert_eq!(prev_hop(&g.path(&"E", &"D").unwrap(), &"E"), Some(&"C"));
    // An unknown target clears prev.
    st.record_move(&g, &"E", &"nowhere");
    assert_eq!(st.prev(), None);
}

#[test]
fn logits_entry_point_and_length_checks() {
    let (g, st) = toy_graph_at_c();
    let ninf = f32::NEG_INFINITY;
    let logits = [0.0f32, ninf, ninf, ninf, 0.5, 0.8];
    let (p, sel) = masked_softmax(&logits);
    assert_eq!(sel, SELECTABLE.to_vec());
    assert!(close(p.iter().sum::<f32>(), 1.0, 1e-6));
    assert_eq!(&p[1..4], &[0.0, 0.0, 0.0]);
    let al = AntiLoop::from_config(&DartConfig::for_variant(Variant::AntiLoop));
    let o = al.apply_logits(&logits, &CANDS, &g, &"C", &st, 2).unwrap();
    assert_eq!((o.original_action, o.action), (5, 4));
    assert!(al.apply(&p, &sel[..5], &CANDS, &g, &"C", &st, 2).is_err());
    assert!(al.apply(&p, &sel, &CANDS[..5], &g, &"C", &st, 2).is_err());
    assert_eq!(masked_softmax(&[ninf, f32::NAN]).0, vec![0.0, 0.0]);
    assert_eq!(argmax_selectable(&[], &[]), 0);
}

#[test]
fn a_state_from_counts_acts_like_the_stepped_one() {
    let (g, stepped) = toy_graph_at_c();
    let given = AntiLoopState::from_counts(Some("B"), [("A", 1), ("B", 1), ("C", 1)]);
    assert_eq!(given.prev(), stepped.prev());
    let al = AntiLoop::from_config(&DartConfig::for_variant(Variant::DecayAntiLoop));
    let probs = [0.20, 0.0, 0.0, 0.0, 0.35, 0.45];
    let a = al
        .apply(&probs, &SELECTABLE, &CANDS, &g, &"C", &stepped, 2)
        .unwrap();
    let b = al
        .apply(&probs, &SELECTABLE, &CANDS, &g, &"C", &given, 2)
        .unwrap();
    assert_eq!(a, b);
    // Two visits of B make the revisit penalty fire on both candidates routed through it.
    let twice = AntiLoopState::from_counts(Some("B"), [("B", 2)]);
    let c = al
        .apply(&probs, &SELECTABLE, &CANDS, &g, &"C", &twice, 2)
        .unwrap();
    assert_eq!((c.backtrack_hits, c.revisit_hits), (1, 1));
}
