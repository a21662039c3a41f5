//! DART test-time controls for a grid-memory VLN navigator (DART-VLN on top of
//! GridMM), as plain data structures and pure functions.
//!
//! This crate owns:
//! - [`DartConfig`] / [`Variant`]: every hyper-parameter and the named
//!   ablations (`baseline`, `update-only`, `decay-only`, `full-mode`,
//!   `decay+anti-loop`, `anti-loop`, and `decay-prune`, this project's variant whose
//!   floored slots leave the readout);
//! - [`SlotMemory`]: the per-episode patch memory with slot metadata (age,
//!   visit count, novelty EMA), the append-only and the gated write paths, the
//!   read-side decay weights and prune mask, and an incremental view for per-slot caches;
//! - [`AntiLoop`]: the next-hop backtrack/revisit penalty on action
//!   probabilities, with [`FloydGraph`] as a reference explored graph.
//!
//! It has **no model dependency** (no tensors, no candle): inputs are `f32`
//! slices and generic node ids, so any backbone can plug it in. Bad input is
//! reported as [`DartError`] or clamped where the spec clamps; nothing panics.

mod anti_loop;
mod config;
mod graph;
mod memory;

#[cfg(test)]
mod tests;

pub use anti_loop::{
    argmax_selectable, masked_softmax, next_hop, prev_hop, AntiLoop, AntiLoopCounters,
    AntiLoopOutcome, AntiLoopState,
};
pub use config::{DartConfig, Switches, Variant};
pub use graph::{ExploredGraph, FloydGraph};
pub use memory::{
    feature_novelty, log_prior, memory_weight, update_gate, MemoryDelta, ObserveStats, Readout,
    SlotMemory,
};

/// Errors for inputs the formulas cannot give a meaning to.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DartError {
    #[error("{what}: expected {expected}, got {got}")]
    DimensionMismatch {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("unknown DART variant {name:?}; valid names: {valid}")]
    UnknownVariant { name: String, valid: String },
    #[error("invalid DART configuration: {0}")]
    InvalidConfig(String),
}
