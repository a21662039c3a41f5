//! An instruction's sub-instructions and their sentence embeddings.
//!
//! Why: R2R instructions are a sequence of short steps ("Walk past the sofa. Turn left at the
//! kitchen, then stop by the fridge."). Matching each step on its own against what a view's
//! caption says is a much plainer signal than matching the whole instruction, and the last step
//! describes the goal, which is what the STOP decision needs.

use crate::{TextError, TextFeatures};
use candle_core::{DType, Tensor};

/// Most sub-instructions kept; the rest are merged into the last one.
pub const MAX_SUB_INSTRUCTIONS: usize = 8;

/// The instruction split at `.`, `!`, `?`, `;`, `,` and before the word "then"; pieces of
/// fewer than two words are merged into the previous piece. Never empty for a non-empty text.
pub fn sub_instructions(text: &str) -> Vec<String> {
    let mut raw: Vec<String> = Vec::new();
    let mut cur = String::new();
    for word in text.split_whitespace() {
        if word.eq_ignore_ascii_case("then") && !cur.trim().is_empty() {
            raw.push(std::mem::take(&mut cur));
        }
        if !cur.is_empty() {
            cur.push(' ');
        }
        cur.push_str(word);
        if word.ends_with(['.', '!', '?', ';', ',']) {
            raw.push(std::mem::take(&mut cur));
        }
    }
    if !cur.trim().is_empty() {
        raw.push(cur);
    }
    let mut out: Vec<String> = Vec::new();
    for piece in raw {
        let words = piece
            .split_whitespace()
            .filter(|w| w.chars().any(char::is_alphanumeric))
            .count();
        let full = out.len() == MAX_SUB_INSTRUCTIONS;
        match out.last_mut() {
            Some(last) if words < 2 || full => {
                last.push(' ');
                last.push_str(&piece);
            }
            _ if words == 0 => {}
            _ => out.push(piece),
        }
    }
    if out.is_empty() && !text.trim().is_empty() {
        out.push(text.trim().to_string());
    }
    out
}

/// Sentence embedding from token features `(1, L, D)`: the mean over all tokens, L2-normalised
/// (sentence-transformers' pooling for MiniLM).
pub fn sentence_embedding(features: &Tensor) -> candle_core::Result<Vec<f32>> {
    let mean: Vec<f32> = features
        .to_dtype(DType::F32)?
        .mean(1)?
        .squeeze(0)?
        .to_vec1()?;
    let norm = mean.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    Ok(mean.into_iter().map(|x| x / norm).collect())
}

/// Unit sentence embeddings of the whole instruction and of each sub-instruction, from `enc`.
#[derive(Debug, Clone)]
pub struct SubInstructionEmbeddings {
    pub whole: Vec<f32>,
    pub parts: Vec<Vec<f32>>,
}

impl SubInstructionEmbeddings {
    pub fn encode(enc: &dyn TextFeatures, text: &str, max_len: usize) -> Result<Self, TextError> {
        let embed = |t: &str| -> Result<Vec<f32>, TextError> {
            let f = enc.features(t, max_len)?;
            sentence_embedding(&f).map_err(|e| TextError::Encode(format!("{t:?}: {e}")))
        };
        Ok(SubInstructionEmbeddings {
            whole: embed(text)?,
            parts: sub_instructions(text)
                .iter()
                .map(|p| embed(p))
                .collect::<Result<_, _>>()?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_at_punctuation_and_then() {
        let s = sub_instructions(
            "Walk past the sofa. Turn left at the kitchen, then stop by the fridge.",
        );
        assert_eq!(
            s,
            [
                "Walk past the sofa.",
                "Turn left at the kitchen,",
                "then stop by the fridge."
            ]
        );
        // One-word pieces join the previous one; no punctuation gives one piece.
        assert_eq!(
            sub_instructions("Go up the stairs. Stop."),
            ["Go up the stairs. Stop."]
        );
        assert_eq!(sub_instructions("go straight"), ["go straight"]);
        assert!(sub_instructions("  ").is_empty());
        let many = "a b, ".repeat(12);
        let s = sub_instructions(&many);
        assert_eq!(s.len(), MAX_SUB_INSTRUCTIONS);
        assert_eq!(s.concat().matches('a').count(), 12, "{s:?}");
    }

    #[test]
    fn sentence_embedding_is_the_normalised_mean() {
        let f = Tensor::new(&[[[3.0f32, 0.0], [3.0, 8.0]]], &candle_core::Device::Cpu).unwrap();
        let e = sentence_embedding(&f).unwrap();
        assert!((e[0] - 0.6).abs() < 1e-6 && (e[1] - 0.8).abs() < 1e-6);
    }
}
