//! Building blocks shared by the GridMM module graph: linear/LayerNorm/softmax that pick a fused
//! kernel at inference and a differentiable composition when gradients are tracked, BERT-style
//! post-LN layers (text encoder, LXRT cross layers), and PyTorch's pre-norm
//! `TransformerEncoderLayer` (panorama and grid encoders).
//!
//! Every `load` takes a `VarBuilder` positioned at the module's upstream state-dict path, so the
//! same code serves checkpoints (`weights`) and fresh `VarMap`s (training).

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

use crate::autograd;
use crate::fast::{self, Act};

/// Upstream BERT initialisation (`init_weights`): N(0, 0.02) weights, zero biases, unit LN
/// gains. Only used by builders that create variables (a `VarMap`); checkpoints ignore it.
pub(crate) const W_INIT: Init = Init::Randn {
    mean: 0.0,
    stdev: 0.02,
};

/// Runs `f` with candle's composed ops instead of the fused inference kernels on this thread.
///
/// The fused kernels agree with the composed ops up to summation order and their own `exp`/`erf`
/// (last bits). A frozen encoder whose outputs other artefacts were computed from (the MiniLM
/// features the shipped navigators were trained on) runs under this to keep its exact values.
pub fn with_composed_ops<R>(f: impl FnOnce() -> R) -> R {
    fast::with_composed(f)
}

/// True when the op must stay on the autograd tape.
fn tracks(ts: &[&Tensor]) -> bool {
    ts.iter().any(|t| t.track_op())
}

/// `y = x Wᵀ + b` on the last dim. Leading dims are flattened so that a batch is one GEMM.
///
/// A weight that is not a variable (checkpoints, detached tensors) is stored transposed,
/// `(in, out)` row-major, which the GEMM reads without repacking; `weight()` is then a view of
/// it. Variables keep their own storage so that gradients reach them.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    /// `weightᵀ`: contiguous for constants, a transposed view of a variable.
    weight_t: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn load(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", W_INIT)?;
        let bias = vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?;
        Self::from_parts(weight, Some(bias))
    }

    pub fn from_parts(weight: Tensor, bias: Option<Tensor>) -> Result<Self> {
        if weight.is_variable() {
            let weight_t = weight.t()?;
            Ok(Self {
                weight,
                weight_t,
                bias,
            })
        } else {
            let weight_t = weight.t()?.contiguous()?;
            Ok(Self {
                weight: weight_t.t()?,
                weight_t,
                bias,
            })
        }
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
    pub fn in_dim(&self) -> Result<usize> {
        self.weight.dim(1)
    }
    pub fn out_dim(&self) -> Result<usize> {
        self.weight.dim(0)
    }
}

impl Linear {
    /// `act(x Wᵀ + b + residual)`: one fused pass at inference, composed ops under autograd.
    pub fn forward_fused(&self, x: &Tensor, residual: Option<&Tensor>, act: Act) -> Result<Tensor> {
        if let Some(y) = fast::linear(x, &self.weight_t, self.bias.as_ref(), residual, act)? {
            return Ok(y);
        }
        let dims = x.dims().to_vec();
        let in_dim = *dims.last().expect("rank >= 1");
        let lead: usize = dims[..dims.len() - 1].iter().product();
        crate::flops::gemm(lead, self.weight.dim(0)?, in_dim);
        let y = x.reshape((lead, in_dim))?.matmul(&self.weight_t)?;
        let y = match &self.bias {
            Some(b) if autograd::applies(&[&y, b]) => autograd::bias_add(&y, b)?,
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out = dims;
        *out.last_mut().expect("rank >= 1") = self.weight.dim(0)?;
        let y = y.reshape(out)?;
        let y = match residual {
            Some(r) => (y + r)?,
            None => y,
        };
        match act {
            Act::None => Ok(y),
            Act::GeluErf if autograd::applies(&[&y]) => autograd::gelu_erf(&y),
            Act::GeluErf => y.gelu_erf(),
        }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_fused(x, None, Act::None)
    }
}

/// LayerNorm over the last dim with a two-pass (centred) variance, as PyTorch computes it;
/// tiny eps (1e-12) makes the one-pass E[x²]−E[x]² formula unsafe.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn load(size: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(size, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(size, "bias", Init::Const(0.0))?,
            eps,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(y) = fast::layer_norm(x, &self.weight, &self.bias, self.eps)? {
            return Ok(y);
        }
        if autograd::applies(&[x, &self.weight, &self.bias]) {
            return autograd::layer_norm(x, &self.weight, &self.bias, self.eps);
        }
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let xn = xc.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        xn.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

/// Softmax on the last dim: fused kernel at inference, differentiable ops under autograd.
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    if tracks(&[x]) && autograd::applies(&[x]) {
        autograd::softmax_last(x)
    } else if tracks(&[x]) {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(&x.contiguous()?)
    }
}

