//! MiniLM-L6 in candle on gridmm's BERT layers, frozen.
//!
//! Loads `model.safetensors` (HF `BertModel` names: `embeddings.*`, `encoder.layer.N.*`, no
//! `bert.` prefix), `config.json` and `tokenizer.json` from the text-encoder folder that
//! [`vln_data::locate_text_encoder`] finds. No dropout, no pooler.

use crate::TextError;
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;
use gridmm::nn::{bert_mask, with_composed_ops, BertDims, BertLayer, Embedding, LayerNorm};
use std::path::{Path, PathBuf};
use vln_tasks::tokenize::InstructionTokenizer;

/// Width of MiniLM-L6 hidden states and sentence embeddings.
pub const MINILM_DIM: usize = 384;

/// The fields of the HF `config.json` the encoder needs.
#[derive(Debug, Clone, serde::Deserialize)]
struct BertConfig {
    hidden_size: usize,
    num_attention_heads: usize,
    num_hidden_layers: usize,
    intermediate_size: usize,
    vocab_size: usize,
    max_position_embeddings: usize,
    type_vocab_size: usize,
    #[serde(default = "default_eps")]
    layer_norm_eps: f64,
    #[serde(default)]
    hidden_act: Option<String>,
}

fn default_eps() -> f64 {
    1e-12
}

/// The frozen MiniLM-L6 sentence encoder with its WordPiece tokenizer.
pub struct MiniLm {
    word: Embedding,
    pos: Tensor,
    tok_type0: Tensor,
    emb_ln: LayerNorm,
    layers: Vec<BertLayer>,
    max_pos: usize,
    tokenizer: InstructionTokenizer,
    device: Device,
    dir: PathBuf,
}

fn need(dir: &Path, name: &str) -> Result<PathBuf, TextError> {
    let p = dir.join(name);
    if p.is_file() {
        Ok(p)
    } else {
        Err(TextError::Missing {
            what: format!("text encoder file {name}"),
            path: p,
        })
    }
}

impl MiniLm {
    /// Loads `config.json`, `model.safetensors` and `tokenizer.json` from `dir` (CPU, f32).
    pub fn load(dir: &Path) -> Result<Self, TextError> {
        let cfg_path = need(dir, "config.json")?;
        let model_path = need(dir, "model.safetensors")?;
        let tok_path = need(dir, "tokenizer.json")?;
        let c: BertConfig = vln_data::io::read_json(&cfg_path)?;
        let malformed = |msg: String| TextError::Malformed {
            path: cfg_path.clone(),
            msg,
        };
        if let Some(act) = &c.hidden_act {
            if act != "gelu" {
                return Err(malformed(format!(
                    "hidden_act {act:?} unsupported (expected gelu)"
                )));
            }
        }
        if c.hidden_size != MINILM_DIM
            || c.num_attention_heads == 0
            || !c.hidden_size.is_multiple_of(c.num_attention_heads)
        {
            return Err(malformed(format!(
                "hidden_size {} / heads {}: expected {MINILM_DIM}",
                c.hidden_size, c.num_attention_heads
            )));
        }
        let device = Device::Cpu;
        let model_err = |e: candle_core::Error| TextError::Malformed {
            path: model_path.clone(),
            msg: e.to_string(),
        };
        // SAFETY: the weights file is opened read-only and not modified while mapped.
        let vb =
            unsafe { VarBuilder::from_mmaped_safetensors(&[&model_path], DType::F32, &device) }
                .map_err(model_err)?;
        let e = vb.pp("embeddings");
        let h = c.hidden_size;
        let word = Embedding::load(c.vocab_size, h, e.pp("word_embeddings")).map_err(model_err)?;
        let pos = e
            .get((c.max_position_embeddings, h), "position_embeddings.weight")
            .map_err(model_err)?;
        let tt = e
            .get((c.type_vocab_size, h), "token_type_embeddings.weight")
            .map_err(model_err)?;
        let tok_type0 = tt.get(0).map_err(model_err)?;
        let emb_ln = LayerNorm::load(h, c.layer_norm_eps, e.pp("LayerNorm")).map_err(model_err)?;
        let dims = BertDims {
            hidden_size: h,
            num_attention_heads: c.num_attention_heads,
            intermediate_size: c.intermediate_size,
            layer_norm_eps: c.layer_norm_eps,
        };
        let layers = (0..c.num_hidden_layers)
            .map(|i| BertLayer::load(&dims, vb.pp("encoder").pp("layer").pp(i)))
            .collect::<candle_core::Result<Vec<_>>>()
            .map_err(model_err)?;
        let tokenizer =
            InstructionTokenizer::from_file(&tok_path).map_err(|e| TextError::Malformed {
                path: tok_path.clone(),
                msg: e.to_string(),
            })?;
        Ok(Self {
            word,
            pos,
            tok_type0,
            emb_ln,
            layers,
            max_pos: c.max_position_embeddings,
            tokenizer,
            device,
            dir: dir.to_path_buf(),
        })
    }

    /// The folder the encoder was loaded from.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// `[CLS] … [SEP]` WordPiece ids of `text` (no padding, no truncation).
    pub fn tokenize(&self, text: &str) -> Result<Vec<u32>, TextError> {
        self.tokenizer
            .encode(text, None)
            .map_err(|e| TextError::Encode(format!("{text:?}: {e}")))
    }

