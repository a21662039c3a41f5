//! Grid Memory Map readout: per-cell, instruction-relevance-weighted aggregation of the stored
//! patch features (GridMM's `forward_navigation_per_step`, first half).
//!
//! Upstream re-projects every stored patch at every step and loops over the 196 cells in
//! Python. Here the two per-patch quantities that do not change during an episode —
//! `grid_proj(F)` and the relevance `r = max_tokens(F · text_proj(txt)ᵀ)` — live in
//! [`GridPatches`], which a caller can keep and extend with the new patches of each step
//! ([`GridPatches::append`]); the cell aggregation is one segment softmax over all patches
//! (a gather of per-cell maxima, one `index_add` for the denominators and one for the weighted
//! sums), not a loop of tiny per-cell ops. Everything stays differentiable (the per-cell maxima
//! are a constant shift, which does not change the softmax or its gradient).

use candle_core::{DType, Device, Tensor};

use crate::error::{GridMMError, Result};

/// Per-patch inputs of the readout for one batch item, in memory-slot order.
#[derive(Debug, Clone)]
pub struct GridPatches {
    /// `grid_proj(grid_fts)`, `(P, hidden)`.
    pub proj: Tensor,
    /// `max over all (padded) text tokens of grid_fts · text_proj(txt_embeds)ᵀ`, `(P,)`.
    pub relevance: Tensor,
}

impl GridPatches {
    /// No patches yet.
    pub fn empty(hidden: usize, device: &Device) -> Result<Self> {
        Ok(Self {
            proj: Tensor::zeros((0, hidden), DType::F32, device)?,
            relevance: Tensor::zeros(0, DType::F32, device)?,
        })
    }

    pub fn len(&self) -> Result<usize> {
        Ok(self.relevance.dim(0)?)
    }

    pub fn is_empty(&self) -> Result<bool> {
        Ok(self.len()? == 0)
    }

    /// Appends the patches of a new observation (slot order = append order).
    pub fn append(&mut self, new: &GridPatches) -> Result<()> {
        if new.len()? == 0 {
            return Ok(());
        }
        if self.len()? == 0 {
            *self = new.clone();
            return Ok(());
        }
        self.proj = Tensor::cat(&[&self.proj, &new.proj], 0)?;
        self.relevance = Tensor::cat(&[&self.relevance, &new.relevance], 0)?;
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
                return Err(GridMMError::Input(format!("replace_rows: row {r} out of range ({n} slots)")));
            }
            src[r] = (n + k) as u32;
        }
        let idx = Tensor::new(src.as_slice(), self.proj.device())?;
        self.proj = Tensor::cat(&[&self.proj, &new.proj], 0)?.index_select(&idx, 0)?;
        self.relevance = Tensor::cat(&[&self.relevance, &new.relevance], 0)?.index_select(&idx, 0)?;
        Ok(())
    }
}

/// One batch item of the readout: its patches, the cell of each patch at this step (0..cells,
/// anything else = invalid / not in the map), and optionally DART's per-patch memory weights.
pub struct CellAssignment<'a> {
    pub patches: &'a GridPatches,
    pub cell_ids: &'a [i64],
    pub memory_weights: Option<&'a [f32]>,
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
    (0..n_cells).map(|k| if k < n { 1 } else if k < s { occ[k] } else { 0 }).collect()
}

