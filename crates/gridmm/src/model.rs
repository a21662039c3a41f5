//! The GridMM navigation model (`GlocalTextPathNavCMT`, DART fork) as a candle module graph.
//!
//! Field names and `VarBuilder` paths mirror the upstream state dict (after stripping
//! `module.vln_bert.`), so `weights` can load official checkpoints and a `VarMap` builder gives
//! a trainable model with the same names. Dropout is omitted (inference semantics). The three
//! entry points mirror upstream's `forward(mode=...)`: language, panorama and navigation.

use std::collections::{HashMap, HashSet};

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;

use crate::error::{GridMMError, Result};
use crate::grid::{aggregate_cells, CellAssignment, GridPadding, GridPatches, GridReadout};
use crate::nn::{
    BertLayer, ClsPrediction, CrossContext, CrossmodalEncoder, Embedding, LayerNorm, Linear,
    LinearLn, PreNormEncoder, ProjectedKv,
};
use crate::GridMMConfig;

/// `BertEmbeddings`: word + position + token type (0), LayerNorm (config eps).
#[derive(Debug, Clone)]
pub struct TextEmbeddings {
    word_embeddings: Embedding,
    position_embeddings: Embedding,
    token_type_embeddings: Embedding,
    layer_norm: LayerNorm,
}

impl TextEmbeddings {
    fn load(cfg: &GridMMConfig, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        Ok(Self {
            word_embeddings: Embedding::load(cfg.vocab_size, h, vb.pp("word_embeddings"))?,
            position_embeddings: Embedding::load(
                cfg.max_position_embeddings,
                h,
                vb.pp("position_embeddings"),
            )?,
            token_type_embeddings: Embedding::load(
                cfg.type_vocab_size,
                h,
                vb.pp("token_type_embeddings"),
            )?,
            layer_norm: LayerNorm::load(h, cfg.layer_norm_eps, vb.pp("LayerNorm"))?,
        })
    }
}

/// `ImageEmbeddings` as used by `forward_panorama_per_step`.
#[derive(Debug, Clone)]
pub struct ImageEmbeddings {
    view: ViewEmbedding,
    loc_linear: Linear,
    loc_layer_norm: LayerNorm,
    /// Only when objects have their own width (`obj_feat_size != image_feat_size`).
    obj: Option<(Linear, LayerNorm)>,
    nav_type_embedding: Embedding,
    layer_norm: LayerNorm,
    pano_encoder: Option<PreNormEncoder>,
}

impl ImageEmbeddings {
    fn load(cfg: &GridMMConfig, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        let obj = if cfg.obj_feat_size > 0 && cfg.obj_feat_size != cfg.image_feat_size {
            Some((
                Linear::load(cfg.obj_feat_size, h, vb.pp("obj_linear"))?,
                LayerNorm::load(h, 1e-12, vb.pp("obj_layer_norm"))?,
            ))
        } else {
            None
        };
        Ok(Self {
            view: ViewEmbedding::load(cfg, vb.clone())?,
            loc_linear: Linear::load(cfg.angle_feat_size + 3, h, vb.pp("loc_linear"))?,
            loc_layer_norm: LayerNorm::load(h, 1e-12, vb.pp("loc_layer_norm"))?,
            obj,
            nav_type_embedding: Embedding::load(3, h, vb.pp("nav_type_embedding"))?,
            layer_norm: LayerNorm::load(h, 1e-12, vb.pp("layer_norm"))?,
            pano_encoder: if cfg.num_pano_layers > 0 {
                Some(PreNormEncoder::load(
                    cfg,
                    cfg.num_pano_layers,
                    vb.pp("pano_encoder"),
                )?)
            } else {
                None
            },
        })
    }
}

/// The view features' embedding: upstream's `img_layer_norm(img_linear(x))`, or with
/// [`GridMMConfig::image_feat_groups`] the sum of one `Linear` + LayerNorm per column group.
#[derive(Debug, Clone)]
enum ViewEmbedding {
    Single(Linear, LayerNorm),
    /// `(first column, width, linear, norm)` per group.
    Groups(Vec<(usize, usize, Linear, LayerNorm)>),
}

impl ViewEmbedding {
    fn load(cfg: &GridMMConfig, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        if cfg.image_feat_groups.is_empty() {
            return Ok(ViewEmbedding::Single(
                Linear::load(cfg.image_feat_size, h, vb.pp("img_linear"))?,
                LayerNorm::load(h, 1e-12, vb.pp("img_layer_norm"))?,
            ));
        }
        let mut groups = Vec::with_capacity(cfg.image_feat_groups.len());
        let mut at = 0;
        for (g, &w) in cfg.image_feat_groups.iter().enumerate() {
            // An all-zero group (a view without detections) maps to the bias alone; a random
            // bias keeps its LayerNorm input at the scale of the others (a zero bias would give
            // LayerNorm a zero-variance row and gradients of 1/sqrt(eps)).
            let lin = vb.pp(format!("img_group_linear.{g}"));
            let weight = lin.get_with_hints((h, w), "weight", crate::nn::W_INIT)?;
            let bias = lin.get_with_hints(h, "bias", crate::nn::W_INIT)?;
            groups.push((
                at,
                w,
                Linear::from_parts(weight, Some(bias))?,
                LayerNorm::load(h, 1e-12, vb.pp(format!("img_group_layer_norm.{g}")))?,
            ));
            at += w;
        }
        Ok(ViewEmbedding::Groups(groups))
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            ViewEmbedding::Single(lin, ln) => Ok(ln.forward(&lin.forward(x)?)?),
            ViewEmbedding::Groups(groups) => {
                let mut sum: Option<Tensor> = None;
                for (at, w, lin, ln) in groups {
                    let xg = x.narrow(candle_core::D::Minus1, *at, *w)?.contiguous()?;
                    let e = ln.forward(&lin.forward(&xg)?)?;
                    sum = Some(match sum {
                        Some(s) => (s + e)?,
                        None => e,
                    });
                }
                Ok(sum.expect("validated: at least one group"))
            }
        }
    }
}

