//! Latency of the model on this machine: builds a model of the given config (default: the
//! full upstream size) with random weights and times each call (median of a few runs).
//!
//! Navigation is timed two ways: `upstream` passes raw patch features, so every stored patch is
//! scored against the instruction again each step, as the PyTorch code does; `cached` keeps the
//! per-patch relevance across steps ([`GridPatches`]) and scores only the 588 patches of the
//! newest observation (included in the time). Both use the instruction context precomputed once
//! per episode, and both project the aggregated cells rather than every patch (see
//! [`crate::grid`]), so the two differ only by the relevance matmul over the old patches.
//!
//! For a per-module breakdown run the `nav_step` example with `GRIDMM_PROFILE=1`
//! ([`crate::prof`]).

use std::fmt::Write as _;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::error::Result;
use crate::model::{GridFeatures, GridItem, NavigationInputs, PanoramaInputs};
use crate::{GridMM, GridMMConfig, GridPatches};

/// The profiler's totals (wall ms, spans, FLOP) per span name since the last [`reset_profile`]
/// (spans are recorded when `GRIDMM_PROFILE` is set).
pub use crate::prof::report as profile_report;
/// Clears the profiler's totals.
pub use crate::prof::reset as reset_profile;
/// One span name's totals in [`profile_report`].
pub use crate::prof::Totals as ProfileTotals;

/// The host's measured f32 FMA peak in GFLOP/s for a number of threads (see [`crate::peak`]).
pub use crate::peak::fma_peak_gflops;

/// FLOP of the model's matrix products made by this thread so far (linear layers,
/// attention, grid relevance; 2 per multiply-add).
pub use crate::flops::this_thread as flop_count;

/// Patches per observation (12 views × 7 × 7).
pub const PATCHES_PER_STEP: usize = 588;

#[derive(Debug, Clone)]
pub struct BenchOptions {
    pub config: GridMMConfig,
    pub batches: Vec<usize>,
    /// Navigation steps t to time: 1 + 4t graph nodes, 588·t grid patches.
    pub steps: Vec<usize>,
    pub runs: usize,
    pub txt_len: usize,
    pub pano_len: usize,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self {
            config: GridMMConfig::full(),
            batches: vec![1, 8],
            steps: vec![1, 7],
            runs: 5,
            txt_len: 80,
            pano_len: 40,
        }
    }
}

#[derive(Debug, Clone)]
pub struct BenchRow {
    pub call: String,
    pub batch: usize,
    /// Floating-point operations of one call's matrix products (see [`flop_count`]).
    pub flop: u64,
    pub median_ms: f64,
    pub min_ms: f64,
    pub runs: usize,
}

#[derive(Debug, Clone)]
pub struct BenchReport {
    pub parameters: usize,
    pub threads: usize,
    /// The host's f32 FMA peak on `threads` threads, measured before the calls (GFLOP/s).
    pub peak_gflops: f64,
    pub rows: Vec<BenchRow>,
}

impl BenchReport {
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "GridMM latency ({:.1} M parameters, {} threads, f32 CPU; this host's f32 FMA peak on \
             {} threads, measured: {:.1} GFLOP/s)",
            self.parameters as f64 / 1e6,
            self.threads,
            self.threads,
            self.peak_gflops
        );
        let _ = writeln!(
            s,
            "{:<34} {:>5} {:>11} {:>9} {:>8} {:>8} {:>6} {:>11}",
            "call", "batch", "median ms", "min ms", "GFLOP", "GFLOP/s", "% peak", "ms at peak"
        );
        for r in &self.rows {
            let gflop = r.flop as f64 / 1e9;
            let rate = gflop / (r.median_ms / 1e3);
            let _ = writeln!(
                s,
                "{:<34} {:>5} {:>11.1} {:>9.1} {:>8.2} {:>8.1} {:>6.0} {:>11.1}",
                r.call,
                r.batch,
                r.median_ms,
                r.min_ms,
                gflop,
                rate,
                100.0 * rate / self.peak_gflops,
                gflop / self.peak_gflops * 1e3
            );
        }
        s
    }

    pub fn get(&self, call: &str, batch: usize) -> Option<&BenchRow> {
        self.rows
            .iter()
            .find(|r| r.call == call && r.batch == batch)
    }
}

