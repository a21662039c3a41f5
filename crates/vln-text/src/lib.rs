//! # vln-text — the frozen text encoder
//!
//! One owner for turning text into vectors, used by evaluation, training and the semantic
//! feature builder alike:
//!
//! * [`MiniLm`] — MiniLM-L6 (`all-MiniLM-L6-v2`, a 6-layer BERT, hidden 384) built from
//!   gridmm's BERT layers ([`gridmm::nn::BertLayer`]): [`MiniLm::encode`] gives
//!   `last_hidden_state`, [`MiniLm::sentence_embeddings`] the sentence-transformers pooling
//!   (masked mean, then L2 normalisation). Inference only.
//! * [`TextFeatures`] — what a navigator asks of an external text encoder (token features of
//!   an instruction); [`MiniLmText`] implements it over MiniLM with an in-memory cache that can
//!   be saved to and loaded from disk.
//! * [`sub_instructions`] / [`SubInstructionEmbeddings`] — an instruction's steps and their
//!   sentence embeddings, pooled from the same cached token features.
//!
//! The encoder runs gridmm's layers with candle's composed ops
//! ([`gridmm::nn::with_composed_ops`]), not the fused inference kernels: the shipped models
//! were trained on features computed that way, and the fused kernels (own `exp`/`erf`) differ
//! in the last bits, which would change their trajectories.

mod cache;
mod minilm;
mod sub_instructions;

pub use cache::{split_cache_file, MiniLmText};
pub use minilm::{MiniLm, MINILM_DIM};
pub use sub_instructions::{
    sentence_embedding, sub_instructions, SubInstructionEmbeddings, MAX_SUB_INSTRUCTIONS,
};

use candle_core::Tensor;
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum TextError {
    #[error("{what} not found: expected {path}")]
    Missing { what: String, path: PathBuf },
    #[error("{path}: {msg}")]
    Malformed { path: PathBuf, msg: String },
    #[error(transparent)]
    File(#[from] vln_data::io::FileError),
    /// Encoding one text failed (the text is named).
    #[error("text encoder: {0}")]
    Encode(String),
}

/// A frozen external text encoder for models with `text_feature_size > 0` (e.g. MiniLM).
pub trait TextFeatures: Send + Sync {
    /// Token features `(1, L, text_feature_size)` of an instruction, `[CLS] … [SEP]` included,
    /// at most `max_len` tokens.
    fn features(&self, text: &str, max_len: usize) -> Result<Tensor, TextError>;
}

#[cfg(test)]
mod tests;