/// `LocalVPEncoder`: viewpoint position embedding + the fusion `CrossmodalEncoder`.
#[derive(Debug, Clone)]
pub struct LocalEncoder {
    vp_pos_embeddings: LinearLn,
    encoder: CrossmodalEncoder,
}

/// `GlobalMapEncoder` (GridMM has no `.encoder` here; `sprel_linear` is loaded, never used).
#[derive(Debug, Clone)]
pub struct GlobalEncoder {
    gmap_pos_embeddings: LinearLn,
    gmap_step_embeddings: Embedding,
    #[allow(dead_code)]
    sprel_linear: Option<Linear>,
}

/// `GlocalTextPathNavCMT`.
#[derive(Debug, Clone)]
pub struct GridMM {
    cfg: GridMMConfig,
    device: Device,
    embeddings: TextEmbeddings,
    /// Projection of external text-encoder features (only when `text_feature_size > 0`).
    text_in: Option<Linear>,
    lang_encoder: Vec<BertLayer>,
    img_embeddings: ImageEmbeddings,
    local_encoder: LocalEncoder,
    global_encoder: GlobalEncoder,
    global_sap_head: ClsPrediction,
    local_sap_head: ClsPrediction,
    grid_sap_head: ClsPrediction,
    grid_encoder: PreNormEncoder,
    grid_txt_encoder: CrossmodalEncoder,
    grid_pos_embeddings: LinearLn,
    text_proj: Linear,
    grid_proj: Linear,
    sap_fuse_linear: Option<ClsPrediction>,
    og_head: Option<ClsPrediction>,
    /// `(1,)`, only with `og_text_match`: the weight of the name-match term in `obj_logits`.
    og_match_scale: Option<Tensor>,
}

/// Inputs of [`GridMM::forward_panorama`] (one panorama per batch item).
#[derive(Debug, Clone)]
pub struct PanoramaInputs {
    /// `(B, Nv, image_feat_size)`, candidates first.
    pub view_img_fts: Tensor,
    /// `(B, No, obj_feat_size)` or `None` (R2R).
    pub obj_img_fts: Option<Tensor>,
    /// `(B, L, angle_feat_size + 3)`, L = max(view_len + obj_len).
    pub loc_fts: Tensor,
    /// `(B, L)` ints: 0 view, 1 navigable, 2 object.
    pub nav_types: Tensor,
    pub view_lens: Vec<usize>,
    /// Per item; ignored when `obj_img_fts` is `None`.
    pub obj_lens: Vec<usize>,
}

/// Instruction-side tensors of navigation that stay fixed for an episode: computing them once
/// (`GridMM::text_context`) and reusing them every step saves the text projections.
#[derive(Debug, Clone)]
pub struct TextContext {
    /// `(B, L, H)` from `forward_language`.
    pub txt_embeds: Tensor,
    /// `(B, L)` u8.
    pub txt_masks: Tensor,
    /// `text_proj(txt_embeds)`, `(B, L, grid_feat_size)` (all padded tokens, as upstream).
    pub text_keys: Tensor,
    grid_txt_kv: Vec<ProjectedKv>,
    local_txt_kv: Vec<ProjectedKv>,
    /// `(B, text_feature_size)`: unit-norm masked mean of the external text features (see
    /// [`Self::with_text_features`]); the instruction side of `og_text_match`.
    pub sentence: Option<Tensor>,
}

impl TextContext {
    /// Keeps the batch items `idx` (in that order), e.g. when finished episodes leave the batch.
    /// Note: upstream's relevance uses every padded token, so the padded length is kept as is.
    pub fn select(&self, idx: &[usize]) -> Result<Self> {
        let ids = Tensor::new(
            idx.iter().map(|&i| i as u32).collect::<Vec<_>>().as_slice(),
            self.txt_embeds.device(),
        )?;
        let sel = |t: &Tensor| t.index_select(&ids, 0);
        let sel_kv = |v: &[ProjectedKv]| -> candle_core::Result<Vec<ProjectedKv>> {
            v.iter()
                .map(|kv| {
                    Ok(ProjectedKv {
                        k: sel(&kv.k)?,
                        v: sel(&kv.v)?,
                    })
                })
                .collect()
        };
        Ok(Self {
            txt_embeds: sel(&self.txt_embeds)?,
            txt_masks: sel(&self.txt_masks)?,
            text_keys: sel(&self.text_keys)?,
            grid_txt_kv: sel_kv(&self.grid_txt_kv)?,
            local_txt_kv: sel_kv(&self.local_txt_kv)?,
            sentence: self.sentence.as_ref().map(sel).transpose()?,
        })
    }

