//! MiniLM-L6 (`all-MiniLM-L6-v2`, a 6-layer BERT, hidden 384) in candle, frozen.
//!
//! Loads `model.safetensors` (HF `BertModel` names: `embeddings.*`, `encoder.layer.N.*`,
//! no `bert.` prefix), `config.json` and `tokenizer.json` from the text-encoder folder that
//! [`vln_data::locate_text_encoder`] finds. [`MiniLm::encode`] returns `last_hidden_state`;
//! [`MiniLm::sentence_embeddings`] is the sentence-transformers pooling (masked mean, then
//! L2 normalisation). Inference only: no dropout, no pooler.

use crate::SemanticError;
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;
use std::path::{Path, PathBuf};
use vln_tasks::tokenize::InstructionTokenizer;

/// Width of MiniLM-L6 hidden states and sentence embeddings.
pub const MINILM_DIM: usize = 384;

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

/// `y = x Wᵀ + b` over the last dim, leading dims flattened into one GEMM.
struct Linear {
    w: Tensor,
    b: Tensor,
}

impl Linear {
    fn load(i: usize, o: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            w: vb.get((o, i), "weight")?,
            b: vb.get(o, "bias")?,
        })
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dims = x.dims().to_vec();
        let i = *dims.last().expect("rank >= 1");
        let lead: usize = dims[..dims.len() - 1].iter().product();
        let y = x
            .reshape((lead, i))?
            .matmul(&self.w.t()?)?
            .broadcast_add(&self.b)?;
        let mut out = dims;
        *out.last_mut().expect("rank >= 1") = self.w.dim(0)?;
        y.reshape(out)
    }
}

/// LayerNorm with a two-pass (centred) variance, as PyTorch computes it.
struct LayerNorm {
    w: Tensor,
    b: Tensor,
    eps: f64,
}

impl LayerNorm {
    fn load(n: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            w: vb.get(n, "weight")?,
            b: vb.get(n, "bias")?,
            eps,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_div(&(var + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.w)?
            .broadcast_add(&self.b)
    }
}

struct Layer {
    q: Linear,
    k: Linear,
    v: Linear,
    att_out: Linear,
    att_ln: LayerNorm,
    inter: Linear,
    out: Linear,
    out_ln: LayerNorm,
    heads: usize,
}

impl Layer {
    fn load(c: &BertConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let (h, i) = (c.hidden_size, c.intermediate_size);
        let a = vb.pp("attention");
        Ok(Self {
            q: Linear::load(h, h, a.pp("self").pp("query"))?,
            k: Linear::load(h, h, a.pp("self").pp("key"))?,
            v: Linear::load(h, h, a.pp("self").pp("value"))?,
            att_out: Linear::load(h, h, a.pp("output").pp("dense"))?,
            att_ln: LayerNorm::load(h, c.layer_norm_eps, a.pp("output").pp("LayerNorm"))?,
            inter: Linear::load(h, i, vb.pp("intermediate").pp("dense"))?,
            out: Linear::load(i, h, vb.pp("output").pp("dense"))?,
            out_ln: LayerNorm::load(h, c.layer_norm_eps, vb.pp("output").pp("LayerNorm"))?,
            heads: c.num_attention_heads,
        })
    }

