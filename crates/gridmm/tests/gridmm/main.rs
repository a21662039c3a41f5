//! gridmm's integration tests in one binary (a module per concern), so the test build links
//! candle once: model shapes and invariants, the upstream parity fixture, malformed
//! checkpoints, the bench harness.

mod bad_checkpoints;
mod bench;
mod common;
mod model;
mod parity;
