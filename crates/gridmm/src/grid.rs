//! Grid Memory Map readout: per-cell, instruction-relevance-weighted aggregation of the stored
//! patch features (GridMM's `forward_navigation_per_step`, first half).
//!
//! Upstream re-projects every stored patch at every step (`grid_proj(F)`, 768 → 768) and loops
//! over the 196 cells in Python. Two exact savings apply here:
//!
//! * The relevance `r = max_tokens(F · text_proj(txt)ᵀ)` of a patch does not change during an
//!   episode; [`GridPatches`] keeps it (with the raw features) and a caller extends it with the
//!   new patches of each step ([`GridPatches::append`], no copy of what is stored).
//! * `grid_proj` is affine and each cell's softmax weights sum to one, so
//!   `Σ_p w_p·grid_proj(F_p) = grid_proj(Σ_p w_p·F_p)`: the readout aggregates the raw features
//!   per cell and projects the (at most 196) cells instead of every patch. Empty cells stay zero,
//!   as upstream's.
//!
//! The cell aggregation is one segment softmax over all patches (a gather of per-cell maxima,
//! one `index_add` for the denominators and one for the weighted sums), not a loop of tiny
//! per-cell ops. Everything stays differentiable (the per-cell maxima are a constant shift, which
//! does not change the softmax or its gradient); without autograd it runs as one fused pass.

use candle_core::{DType, Device, Module, Tensor};

use crate::error::{GridMMError, Result};
use crate::nn::Linear;

/// Per-patch inputs of the readout for one batch item, in memory-slot order, stored as the
/// chunks they were appended in.
#[derive(Debug, Clone)]
pub struct GridPatches {
    /// Raw patch features, `(P_i, grid_feat_size)` per chunk.
    features: Vec<Tensor>,
    /// `max over all (padded) text tokens of F · text_proj(txt_embeds)ᵀ`, `(P_i,)` per chunk.
    relevance: Vec<Tensor>,
    width: usize,
    device: Device,
}

impl GridPatches {
    /// No patches yet; `width` is the feature width (`grid_feat_size`).
    pub fn empty(width: usize, device: &Device) -> Result<Self> {
        Ok(Self {
            features: Vec::new(),
            relevance: Vec::new(),
            width,
            device: device.clone(),
        })
    }

    /// One chunk: `features` `(P, width)` with their relevance `(P,)`.
    pub fn new(features: Tensor, relevance: Tensor) -> Result<Self> {
        let (p, width) = features.dims2()?;
        if relevance.dims() != [p] {
            return Err(GridMMError::Input(format!(
                "relevance {:?} for {p} patches",
                relevance.dims()
            )));
        }
        let device = features.device().clone();
        let mut g = Self::empty(width, &device)?;
        if p > 0 {
            g.features.push(features);
            g.relevance.push(relevance);
        }
        Ok(g)
    }

    pub fn len(&self) -> Result<usize> {
        self.relevance.iter().map(|r| Ok(r.dim(0)?)).sum()
    }

    pub fn is_empty(&self) -> Result<bool> {
        Ok(self.len()? == 0)
    }

    pub fn width(&self) -> usize {
        self.width
    }

    /// Chunks `(features, relevance)` in slot order.
    pub fn chunks(&self) -> impl Iterator<Item = (&Tensor, &Tensor)> {
        self.features.iter().zip(&self.relevance)
    }

    /// All raw features, `(P, width)`.
    pub fn features(&self) -> Result<Tensor> {
        match self.features.len() {
            0 => Ok(Tensor::zeros((0, self.width), DType::F32, &self.device)?),
            1 => Ok(self.features[0].clone()),
            _ => Ok(Tensor::cat(&self.features, 0)?),
        }
    }

    /// All relevances, `(P,)`.
    pub fn relevance(&self) -> Result<Tensor> {
        match self.relevance.len() {
            0 => Ok(Tensor::zeros(0, DType::F32, &self.device)?),
            1 => Ok(self.relevance[0].clone()),
            _ => Ok(Tensor::cat(&self.relevance, 0)?),
        }
    }

