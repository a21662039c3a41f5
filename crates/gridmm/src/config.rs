//! Model configuration, with the upstream (bert-base sized) and CI-tiny presets.

use serde::Deserialize;

use crate::error::{GridMMError, Result};

/// Hyper-parameters of `GlocalTextPathNavCMT`. Field names follow the upstream config (and the
/// `config` object of the parity fixture's `meta.json`), so a JSON config deserialises directly;
/// unknown keys are ignored. Upstream's literal 768s are `grid_feat_size` (the CLIP patch width
/// that `text_proj` maps into and `grid_proj` maps from) and `hidden_size` (the zero buffers).
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
pub struct GridMMConfig {
    pub hidden_size: usize,
    pub num_attention_heads: usize,
    pub intermediate_size: usize,
    pub vocab_size: usize,
    pub max_position_embeddings: usize,
    #[serde(default = "default_type_vocab")]
    pub type_vocab_size: usize,
    /// eps of the BERT-style LayerNorms (embeddings, BERT/LXRT layer outputs).
    #[serde(default = "default_ln_eps")]
    pub layer_norm_eps: f64,
    /// Width of the raw grid (CLIP patch) features; 768 upstream.
    pub grid_feat_size: usize,
    /// Number of egocentric grid cells (14 x 14 upstream); cell ids are `0..grid_cells`.
    #[serde(default = "default_grid_cells")]
    pub grid_cells: usize,
    /// Size of the `gmap_step_embeddings` table.
    pub max_action_steps: usize,
    pub image_feat_size: usize,
    /// Widths of consecutive column groups of the view feature, summing to `image_feat_size`:
    /// each group gets its own `Linear` + LayerNorm (`img_group_linear.{g}`,
    /// `img_group_layer_norm.{g}`) and the group embeddings are summed, so a group of small
    /// columns (a unit-norm sentence embedding) counts as much at initialisation as one of
    /// metres or counts. Empty (upstream, official checkpoints): one `img_linear` over all
    /// columns. Not an upstream field.
    #[serde(default)]
    pub image_feat_groups: Vec<usize>,
    pub angle_feat_size: usize,
    /// 0 disables objects (R2R); > 0 adds `og_head` (REVERIE).
    #[serde(default)]
    pub obj_feat_size: usize,
    /// Adds `og_match_scale · cos(name, instruction)` to `og_head`'s object logits, the name
    /// being the first `text_feature_size` dims of each object feature and the instruction the
    /// masked mean of the text-encoder features (see [`crate::GridMM::object_text_match`]).
    /// A direct name-match path for observations whose objects are name embeddings in the
    /// text encoder's space; not an upstream field (false for official checkpoints).
    #[serde(default)]
    pub og_text_match: bool,
    pub num_l_layers: usize,
    /// When > 0 the instruction arrives as features of a frozen external text encoder (e.g.
    /// MiniLM, 384) instead of token ids: `text_in` maps them to the hidden size before the
    /// position/type embeddings and `num_l_layers` (see [`crate::GridMM::forward_text_features`]).
    /// Not an upstream field; 0 for official checkpoints.
    #[serde(default)]
    pub text_feature_size: usize,
    pub num_pano_layers: usize,
    pub num_x_layers: usize,
    /// Upstream builds `global_encoder.sprel_linear` iff set (GridMM never uses it).
    #[serde(default = "default_true")]
    pub graph_sprels: bool,
    /// Upstream builds `sap_fuse_linear` iff set (dynamic fusion); otherwise the weight is 0.5.
    #[serde(default = "default_true")]
    pub glocal_fuse: bool,
    /// Must be false: the language branch of the x-layers is not part of GridMM checkpoints.
    #[serde(default)]
    pub use_lang2visn_attn: bool,
}

fn default_type_vocab() -> usize {
    2
}
fn default_ln_eps() -> f64 {
    1e-12
}
fn default_grid_cells() -> usize {
    196
}
fn default_true() -> bool {
    true
}

impl GridMMConfig {
    /// The released R2R GridMM: bert-base sizes, 9 text / 2 pano / 4 cross layers, 161 M params.
    pub fn full() -> Self {
        Self {
            hidden_size: 768,
            num_attention_heads: 12,
            intermediate_size: 3072,
            vocab_size: 30522,
            max_position_embeddings: 512,
            type_vocab_size: 2,
            layer_norm_eps: 1e-12,
            grid_feat_size: 768,
            grid_cells: 196,
            max_action_steps: 100,
            image_feat_size: 768,
            image_feat_groups: Vec::new(),
            angle_feat_size: 4,
            obj_feat_size: 0,
            og_text_match: false,
            num_l_layers: 9,
            text_feature_size: 0,
            num_pano_layers: 2,
            num_x_layers: 4,
            graph_sprels: true,
            glocal_fuse: true,
            use_lang2visn_attn: false,
        }
    }

    /// The REVERIE variant: as `full()` plus 768-d object features and `og_head`.
    pub fn full_reverie() -> Self {
        Self {
            obj_feat_size: 768,
            ..Self::full()
        }
    }

    /// The CI-sized model of the design spec (section 6): same code path, tiny widths.
    pub fn tiny() -> Self {
        Self {
            hidden_size: 32,
            num_attention_heads: 2,
            intermediate_size: 64,
            vocab_size: 128,
            max_position_embeddings: 64,
            grid_feat_size: 16,
            max_action_steps: 16,
            image_feat_size: 16,
            num_l_layers: 1,
            num_pano_layers: 1,
            num_x_layers: 1,
            ..Self::full()
        }
    }

    /// Parses a JSON config object (unknown keys ignored).
    pub fn from_json_value(v: &serde_json::Value) -> Result<Self> {
        let cfg: Self = serde_json::from_value(v.clone())
            .map_err(|e| GridMMError::Config(format!("cannot parse config: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks the invariants the module graph relies on.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(GridMMError::Config(m));
        if self.hidden_size == 0 || self.num_attention_heads == 0 {
            return bad("hidden_size and num_attention_heads must be > 0".into());
        }
        if !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            return bad(format!(
                "hidden_size {} is not divisible by num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            ));
        }
        if self.type_vocab_size < 2 {
            return bad("type_vocab_size must be >= 2 (panorama tokens use token type 1)".into());
        }
        if self.use_lang2visn_attn {
            return bad("use_lang2visn_attn=true is not supported (GridMM does not use it)".into());
        }
        if !self.image_feat_groups.is_empty() {
            let sum: usize = self.image_feat_groups.iter().sum();
            if sum != self.image_feat_size || self.image_feat_groups.contains(&0) {
                return bad(format!(
                    "image_feat_groups {:?} must be non-zero widths summing to image_feat_size {}",
                    self.image_feat_groups, self.image_feat_size
                ));
            }
            if self.obj_feat_size == self.image_feat_size {
                return bad(format!(
                    "image_feat_groups needs objects of their own width (obj_feat_size {} = image_feat_size)",
                    self.obj_feat_size
                ));
            }
        }
        if self.grid_cells == 0 {
            return bad("grid_cells must be > 0".into());
        }
        if self.og_text_match
            && (self.text_feature_size == 0 || self.obj_feat_size < self.text_feature_size)
        {
            return bad(format!(
                "og_text_match needs text features and object features at least as wide (text_feature_size {}, obj_feat_size {})",
                self.text_feature_size, self.obj_feat_size
            ));
        }
        Ok(())
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// Whether the model has an object-grounding head (REVERIE).
    pub fn has_objects(&self) -> bool {
        self.obj_feat_size > 0
    }
}