/// `nn.Embedding`: a row lookup (differentiable through `index_select`).
#[derive(Debug, Clone)]
pub struct Embedding {
    table: Tensor,
}

impl Embedding {
    pub fn load(n: usize, dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            table: vb.get_with_hints((n, dim), "weight", W_INIT)?,
        })
    }
    pub fn table(&self) -> &Tensor {
        &self.table
    }
    /// `ids` of any integer dtype and shape; returns `ids.shape + [dim]`.
    pub fn forward_ids(&self, ids: &Tensor) -> Result<Tensor> {
        let dims = ids.dims().to_vec();
        let flat = ids.flatten_all()?.to_dtype(DType::U32)?;
        let rows = self.table.index_select(&flat, 0)?;
        let mut out = dims;
        out.push(self.table.dim(1)?);
        rows.reshape(out)
    }
}

/// BERT-style additive mask `(1 − m)·−10000`, shape `(B, 1, 1, L)`, from a `(B, L)` 0/1 mask.
pub fn bert_mask(mask: &Tensor) -> Result<Tensor> {
    let (b, l) = mask.dims2()?;
    let m = mask.to_dtype(DType::F32)?;
    ((1.0 - m)? * -10000.0)?.reshape((b, 1, 1, l))
}

/// `nn.MultiheadAttention` key-padding mask: −inf where `mask == 0`, shape `(B, 1, 1, L)`.
pub fn key_padding_mask(mask: &Tensor) -> Result<Tensor> {
    let (b, l) = mask.dims2()?;
    let keep = mask.to_dtype(DType::U8)?; // nonzero = keep
    let zeros = Tensor::zeros((b, l), DType::F32, mask.device())?;
    let ninf = Tensor::full(f32::NEG_INFINITY, (b, l), mask.device())?;
    keep.where_cond(&zeros, &ninf)?.reshape((b, 1, 1, l))
}

/// (B, L, H) -> (B, heads, L, d)
fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, l, h) = x.dims3()?;
    x.reshape((b, l, heads, h / heads))?
        .transpose(1, 2)?
        .contiguous()
}

/// (B, heads, L, d) -> (B, L, H)
fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, nh, l, d) = x.dims4()?;
    x.transpose(1, 2)?.reshape((b, l, nh * d))
}

/// Multi-head scaled dot-product attention over projected q `(B, Lq, H)`, k, v `(B, Lk, H)`
/// (heads are `H/heads` slices of the last dim); `mask` is additive `(B, 1, 1, Lk)`, broadcast
/// over heads and queries. Returns the merged heads `(B, Lq, H)`.
pub fn sdpa(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    heads: usize,
) -> Result<Tensor> {
    if let Some(y) = fast::attention(q, k, v, mask, heads)? {
        return Ok(y);
    }
    let (q, k, v) = (
        split_heads(q, heads)?,
        split_heads(k, heads)?,
        split_heads(v, heads)?,
    );
    let d = q.dim(D::Minus1)?;
    let (bh, lq, lk) = (
        q.elem_count() / (q.dim(D::Minus2)? * d),
        q.dim(D::Minus2)?,
        k.dim(D::Minus2)?,
    );
    crate::flops::gemm(bh * lq, lk, d);
    crate::flops::gemm(bh * lq, d, lk);
    let scores = (q.matmul(&k.t()?)? / (d as f64).sqrt())?;
    let scores = match mask {
        Some(m) => scores.broadcast_add(m)?,
        None => scores,
    };
    merge_heads(&softmax_last(&scores)?.matmul(&v)?)
}