    /// Appends the patches of a new observation (slot order = append order); keeps the stored
    /// chunks as they are.
    pub fn append(&mut self, new: &GridPatches) -> Result<()> {
        if new.len()? == 0 {
            return Ok(());
        }
        if self.len()? == 0 {
            self.width = new.width;
        }
        if new.width != self.width {
            return Err(GridMMError::Input(format!(
                "append: width {} onto {}",
                new.width, self.width
            )));
        }
        self.features.extend(new.features.iter().cloned());
        self.relevance.extend(new.relevance.iter().cloned());
        Ok(())
    }

    /// Replaces the slots `rows` (e.g. slots merged by DART's write-side update) with `new`,
    /// whose rows are in the order of `rows`.
    pub fn replace_rows(&mut self, rows: &[usize], new: &GridPatches) -> Result<()> {
        let n = self.len()?;
        if new.len()? != rows.len() {
            return Err(GridMMError::Input(format!(
                "replace_rows: {} rows but {} new patches",
                rows.len(),
                new.len()?
            )));
        }
        // Source index per slot: old slot i -> i, replaced slot -> n + k.
        let mut src: Vec<u32> = (0..n as u32).collect();
        for (k, &r) in rows.iter().enumerate() {
            if r >= n {
                return Err(GridMMError::Input(format!(
                    "replace_rows: row {r} out of range ({n} slots)"
                )));
            }
            src[r] = (n + k) as u32;
        }
        if rows.is_empty() {
            return Ok(());
        }
        let idx = Tensor::new(src.as_slice(), &self.device)?;
        let features =
            Tensor::cat(&[&self.features()?, &new.features()?], 0)?.index_select(&idx, 0)?;
        let relevance =
            Tensor::cat(&[&self.relevance()?, &new.relevance()?], 0)?.index_select(&idx, 0)?;
        *self = Self::new(features, relevance)?;
        Ok(())
    }
}

/// One batch item of the readout: its patches, the cell of each patch at this step (0..cells,
/// anything else = invalid / not in the map), and optionally an additive log-prior per patch
/// (DART's read-side decay: the caller computes it, the model only adds it to the intra-cell
/// softmax logits).
pub struct CellAssignment<'a> {
    pub patches: &'a GridPatches,
    pub cell_ids: &'a [i64],
    pub log_priors: Option<&'a [f32]>,
}

/// Result of the readout: kept (non-empty) cells in cell-id order, zero-padded to the batch max.
#[derive(Debug, Clone)]
pub struct GridReadout {
    /// `(B, C, hidden)`: aggregated features + `grid_pos_embeddings` of the cell; padding = 0.
    pub embeds: Tensor,
    /// `(B, C)` u8: 1 for kept cells (plus upstream's stray padding bits, see
    /// [`upstream_cell_mask`]).
    pub masks: Tensor,
    /// Kept cell ids per item, in slot order.
    pub cells: Vec<Vec<usize>>,
}

/// The kept-cell mask exactly as upstream leaves it, over all `n_cells` slots.
///
/// Upstream rewrites the mask in place through a view of itself
/// (`grid_mask = grid_masks[b]; grid_masks[b,:grid_mask.sum()] = 1; grid_masks[b,grid_mask.sum():] = 0`),
/// so the second `sum()` sees the first write: with `n` kept cells and `m` the original
/// per-cell-id occupancy, slot `k` ends up 1 for `k < n`, `m[k]` for `n <= k < s` with
/// `s = n + #{k >= n : m[k] = 1}`, and 0 beyond. Padding slots (zero rows) of items with fewer
/// cells than the batch maximum can therefore be attended. Copied for parity.
pub fn upstream_cell_mask(kept_cells: &[usize], n_cells: usize) -> Vec<u8> {
    let n = kept_cells.len();
    let mut occ = vec![0u8; n_cells];
    for &c in kept_cells {
        occ[c] = 1;
    }
    let s = n + occ[n.min(n_cells)..].iter().filter(|&&x| x == 1).count();
    (0..n_cells)
        .map(|k| {
            if k < n {
                1
            } else if k < s {
                occ[k]
            } else {
                0
            }
        })
        .collect()
}