/// `(median ms, min ms, FLOP of one call)`; the warm-up call is the one counted.
fn time<F: FnMut() -> Result<()>>(runs: usize, mut f: F) -> Result<(f64, f64, u64)> {
    let before = flop_count();
    f()?; // warm-up
    let flop = flop_count() - before;
    let mut ms = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        f()?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(|a, b| a.total_cmp(b));
    Ok((ms[ms.len() / 2], ms[0], flop))
}

/// Deterministic pseudo-random values in [-1, 1) (keeps the bench free of RNG deps).
fn pseudo(n: usize, seed: u64) -> Vec<f32> {
    let mut x = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((x >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn rand_t(shape: &[usize], seed: u64, dev: &Device) -> Result<Tensor> {
    let n = shape.iter().product();
    Ok(Tensor::from_vec(pseudo(n, seed), shape, dev)?)
}

/// Nanoseconds on CPU of all threads of this process (Linux `schedstat`); 0 elsewhere. Steadier
/// than wall time on a loaded machine.
pub fn cpu_ns() -> u64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else {
        return 0;
    };
    dir.filter_map(|e| e.ok())
        .filter_map(|e| std::fs::read_to_string(e.path().join("schedstat")).ok())
        .filter_map(|s| {
            s.split_whitespace()
                .next()
                .and_then(|x| x.parse::<u64>().ok())
        })
        .sum()
}

/// An inference model of `cfg` with upstream-style random initialisation (N(0, 0.02)), and its
/// parameter count. The weights are detached (no autograd tape).
pub fn random_model(cfg: &GridMMConfig, dev: &Device) -> Result<(GridMM, usize)> {
    let vm = VarMap::new();
    GridMM::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, dev))?;
    let tensors: std::collections::HashMap<String, Tensor> = vm
        .data()
        .lock()
        .expect("varmap poisoned")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    let params = tensors.values().map(|t| t.elem_count()).sum();
    let model = GridMM::new(cfg, VarBuilder::from_tensors(tensors, DType::F32, dev))?;
    Ok((model, params))
}

/// Like [`random_model`] but a pure function of `seed`: matrices get pseudo-random values of
/// upstream's scale (±0.02·√3, the std of N(0, 0.02)), LayerNorm gains stay 1 and biases 0.
/// Tests use it so that a random model behaves the same on every run.
pub fn seeded_model(cfg: &GridMMConfig, dev: &Device, seed: u64) -> Result<GridMM> {
    let vm = VarMap::new();
    GridMM::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, dev))?;
    let data = vm.data().lock().expect("varmap poisoned");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut tensors = std::collections::HashMap::new();
    for (i, name) in names.into_iter().enumerate() {
        let t = data[name].as_tensor();
        let v = if t.rank() >= 2 {
            let n = t.elem_count();
            let vals: Vec<f32> = pseudo(n, seed.wrapping_add(i as u64 * 7919))
                .into_iter()
                .map(|x| x * 0.02 * 3f32.sqrt())
                .collect();
            Tensor::from_vec(vals, t.shape(), dev)?
        } else {
            t.detach()
        };
        tensors.insert(name.clone(), v);
    }
    drop(data);
    GridMM::new(cfg, VarBuilder::from_tensors(tensors, DType::F32, dev))
}