/// Key/value projections of a context, `(B, L, H)` each. Lets a caller project a fixed context
/// (the instruction) once per episode and reuse it every step.
#[derive(Debug, Clone)]
pub struct ProjectedKv {
    pub k: Tensor,
    pub v: Tensor,
}

impl ProjectedKv {
    /// Concatenates along the sequence axis (`[self ; other]`).
    pub fn cat(parts: &[&ProjectedKv]) -> Result<ProjectedKv> {
        let ks: Vec<&Tensor> = parts.iter().map(|p| &p.k).collect();
        let vs: Vec<&Tensor> = parts.iter().map(|p| &p.v).collect();
        Ok(ProjectedKv {
            k: Tensor::cat(&ks, 1)?,
            v: Tensor::cat(&vs, 1)?,
        })
    }
}

/// BERT `BertSelfAttention` / LXMERT `BertOutAttention` (query, key, value linears).
#[derive(Debug, Clone)]
pub struct QkvAttention {
    query: Linear,
    key: Linear,
    value: Linear,
    heads: usize,
}

impl QkvAttention {
    pub fn load(hidden: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            query: Linear::load(hidden, hidden, vb.pp("query"))?,
            key: Linear::load(hidden, hidden, vb.pp("key"))?,
            value: Linear::load(hidden, hidden, vb.pp("value"))?,
            heads,
        })
    }

    pub fn project_kv(&self, ctx: &Tensor) -> Result<ProjectedKv> {
        Ok(ProjectedKv {
            k: self.key.forward(ctx)?,
            v: self.value.forward(ctx)?,
        })
    }

    pub fn forward_kv(
        &self,
        x: &Tensor,
        kv: &ProjectedKv,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        sdpa(&self.query.forward(x)?, &kv.k, &kv.v, mask, self.heads)
    }

    pub fn forward(&self, x: &Tensor, ctx: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        self.forward_kv(x, &self.project_kv(ctx)?, mask)
    }
}

/// `BertSelfOutput`: dense, residual, post-LN.
#[derive(Debug, Clone)]
pub struct DenseResidualLn {
    dense: Linear,
    ln: LayerNorm,
}

impl DenseResidualLn {
    pub fn load(in_dim: usize, hidden: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            dense: Linear::load(in_dim, hidden, vb.pp("dense"))?,
            ln: LayerNorm::load(hidden, eps, vb.pp("LayerNorm"))?,
        })
    }
    pub fn forward(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        if crate::dropout::active() {
            // BertSelfOutput / BertOutput: LN(dropout(dense(x)) + residual).
            let y = crate::dropout::apply(&self.dense.forward(x)?)?;
            return self.ln.forward(&(y + residual)?);
        }
        self.ln
            .forward(&self.dense.forward_fused(x, Some(residual), Act::None)?)
    }
}

/// `BertAttention` (self) and `BertXAttention` (cross): attention + `BertSelfOutput`.
/// Upstream names the attention `self` in the former and `att` in the latter.
#[derive(Debug, Clone)]
pub struct BertAttentionBlock {
    att: QkvAttention,
    output: DenseResidualLn,
}

impl BertAttentionBlock {
    pub fn load(cfg: &BertDims, att_name: &str, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        Ok(Self {
            att: QkvAttention::load(h, cfg.num_attention_heads, vb.pp(att_name))?,
            output: DenseResidualLn::load(h, h, cfg.layer_norm_eps, vb.pp("output"))?,
        })
    }
    pub fn project_kv(&self, ctx: &Tensor) -> Result<ProjectedKv> {
        self.att.project_kv(ctx)
    }
    pub fn forward_kv(
        &self,
        x: &Tensor,
        kv: &ProjectedKv,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.output.forward(&self.att.forward_kv(x, kv, mask)?, x)
    }
    pub fn forward(&self, x: &Tensor, ctx: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        self.output.forward(&self.att.forward(x, ctx, mask)?, x)
    }
}