    /// `mask`: additive `(B, 1, 1, L)`.
    fn forward(&self, x: &Tensor, mask: &Tensor) -> candle_core::Result<Tensor> {
        let (b, l, h) = x.dims3()?;
        let d = h / self.heads;
        let split = |t: Tensor| {
            t.reshape((b, l, self.heads, d))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = split(self.q.forward(x)?)?;
        let k = split(self.k.forward(x)?)?;
        let v = split(self.v.forward(x)?)?;
        let s = (q.matmul(&k.t()?)? / (d as f64).sqrt())?.broadcast_add(mask)?;
        let p = candle_nn::ops::softmax_last_dim(&s.contiguous()?)?;
        let ctx = p.matmul(&v)?.transpose(1, 2)?.reshape((b, l, h))?;
        let a = self.att_ln.forward(&(self.att_out.forward(&ctx)? + x)?)?;
        let f = self.out.forward(&self.inter.forward(&a)?.gelu_erf()?)?;
        self.out_ln.forward(&(f + a)?)
    }
}

/// The frozen MiniLM-L6 sentence encoder with its WordPiece tokenizer.
pub struct MiniLm {
    word: Tensor,
    pos: Tensor,
    tok_type0: Tensor,
    emb_ln: LayerNorm,
    layers: Vec<Layer>,
    max_pos: usize,
    tokenizer: InstructionTokenizer,
    device: Device,
    dir: PathBuf,
}

fn need(dir: &Path, name: &str) -> Result<PathBuf, SemanticError> {
    let p = dir.join(name);
    if p.is_file() {
        Ok(p)
    } else {
        Err(SemanticError::Missing {
            what: format!("text encoder file {name}"),
            path: p,
        })
    }
}

impl MiniLm {
    /// Loads `config.json`, `model.safetensors` and `tokenizer.json` from `dir` (CPU, f32).
    pub fn load(dir: &Path) -> Result<Self, SemanticError> {
        let cfg_path = need(dir, "config.json")?;
        let model_path = need(dir, "model.safetensors")?;
        let tok_path = need(dir, "tokenizer.json")?;
        let cfg_text = std::fs::read(&cfg_path).map_err(|e| SemanticError::io(&cfg_path, e))?;
        let c: BertConfig =
            serde_json::from_slice(&cfg_text).map_err(|e| SemanticError::Malformed {
                path: cfg_path.clone(),
                msg: e.to_string(),
            })?;
        if let Some(act) = &c.hidden_act {
            if act != "gelu" {
                return Err(SemanticError::Malformed {
                    path: cfg_path,
                    msg: format!("hidden_act {act:?} unsupported (expected gelu)"),
                });
            }
        }
        if c.hidden_size != MINILM_DIM
            || c.num_attention_heads == 0
            || !c.hidden_size.is_multiple_of(c.num_attention_heads)
        {
            return Err(SemanticError::Malformed {
                path: cfg_path,
                msg: format!(
                    "hidden_size {} / heads {}: expected {MINILM_DIM}",
                    c.hidden_size, c.num_attention_heads
                ),
            });
        }
        let device = Device::Cpu;
        let model_err = |e: candle_core::Error| SemanticError::Malformed {
            path: model_path.clone(),
            msg: e.to_string(),
        };
        // SAFETY: the weights file is opened read-only and not modified while mapped.
        let vb =
            unsafe { VarBuilder::from_mmaped_safetensors(&[&model_path], DType::F32, &device) }
                .map_err(model_err)?;
        let e = vb.pp("embeddings");
        let h = c.hidden_size;
        let word = e
            .get((c.vocab_size, h), "word_embeddings.weight")
            .map_err(model_err)?;
        let pos = e
            .get((c.max_position_embeddings, h), "position_embeddings.weight")
            .map_err(model_err)?;
        let tt = e
            .get((c.type_vocab_size, h), "token_type_embeddings.weight")
            .map_err(model_err)?;
        let tok_type0 = tt.get(0).map_err(model_err)?;
        let emb_ln = LayerNorm::load(h, c.layer_norm_eps, e.pp("LayerNorm")).map_err(model_err)?;
        let layers = (0..c.num_hidden_layers)
            .map(|i| Layer::load(&c, vb.pp("encoder").pp("layer").pp(i)))
            .collect::<candle_core::Result<Vec<_>>>()
            .map_err(model_err)?;
        let tokenizer =
            InstructionTokenizer::from_file(&tok_path).map_err(|e| SemanticError::Malformed {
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
    pub fn tokenize(&self, text: &str) -> Result<Vec<u32>, SemanticError> {
        self.tokenizer
            .encode(text, None)
            .map_err(|e| SemanticError::Encoder(e.to_string()))
    }

    /// `BertModel` forward: `ids` `(B, L)` integer ids, `mask` `(B, L)` 0/1 → `last_hidden_state`
    /// `(B, L, 384)` f32.
    pub fn encode(&self, ids: &Tensor, mask: &Tensor) -> Result<Tensor, SemanticError> {
        self.encode_inner(ids, mask)
            .map_err(|e| SemanticError::Encoder(e.to_string()))
    }

    fn encode_inner(&self, ids: &Tensor, mask: &Tensor) -> candle_core::Result<Tensor> {
        let (b, l) = ids.dims2()?;
        if mask.dims() != [b, l] {
            candle_core::bail!("mask {:?} vs ids {:?}", mask.dims(), ids.dims());
        }
        if l > self.max_pos {
            candle_core::bail!("{l} tokens exceed max_position_embeddings {}", self.max_pos);
        }
        let flat = ids.flatten_all()?.to_dtype(DType::U32)?;
        let h = self.word.dim(1)?;
        let x = self.word.index_select(&flat, 0)?.reshape((b, l, h))?;
        let x = x
            .broadcast_add(&self.pos.narrow(0, 0, l)?.unsqueeze(0)?)?
            .broadcast_add(&self.tok_type0)?;
        let mut x = self.emb_ln.forward(&x)?;
        let m = mask.to_dtype(DType::F32)?;
        let add = ((1.0 - m)? * -10000.0)?.reshape((b, 1, 1, l))?;
        for layer in &self.layers {
            x = layer.forward(&x, &add)?;
        }
        Ok(x)
    }

    /// Masked mean of `hidden` `(B, L, H)` over `mask` `(B, L)`, then L2-normalised rows.
    pub fn mean_pool_normalize(hidden: &Tensor, mask: &Tensor) -> Result<Tensor, SemanticError> {
        let f = || -> candle_core::Result<Tensor> {
            let m = mask.to_dtype(DType::F32)?.unsqueeze(2)?;
            let sum = hidden.broadcast_mul(&m)?.sum(1)?;
            let cnt = m.sum(1)?.clamp(1e-9, f64::MAX)?;
            let mean = sum.broadcast_div(&cnt)?;
            let norm = mean.sqr()?.sum_keepdim(1)?.sqrt()?.clamp(1e-12, f64::MAX)?;
            mean.broadcast_div(&norm)
        };
        f().map_err(|e| SemanticError::Encoder(e.to_string()))
    }

    /// Sentence embeddings (384-d, unit norm) of `texts`, one text at a time so each
    /// embedding depends on its text only (not on batch composition or padding).
    pub fn sentence_embeddings(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, SemanticError> {
        let mut out = Vec::with_capacity(texts.len());
        for t in texts {
            let ids = self.tokenize(t)?;
            let n = ids.len();
            let e = |e: candle_core::Error| SemanticError::Encoder(format!("{t:?}: {e}"));
            let idt = Tensor::from_vec(ids, (1, n), &self.device).map_err(e)?;
            let mask = Tensor::ones((1, n), DType::F32, &self.device).map_err(e)?;
            let h = self.encode(&idt, &mask)?;
            let v = Self::mean_pool_normalize(&h, &mask)?;
            let row: Vec<f32> = v.squeeze(0).and_then(|r| r.to_vec1()).map_err(e)?;
            if row.iter().any(|x| !x.is_finite()) {
                return Err(SemanticError::Encoder(format!(
                    "non-finite embedding for {t:?}"
                )));
            }
            out.push(row);
        }
        Ok(out)
    }
}
