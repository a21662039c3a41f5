//! Parity against upstream PyTorch outputs, on a fixture directory laid out as
//! `shared/fixtures/gridmm-parity`: `meta.json` (config + string ids), a checkpoint
//! (`gridmm_tiny_best.pt`), and `io.safetensors` with `input.*` and upstream `output.*`.
//!
//! The check runs the three calls with the fixture's inputs (navigation takes upstream's own
//! `txt_embeds` and `vp_img_embeds`, so each stage is compared on its own), with the grid decay
//! off and on (weights from `output.memory_weights.<b>`), once with raw grid features and once
//! through the cached-projection path, and compares our decay formula with upstream's weights.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use crate::error::{GridMMError, Result};
use crate::model::{GridFeatures, GridItem, NavigationInputs, NavigationOutputs, PanoramaInputs};
use crate::{GridMM, GridMMConfig};

/// A read-side decay formula to check against upstream's per-patch weights:
/// `(age, visit_count, novelty_ema) -> weights`, one value per patch. The model crate does not
/// own DART; the caller passes DART's formula in.
pub type DecayFormula<'a> = &'a dyn Fn(&[f32], &[f32], &[f32]) -> Vec<f32>;

/// DART's read-side contract as the caller supplies it.
pub struct ReadDecay<'a> {
    /// Checked against upstream's per-patch weights when given.
    pub formula: Option<DecayFormula<'a>>,
    /// Weight -> additive log-prior of the intra-cell softmax (`dart::log_prior`), applied to
    /// upstream's per-patch weights for the decay-on runs.
    pub log_prior: &'a dyn Fn(f32) -> f32,
}

/// Tolerance on max |Δ| for every compared tensor.
pub const PARITY_TOLERANCE: f32 = 1e-4;

/// One compared tensor.
#[derive(Debug, Clone)]
pub struct TensorDiff {
    /// Fixture key without `output.` (a suffix in brackets names a variant of our computation).
    pub name: String,
    pub shape: Vec<usize>,
    /// max |ours − upstream|; `−inf == −inf` counts as equal; any other non-finite mismatch
    /// (or a shape mismatch / missing output) is `+inf`.
    pub max_abs_diff: f32,
    pub note: Option<String>,
}

impl TensorDiff {
    pub fn passed(&self, tol: f32) -> bool {
        self.max_abs_diff <= tol
    }
}

#[derive(Debug, Clone)]
pub struct ParityReport {
    pub fixture_dir: PathBuf,
    pub weights: PathBuf,
    pub config: GridMMConfig,
    pub tolerance: f32,
    pub diffs: Vec<TensorDiff>,
}

impl ParityReport {
    pub fn passed(&self) -> bool {
        !self.diffs.is_empty() && self.diffs.iter().all(|d| d.passed(self.tolerance))
    }

    pub fn worst(&self) -> Option<&TensorDiff> {
        self.diffs
            .iter()
            .max_by(|a, b| a.max_abs_diff.total_cmp(&b.max_abs_diff))
    }

    /// A plain-text table, one row per compared tensor, and a verdict line.
    pub fn table(&self) -> String {
        let w = self
            .diffs
            .iter()
            .map(|d| d.name.len())
            .max()
            .unwrap_or(6)
            .max(6);
        let mut s = String::new();
        let _ = writeln!(s, "GridMM parity: fixture {}", self.fixture_dir.display());
        let _ = writeln!(s, "weights {}", self.weights.display());
        let _ = writeln!(
            s,
            "{:<w$}  {:<14}  {:>11}  result",
            "tensor", "shape", "max|Δ|"
        );
        for d in &self.diffs {
            let _ = writeln!(
                s,
                "{:<w$}  {:<14}  {:>11.3e}  {}{}",
                d.name,
                format!("{:?}", d.shape),
                d.max_abs_diff,
                if d.passed(self.tolerance) {
                    "ok"
                } else {
                    "FAIL"
                },
                d.note
                    .as_ref()
                    .map(|n| format!(" ({n})"))
                    .unwrap_or_default()
            );
        }
        let worst = self
            .worst()
            .map(|d| d.max_abs_diff)
            .unwrap_or(f32::INFINITY);
        let _ = writeln!(
            s,
            "{}: {} tensors, worst max|Δ| {:.3e}, tolerance {:.0e}",
            if self.passed() { "PASS" } else { "FAIL" },
            self.diffs.len(),
            worst,
            self.tolerance
        );
        s
    }
}

