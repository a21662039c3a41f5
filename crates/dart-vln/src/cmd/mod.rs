//! One module per subcommand. Each serves its own command only: what two commands share lives
//! beside this folder (`session`, `report`, `journal`, `args`, `feature_cache`) or in a crate.

pub mod average;
pub mod bench;
pub mod compare;
pub mod convert;
pub mod data;
pub mod ensemble;
pub mod eval;
pub mod export;
pub mod features;
pub mod merge;
pub mod parity;
pub mod score;
pub mod setup;
pub mod show;
pub mod sweep;
pub mod train;
pub mod train_stop_head;