    /// Stacks contexts of equal padded length along the batch axis (lockstep batching of
    /// episodes encoded one by one). Unequal lengths are refused: upstream's relevance reads
    /// every padded token, so padding one instruction to another's length would change it.
    pub fn stack(parts: &[&TextContext]) -> Result<Self> {
        let Some(first) = parts.first() else {
            return Err(GridMMError::Input("no text contexts to stack".into()));
        };
        let l = first.txt_embeds.dim(1)?;
        if let Some(p) = parts.iter().find(|p| p.txt_embeds.dim(1).ok() != Some(l)) {
            return Err(GridMMError::Input(format!(
                "text contexts of {} and {l} tokens cannot share a batch",
                p.txt_embeds.dim(1)?
            )));
        }
        let cat = |f: &dyn Fn(&TextContext) -> &Tensor| -> candle_core::Result<Tensor> {
            Tensor::cat(&parts.iter().map(|p| f(p)).collect::<Vec<_>>(), 0)
        };
        let cat_kv = |f: &dyn Fn(&TextContext) -> &[ProjectedKv]| -> Result<Vec<ProjectedKv>> {
            (0..f(first).len())
                .map(|layer| {
                    Ok(ProjectedKv {
                        k: cat(&|p| &f(p)[layer].k)?,
                        v: cat(&|p| &f(p)[layer].v)?,
                    })
                })
                .collect()
        };
        let sentence = match first.sentence {
            Some(_) => {
                let s: Option<Vec<&Tensor>> = parts.iter().map(|p| p.sentence.as_ref()).collect();
                let s = s.ok_or_else(|| {
                    GridMMError::Input("some text contexts lack a sentence vector".into())
                })?;
                Some(Tensor::cat(&s, 0)?)
            }
            None => None,
        };
        Ok(Self {
            txt_embeds: cat(&|p| &p.txt_embeds)?,
            txt_masks: cat(&|p| &p.txt_masks)?,
            text_keys: cat(&|p| &p.text_keys)?,
            grid_txt_kv: cat_kv(&|p| &p.grid_txt_kv)?,
            local_txt_kv: cat_kv(&|p| &p.local_txt_kv)?,
            sentence,
        })
    }

    /// Keeps the instruction's sentence vector: the masked mean of the external text features
    /// `feats` `(B, L, D)`, L2-normalised (sentence-transformers pooling).
    pub fn with_text_features(mut self, feats: &Tensor, txt_masks: &Tensor) -> Result<Self> {
        let m = txt_masks.to_dtype(DType::F32)?.unsqueeze(2)?;
        let sum = feats.broadcast_mul(&m)?.sum(1)?;
        let mean = sum.broadcast_div(&m.sum(1)?.clamp(1e-9, f64::INFINITY)?)?;
        let norm = mean
            .sqr()?
            .sum_keepdim(1)?
            .sqrt()?
            .clamp(1e-12, f64::INFINITY)?;
        self.sentence = Some(mean.broadcast_div(&norm)?);
        Ok(self)
    }

    pub fn batch_size(&self) -> Result<usize> {
        Ok(self.txt_embeds.dim(0)?)
    }
}

/// Grid memory of one batch item, as raw patch features or with their relevance cached.
#[derive(Debug, Clone)]
pub enum GridFeatures {
    /// `(P, grid_feat_size)` raw (CLIP) patch features; scored on every call, like upstream.
    Raw(Tensor),
    /// Features with their relevance, kept by the caller (see [`GridMM::project_grid_patches`]).
    Projected(GridPatches),
}

/// Grid inputs of one batch item.
#[derive(Debug, Clone)]
pub struct GridItem {
    pub features: GridFeatures,
    /// Cell id per patch at this step (`0..grid_cells`, −1 = invalid patch).
    pub cell_ids: Vec<i64>,
    /// Additive log-prior per patch for the intra-cell softmax: DART's read-side decay, as
    /// `dart::log_prior` of each slot's weight (`None` = GridMM baseline).
    pub log_priors: Option<Vec<f32>>,
}

/// Inputs of [`GridMM::forward_navigation`] (names as upstream's batch dict; masks any dtype,
/// nonzero = true). `gmap_pair_dists` is not taken: GridMM ignores it.
#[derive(Debug, Clone)]
pub struct NavigationInputs {
    /// `(B, N, H)`: [STOP]=0, visited, unvisited node embeddings.
    pub gmap_img_embeds: Tensor,
    /// `(B, N)` ints < `max_action_steps`.
    pub gmap_step_ids: Tensor,
    /// `(B, N, angle_feat_size + 3)`.
    pub gmap_pos_fts: Tensor,
    pub gmap_masks: Tensor,
    pub gmap_visited_masks: Tensor,
    /// Node ids per item (`None` for STOP and padding), length N each.
    pub gmap_vpids: Vec<Vec<Option<String>>>,
    /// `(B, M, H)` = [zeros ; pano_embeds].
    pub vp_img_embeds: Tensor,
    /// `(B, M, 2·angle_feat_size + 6)`.
    pub vp_pos_fts: Tensor,
    pub vp_masks: Tensor,
    pub vp_nav_masks: Tensor,
    /// `(B, M)` object-token mask (REVERIE) or `None`.
    pub vp_obj_masks: Option<Tensor>,
    /// `(B, M)`: [`GridMM::object_text_match`] at the object tokens, 0 elsewhere; required
    /// when the config sets `og_text_match`, ignored otherwise.
    pub vp_obj_text_match: Option<Tensor>,
    /// Candidate node id per local token (`None` for STOP/non-candidates), length M each.
    pub vp_cand_vpids: Vec<Vec<Option<String>>>,
    pub grid: Vec<GridItem>,
    /// `(B, grid_cells, 5)`.
    pub gridmap_pos_fts: Tensor,
    /// Cell-mask padding: upstream's (parity with its batches) or masked (lockstep batches
    /// that equal batch 1). The same at batch 1.
    pub grid_padding: GridPadding,
}