/// How the cell mask treats the padding slots of items with fewer cells than the batch's most.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum GridPadding {
    /// Upstream's in-place rewrite ([`upstream_cell_mask`]): some padding slots stay attended,
    /// so an item's output depends on its batch mates. For parity with upstream batches.
    #[default]
    Upstream,
    /// Padding slots are masked: each item sees what it would see alone (lockstep batches).
    Masked,
}

/// Aggregates each item's patches into its non-empty cells and projects them with `grid_proj`.
/// `pos_embeds`: `(B, cells, hidden)`, the already embedded `gridmap_pos_fts`.
pub fn aggregate_cells(
    items: &[CellAssignment<'_>],
    pos_embeds: &Tensor,
    n_cells: usize,
    grid_proj: &Linear,
    padding: GridPadding,
) -> Result<GridReadout> {
    let (b, pc, hidden) = pos_embeds.dims3()?;
    if b != items.len() || pc != n_cells {
        return Err(GridMMError::Input(format!(
            "gridmap_pos_fts embeds are {:?}, expected ({}, {n_cells}, H)",
            pos_embeds.dims(),
            items.len()
        )));
    }
    let dev = pos_embeds.device();
    let width = grid_proj.in_dim()?;

    struct Plan {
        valid: Vec<u32>,
        slot: Vec<u32>,
        cells: Vec<usize>,
        logits_const: Vec<f32>,
    }
    let mut plans = Vec::with_capacity(b);
    for (i, it) in items.iter().enumerate() {
        let p = it.patches.len()?;
        if it.cell_ids.len() != p {
            return Err(GridMMError::Input(format!(
                "item {i}: {} grid cell ids for {p} patches",
                it.cell_ids.len()
            )));
        }
        if p > 0 && it.patches.width() != width {
            return Err(GridMMError::Input(format!(
                "item {i}: patch width {} != grid_feat_size {width}",
                it.patches.width()
            )));
        }
        if let Some(w) = it.log_priors {
            if w.len() != p {
                return Err(GridMMError::Input(format!(
                    "item {i}: {} memory log-priors for {p} patches",
                    w.len()
                )));
            }
        }
        let mut count = vec![0usize; n_cells];
        for &c in it.cell_ids {
            if c >= 0 && (c as usize) < n_cells {
                count[c as usize] += 1;
            }
        }
        let mut slot_of = vec![u32::MAX; n_cells];
        let mut cells = Vec::new();
        for (c, &n) in count.iter().enumerate() {
            if n > 0 {
                slot_of[c] = cells.len() as u32;
                cells.push(c);
            }
        }
        let mut valid = Vec::new();
        let mut slot = Vec::new();
        let mut logits_const = Vec::new();
        for (k, &c) in it.cell_ids.iter().enumerate() {
            if c >= 0 && (c as usize) < n_cells {
                valid.push(k as u32);
                slot.push(slot_of[c as usize]);
                if let Some(lp) = it.log_priors {
                    logits_const.push(lp[k]);
                }
            }
        }
        plans.push(Plan {
            valid,
            slot,
            cells,
            logits_const,
        });
    }
    let c_max = plans.iter().map(|p| p.cells.len()).max().unwrap_or(0);

    let mut masks = vec![0u8; b * c_max];
    for (i, plan) in plans.iter().enumerate() {
        let row = &mut masks[i * c_max..(i + 1) * c_max];
        match padding {
            GridPadding::Upstream => {
                row.copy_from_slice(&upstream_cell_mask(&plan.cells, n_cells)[..c_max])
            }
            GridPadding::Masked => row[..plan.cells.len()].fill(1),
        }
    }
    let masks_t = Tensor::from_vec(masks, (b, c_max), dev)?;
    let cells: Vec<Vec<usize>> = plans.iter().map(|p| p.cells.clone()).collect();
    if c_max == 0 {
        return Ok(GridReadout {
            embeds: Tensor::zeros((b, 0, hidden), DType::F32, dev)?,
            masks: masks_t,
            cells,
        });
    }

    let fast = items.iter().all(|it| {
        it.patches.chunks().all(|(f, r)| {
            !f.track_op()
                && !r.track_op()
                && f.dtype() == DType::F32
                && r.dtype() == DType::F32
                && matches!(f.device(), Device::Cpu)
        })
    });
    // Softmax weights per valid patch: exp(l − max_cell) / Σ_cell, l = relevance (+ log w).
    let weights_of = |plan: &Plan, rel: &[f32]| -> Vec<f32> {
        let n_kept = plan.cells.len();
        let logits: Vec<f32> = if plan.logits_const.is_empty() {
            plan.valid.iter().map(|&k| rel[k as usize]).collect()
        } else {
            plan.valid
                .iter()
                .zip(&plan.logits_const)
                .map(|(&k, c)| rel[k as usize] + c)
                .collect()
        };
        let mut cmax = vec![f32::NEG_INFINITY; n_kept];
        for (&s, &l) in plan.slot.iter().zip(&logits) {
            let m = &mut cmax[s as usize];
            if l > *m {
                *m = l;
            }
        }
        let e: Vec<f32> = plan
            .slot
            .iter()
            .zip(&logits)
            .map(|(&s, &l)| (l - cmax[s as usize]).exp())
            .collect();
        let mut denom = vec![0f32; n_kept];
        for (&s, &e) in plan.slot.iter().zip(&e) {
            denom[s as usize] += e;
        }
        plan.slot
            .iter()
            .zip(&e)
            .map(|(&s, &e)| e / denom[s as usize])
            .collect()
    };

    let agg = if fast {
        // One pass over the stored features: agg[slot] += w · F[p].
        let mut agg = vec![0f32; b * c_max * width];
        for (i, (it, plan)) in items.iter().zip(&plans).enumerate() {
            if plan.valid.is_empty() {
                continue;
            }
            let rel: Vec<f32> = it.patches.relevance()?.to_vec1()?;
            let wts = weights_of(plan, &rel);
            let out = &mut agg[i * c_max * width..(i + 1) * c_max * width];
            let mut k = 0usize; // position in plan.valid
            let mut base = 0usize; // slot index of the chunk's first row
            for (f, _) in it.patches.chunks() {
                let rows = f.dim(0)?;
                let f = f.contiguous()?;
                let (storage, layout) = f.storage_and_layout();
                let data = match &*storage {
                    candle_core::Storage::Cpu(candle_core::CpuStorage::F32(d)) => d,
                    _ => {
                        return Err(GridMMError::Input(
                            "grid features: expected f32 CPU storage".into(),
                        ))
                    }
                };
                let (o, _) = layout.contiguous_offsets().expect("contiguous");
                while k < plan.valid.len() && (plan.valid[k] as usize) < base + rows {
                    let r = plan.valid[k] as usize - base;
                    let src = &data[o + r * width..o + (r + 1) * width];
                    let s = plan.slot[k] as usize;
                    let w = wts[k];
                    out[s * width..(s + 1) * width]
                        .iter_mut()
                        .zip(src)
                        .for_each(|(a, x)| *a += w * x);
                    k += 1;
                }
                base += rows;
            }
        }
        Tensor::from_vec(agg, (b, c_max, width), dev)?
    } else {
        let mut aggs = Vec::with_capacity(b);
        for (it, plan) in items.iter().zip(&plans) {
            let n_kept = plan.cells.len();
            let mut agg = Tensor::zeros((c_max, width), DType::F32, dev)?;
            if !plan.valid.is_empty() {
                let p = it.patches.len()?;
                let all_valid = plan.valid.len() == p;
                let valid_idx = Tensor::new(plan.valid.as_slice(), dev)?;
                let (fts, rel) = if all_valid {
                    (it.patches.features()?, it.patches.relevance()?)
                } else {
                    (
                        it.patches.features()?.index_select(&valid_idx, 0)?,
                        it.patches.relevance()?.index_select(&valid_idx, 0)?,
                    )
                };
                let rel = rel.to_dtype(DType::F32)?;
                let logits = if it.log_priors.is_some() {
                    (&rel + Tensor::new(plan.logits_const.as_slice(), dev)?)?
                } else {
                    rel
                };
                // Per-cell max (a constant shift for stability), gathered back to the patches.
                let lv: Vec<f32> = logits.to_vec1()?;
                let mut cmax = vec![f32::NEG_INFINITY; n_kept];
                for (&s, &l) in plan.slot.iter().zip(&lv) {
                    let m = &mut cmax[s as usize];
                    if l > *m {
                        *m = l;
                    }
                }
                let shift: Vec<f32> = plan.slot.iter().map(|&s| cmax[s as usize]).collect();
                let slot_idx = Tensor::new(plan.slot.as_slice(), dev)?;
                let e = (logits - Tensor::new(shift.as_slice(), dev)?)?.exp()?;
                let denom = Tensor::zeros(n_kept, DType::F32, dev)?.index_add(&slot_idx, &e, 0)?;
                let wts = (e / denom.index_select(&slot_idx, 0)?)?;
                let weighted = fts
                    .to_dtype(DType::F32)?
                    .broadcast_mul(&wts.unsqueeze(1)?)?;
                agg = agg.index_add(&slot_idx, &weighted, 0)?;
            }
            aggs.push(agg);
        }
        Tensor::stack(&aggs, 0)?
    };

    // grid_proj of the kept cells; padding rows stay zero. Cell position embeddings of the kept
    // cells are added (zero for padding).
    let kept: Vec<f32> = plans
        .iter()
        .flat_map(|p| (0..c_max).map(move |s| (s < p.cells.len()) as u8 as f32))
        .collect();
    let kept = Tensor::from_vec(kept, (b, c_max, 1), dev)?;
    let mut pos_idx = Vec::with_capacity(b * c_max);
    for (i, plan) in plans.iter().enumerate() {
        for s in 0..c_max {
            // Row b·cells + cell of the flattened pos_embeds; padding points at row 0 (masked).
            pos_idx.push(plan.cells.get(s).map_or(0, |&c| (i * n_cells + c) as u32));
        }
    }
    let pos = pos_embeds
        .reshape((b * n_cells, hidden))?
        .index_select(&Tensor::from_vec(pos_idx, b * c_max, dev)?, 0)?
        .reshape((b, c_max, hidden))?;
    let embeds = (grid_proj.forward(&agg)? + pos)?.broadcast_mul(&kept)?;
    Ok(GridReadout {
        embeds,
        masks: masks_t,
        cells,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Checks the vectorised segment softmax against a direct per-cell computation.
    #[test]
    fn segment_softmax_matches_per_cell_loop() -> Result<()> {
        let dev = Device::Cpu;
        let p = 9;
        let h = 3;
        let proj_v: Vec<f32> = (0..p * h)
            .map(|i| ((i * 7919) % 13) as f32 * 0.3 - 1.5)
            .collect();
        let rel_v: Vec<f32> = vec![5.0, -2.0, 80.0, 0.5, 1.0, 1.0, -100.0, 3.0, 2.0];
        let cells: Vec<i64> = vec![4, 4, 1, -1, 4, 7, 1, 1, 300];
        let w: Vec<f32> = vec![0.5, 1.0, 0.9, 0.4, 0.35, 1.0, 0.7, 1e-9, 0.6];
        // The caller's log-prior (DART floors the weight at 1e-6 before the log).
        let lp: Vec<f32> = w.iter().map(|x| x.max(1e-6).ln()).collect();
        // Two chunks, to exercise the chunk walk; grid_proj = identity, so the cells are the
        // weighted sums themselves.
        let mut patches = GridPatches::new(
            Tensor::from_vec(proj_v[..4 * h].to_vec(), (4, h), &dev)?,
            Tensor::from_vec(rel_v[..4].to_vec(), 4, &dev)?,
        )?;
        patches.append(&GridPatches::new(
            Tensor::from_vec(proj_v[4 * h..].to_vec(), (p - 4, h), &dev)?,
            Tensor::from_vec(rel_v[4..].to_vec(), p - 4, &dev)?,
        )?)?;
        let n_cells = 8;
        let pos = Tensor::zeros((1, n_cells, h), DType::F32, &dev)?;
        let eye = Linear::from_parts(
            Tensor::eye(h, DType::F32, &dev)?,
            Some(Tensor::zeros(h, DType::F32, &dev)?),
        )?;
        let out = aggregate_cells(
            &[CellAssignment {
                patches: &patches,
                cell_ids: &cells,
                log_priors: Some(&lp),
            }],
            &pos,
            n_cells,
            &eye,
            GridPadding::Upstream,
        )?;
        assert_eq!(out.cells, vec![vec![1, 4, 7]]);
        // The differentiable path (a variable on the tape) gives the same cells.
        let var = candle_core::Var::from_tensor(&patches.features()?)?;
        let tracked = GridPatches::new(var.as_tensor().clone(), patches.relevance()?)?;
        let out2 = aggregate_cells(
            &[CellAssignment {
                patches: &tracked,
                cell_ids: &cells,
                log_priors: Some(&lp),
            }],
            &pos,
            n_cells,
            &eye,
            GridPadding::Upstream,
        )?;
        let diff = (out.embeds.clone() - out2.embeds)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        assert!(
            diff < 1e-6,
            "fast vs differentiable readout differ by {diff}"
        );
        let got: Vec<Vec<f32>> = out.embeds.get(0)?.to_vec2()?;
        for (slot, &cell) in [1usize, 4, 7].iter().enumerate() {
            let members: Vec<usize> = (0..p).filter(|&k| cells[k] == cell as i64).collect();
            let logits: Vec<f64> = members
                .iter()
                .map(|&k| rel_v[k] as f64 + lp[k] as f64)
                .collect();
            let m = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let z: f64 = logits.iter().map(|l| (l - m).exp()).sum();
            for d in 0..h {
                let want: f64 = members
                    .iter()
                    .zip(&logits)
                    .map(|(&k, l)| (l - m).exp() / z * proj_v[k * h + d] as f64)
                    .sum();
                assert!(
                    (got[slot][d] as f64 - want).abs() < 1e-5,
                    "cell {cell} dim {d}: {} vs {want}",
                    got[slot][d]
                );
            }
        }
        Ok(())
    }

    #[test]
    fn replace_rows_swaps_slots() -> Result<()> {
        let dev = Device::Cpu;
        let mut g = GridPatches::new(
            Tensor::from_vec(vec![0f32, 1., 2., 3.], (4, 1), &dev)?,
            Tensor::from_vec(vec![0f32, 1., 2., 3.], 4, &dev)?,
        )?;
        let new = GridPatches::new(
            Tensor::from_vec(vec![30f32, 10.], (2, 1), &dev)?,
            Tensor::from_vec(vec![30f32, 10.], 2, &dev)?,
        )?;
        g.replace_rows(&[3, 1], &new)?;
        assert_eq!(g.relevance()?.to_vec1::<f32>()?, vec![0., 10., 2., 30.]);
        assert_eq!(
            g.features()?.flatten_all()?.to_vec1::<f32>()?,
            vec![0., 10., 2., 30.]
        );
        let one = GridPatches::new(
            new.features()?.narrow(0, 0, 1)?,
            new.relevance()?.narrow(0, 0, 1)?,
        )?;
        assert!(g.replace_rows(&[9], &one).is_err());
        Ok(())
    }
}