/// Aggregates each item's patches into its non-empty cells. `pos_embeds`: `(B, cells, hidden)`,
/// the already embedded `gridmap_pos_fts`.
pub fn aggregate_cells(items: &[CellAssignment<'_>], pos_embeds: &Tensor, n_cells: usize) -> Result<GridReadout> {
    let (b, pc, hidden) = pos_embeds.dims3()?;
    if b != items.len() || pc != n_cells {
        return Err(GridMMError::Input(format!(
            "gridmap_pos_fts embeds are {:?}, expected ({}, {n_cells}, H)",
            pos_embeds.dims(),
            items.len()
        )));
    }
    let dev = pos_embeds.device();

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
            return Err(GridMMError::Input(format!("item {i}: {} grid cell ids for {p} patches", it.cell_ids.len())));
        }
        if let Some(w) = it.memory_weights {
            if w.len() != p {
                return Err(GridMMError::Input(format!("item {i}: {} memory weights for {p} patches", w.len())));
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
                if let Some(w) = it.memory_weights {
                    logits_const.push(w[k].max(1e-6).ln());
                }
            }
        }
        plans.push(Plan { valid, slot, cells, logits_const });
    }
    let c_max = plans.iter().map(|p| p.cells.len()).max().unwrap_or(0);

    let mut embeds = Vec::with_capacity(b);
    let mut masks = vec![0u8; b * c_max];
    for (i, plan) in plans.iter().enumerate() {
        masks[i * c_max..(i + 1) * c_max].copy_from_slice(&upstream_cell_mask(&plan.cells, n_cells)[..c_max]);
    }
    for (i, (it, plan)) in items.iter().zip(&plans).enumerate() {
        let n_kept = plan.cells.len();
        if c_max == 0 {
            continue;
        }
        let mut agg = Tensor::zeros((c_max, hidden), DType::F32, dev)?;
        if !plan.valid.is_empty() {
            let p = it.patches.len()?;
            let all_valid = plan.valid.len() == p;
            let valid_idx = Tensor::new(plan.valid.as_slice(), dev)?;
            let (proj, rel) = if all_valid {
                (it.patches.proj.clone(), it.patches.relevance.clone())
            } else {
                (it.patches.proj.index_select(&valid_idx, 0)?, it.patches.relevance.index_select(&valid_idx, 0)?)
            };
            let rel = rel.to_dtype(DType::F32)?;
            let logits = if it.memory_weights.is_some() {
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
            let weighted = proj.broadcast_mul(&wts.unsqueeze(1)?)?;
            agg = agg.index_add(&slot_idx, &weighted, 0)?;
        }
        // Cell position embeddings of the kept cells; padding rows stay zero.
        let cell_idx: Vec<u32> = plan.cells.iter().map(|&c| c as u32).collect();
        let pos_i = pos_embeds.get(i)?;
        let pos_kept = if n_kept > 0 {
            pos_i.index_select(&Tensor::new(cell_idx.as_slice(), dev)?, 0)?
        } else {
            Tensor::zeros((0, hidden), DType::F32, dev)?
        };
        let pos_padded = if n_kept < c_max {
            Tensor::cat(&[&pos_kept, &Tensor::zeros((c_max - n_kept, hidden), DType::F32, dev)?], 0)?
        } else {
            pos_kept
        };
        embeds.push((agg + pos_padded)?);
    }
    let embeds = if c_max == 0 {
        Tensor::zeros((b, 0, hidden), DType::F32, dev)?
    } else {
        Tensor::stack(&embeds, 0)?
    };
    let masks = Tensor::from_vec(masks, (b, c_max), dev)?;
    Ok(GridReadout { embeds, masks, cells: plans.into_iter().map(|p| p.cells).collect() })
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
        let proj_v: Vec<f32> = (0..p * h).map(|i| ((i * 7919) % 13) as f32 * 0.3 - 1.5).collect();
        let rel_v: Vec<f32> = vec![5.0, -2.0, 80.0, 0.5, 1.0, 1.0, -100.0, 3.0, 2.0];
        let cells: Vec<i64> = vec![4, 4, 1, -1, 4, 7, 1, 1, 300];
        let w: Vec<f32> = vec![0.5, 1.0, 0.9, 0.4, 0.35, 1.0, 0.7, 1e-9, 0.6];
        let patches = GridPatches {
            proj: Tensor::from_vec(proj_v.clone(), (p, h), &dev)?,
            relevance: Tensor::from_vec(rel_v.clone(), p, &dev)?,
        };
        let n_cells = 8;
        let pos = Tensor::zeros((1, n_cells, h), DType::F32, &dev)?;
        let out = aggregate_cells(
            &[CellAssignment { patches: &patches, cell_ids: &cells, memory_weights: Some(&w) }],
            &pos,
            n_cells,
        )?;
        assert_eq!(out.cells, vec![vec![1, 4, 7]]);
        let got: Vec<Vec<f32>> = out.embeds.get(0)?.to_vec2()?;
        for (slot, &cell) in [1usize, 4, 7].iter().enumerate() {
            let members: Vec<usize> = (0..p).filter(|&k| cells[k] == cell as i64).collect();
            let logits: Vec<f64> = members.iter().map(|&k| rel_v[k] as f64 + (w[k].max(1e-6) as f64).ln()).collect();
            let m = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let z: f64 = logits.iter().map(|l| (l - m).exp()).sum();
            for d in 0..h {
                let want: f64 = members
                    .iter()
                    .zip(&logits)
                    .map(|(&k, l)| (l - m).exp() / z * proj_v[k * h + d] as f64)
                    .sum();
                assert!((got[slot][d] as f64 - want).abs() < 1e-5, "cell {cell} dim {d}: {} vs {want}", got[slot][d]);
            }
        }
        Ok(())
    }

    #[test]
    fn replace_rows_swaps_slots() -> Result<()> {
        let dev = Device::Cpu;
        let mut g = GridPatches {
            proj: Tensor::from_vec(vec![0f32, 1., 2., 3.], (4, 1), &dev)?,
            relevance: Tensor::from_vec(vec![0f32, 1., 2., 3.], 4, &dev)?,
        };
        let new = GridPatches {
            proj: Tensor::from_vec(vec![30f32, 10.], (2, 1), &dev)?,
            relevance: Tensor::from_vec(vec![30f32, 10.], 2, &dev)?,
        };
        g.replace_rows(&[3, 1], &new)?;
        assert_eq!(g.relevance.to_vec1::<f32>()?, vec![0., 10., 2., 30.]);
        assert!(g.replace_rows(&[9], &GridPatches { proj: new.proj.narrow(0, 0, 1)?, relevance: new.relevance.narrow(0, 0, 1)? }).is_err());
        Ok(())
    }
}