/// Outputs of [`GridMM::forward_navigation`]; masked logits are −inf.
#[derive(Debug, Clone)]
pub struct NavigationOutputs {
    pub gmap_embeds: Tensor,
    pub vp_embeds: Tensor,
    pub global_logits: Tensor,
    pub local_logits: Tensor,
    /// DUET fusion of global and local logits over the graph nodes, `(B, N)`.
    pub fused_logits: Tensor,
    pub obj_logits: Option<Tensor>,
    /// Training auxiliary of GridMM (unused at inference), `(B, N)`.
    pub grid_logits: Tensor,
    /// `sigmoid(sap_fuse_linear(...))`, `(B, 1)` (0.5 without `glocal_fuse`).
    pub fuse_weights: Tensor,
    /// The grid cells the model saw (kept cells per item, their masks).
    pub grid_cells: Vec<Vec<usize>>,
    pub grid_masks: Tensor,
}

fn u8_mask(t: &Tensor) -> Result<Tensor> {
    Ok(t.ne(&t.zeros_like()?)?.to_dtype(DType::U8)?)
}

/// `x` with −inf where `fill` (u8) is nonzero.
fn masked_neg_inf(x: &Tensor, fill: &Tensor) -> Result<Tensor> {
    let ninf = Tensor::full(f32::NEG_INFINITY, x.shape(), x.device())?;
    Ok(fill.where_cond(&ninf, x)?)
}

/// Upstream `gen_seq_masks`: `(B, max(lens))` u8.
fn seq_masks(lens: &[usize], device: &Device) -> Result<Tensor> {
    let l = lens.iter().copied().max().unwrap_or(0);
    let v: Vec<u8> = lens
        .iter()
        .flat_map(|&n| (0..l).map(move |t| (t < n) as u8))
        .collect();
    Ok(Tensor::from_vec(v, (lens.len(), l), device)?)
}

impl GridMM {
    /// Builds the module graph; `vb` must be at the `GlocalTextPathNavCMT` root (names without
    /// `vln_bert.`). Works with any backend: checkpoint tensors, `VarMap` (training), zeros.
    pub fn new(cfg: &GridMMConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let h = cfg.hidden_size;
        let lvb = vb.pp("lang_encoder").pp("layer");
        let lang_encoder = (0..cfg.num_l_layers)
            .map(|i| BertLayer::load(&cfg.into(), lvb.pp(i)))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let le = vb.pp("local_encoder");
        let ge = vb.pp("global_encoder");
        Ok(Self {
            cfg: cfg.clone(),
            device: vb.device().clone(),
            embeddings: TextEmbeddings::load(cfg, vb.pp("embeddings"))?,
            text_in: if cfg.text_feature_size > 0 {
                Some(Linear::load(cfg.text_feature_size, h, vb.pp("text_in"))?)
            } else {
                None
            },
            lang_encoder,
            img_embeddings: ImageEmbeddings::load(cfg, vb.pp("img_embeddings"))?,
            local_encoder: LocalEncoder {
                vp_pos_embeddings: LinearLn::load(
                    cfg.angle_feat_size * 2 + 6,
                    h,
                    le.pp("vp_pos_embeddings"),
                )?,
                encoder: CrossmodalEncoder::load(cfg, cfg.num_x_layers, le.pp("encoder"))?,
            },
            global_encoder: GlobalEncoder {
                gmap_pos_embeddings: LinearLn::load(
                    cfg.angle_feat_size + 3,
                    h,
                    ge.pp("gmap_pos_embeddings"),
                )?,
                gmap_step_embeddings: Embedding::load(
                    cfg.max_action_steps,
                    h,
                    ge.pp("gmap_step_embeddings"),
                )?,
                sprel_linear: if cfg.graph_sprels {
                    Some(Linear::load(1, 1, ge.pp("sprel_linear"))?)
                } else {
                    None
                },
            },
            global_sap_head: ClsPrediction::load(h, h, vb.pp("global_sap_head"))?,
            local_sap_head: ClsPrediction::load(h, h, vb.pp("local_sap_head"))?,
            grid_sap_head: ClsPrediction::load(h, h, vb.pp("grid_sap_head"))?,
            grid_encoder: PreNormEncoder::load(cfg, 1, vb.pp("grid_encoder"))?,
            grid_txt_encoder: CrossmodalEncoder::load(cfg, 1, vb.pp("grid_txt_encoder"))?,
            grid_pos_embeddings: LinearLn::load(5, h, vb.pp("grid_pos_embeddings"))?,
            text_proj: Linear::load(h, cfg.grid_feat_size, vb.pp("text_proj"))?,
            grid_proj: Linear::load(cfg.grid_feat_size, h, vb.pp("grid_proj"))?,
            sap_fuse_linear: if cfg.glocal_fuse {
                Some(ClsPrediction::load(h, 2 * h, vb.pp("sap_fuse_linear"))?)
            } else {
                None
            },
            og_head: if cfg.obj_feat_size > 0 {
                Some(ClsPrediction::load(h, h, vb.pp("og_head"))?)
            } else {
                None
            },
            // Initialised at 10: a cosine gap of 0.2 between two names is then 2 nats, so the
            // term matters from the first step instead of after thousands of AdamW steps.
            og_match_scale: if cfg.og_text_match {
                Some(vb.get_with_hints(1, "og_match_scale", candle_nn::Init::Const(10.0))?)
            } else {
                None
            },
        })
    }

