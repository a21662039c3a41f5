//! The tokenizer of models that take their text as features.

use crate::error::io_err;
use crate::Result;
use vln_tasks::tokenize::InstructionTokenizer;

/// A tokenizer whose ids are all 0: models with `text_feature_size > 0` and `vocab_size 1` take
/// their text from [`vln_text::TextFeatures`], but [`vln_nav::Navigator::encode_text`] still
/// tokenizes and checks ids against the vocabulary.
pub fn zero_id_tokenizer() -> Result<InstructionTokenizer> {
    let json = r#"{"version":"1.0","truncation":null,"padding":null,"added_tokens":[],"normalizer":null,
"pre_tokenizer":{"type":"Whitespace"},"post_processor":null,"decoder":null,
"model":{"type":"WordLevel","vocab":{"[UNK]":0},"unk_token":"[UNK]"}}"#;
    // A file per call: concurrent callers must not read a file another one is removing.
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    let p = std::env::temp_dir().join(format!(
        "vln-train-zero-tokenizer-{}-{n}.json",
        std::process::id()
    ));
    std::fs::write(&p, json).map_err(|e| io_err(&p, e))?;
    let t = InstructionTokenizer::from_file(&p);
    let _ = std::fs::remove_file(&p);
    Ok(t?)
}
