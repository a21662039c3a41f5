//! End-to-end tests of the `dart-vln` binary on the real benchmark data (../shared), one test
//! binary for all commands so CI links it once. They find the data as the CLI does and fail
//! (not skip) without it.

mod bench;
mod common;
mod compare;
mod data;
mod eval;
mod fetch;
mod hardened;
mod parity;
mod resume;
mod score;
mod setup;
mod shard_merge;
mod shipped_model;
mod show;
mod stop_head;
mod sweep;
mod train;