    /// `BertModel` forward: `ids` `(B, L)` integer ids, `mask` `(B, L)` 0/1 → `last_hidden_state`
    /// `(B, L, 384)` f32.
    pub fn encode(&self, ids: &Tensor, mask: &Tensor) -> Result<Tensor, TextError> {
        with_composed_ops(|| self.encode_inner(ids, mask))
            .map_err(|e| TextError::Encode(e.to_string()))
    }

    fn encode_inner(&self, ids: &Tensor, mask: &Tensor) -> candle_core::Result<Tensor> {
        let (b, l) = ids.dims2()?;
        if mask.dims() != [b, l] {
            candle_core::bail!("mask {:?} vs ids {:?}", mask.dims(), ids.dims());
        }
        if l > self.max_pos {
            candle_core::bail!("{l} tokens exceed max_position_embeddings {}", self.max_pos);
        }
        let x = self
            .word
            .forward_ids(ids)?
            .broadcast_add(&self.pos.narrow(0, 0, l)?.unsqueeze(0)?)?
            .broadcast_add(&self.tok_type0)?;
        let mut x = self.emb_ln.forward(&x)?;
        let add = bert_mask(mask)?;
        for layer in &self.layers {
            x = layer.forward(&x, &add)?;
        }
        Ok(x)
    }

    /// Masked mean of `hidden` `(B, L, H)` over `mask` `(B, L)`, then L2-normalised rows.
    pub fn mean_pool_normalize(hidden: &Tensor, mask: &Tensor) -> Result<Tensor, TextError> {
        let f = || -> candle_core::Result<Tensor> {
            let m = mask.to_dtype(DType::F32)?.unsqueeze(2)?;
            let sum = hidden.broadcast_mul(&m)?.sum(1)?;
            let cnt = m.sum(1)?.clamp(1e-9, f64::MAX)?;
            let mean = sum.broadcast_div(&cnt)?;
            let norm = mean
                .sqr()?
                .sum_keepdim(D::Minus1)?
                .sqrt()?
                .clamp(1e-12, f64::MAX)?;
            mean.broadcast_div(&norm)
        };
        f().map_err(|e| TextError::Encode(e.to_string()))
    }

    /// Sentence embeddings (384-d, unit norm) of `texts`, one text at a time so each
    /// embedding depends on its text only (not on batch composition or padding).
    pub fn sentence_embeddings(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, TextError> {
        let mut out = Vec::with_capacity(texts.len());
        for t in texts {
            let ids = self.tokenize(t)?;
            let n = ids.len();
            let e = |e: candle_core::Error| TextError::Encode(format!("{t:?}: {e}"));
            let idt = Tensor::from_vec(ids, (1, n), &self.device).map_err(e)?;
            let mask = Tensor::ones((1, n), DType::F32, &self.device).map_err(e)?;
            let h = self.encode(&idt, &mask)?;
            let v = Self::mean_pool_normalize(&h, &mask)?;
            let row: Vec<f32> = v.squeeze(0).and_then(|r| r.to_vec1()).map_err(e)?;
            if row.iter().any(|x| !x.is_finite()) {
                return Err(TextError::Encode(format!("non-finite embedding for {t:?}")));
            }
            out.push(row);
        }
        Ok(out)
    }

    /// Sentence embeddings of many texts, computed in batches of equal token length (so no
    /// padding enters any row) and returned in input order. `progress(done)` is called after
    /// every batch. Equal to [`Self::sentence_embeddings`] up to GEMM summation order (tested
    /// ≤ 1e-5); deterministic for a given input list. This is what makes embedding the
    /// ~200 k caption sentences a matter of minutes rather than an hour.
    pub fn sentence_embeddings_batched(
        &self,
        texts: &[&str],
        max_batch: usize,
        progress: &mut dyn FnMut(usize),
    ) -> Result<Vec<Vec<f32>>, TextError> {
        let mut ids = Vec::with_capacity(texts.len());
        for t in texts {
            let mut v = self.tokenize(t)?;
            if v.len() > self.max_pos {
                // Keep [CLS] … and the final [SEP], as HF truncation does.
                let sep = *v.last().expect("non-empty");
                v.truncate(self.max_pos - 1);
                v.push(sep);
            }
            ids.push(v);
        }
        let mut order: Vec<usize> = (0..texts.len()).collect();
        order.sort_by_key(|&i| (ids[i].len(), i));
        let mut out = vec![Vec::new(); texts.len()];
        let mut done = 0;
        let mut at = 0;
        while at < order.len() {
            let n = ids[order[at]].len();
            let mut end = at;
            while end < order.len() && end - at < max_batch.max(1) && ids[order[end]].len() == n {
                end += 1;
            }
            let group = &order[at..end];
            let b = group.len();
            let e = |e: candle_core::Error| {
                TextError::Encode(format!("{:?} (+{} more): {e}", texts[group[0]], b - 1))
            };
            let flat: Vec<u32> = group.iter().flat_map(|&i| ids[i].iter().copied()).collect();
            let idt = Tensor::from_vec(flat, (b, n), &self.device).map_err(e)?;
            let mask = Tensor::ones((b, n), DType::F32, &self.device).map_err(e)?;
            let h = self.encode(&idt, &mask)?;
            let v = Self::mean_pool_normalize(&h, &mask)?;
            let rows: Vec<Vec<f32>> = v.to_vec2().map_err(e)?;
            for (&i, row) in group.iter().zip(rows) {
                if row.iter().any(|x| !x.is_finite()) {
                    return Err(TextError::Encode(format!(
                        "non-finite embedding for {:?}",
                        texts[i]
                    )));
                }
                out[i] = row;
            }
            done += b;
            progress(done);
            at = end;
        }
        Ok(out)
    }
}