/// max |a − b| with `±inf == ±inf` (same sign) as equal; NaN or other non-finite mismatch = inf.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    if a.len() != b.len() {
        return f32::INFINITY;
    }
    let mut m = 0f32;
    for (&x, &y) in a.iter().zip(b) {
        let d = if x.is_finite() && y.is_finite() {
            (x - y).abs()
        } else if x.is_infinite() && x == y {
            0.0
        } else {
            f32::INFINITY
        };
        if d > m {
            m = d;
        }
    }
    m
}

fn diff(name: &str, ours: Option<&Tensor>, theirs: &Tensor) -> Result<TensorDiff> {
    let shape = theirs.dims().to_vec();
    let Some(ours) = ours else {
        return Ok(TensorDiff {
            name: name.into(),
            shape,
            max_abs_diff: f32::INFINITY,
            note: Some("not produced".into()),
        });
    };
    if ours.dims() != theirs.dims() {
        return Ok(TensorDiff {
            name: name.into(),
            shape,
            max_abs_diff: f32::INFINITY,
            note: Some(format!(
                "shape {:?} vs upstream {:?}",
                ours.dims(),
                theirs.dims()
            )),
        });
    }
    let a: Vec<f32> = ours.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let b: Vec<f32> = theirs.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    Ok(TensorDiff {
        name: name.into(),
        shape,
        max_abs_diff: max_abs_diff(&a, &b),
        note: None,
    })
}

struct Io(HashMap<String, Tensor>);

impl Io {
    fn get(&self, k: &str) -> Result<&Tensor> {
        self.0
            .get(k)
            .ok_or_else(|| GridMMError::Fixture(format!("io.safetensors lacks `{k}`")))
    }
    fn opt(&self, k: &str) -> Option<&Tensor> {
        self.0.get(k)
    }
    fn usizes(&self, k: &str) -> Result<Vec<usize>> {
        let v: Vec<i64> = self.get(k)?.to_dtype(DType::I64)?.to_vec1()?;
        v.into_iter()
            .map(|x| {
                usize::try_from(x)
                    .map_err(|_| GridMMError::Fixture(format!("`{k}` has negative entry {x}")))
            })
            .collect()
    }
    fn f32s(&self, k: &str) -> Result<Vec<f32>> {
        Ok(self.get(k)?.to_dtype(DType::F32)?.to_vec1()?)
    }
}

fn string_ids(meta: &serde_json::Value, key: &str) -> Result<Vec<Vec<Option<String>>>> {
    let arr = meta
        .get(key)
        .and_then(|v| v.as_array())
        .ok_or_else(|| GridMMError::Fixture(format!("meta.json lacks `{key}`")))?;
    arr.iter()
        .map(|row| {
            row.as_array()
                .ok_or_else(|| {
                    GridMMError::Fixture(format!("meta.json `{key}` rows must be lists"))
                })?
                .iter()
                .map(|x| match x {
                    serde_json::Value::Null => Ok(None),
                    serde_json::Value::String(s) => Ok(Some(s.clone())),
                    other => Err(GridMMError::Fixture(format!(
                        "meta.json `{key}`: unexpected id {other}"
                    ))),
                })
                .collect()
        })
        .collect()
}

/// The checkpoint of a fixture: `gridmm_tiny_best.pt` if present, else the only `*.pt`.
fn fixture_checkpoint(dir: &Path) -> Result<PathBuf> {
    let p = dir.join("gridmm_tiny_best.pt");
    if p.exists() {
        return Ok(p);
    }
    let pts: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| GridMMError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "pt"))
        .collect();
    match pts.as_slice() {
        [one] => Ok(one.clone()),
        _ => Err(GridMMError::Fixture(format!(
            "{}: expected gridmm_tiny_best.pt or exactly one .pt file, found {}",
            dir.display(),
            pts.len()
        ))),
    }
}