/// `BertIntermediate` + `BertOutput`: dense → GELU(erf) → dense, residual, post-LN.
#[derive(Debug, Clone)]
pub struct BertFfn {
    inter: Linear,
    output: DenseResidualLn,
}

impl BertFfn {
    pub fn load(cfg: &BertDims, inter_name: &str, out_name: &str, vb: VarBuilder) -> Result<Self> {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Self {
            inter: Linear::load(h, i, vb.pp(inter_name).pp("dense"))?,
            output: DenseResidualLn::load(i, h, cfg.layer_norm_eps, vb.pp(out_name))?,
        })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.output
            .forward(&self.inter.forward_fused(x, None, Act::GeluErf)?, x)
    }
}

/// The sizes of a BERT layer stack: GridMM's own encoders and any BERT checkpoint (e.g. the
/// frozen MiniLM text encoder) share the same layers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BertDims {
    pub hidden_size: usize,
    pub num_attention_heads: usize,
    pub intermediate_size: usize,
    pub layer_norm_eps: f64,
}

impl From<&crate::GridMMConfig> for BertDims {
    fn from(c: &crate::GridMMConfig) -> Self {
        BertDims {
            hidden_size: c.hidden_size,
            num_attention_heads: c.num_attention_heads,
            intermediate_size: c.intermediate_size,
            layer_norm_eps: c.layer_norm_eps,
        }
    }
}

/// `BertLayer`: post-LN self-attention + FFN (text encoder).
#[derive(Debug, Clone)]
pub struct BertLayer {
    attention: BertAttentionBlock,
    ffn: BertFfn,
}

impl BertLayer {
    pub fn load(cfg: &BertDims, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            attention: BertAttentionBlock::load(cfg, "self", vb.pp("attention"))?,
            ffn: BertFfn::load(cfg, "intermediate", "output", vb.clone())?,
        })
    }
    /// `mask`: additive BERT mask `(B,1,1,L)`.
    pub fn forward(&self, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let a = self.attention.forward(x, x, Some(mask))?;
        self.ffn.forward(&a)
    }
}

/// `GraphLXRTXLayer` without the language branch: visn cross-attends to the context, then
/// self-attends, then FFN (all post-LN, −10000 masks).
#[derive(Debug, Clone)]
pub struct GraphLxrtXLayer {
    visual_attention: BertAttentionBlock,
    visn_self_att: BertAttentionBlock,
    visn_ffn: BertFfn,
}

impl GraphLxrtXLayer {
    pub fn load(cfg: &crate::GridMMConfig, vb: VarBuilder) -> Result<Self> {
        let d = BertDims::from(cfg);
        Ok(Self {
            visual_attention: BertAttentionBlock::load(&d, "att", vb.pp("visual_attention"))?,
            visn_self_att: BertAttentionBlock::load(&d, "self", vb.pp("visn_self_att"))?,
            visn_ffn: BertFfn::load(&d, "visn_inter", "visn_output", vb.clone())?,
        })
    }
    pub fn project_ctx(&self, ctx: &Tensor) -> Result<ProjectedKv> {
        self.visual_attention.project_kv(ctx)
    }
    /// `ctx_kv`: projected context; `ctx_mask`/`visn_mask`: additive BERT masks.
    pub fn forward_kv(
        &self,
        ctx_kv: &ProjectedKv,
        ctx_mask: &Tensor,
        visn: &Tensor,
        visn_mask: &Tensor,
    ) -> Result<Tensor> {
        let sp = crate::prof::span("xlayer.cross_att");
        let x = self
            .visual_attention
            .forward_kv(visn, ctx_kv, Some(ctx_mask))?;
        drop(sp);
        let sp = crate::prof::span("xlayer.self_att");
        let x = self.visn_self_att.forward(&x, &x, Some(visn_mask))?;
        drop(sp);
        let _sp = crate::prof::span("xlayer.ffn");
        self.visn_ffn.forward(&x)
    }
}