pub fn run_bench(opts: &BenchOptions) -> Result<BenchReport> {
    let dev = Device::Cpu;
    let cfg = &opts.config;
    let threads = candle_core::utils::get_num_threads();
    let peak_gflops = fma_peak_gflops(threads, 0.3, 3);
    let (model, parameters) = random_model(cfg, &dev)?;
    let mut rows = Vec::new();
    for &b in &opts.batches {
        let l = opts.txt_len;
        let ids: Vec<u32> = pseudo(b * l, 1)
            .iter()
            .map(|x| ((x + 1.0) * 0.5 * (cfg.vocab_size - 1) as f32) as u32)
            .collect();
        let ids = Tensor::from_vec(ids, (b, l), &dev)?;
        let masks = Tensor::ones((b, l), DType::U8, &dev)?;
        let mut txt = None;
        let (med, min, flop) = time(opts.runs, || {
            txt = Some(model.forward_language(&ids, &masks)?.detach());
            Ok(())
        })?;
        rows.push(BenchRow {
            call: format!("language ({l} tokens)"),
            batch: b,
            flop,
            median_ms: med,
            min_ms: min,
            runs: opts.runs,
        });
        let txt = txt.expect("ran");

        let np = opts.pano_len;
        let pano_in = PanoramaInputs {
            view_img_fts: rand_t(&[b, np, cfg.image_feat_size], 2, &dev)?,
            obj_img_fts: None,
            loc_fts: rand_t(&[b, np, cfg.angle_feat_size + 3], 3, &dev)?,
            nav_types: Tensor::from_vec(
                (0..b * np).map(|i| (i % np < 4) as u32).collect::<Vec<_>>(),
                (b, np),
                &dev,
            )?,
            view_lens: vec![np; b],
            obj_lens: vec![],
        };
        let mut pano = None;
        let (med, min, flop) = time(opts.runs, || {
            pano = Some(model.forward_panorama(&pano_in)?.0.detach());
            Ok(())
        })?;
        rows.push(BenchRow {
            call: format!("panorama ({np} tokens)"),
            batch: b,
            flop,
            median_ms: med,
            min_ms: min,
            runs: opts.runs,
        });
        let pano = pano.expect("ran");

        let text = model.text_context(&txt, &masks)?;
        for &t in &opts.steps {
            let case = NavCase::new(&model, &text, &pano, t)?;
            let (med, min, flop) = time(opts.runs, || {
                model.forward_navigation(&text, &case.upstream_inputs())?;
                Ok(())
            })?;
            rows.push(BenchRow {
                call: format!("navigation t={t} upstream"),
                batch: b,
                flop,
                median_ms: med,
                min_ms: min,
                runs: opts.runs,
            });
            let (med, min, flop) = time(opts.runs, || {
                case.run_cached(&model, &text)?;
                Ok(())
            })?;
            rows.push(BenchRow {
                call: format!("navigation t={t} cached"),
                batch: b,
                flop,
                median_ms: med,
                min_ms: min,
                runs: opts.runs,
            });
        }
    }
    Ok(BenchReport {
        parameters,
        threads,
        peak_gflops,
        rows,
    })
}

/// Navigation inputs of upstream size at step `t` (1 + 4t graph nodes, 588·t patches) for a
/// batch of `pano.dim(0)`, with the projections of the first t−1 observations already cached.
pub struct NavCase {
    pub t: usize,
    pub base: NavigationInputs,
    pub grid_fts: Vec<Tensor>,
    pub cells: Vec<Vec<i64>>,
    pub log_priors: Vec<Vec<f32>>,
    /// Cached projections of the first t−1 observations, per item.
    pub kept: Vec<GridPatches>,
}