/// Runs the fixture through the model and compares every `output.*` tensor.
pub fn run_parity(
    fixture_dir: &Path,
    weights_override: Option<&Path>,
    decay: &ReadDecay<'_>,
) -> Result<ParityReport> {
    let meta_path = fixture_dir.join("meta.json");
    let meta_txt =
        std::fs::read_to_string(&meta_path).map_err(|e| GridMMError::io(&meta_path, e))?;
    let meta: serde_json::Value = serde_json::from_str(&meta_txt)
        .map_err(|e| GridMMError::Fixture(format!("{}: {e}", meta_path.display())))?;
    let cfg = GridMMConfig::from_json_value(
        meta.get("config")
            .ok_or_else(|| GridMMError::Fixture("meta.json lacks `config`".into()))?,
    )?;
    let weights = match weights_override {
        Some(p) => p.to_path_buf(),
        None => fixture_checkpoint(fixture_dir)?,
    };
    let dev = Device::Cpu;
    let model = crate::weights::load_model(&cfg, &weights, &dev)?;
    let io_path = fixture_dir.join("io.safetensors");
    let io = Io(candle_core::safetensors::load(&io_path, &dev)
        .map_err(|e| GridMMError::Fixture(format!("{}: {e}", io_path.display())))?);

    let mut diffs = Vec::new();
    let mut cmp = |name: &str, ours: Option<&Tensor>| -> Result<()> {
        let key = format!("output.{}", name.split(" [").next().unwrap_or(name));
        if let Some(theirs) = io.opt(&key) {
            diffs.push(diff(name, ours, theirs)?);
        }
        Ok(())
    };

    // 1. language
    let txt_embeds =
        model.forward_language(io.get("input.txt_ids")?, io.get("input.txt_masks")?)?;
    cmp("txt_embeds", Some(&txt_embeds))?;

    // 2. panorama
    let obj = io.opt("input.obj_img_fts").cloned();
    let pano_in = PanoramaInputs {
        view_img_fts: io.get("input.view_img_fts")?.clone(),
        obj_lens: if obj.is_some() {
            io.usizes("input.obj_lens")?
        } else {
            Vec::new()
        },
        obj_img_fts: obj,
        loc_fts: io.get("input.loc_fts")?.clone(),
        nav_types: io.get("input.nav_types")?.clone(),
        view_lens: io.usizes("input.view_lens")?,
    };
    let (pano_embeds, pano_masks) = model.forward_panorama(&pano_in)?;
    cmp("pano_embeds", Some(&pano_embeds))?;
    cmp("pano_masks", Some(&pano_masks))?;

    // 3. navigation, on upstream's own txt_embeds / vp_img_embeds.
    let up_txt = io.opt("output.txt_embeds").cloned().unwrap_or(txt_embeds);
    let text = model.text_context(&up_txt, io.get("input.txt_masks")?)?;
    let b = io.get("input.gmap_img_embeds")?.dim(0)?;
    let mut raw_items = Vec::with_capacity(b);
    for i in 0..b {
        let cells: Vec<i64> = io
            .get(&format!("input.grid_map.{i}"))?
            .to_dtype(DType::I64)?
            .to_vec1()?;
        raw_items.push((io.get(&format!("input.grid_fts.{i}"))?.clone(), cells));
    }
    let base = NavigationInputs {
        gmap_img_embeds: io.get("input.gmap_img_embeds")?.clone(),
        gmap_step_ids: io.get("input.gmap_step_ids")?.clone(),
        gmap_pos_fts: io.get("input.gmap_pos_fts")?.clone(),
        gmap_masks: io.get("input.gmap_masks")?.clone(),
        gmap_visited_masks: io.get("input.gmap_visited_masks")?.clone(),
        gmap_vpids: string_ids(&meta, "gmap_vpids")?,
        vp_img_embeds: io.get("input.vp_img_embeds")?.clone(),
        vp_pos_fts: io.get("input.vp_pos_fts")?.clone(),
        vp_masks: io.get("input.vp_masks")?.clone(),
        vp_nav_masks: io.get("input.vp_nav_masks")?.clone(),
        vp_obj_masks: io.opt("input.vp_obj_masks").cloned(),
        vp_obj_text_match: None,
        vp_cand_vpids: string_ids(&meta, "vp_cand_vpids")?,
        grid: Vec::new(),
        gridmap_pos_fts: io.get("input.gridmap_pos_fts")?.clone(),
        grid_padding: crate::GridPadding::Upstream,
    };

    // The caller's decay formula against upstream's per-patch weights.
    let mut upstream_w = Vec::with_capacity(b);
    for i in 0..b {
        let key = format!("output.memory_weights.{i}");
        let Some(w) = io.opt(&key) else {
            upstream_w.push(None);
            continue;
        };
        upstream_w.push(Some(w.to_dtype(DType::F32)?.to_vec1::<f32>()?));
        let age = format!("input.grid_age.{i}");
        if let (Some(formula), Some(_)) = (decay.formula, io.opt(&age)) {
            let ours = formula(
                &io.f32s(&age)?,
                &io.f32s(&format!("input.grid_visit_count.{i}"))?,
                &io.f32s(&format!("input.grid_novelty_ema.{i}"))?,
            );
            let n = ours.len();
            let ours = Tensor::from_vec(ours, n, &dev)?;
            cmp(&format!("memory_weights.{i} [DART formula]"), Some(&ours))?;
        }
    }

    let run = |decay_on: bool, cached: bool| -> Result<NavigationOutputs> {
        let mut inp = base.clone();
        for (i, (fts, cells)) in raw_items.iter().enumerate() {
            let features = if cached {
                // Cache path: project in two chunks, append, as a navigator would per step.
                let p = fts.dim(0)?;
                let half = p / 2;
                let mut g = model.project_grid_patches(&text, i, &fts.narrow(0, 0, half)?)?;
                g.append(&model.project_grid_patches(
                    &text,
                    i,
                    &fts.narrow(0, half, p - half)?,
                )?)?;
                GridFeatures::Projected(g)
            } else {
                GridFeatures::Raw(fts.clone())
            };
            let log_priors = if decay_on {
                let w = upstream_w[i].as_ref().ok_or_else(|| {
                    GridMMError::Fixture(format!("io.safetensors lacks output.memory_weights.{i}"))
                })?;
                Some(w.iter().map(|&x| (decay.log_prior)(x)).collect())
            } else {
                None
            };
            inp.grid.push(GridItem {
                features,
                cell_ids: cells.clone(),
                log_priors,
            });
        }
        model.forward_navigation(&text, &inp)
    };
    for (decay, cached) in [(false, false), (true, false), (true, true)] {
        let has = io.0.keys().any(|k| {
            k.starts_with(if decay {
                "output.decay_on."
            } else {
                "output.decay_off."
            })
        });
        if !has {
            continue;
        }
        let out = run(decay, cached)?;
        let pre = if decay { "decay_on" } else { "decay_off" };
        let suf = if cached { " [cached grid]" } else { "" };
        cmp(&format!("{pre}.gmap_embeds{suf}"), Some(&out.gmap_embeds))?;
        cmp(&format!("{pre}.vp_embeds{suf}"), Some(&out.vp_embeds))?;
        cmp(
            &format!("{pre}.global_logits{suf}"),
            Some(&out.global_logits),
        )?;
        cmp(&format!("{pre}.local_logits{suf}"), Some(&out.local_logits))?;
        cmp(&format!("{pre}.fused_logits{suf}"), Some(&out.fused_logits))?;
        cmp(&format!("{pre}.obj_logits{suf}"), out.obj_logits.as_ref())?;
        cmp(&format!("{pre}.grid_logits{suf}"), Some(&out.grid_logits))?;
    }

    // Every upstream output must have been compared.
    let compared: std::collections::HashSet<String> = diffs
        .iter()
        .map(|d| d.name.split(" [").next().unwrap_or(&d.name).to_string())
        .collect();
    let mut left: Vec<&String> =
        io.0.keys()
            .filter(|k| k.starts_with("output."))
            .filter(|k| {
                let n = &k["output.".len()..];
                !compared.contains(n) && !n.starts_with("memory_weights.")
            })
            .collect();
    left.sort();
    for k in left {
        diffs.push(TensorDiff {
            name: k["output.".len()..].to_string(),
            shape: io.get(k)?.dims().to_vec(),
            max_abs_diff: f32::INFINITY,
            note: Some("not computed by this parity run".into()),
        });
    }

    Ok(ParityReport {
        fixture_dir: fixture_dir.to_path_buf(),
        weights,
        config: cfg,
        tolerance: PARITY_TOLERANCE,
        diffs,
    })
}

/// Convenience for callers holding a model already (e.g. a CLI that loaded it elsewhere).
pub fn model_config_summary(model: &GridMM) -> String {
    let c = model.config();
    format!(
        "hidden {} heads {} ffn {} layers text/pano/x {}/{}/{} grid_feat {} objects {}",
        c.hidden_size,
        c.num_attention_heads,
        c.intermediate_size,
        c.num_l_layers,
        c.num_pano_layers,
        c.num_x_layers,
        c.grid_feat_size,
        c.has_objects()
    )
}
