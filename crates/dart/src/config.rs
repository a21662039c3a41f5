//! Hyper-parameters and the named ablation variants.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::DartError;

/// Every DART knob in one place, so an experiment is fully described by one
/// serialisable value.
///
/// `Default` gives the paper's hyper-parameters with all three switches **off**
/// (plain GridMM, like the upstream parser defaults `--dynamic_memory_mode off`
/// and no `--anti_loop_enabled`). Use [`DartConfig::for_variant`] to switch a
/// variant on. Missing fields deserialise to their defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DartConfig {
    // --- read-side decay (spec 1.3) ---
    /// λ in `exp(-λ·age)` (`--dynamic_memory_decay_lambda`).
    pub decay_lambda: f64,
    /// α in the read-side repeat factor `max(1 - α·c/(c+1), 0.1)`.
    /// Upstream this is the same flag (`--dynamic_memory_repeat_weight`) as the
    /// write gate's λc; they are separate fields here so either can be ablated.
    /// [`DartConfig::set_repeat_weight`] sets both, as upstream does.
    pub repeat_weight: f64,
    /// Lower clamp of the memory weight (`--dynamic_memory_min_mem_weight`).
    pub min_mem_weight: f64,
    /// Upper clamp of the memory weight (`--dynamic_memory_max_mem_weight`).
    pub max_mem_weight: f64,

    // --- anti-loop (spec 1.5) ---
    /// β_back, subtracted from a candidate's probability when its first hop
    /// returns to the node the agent just came through.
    pub backtrack_penalty: f64,
    /// β_rev, subtracted when the first hop is a decision node visited ≥ k times.
    ///
    /// 0.06 is the paper's value (the newer upstream README's "paper
    /// configuration"). The upstream *code* default and its README "tuned
    /// value" are 0.0; the first commit (`ef3df92`) used β_back 0.08,
    /// β_rev 0.03, k = 2, min_step = 2.
    pub revisit_penalty: f64,
    /// k: visit count from which the revisit penalty applies.
    pub revisit_thresh: u32,
    /// First 0-based decision step `t` at which the anti-loop runs.
    pub min_step: usize,

    // --- write-side update gate (spec 1.4) ---
    /// g0.
    pub base_gate: f64,
    /// λn, weight of the feature novelty.
    pub novelty_weight: f64,
    /// λa, weight of the normalised slot age.
    pub age_weight: f64,
    /// λc, weight of `c/(c+1)` (damps slots that were merged many times).
    pub gate_repeat_weight: f64,
    /// gmin.
    pub min_gate: f64,
    /// gmax.
    pub max_gate: f64,
    /// T_max, the age (in steps) at which `age_norm` saturates
    /// (upstream module constant `TRAIN_MAX_STEP`).
    pub gate_age_horizon: u32,
    /// r_match in metres: a new patch merges into the nearest slot within it.
    pub match_radius: f32,
    /// ρ in `n ← ρ·n + (1-ρ)·novelty` (hard-coded 0.5 upstream).
    pub novelty_ema_rho: f64,

    // --- switches ---
    /// Gated write path instead of append-only memory.
    pub write_update: bool,
    /// Additive log-prior on the intra-cell softmax.
    pub read_decay: bool,
    /// Next-hop penalty on the action probabilities.
    pub anti_loop: bool,
    /// Leave slots whose read weight sits at its floor (`min_mem_weight`) out of the readout
    /// altogether, instead of only down-weighting them: this project's rule for the paper's
    /// "distilled set of informative slots", the one form of decay that removes work. Not in
    /// the upstream code.
    pub read_prune: bool,
}

impl Default for DartConfig {
    fn default() -> Self {
        Self {
            decay_lambda: 0.12,
            repeat_weight: 0.15,
            min_mem_weight: 0.35,
            max_mem_weight: 1.0,
            backtrack_penalty: 0.22,
            revisit_penalty: 0.06,
            revisit_thresh: 2,
            min_step: 1,
            base_gate: 0.15,
            novelty_weight: 0.35,
            age_weight: 0.20,
            gate_repeat_weight: 0.15,
            min_gate: 0.05,
            max_gate: 0.85,
            gate_age_horizon: 20,
            match_radius: 0.75,
            novelty_ema_rho: 0.5,
            write_update: false,
            read_decay: false,
            anti_loop: false,
            read_prune: false,
        }
    }
}

impl DartConfig {
    /// Paper hyper-parameters with the variant's switches set.
    pub fn for_variant(variant: Variant) -> Self {
        Self::default().with_variant(variant)
    }

    /// Keeps the hyper-parameters, replaces the three switches.
    pub fn with_variant(mut self, variant: Variant) -> Self {
        self.set_variant(variant);
        self
    }

    /// In-place form of [`DartConfig::with_variant`].
    pub fn set_variant(&mut self, variant: Variant) {
        let s = variant.switches();
        self.write_update = s.write_update;
        self.read_decay = s.read_decay;
        self.anti_loop = s.anti_loop;
        self.read_prune = s.read_prune;
    }

    /// The named variant these switches correspond to; `None` for a
    /// combination no variant names (update + anti-loop, all three, …).
    pub fn variant(&self) -> Option<Variant> {
        Variant::ALL
            .iter()
            .copied()
            .find(|v| v.switches() == self.switches())
    }

    /// The three switches.
    pub fn switches(&self) -> Switches {
        Switches {
            write_update: self.write_update,
            read_decay: self.read_decay,
            anti_loop: self.anti_loop,
            read_prune: self.read_prune,
        }
    }

    /// Sets α and λc together, which is what the single upstream flag does.
    pub fn set_repeat_weight(&mut self, w: f64) {
        self.repeat_weight = w;
        self.gate_repeat_weight = w;
    }