    /// Loads a checkpoint (zip `.pt` or `.safetensors`) with strict checks; see [`crate::weights`].
    pub fn load(cfg: &GridMMConfig, path: &std::path::Path, device: &Device) -> Result<Self> {
        crate::weights::load_model(cfg, path, device)
    }

    pub fn config(&self) -> &GridMMConfig {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// `forward_text`: `txt_ids` `(B, L)` ints, `txt_masks` `(B, L)` → `txt_embeds` `(B, L, H)`.
    pub fn forward_language(&self, txt_ids: &Tensor, txt_masks: &Tensor) -> Result<Tensor> {
        let (b, l) = txt_ids.dims2()?;
        if l > self.cfg.max_position_embeddings {
            return Err(GridMMError::Input(format!(
                "{l} tokens exceed max_position_embeddings {}",
                self.cfg.max_position_embeddings
            )));
        }
        if txt_masks.dims() != [b, l] {
            return Err(GridMMError::Input(format!(
                "txt_masks {:?} vs txt_ids {:?}",
                txt_masks.dims(),
                txt_ids.dims()
            )));
        }
        let words = self.embeddings.word_embeddings.forward_ids(txt_ids)?;
        self.encode_text_tokens(words, txt_masks)
    }

    /// Like [`Self::forward_language`] for a model whose instruction comes from a frozen
    /// external encoder: `feats` `(B, L, text_feature_size)` replace the word embeddings.
    pub fn forward_text_features(&self, feats: &Tensor, txt_masks: &Tensor) -> Result<Tensor> {
        let Some(text_in) = &self.text_in else {
            return Err(GridMMError::Input(
                "this model takes token ids (text_feature_size = 0)".into(),
            ));
        };
        let (b, l, f) = feats.dims3()?;
        if f != self.cfg.text_feature_size || txt_masks.dims() != [b, l] {
            return Err(GridMMError::Input(format!(
                "text features {:?} / masks {:?} do not fit text_feature_size {}",
                feats.dims(),
                txt_masks.dims(),
                self.cfg.text_feature_size
            )));
        }
        if l > self.cfg.max_position_embeddings {
            return Err(GridMMError::Input(format!(
                "{l} tokens exceed max_position_embeddings {}",
                self.cfg.max_position_embeddings
            )));
        }
        self.encode_text_tokens(text_in.forward(feats)?, txt_masks)
    }

    /// Position + type embeddings, LayerNorm and the language layers over token vectors.
    fn encode_text_tokens(&self, tokens: Tensor, txt_masks: &Tensor) -> Result<Tensor> {
        let l = tokens.dim(1)?;
        let e = &self.embeddings;
        let pos = Tensor::arange(0u32, l as u32, &self.device)?;
        let x = tokens
            .broadcast_add(&e.position_embeddings.forward_ids(&pos)?.unsqueeze(0)?)?
            .broadcast_add(&e.token_type_embeddings.table().get(0)?)?;
        let mut x = e.layer_norm.forward(&x)?;
        let mask = crate::nn::bert_mask(txt_masks)?;
        for layer in &self.lang_encoder {
            x = layer.forward(&x, &mask)?;
        }
        Ok(x)
    }

    /// `forward_panorama_per_step` → `(pano_embeds (B, L, H), pano_masks (B, L) u8)`, views
    /// then objects per item, zero-padded to the longest.
    pub fn forward_panorama(&self, inp: &PanoramaInputs) -> Result<(Tensor, Tensor)> {
        let _sp = crate::prof::span("panorama");
        let ie = &self.img_embeddings;
        let (b, nv, _) = inp.view_img_fts.dims3()?;
        if inp.view_lens.len() != b {
            return Err(GridMMError::Input(format!(
                "{} view_lens for batch {b}",
                inp.view_lens.len()
            )));
        }
        let view = ie.view.forward(&inp.view_img_fts)?;
        let (img, lens) = match &inp.obj_img_fts {
            Some(obj_fts) => {
                let (b2, no, _) = obj_fts.dims3()?;
                if b2 != b || inp.obj_lens.len() != b {
                    return Err(GridMMError::Input(
                        "obj_img_fts / obj_lens batch mismatch".into(),
                    ));
                }
                let obj = match &ie.obj {
                    Some((lin, ln)) => ln.forward(&lin.forward(obj_fts)?)?,
                    // Objects of the views' width share the view embedding (upstream).
                    None => ie.view.forward(obj_fts)?,
                };
                let lens: Vec<usize> = inp
                    .view_lens
                    .iter()
                    .zip(&inp.obj_lens)
                    .map(|(v, o)| v + o)
                    .collect();
                let lmax = lens.iter().copied().max().unwrap_or(0);
                let h = self.cfg.hidden_size;
                let zero_row = (b * nv + b * no) as u32;
                let mut idx = Vec::with_capacity(b * lmax);
                for i in 0..b {
                    let (vl, ol) = (inp.view_lens[i], inp.obj_lens[i]);
                    if vl > nv || ol > no {
                        return Err(GridMMError::Input(format!(
                            "item {i}: view_len {vl} / obj_len {ol} exceed {nv} / {no}"
                        )));
                    }
                    for t in 0..lmax {
                        idx.push(if t < vl {
                            (i * nv + t) as u32
                        } else if t < vl + ol {
                            (b * nv + i * no + (t - vl)) as u32
                        } else {
                            zero_row
                        });
                    }
                }
                let pool = Tensor::cat(
                    &[
                        &view.reshape((b * nv, h))?,
                        &obj.reshape((b * no, h))?,
                        &Tensor::zeros((1, h), DType::F32, &self.device)?,
                    ],
                    0,
                )?;
                let idx = Tensor::from_vec(idx, b * lmax, &self.device)?;
                (pool.index_select(&idx, 0)?.reshape((b, lmax, h))?, lens)
            }
            None => (view, inp.view_lens.clone()),
        };
        let l = img.dim(1)?;
        if inp.loc_fts.dims()[..2] != [b, l] || inp.nav_types.dims() != [b, l] {
            return Err(GridMMError::Input(format!(
                "loc_fts {:?} / nav_types {:?} do not match the {b} x {l} panorama tokens",
                inp.loc_fts.dims(),
                inp.nav_types.dims()
            )));
        }
        let tok1 = self.embeddings.token_type_embeddings.table().get(1)?;
        let x = (img
            + ie.loc_layer_norm
                .forward(&ie.loc_linear.forward(&inp.loc_fts)?)?)?
        .add(&ie.nav_type_embedding.forward_ids(&inp.nav_types)?)?
        .broadcast_add(&tok1)?;
        // Upstream's embedding dropout (training only, see `with_dropout`).
        let x = crate::dropout::apply(&ie.layer_norm.forward(&x)?)?;
        let masks = seq_masks(&lens, &self.device)?;
        if masks.dim(1)? != l {
            return Err(GridMMError::Input(format!(
                "max panorama length {} != {l} padded tokens",
                masks.dim(1)?
            )));
        }
        let x = match &ie.pano_encoder {
            Some(enc) => enc.forward(&x, &masks)?,
            None => x,
        };
        Ok((x, masks))
    }

    /// Precomputes the instruction-side tensors that navigation reuses every step.
    pub fn text_context(&self, txt_embeds: &Tensor, txt_masks: &Tensor) -> Result<TextContext> {
        Ok(TextContext {
            txt_embeds: txt_embeds.clone(),
            txt_masks: u8_mask(txt_masks)?,
            text_keys: self.text_proj.forward(txt_embeds)?,
            grid_txt_kv: self.grid_txt_encoder.project_ctx(txt_embeds)?,
            local_txt_kv: self.local_encoder.encoder.project_ctx(txt_embeds)?,
            sentence: None,
        })
    }

    /// `og_text_match`'s score of objects `obj_fts` `(B, No, obj_feat_size)`: the cosine of each
    /// object's name (its first `text_feature_size` dims) with `text.sentence`, `(B, No)`.
    pub fn object_text_match(&self, text: &TextContext, obj_fts: &Tensor) -> Result<Tensor> {
        let Some(sentence) = &text.sentence else {
            return Err(GridMMError::Input(
                "object_text_match needs TextContext::with_text_features".into(),
            ));
        };
        let d = self.cfg.text_feature_size;
        if obj_fts.dims3()?.2 < d {
            return Err(GridMMError::Input(format!(
                "object features {:?} are narrower than the text features ({d})",
                obj_fts.dims()
            )));
        }
        let name = obj_fts.narrow(2, 0, d)?;
        let norm = name
            .sqr()?
            .sum_keepdim(2)?
            .sqrt()?
            .clamp(1e-12, f64::INFINITY)?;
        Ok(name
            .broadcast_div(&norm)?
            .matmul(&sentence.unsqueeze(2)?)?
            .squeeze(2)?)
    }

    /// The relevance `max_tokens(F · text_keysᵀ)` of new patches `F` `(P, grid_feat_size)` for
    /// batch item `item` of `text`, kept with `F`; append the result to the item's cached
    /// [`GridPatches`] instead of re-scoring the whole memory every step. (`grid_proj` is
    /// applied to the aggregated cells, see [`crate::grid`].)
    pub fn project_grid_patches(
        &self,
        text: &TextContext,
        item: usize,
        grid_fts: &Tensor,
    ) -> Result<GridPatches> {
        let fts = grid_fts.to_dtype(DType::F32)?;
        let (_p, g) = fts.dims2()?;
        if g != self.cfg.grid_feat_size {
            return Err(GridMMError::Input(format!(
                "grid_fts width {g} != grid_feat_size {}",
                self.cfg.grid_feat_size
            )));
        }
        if fts.dim(0)? == 0 {
            return GridPatches::empty(self.cfg.grid_feat_size, fts.device());
        }
        let keys = text.text_keys.get(item)?; // (L, G)
        crate::flops::gemm(fts.dim(0)?, keys.dim(0)?, g);
        let relevance = fts.matmul(&keys.t()?)?.max(D::Minus1)?;
        GridPatches::new(fts, relevance)
    }

    /// Cell readout of the grid memory (kept cells, padded), without the rest of navigation.
    pub fn grid_readout(
        &self,
        text: &TextContext,
        grid: &[GridItem],
        gridmap_pos_fts: &Tensor,
        padding: GridPadding,
    ) -> Result<GridReadout> {
        let projected: Vec<std::borrow::Cow<'_, GridPatches>> = grid
            .iter()
            .enumerate()
            .map(|(i, it)| match &it.features {
                GridFeatures::Raw(f) => self
                    .project_grid_patches(text, i, f)
                    .map(std::borrow::Cow::Owned),
                GridFeatures::Projected(p) => Ok(std::borrow::Cow::Borrowed(p)),
            })
            .collect::<Result<_>>()?;
        let items: Vec<CellAssignment<'_>> = grid
            .iter()
            .zip(&projected)
            .map(|(it, p)| CellAssignment {
                patches: p.as_ref(),
                cell_ids: &it.cell_ids,
                log_priors: it.log_priors.as_deref(),
            })
            .collect();
        let pos = self.grid_pos_embeddings.forward(gridmap_pos_fts)?;
        aggregate_cells(&items, &pos, self.cfg.grid_cells, &self.grid_proj, padding)
    }

    /// `forward_navigation_per_step`.
    pub fn forward_navigation(
        &self,
        text: &TextContext,
        inp: &NavigationInputs,
    ) -> Result<NavigationOutputs> {
        let _sp = crate::prof::span("navigation");
        let (b, n_g, _) = inp.gmap_img_embeds.dims3()?;
        let (b2, n_v, _) = inp.vp_img_embeds.dims3()?;
        if b2 != b || inp.grid.len() != b || text.batch_size()? != b {
            return Err(GridMMError::Input(format!(
                "batch sizes differ: gmap {b}, vp {b2}, grid {}, text {}",
                inp.grid.len(),
                text.batch_size()?
            )));
        }
        let gmap_masks = u8_mask(&inp.gmap_masks)?;
        let visited = u8_mask(&inp.gmap_visited_masks)?;
        let vp_masks = u8_mask(&inp.vp_masks)?;
        let vp_nav = u8_mask(&inp.vp_nav_masks)?;

        let sp = crate::prof::span("nav.grid_readout");
        let grid = self.grid_readout(text, &inp.grid, &inp.gridmap_pos_fts, inp.grid_padding)?;
        drop(sp);
        let c = grid.embeds.dim(1)?;

        let ge = &self.global_encoder;
        let gmap_embeds = (&inp.gmap_img_embeds
            + ge.gmap_step_embeddings.forward_ids(&inp.gmap_step_ids)?)?
        .add(&ge.gmap_pos_embeddings.forward(&inp.gmap_pos_fts)?)?;
        let vp_embeds = (&inp.vp_img_embeds
            + self
                .local_encoder
                .vp_pos_embeddings
                .forward(&inp.vp_pos_fts)?)?;

        let map_embeds = Tensor::cat(&[&grid.embeds, &gmap_embeds], 1)?;
        let map_masks = Tensor::cat(&[&grid.masks, &gmap_masks], 1)?;
        let sp = crate::prof::span("nav.grid_encoder");
        let map_embeds = self.grid_encoder.forward(&map_embeds, &map_masks)?;
        drop(sp);
        let sp = crate::prof::span("nav.grid_txt_encoder");
        let map_embeds = self.grid_txt_encoder.forward(
            CrossContext::Cached(&text.grid_txt_kv),
            &text.txt_masks,
            &map_embeds,
            &map_masks,
        )?;
        drop(sp);
        let gmap_x = map_embeds.narrow(1, c, n_g)?;
        let sp = crate::prof::span("nav.fusion_encoder");

        // Fusion encoder: [graph nodes ; viewpoint tokens] attend to [map ; instruction].
        let kv_masks = Tensor::cat(&[&map_masks, &text.txt_masks], 1)?;
        let q = Tensor::cat(&[&gmap_x, &vp_embeds], 1)?;
        let q_masks = Tensor::cat(&[&gmap_masks, &vp_masks], 1)?;
        let q = self.local_encoder.encoder.forward(
            CrossContext::RawThenCached {
                raw: &map_embeds,
                cached: &text.local_txt_kv,
            },
            &kv_masks,
            &q,
            &q_masks,
        )?;
        drop(sp);
        let _sp = crate::prof::span("nav.heads");
        let gmap_out = q.narrow(1, 0, n_g)?;
        let vp_out = q.narrow(1, n_g, n_v)?;

        let fuse_weights = match &self.sap_fuse_linear {
            Some(head) => {
                let x = Tensor::cat(
                    &[
                        &gmap_out.narrow(1, 0, 1)?.squeeze(1)?,
                        &vp_out.narrow(1, 0, 1)?.squeeze(1)?,
                    ],
                    1,
                )?;
                candle_nn::ops::sigmoid(&head.forward(&x)?)?
            }
            None => Tensor::full(0.5f32, (b, 1), &self.device)?,
        };
        let node_fill =
            (&visited + (1.0 - gmap_masks.to_dtype(DType::F32)?)?.to_dtype(DType::U8)?)?;
        let global = self
            .global_sap_head
            .forward(&gmap_out)?
            .squeeze(2)?
            .broadcast_mul(&fuse_weights)?;
        let global = masked_neg_inf(&global, &node_fill)?;
        let grid_logits = self.grid_sap_head.forward(&gmap_x)?.squeeze(2)?;
        let grid_logits = masked_neg_inf(&grid_logits, &node_fill)?;
        let local = self
            .local_sap_head
            .forward(&vp_out)?
            .squeeze(2)?
            .broadcast_mul(&(1.0 - &fuse_weights)?)?;
        let local = masked_neg_inf(
            &local,
            &(1.0 - vp_nav.to_dtype(DType::F32)?)?.to_dtype(DType::U8)?,
        )?;

        let fused = fuse_logits(
            &global,
            &local,
            &inp.gmap_vpids,
            &visited,
            &inp.vp_cand_vpids,
        )?;

        let obj_logits = match (&inp.vp_obj_masks, &self.og_head) {
            (Some(m), Some(head)) => {
                let fill = (1.0 - u8_mask(m)?.to_dtype(DType::F32)?)?.to_dtype(DType::U8)?;
                let mut logits = head.forward(&vp_out)?.squeeze(2)?;
                if let Some(scale) = &self.og_match_scale {
                    let Some(matched) = &inp.vp_obj_text_match else {
                        return Err(GridMMError::Input(
                            "this model (og_text_match) needs vp_obj_text_match".into(),
                        ));
                    };
                    if matched.dims() != logits.dims() {
                        return Err(GridMMError::Input(format!(
                            "vp_obj_text_match {:?} vs {:?} local tokens",
                            matched.dims(),
                            logits.dims()
                        )));
                    }
                    logits = (logits + matched.broadcast_mul(scale)?)?;
                }
                Some(masked_neg_inf(&logits, &fill)?)
            }
            (Some(_), None) => {
                return Err(GridMMError::Input(
                    "vp_obj_masks given but the model has no og_head (obj_feat_size = 0)".into(),
                ))
            }
            (None, _) => None,
        };

        Ok(NavigationOutputs {
            gmap_embeds: gmap_out,
            vp_embeds: vp_out,
            global_logits: global,
            local_logits: local,
            fused_logits: fused,
            obj_logits,
            grid_logits,
            fuse_weights,
            grid_cells: grid.cells,
            grid_masks: grid.masks,
        })
    }
}

/// DUET's fusion: `fused = global`; `fused[0] += local[0]`; every unvisited node j adds the
/// local logit of the candidate token pointing at it (last one wins, as upstream's dict), or,
/// if no candidate points at it, the sum of the local logits of candidates that are visited
/// nodes (the "backtrack" mass). Keys compare as upstream's Python objects, `None` included.
/// Built from gathers so that it stays differentiable.
pub fn fuse_logits(
    global: &Tensor,
    local: &Tensor,
    gmap_vpids: &[Vec<Option<String>>],
    visited: &Tensor,
    vp_cand_vpids: &[Vec<Option<String>>],
) -> Result<Tensor> {
    let (b, n_g) = global.dims2()?;
    let (_, n_v) = local.dims2()?;
    if gmap_vpids.len() != b || vp_cand_vpids.len() != b {
        return Err(GridMMError::Input(format!(
            "{} gmap_vpids / {} vp_cand_vpids lists for batch {b}",
            gmap_vpids.len(),
            vp_cand_vpids.len()
        )));
    }
    let visited: Vec<Vec<u8>> = visited.to_dtype(DType::U8)?.to_vec2()?;
    let dev = global.device();
    let ext = n_v + 2; // [local..., backtrack, zero]
    let mut gather = Vec::with_capacity(b * n_g);
    let mut bw_src = Vec::new();
    let mut bw_dst = Vec::new();
    for i in 0..b {
        if gmap_vpids[i].len() != n_g || vp_cand_vpids[i].len() > n_v {
            return Err(GridMMError::Input(format!(
                "item {i}: {} gmap_vpids for {n_g} nodes, {} vp_cand_vpids for {n_v} tokens",
                gmap_vpids[i].len(),
                vp_cand_vpids[i].len()
            )));
        }
        let vis: HashSet<Option<&str>> = gmap_vpids[i]
            .iter()
            .zip(&visited[i])
            .filter(|(_, &m)| m != 0)
            .map(|(v, _)| v.as_deref())
            .collect();
        let mut tmp: HashMap<Option<&str>, usize> = HashMap::new();
        for (j, cand) in vp_cand_vpids[i].iter().enumerate().skip(1) {
            let key = cand.as_deref();
            if vis.contains(&key) {
                bw_src.push((i * n_v + j) as u32);
                bw_dst.push(i as u32);
            } else {
                tmp.insert(key, j);
            }
        }
        for (j, vp) in gmap_vpids[i].iter().enumerate() {
            let col = if j == 0 {
                0
            } else if vis.contains(&vp.as_deref()) {
                n_v + 1
            } else {
                *tmp.get(&vp.as_deref()).unwrap_or(&n_v)
            };
            gather.push((i * ext + col) as u32);
        }
    }
    let bw = if bw_src.is_empty() {
        Tensor::zeros(b, DType::F32, dev)?
    } else {
        let src = local
            .flatten_all()?
            .index_select(&Tensor::new(bw_src.as_slice(), dev)?, 0)?;
        Tensor::zeros(b, DType::F32, dev)?.index_add(
            &Tensor::new(bw_dst.as_slice(), dev)?,
            &src,
            0,
        )?
    };
    let local_ext = Tensor::cat(
        &[
            local,
            &bw.unsqueeze(1)?,
            &Tensor::zeros((b, 1), DType::F32, dev)?,
        ],
        1,
    )?;
    let add = local_ext
        .flatten_all()?
        .index_select(&Tensor::new(gather.as_slice(), dev)?, 0)?
        .reshape((b, n_g))?;
    Ok((global + add)?)
}