/// Context of a cross-modal encoder: either raw embeddings, or raw embeddings followed by a part
/// whose per-layer projections were computed before (e.g. the instruction, once per episode).
pub enum CrossContext<'a> {
    Raw(&'a Tensor),
    Cached(&'a [ProjectedKv]),
    RawThenCached {
        raw: &'a Tensor,
        cached: &'a [ProjectedKv],
    },
}

/// `CrossmodalEncoder`: a stack of `GraphLXRTXLayer` under `x_layers.N`.
#[derive(Debug, Clone)]
pub struct CrossmodalEncoder {
    x_layers: Vec<GraphLxrtXLayer>,
}

impl CrossmodalEncoder {
    pub fn load(cfg: &crate::GridMMConfig, n_layers: usize, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("x_layers");
        let x_layers = (0..n_layers)
            .map(|i| GraphLxrtXLayer::load(cfg, vb.pp(i)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { x_layers })
    }

    /// Per-layer context projections of `ctx` (to be passed as `CrossContext::RawThenCached`).
    pub fn project_ctx(&self, ctx: &Tensor) -> Result<Vec<ProjectedKv>> {
        self.x_layers.iter().map(|l| l.project_ctx(ctx)).collect()
    }

    /// `ctx_mask`, `visn_mask`: (B, L) 0/1 masks; `ctx_mask` covers the whole context.
    pub fn forward(
        &self,
        ctx: CrossContext<'_>,
        ctx_mask: &Tensor,
        visn: &Tensor,
        visn_mask: &Tensor,
    ) -> Result<Tensor> {
        let ctx_m = bert_mask(ctx_mask)?;
        let visn_m = bert_mask(visn_mask)?;
        let mut x = visn.clone();
        for (i, layer) in self.x_layers.iter().enumerate() {
            let kv = match &ctx {
                CrossContext::Raw(c) => layer.project_ctx(c)?,
                CrossContext::Cached(cached) => cached
                    .get(i)
                    .ok_or_else(|| {
                        candle_core::Error::Msg(format!(
                            "cached context has {} layers, need {}",
                            cached.len(),
                            i + 1
                        ))
                    })?
                    .clone(),
                CrossContext::RawThenCached { raw, cached } => {
                    let kv = cached.get(i).ok_or_else(|| {
                        candle_core::Error::Msg(format!(
                            "cached context has {} layers, need {}",
                            cached.len(),
                            i + 1
                        ))
                    })?;
                    if raw.dim(1)? == 0 {
                        kv.clone()
                    } else {
                        let _sp = crate::prof::span("xlayer.ctx_kv_proj");
                        ProjectedKv::cat(&[&layer.project_ctx(raw)?, kv])?
                    }
                }
            };
            x = layer.forward_kv(&kv, &ctx_m, &x, &visn_m)?;
        }
        Ok(x)
    }
}

/// PyTorch `TransformerEncoderLayer` with `normalize_before=True` (upstream
/// `models/transformer.py`): fused `in_proj` (rows q, k, v), norm1/norm2 with eps 1e-5.
#[derive(Debug, Clone)]
pub struct PreNormEncoderLayer {
    in_proj: Linear,
    out_proj: Linear,
    linear1: Linear,
    linear2: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
    heads: usize,
}

/// eps of `nn.LayerNorm` defaults, used by norm1/norm2 of the pre-norm layers.
pub const TORCH_LN_EPS: f64 = 1e-5;

impl PreNormEncoderLayer {
    pub fn load(cfg: &crate::GridMMConfig, vb: VarBuilder) -> Result<Self> {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        let att = vb.pp("self_attn");
        let in_w = att.get_with_hints((3 * h, h), "in_proj_weight", W_INIT)?;
        let in_b = att.get_with_hints(3 * h, "in_proj_bias", Init::Const(0.0))?;
        Ok(Self {
            in_proj: Linear::from_parts(in_w, Some(in_b))?,
            out_proj: Linear::load(h, h, att.pp("out_proj"))?,
            linear1: Linear::load(h, i, vb.pp("linear1"))?,
            linear2: Linear::load(i, h, vb.pp("linear2"))?,
            norm1: LayerNorm::load(h, TORCH_LN_EPS, vb.pp("norm1"))?,
            norm2: LayerNorm::load(h, TORCH_LN_EPS, vb.pp("norm2"))?,
            heads: cfg.num_attention_heads,
        })
    }

    /// `kpm`: additive key-padding mask (0 / −inf), `(B,1,1,L)`.
    pub fn forward(&self, x: &Tensor, kpm: &Tensor) -> Result<Tensor> {
        let h = x.dim(D::Minus1)?;
        let xn = self.norm1.forward(x)?;
        let qkv = self.in_proj.forward(&xn)?;
        let q = qkv.narrow(D::Minus1, 0, h)?;
        let k = qkv.narrow(D::Minus1, h, h)?;
        let v = qkv.narrow(D::Minus1, 2 * h, h)?;
        let a = sdpa(&q, &k, &v, Some(kpm), self.heads)?;
        if crate::dropout::active() {
            // PyTorch's layer: x + dropout1(attention), x + dropout2(FFN) (and a dropout
            // inside the FFN, after the activation).
            let x = (x + crate::dropout::apply(&self.out_proj.forward(&a)?)?)?;
            let f = self
                .linear1
                .forward_fused(&self.norm2.forward(&x)?, None, Act::GeluErf)?;
            let f = self.linear2.forward(&crate::dropout::apply(&f)?)?;
            return x + crate::dropout::apply(&f)?;
        }
        let x = self.out_proj.forward_fused(&a, Some(x), Act::None)?;
        let f = self
            .linear1
            .forward_fused(&self.norm2.forward(&x)?, None, Act::GeluErf)?;
        self.linear2.forward_fused(&f, Some(&x), Act::None)
    }
}

/// `TransformerEncoder(layers, norm=LayerNorm(eps=1e-12))` as built by
/// `create_transformer_encoder(..., norm=True)`.
#[derive(Debug, Clone)]
pub struct PreNormEncoder {
    layers: Vec<PreNormEncoderLayer>,
    norm: LayerNorm,
}

impl PreNormEncoder {
    pub fn load(cfg: &crate::GridMMConfig, n_layers: usize, vb: VarBuilder) -> Result<Self> {
        let lvb = vb.pp("layers");
        let layers = (0..n_layers)
            .map(|i| PreNormEncoderLayer::load(cfg, lvb.pp(i)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            layers,
            norm: LayerNorm::load(cfg.hidden_size, 1e-12, vb.pp("norm"))?,
        })
    }

    /// `mask`: (B, L) 0/1 validity mask (converted to a −inf key-padding mask).
    pub fn forward(&self, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let kpm = key_padding_mask(mask)?;
        let mut x = x.clone();
        for l in &self.layers {
            x = l.forward(&x, &kpm)?;
        }
        self.norm.forward(&x)
    }
}

/// `ClsPrediction`: Linear → ReLU → LayerNorm(1e-12) → Linear(·, 1), under `net.{0,2,3}`.
#[derive(Debug, Clone)]
pub struct ClsPrediction {
    l0: Linear,
    ln: LayerNorm,
    l3: Linear,
}

impl ClsPrediction {
    pub fn load(hidden: usize, input: usize, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("net");
        Ok(Self {
            l0: Linear::load(input, hidden, vb.pp(0))?,
            ln: LayerNorm::load(hidden, 1e-12, vb.pp(2))?,
            l3: Linear::load(hidden, 1, vb.pp(3))?,
        })
    }
}

impl Module for ClsPrediction {
    /// (..., input) -> (..., 1)
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.l3
            .forward(&self.ln.forward(&self.l0.forward(x)?.relu()?)?)
    }
}

/// `nn.Sequential(nn.Linear(in, H), BertLayerNorm(H, 1e-12))` under `.0` / `.1`.
#[derive(Debug, Clone)]
pub struct LinearLn {
    linear: Linear,
    ln: LayerNorm,
}

impl LinearLn {
    pub fn load(in_dim: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            linear: Linear::load(in_dim, hidden, vb.pp(0))?,
            ln: LayerNorm::load(hidden, 1e-12, vb.pp(1))?,
        })
    }
}

impl Module for LinearLn {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.ln.forward(&self.linear.forward(x)?)
    }
}