    /// Rejects values that would make the formulas meaningless (the formulas
    /// themselves never panic, but a swapped clamp range silently does odd
    /// things).
    pub fn validate(&self) -> Result<(), DartError> {
        let finite = [
            ("decay_lambda", self.decay_lambda),
            ("repeat_weight", self.repeat_weight),
            ("min_mem_weight", self.min_mem_weight),
            ("max_mem_weight", self.max_mem_weight),
            ("backtrack_penalty", self.backtrack_penalty),
            ("revisit_penalty", self.revisit_penalty),
            ("base_gate", self.base_gate),
            ("novelty_weight", self.novelty_weight),
            ("age_weight", self.age_weight),
            ("gate_repeat_weight", self.gate_repeat_weight),
            ("min_gate", self.min_gate),
            ("max_gate", self.max_gate),
            ("match_radius", self.match_radius as f64),
            ("novelty_ema_rho", self.novelty_ema_rho),
        ];
        for (name, v) in finite {
            if !v.is_finite() {
                return Err(DartError::InvalidConfig(format!(
                    "{name} must be finite, got {v}"
                )));
            }
        }
        if self.min_mem_weight > self.max_mem_weight {
            return Err(DartError::InvalidConfig(format!(
                "min_mem_weight {} > max_mem_weight {}",
                self.min_mem_weight, self.max_mem_weight
            )));
        }
        if self.min_gate > self.max_gate {
            return Err(DartError::InvalidConfig(format!(
                "min_gate {} > max_gate {}",
                self.min_gate, self.max_gate
            )));
        }
        if self.match_radius < 0.0 {
            return Err(DartError::InvalidConfig(format!(
                "match_radius must be >= 0, got {}",
                self.match_radius
            )));
        }
        if !(0.0..=1.0).contains(&self.novelty_ema_rho) {
            return Err(DartError::InvalidConfig(format!(
                "novelty_ema_rho must be in [0,1], got {}",
                self.novelty_ema_rho
            )));
        }
        Ok(())
    }
}

/// The on/off switches of a variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub struct Switches {
    pub write_update: bool,
    pub read_decay: bool,
    pub anti_loop: bool,
    pub read_prune: bool,
}

/// A named ablation. Printed and parsed with the names used in reports; the
/// upstream `--dynamic_memory_mode` names are accepted as aliases.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Variant {
    #[serde(rename = "baseline", alias = "off")]
    Baseline,
    #[serde(rename = "update-only", alias = "update_only")]
    UpdateOnly,
    #[serde(rename = "decay-only", alias = "decay_only")]
    DecayOnly,
    #[serde(rename = "full-mode", alias = "full")]
    FullMode,
    #[serde(rename = "decay+anti-loop")]
    DecayAntiLoop,
    #[serde(rename = "anti-loop")]
    AntiLoop,
    /// Read decay whose floored slots leave the readout (`read_prune`; not in the paper).
    #[serde(rename = "decay-prune")]
    DecayPrune,
}

impl Variant {
    /// Every named variant.
    pub const ALL: [Variant; 7] = [
        Variant::Baseline,
        Variant::UpdateOnly,
        Variant::DecayOnly,
        Variant::FullMode,
        Variant::DecayAntiLoop,
        Variant::AntiLoop,
        Variant::DecayPrune,
    ];

    /// The five variants compared in the paper, in its order.
    pub fn all_default() -> Vec<Variant> {
        vec![
            Variant::Baseline,
            Variant::UpdateOnly,
            Variant::DecayOnly,
            Variant::FullMode,
            Variant::DecayAntiLoop,
        ]
    }

    /// Canonical name.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Baseline => "baseline",
            Variant::UpdateOnly => "update-only",
            Variant::DecayOnly => "decay-only",
            Variant::FullMode => "full-mode",
            Variant::DecayAntiLoop => "decay+anti-loop",
            Variant::AntiLoop => "anti-loop",
            Variant::DecayPrune => "decay-prune",
        }
    }

    /// Which mechanisms the variant turns on.
    pub fn switches(self) -> Switches {
        let (write_update, read_decay, anti_loop, read_prune) = match self {
            Variant::Baseline => (false, false, false, false),
            Variant::UpdateOnly => (true, false, false, false),
            Variant::DecayOnly => (false, true, false, false),
            Variant::FullMode => (true, true, false, false),
            Variant::DecayAntiLoop => (false, true, true, false),
            Variant::AntiLoop => (false, false, true, false),
            Variant::DecayPrune => (false, true, false, true),
        };
        Switches {
            write_update,
            read_decay,
            anti_loop,
            read_prune,
        }
    }

    fn valid_names() -> String {
        let canon: Vec<&str> = Variant::ALL.iter().map(|v| v.name()).collect();
        format!(
            "{} (upstream aliases: off, update_only, decay_only, full)",
            canon.join(", ")
        )
    }
}

impl fmt::Display for Variant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Variant {
    type Err = DartError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let v = match s.trim() {
            "baseline" | "off" => Variant::Baseline,
            "update-only" | "update_only" => Variant::UpdateOnly,
            "decay-only" | "decay_only" => Variant::DecayOnly,
            "full-mode" | "full" => Variant::FullMode,
            "decay+anti-loop" => Variant::DecayAntiLoop,
            "anti-loop" => Variant::AntiLoop,
            "decay-prune" => Variant::DecayPrune,
            other => {
                return Err(DartError::UnknownVariant {
                    name: other.to_string(),
                    valid: Variant::valid_names(),
                })
            }
        };
        Ok(v)
    }
}