impl NavCase {
    /// `pano`: `(B, pano_len, H)` panorama embeddings (the viewpoint tokens).
    pub fn new(model: &GridMM, text: &crate::TextContext, pano: &Tensor, t: usize) -> Result<Self> {
        let cfg = model.config();
        let dev = model.device().clone();
        let dev = &dev;
        let h = cfg.hidden_size;
        let (b, np, _) = pano.dims3()?;
        let n_g = 1 + 4 * t;
        let n_p = PATCHES_PER_STEP * t;
        let nv = np + 1;
        let grid_fts: Vec<Tensor> = (0..b)
            .map(|i| rand_t(&[n_p, cfg.grid_feat_size], 10 + i as u64, dev))
            .collect::<Result<_>>()?;
        let cells: Vec<Vec<i64>> = (0..b)
            .map(|i| {
                pseudo(n_p, 20 + i as u64)
                    .iter()
                    .map(|x| {
                        if *x < -0.95 {
                            -1
                        } else {
                            ((x + 1.0) * 0.5 * (cfg.grid_cells as f32 - 1.0)) as i64
                        }
                    })
                    .collect()
            })
            .collect();
        // Log-priors of decay weights in [0.35, 0.95] (what DART would hand the model).
        let log_priors: Vec<Vec<f32>> = (0..b)
            .map(|i| {
                pseudo(n_p, 30 + i as u64)
                    .iter()
                    .map(|x| (0.35 + 0.3 * (x + 1.0)).ln())
                    .collect()
            })
            .collect();
        let visited: Vec<u8> = (0..b * n_g)
            .map(|k| {
                let j = k % n_g;
                (j >= 1 && j <= t) as u8
            })
            .collect();
        let gmap_vpids: Vec<Vec<Option<String>>> = (0..b)
            .map(|_| {
                (0..n_g)
                    .map(|j| if j == 0 { None } else { Some(format!("n{j}")) })
                    .collect()
            })
            .collect();
        let vp_cand: Vec<Vec<Option<String>>> = (0..b)
            .map(|_| {
                (0..nv)
                    .map(|j| {
                        if (1..=4).contains(&j) {
                            Some(format!("n{}", n_g - j))
                        } else {
                            None
                        }
                    })
                    .collect()
            })
            .collect();
        let vp_img = Tensor::cat(&[&Tensor::zeros((b, 1, h), DType::F32, dev)?, pano], 1)?;
        let nav_mask: Vec<u8> = (0..b * nv)
            .map(|k| {
                let j = k % nv;
                (j <= 4) as u8
            })
            .collect();
        let base = NavigationInputs {
            gmap_img_embeds: rand_t(&[b, n_g, h], 40, dev)?,
            gmap_step_ids: Tensor::from_vec(
                (0..b * n_g)
                    .map(|k| ((k % n_g).min(t)) as u32)
                    .collect::<Vec<_>>(),
                (b, n_g),
                dev,
            )?,
            gmap_pos_fts: rand_t(&[b, n_g, cfg.angle_feat_size + 3], 41, dev)?,
            gmap_masks: Tensor::ones((b, n_g), DType::U8, dev)?,
            gmap_visited_masks: Tensor::from_vec(visited, (b, n_g), dev)?,
            gmap_vpids,
            vp_img_embeds: vp_img,
            vp_pos_fts: rand_t(&[b, nv, 2 * cfg.angle_feat_size + 6], 42, dev)?,
            vp_masks: Tensor::ones((b, nv), DType::U8, dev)?,
            vp_nav_masks: Tensor::from_vec(nav_mask, (b, nv), dev)?,
            vp_obj_masks: None,
            vp_obj_text_match: None,
            vp_cand_vpids: vp_cand,
            grid: Vec::new(),
            gridmap_pos_fts: rand_t(&[b, cfg.grid_cells, 5], 43, dev)?,
            grid_padding: crate::GridPadding::Upstream,
        };
        let old = n_p - PATCHES_PER_STEP;
        let kept: Vec<GridPatches> = (0..b)
            .map(|i| model.project_grid_patches(text, i, &grid_fts[i].narrow(0, 0, old)?))
            .collect::<Result<_>>()?;
        Ok(Self {
            t,
            base,
            grid_fts,
            cells,
            log_priors,
            kept,
        })
    }

    /// Upstream-style inputs: raw features, everything re-projected by the call.
    pub fn upstream_inputs(&self) -> NavigationInputs {
        let mut raw = self.base.clone();
        raw.grid = (0..self.grid_fts.len())
            .map(|i| GridItem {
                features: GridFeatures::Raw(self.grid_fts[i].clone()),
                cell_ids: self.cells[i].clone(),
                log_priors: Some(self.log_priors[i].clone()),
            })
            .collect();
        raw
    }

    /// One cached step: projects only the newest observation's 588 patches per item, appends
    /// them to the kept projections, then runs navigation.
    pub fn run_cached(
        &self,
        model: &GridMM,
        text: &crate::TextContext,
    ) -> Result<crate::NavigationOutputs> {
        let old = PATCHES_PER_STEP * (self.t - 1);
        let mut inp = self.base.clone();
        let sp = crate::prof::span("nav.project_new_patches");
        for i in 0..self.grid_fts.len() {
            let mut g = self.kept[i].clone();
            g.append(&model.project_grid_patches(
                text,
                i,
                &self.grid_fts[i].narrow(0, old, PATCHES_PER_STEP)?,
            )?)?;
            inp.grid.push(GridItem {
                features: GridFeatures::Projected(g),
                cell_ids: self.cells[i].clone(),
                log_priors: Some(self.log_priors[i].clone()),
            });
        }
        drop(sp);
        let _sp = crate::prof::span("nav.total");
        model.forward_navigation(text, &inp)
    }
}

/// Random language + panorama outputs of bench size for batch `b` (for [`NavCase::new`]).
pub fn bench_context(
    model: &GridMM,
    b: usize,
    txt_len: usize,
    pano_len: usize,
) -> Result<(crate::TextContext, Tensor)> {
    let cfg = model.config();
    let dev = model.device().clone();
    let txt = rand_t(&[b, txt_len, cfg.hidden_size], 50, &dev)?;
    let masks = Tensor::ones((b, txt_len), DType::U8, &dev)?;
    let pano = rand_t(&[b, pano_len, cfg.hidden_size], 51, &dev)?;
    Ok((model.text_context(&txt, &masks)?, pano))
}
