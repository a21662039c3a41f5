//! BERT-uncased WordPiece tokenization of instructions from a `tokenizer.json`.
//!
//! The MiniLM `tokenizer.json` has padding and truncation to 128 baked in; both are turned
//! off here so an instruction's ids depend on nothing but its text. Ids are
//! `[CLS] … [SEP]`, as upstream's `tokenizer.encode(instr, add_special_tokens=True)`, and
//! are cut to `max_len` the upstream way (`ids[:max_instr_len]`, which can drop `[SEP]`).

use crate::TaskError;
use std::path::Path;

pub struct InstructionTokenizer {
    inner: tokenizers::Tokenizer,
}

impl InstructionTokenizer {
    pub fn from_file(path: &Path) -> Result<Self, TaskError> {
        let mut inner = tokenizers::Tokenizer::from_file(path).map_err(|e| {
            TaskError::Tokenizer(format!("cannot load tokenizer {}: {e}", path.display()))
        })?;
        inner.with_padding(None);
        inner.with_truncation(None).map_err(|e| {
            TaskError::Tokenizer(format!(
                "{}: cannot disable truncation: {e}",
                path.display()
            ))
        })?;
        Ok(InstructionTokenizer { inner })
    }

    /// Token ids with `[CLS]`/`[SEP]`, truncated to `max_len` when given.
    pub fn encode(&self, text: &str, max_len: Option<usize>) -> Result<Vec<u32>, TaskError> {
        let enc = self
            .inner
            .encode(text, true)
            .map_err(|e| TaskError::Tokenizer(format!("cannot tokenize {text:?}: {e}")))?;
        let mut ids = enc.get_ids().to_vec();
        if let Some(m) = max_len {
            ids.truncate(m);
        }
        Ok(ids)
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn minilm() -> std::path::PathBuf {
        vln_data::locate_text_encoder(None)
            .expect("text encoder (../shared/models/minilm-l6) is required for this test")
    }

    #[test]
    fn matches_reference_ids_and_has_no_baked_in_padding() {
        let dir = minilm();
        let tok = InstructionTokenizer::from_file(&dir.join("tokenizer.json")).unwrap();
        let shared = vln_data::shared_dir().expect("../shared is required for this test");
        let refdir = shared.join("fixtures/minilm-reference");
        let meta: serde_json::Value =
            serde_json::from_slice(&std::fs::read(refdir.join("meta.json")).unwrap()).unwrap();
        let bytes = std::fs::read(refdir.join("reference.safetensors")).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let ids = st.tensor("input_ids").unwrap();
        let mask = st.tensor("attention_mask").unwrap();
        let cols = ids.shape()[1];
        let as_i64 = |b: &[u8]| {
            b.chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect::<Vec<_>>()
        };
        let (ids, mask) = (as_i64(ids.data()), as_i64(mask.data()));
        for (row, s) in meta["sentences"].as_array().unwrap().iter().enumerate() {
            let got = tok.encode(s.as_str().unwrap(), None).unwrap();
            let want: Vec<u32> = (0..cols)
                .filter(|&c| mask[row * cols + c] == 1)
                .map(|c| ids[row * cols + c] as u32)
                .collect();
            assert_eq!(got, want, "sentence {row}");
        }
        // A long text must not be cut or padded to the baked-in 128.
        let long = "walk forward and turn left ".repeat(40);
        let n = tok.encode(&long, None).unwrap().len();
        assert!(n > 128, "got {n} ids");
        assert_eq!(tok.encode("go", None).unwrap().len(), 3);
        assert_eq!(tok.encode(&long, Some(80)).unwrap().len(), 80);
    }

    #[test]
    fn missing_tokenizer_is_named() {
        let err = InstructionTokenizer::from_file(Path::new("/nonexistent/tokenizer.json"))
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("/nonexistent/tokenizer.json"), "{err}");
    }
}
