//! # gridmm — the GridMM navigator in candle
//!
//! This crate owns the GridMM model (`GlocalTextPathNavCMT` of `MrZihan/GridMM`, as forked by
//! DART-VLN) for the rest of dart-vln:
//!
//! * [`GridMMConfig`] — hyper-parameters (upstream [`GridMMConfig::full`], CI
//!   [`GridMMConfig::tiny`], or any JSON config such as a fixture's `meta.json`).
//! * [`GridMM`] — the module graph with upstream state-dict names and its three calls:
//!   [`GridMM::forward_language`], [`GridMM::forward_panorama`] and
//!   [`GridMM::forward_navigation`] (the latter takes a per-episode [`TextContext`] and per-item
//!   grid memories that may be cached projections, see [`grid`]). The forward pass stays
//!   differentiable so a `VarMap`-built model can be trained.
//! * [`weights`] — reading official zip-format `.pt` checkpoints (without executing pickle
//!   code) and `.safetensors`, strict key/shape/dtype/NaN checks, and `.pt` → safetensors
//!   conversion.
//! * [`parity`] — the check against upstream PyTorch outputs (`shared/fixtures/gridmm-parity`).
//! * [`bench`] — latency of the full-size model on this machine.
//!
//! It does not own the environment (grid cell assignment, the ×13 cell multiplier, graph
//! bookkeeping), the DART write-side update, or the agent's decoding loop.

// Kernels and the profiler are private: callers reach them through the `nn` layers (which
// pick the fused kernel at inference and the differentiable composition under autograd) and
// through `bench` (the profiler's report).
mod autograd;
pub mod bench;
pub mod config;
mod dropout;
pub mod error;
mod fast;
mod flops;
pub mod grid;
pub mod model;
pub mod nn;
pub mod parity;
mod peak;
mod prof;
pub mod weights;

pub use config::GridMMConfig;
pub use dropout::with_dropout;
pub use error::{GridMMError, Result, ShapeMismatch, WeightReport};
pub use grid::{GridPadding, GridPatches, GridReadout};
pub use model::{
    fuse_logits, GridFeatures, GridItem, GridMM, NavigationInputs, NavigationOutputs,
    PanoramaInputs, TextContext,
};
pub use weights::{convert, load_model, read_state_dict, ConvertReport};
