//! `dart-vln bench model`: latency of the full-size GridMM per call; `dart-vln bench episodes`:
//! whole episodes of the full-size navigator (random weights, synthetic upstream-layout
//! features) per DART variant, so a variant's runtime is measured where the model is large.

use crate::ctx::Ctx;
use anyhow::Context;
use dart::{DartConfig, Variant};
use std::sync::Arc;
use std::time::Instant;
use vln_data::{DataDir, Task};

#[derive(clap::Subcommand)]
pub enum BenchCmd {
    /// Latency of the full-size GridMM (random weights) per language / panorama / navigation call.
    Model(BenchModelArgs),
    /// Wall time of whole episodes per DART variant: the full-size GridMM (seeded random
    /// weights) on synthetic features in the upstream layout (588 grid patches per viewpoint),
    /// over real episodes and scan graphs, one episode at a time. Random weights would stop at
    /// once, so the agent never takes STOP: every episode runs the full 15 decisions and the
    /// memory grows as in a long episode.
    Episodes(BenchEpisodesArgs),
}

#[derive(clap::Args)]
pub struct BenchEpisodesArgs {
    /// Benchmark whose episodes and graphs are walked.
    #[arg(long, default_value = "r2r")]
    pub task: Task,
    #[arg(long, default_value = "val_unseen")]
    pub split: String,
    /// Episodes (evenly spaced over the split).
    #[arg(long, default_value_t = 12)]
    pub episodes: usize,
    /// Variants, each timed on the same episodes.
    #[arg(long, value_delimiter = ',', default_value = "decay-only,decay-prune")]
    pub variants: Vec<Variant>,
    /// Timed passes over the episodes per variant (the minimum is reported).
    #[arg(long, default_value_t = 2)]
    pub runs: usize,
    /// Use the tiny CI config instead of the upstream size.
    #[arg(long)]
    pub tiny: bool,
}

#[derive(clap::Args)]
pub struct BenchModelArgs {
    /// Timed runs per call (median reported).
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
    /// Batch sizes.
    #[arg(long, value_delimiter = ',', default_value = "1,8")]
    pub batch: Vec<usize>,
    /// Navigation steps t (1 + 4t graph nodes, 588·t grid patches).
    #[arg(long, value_delimiter = ',', default_value = "1,7")]
    pub steps: Vec<usize>,
    /// Use the tiny CI config instead of the upstream size.
    #[arg(long)]
    pub tiny: bool,
}

pub fn run(ctx: &Ctx, cmd: BenchCmd) -> anyhow::Result<()> {
    match cmd {
        BenchCmd::Episodes(a) => episodes(ctx, &a),
        BenchCmd::Model(a) => {
            let config = if a.tiny {
                gridmm::GridMMConfig::tiny()
            } else {
                gridmm::GridMMConfig::full()
            };
            let opts = gridmm::bench::BenchOptions {
                config,
                batches: a.batch,
                steps: a.steps,
                runs: a.runs.max(1),
                ..Default::default()
            };
            let report = gridmm::bench::run_bench(&opts)?;
            print!("{}", report.table());
            Ok(())
        }
    }
}

/// The bench's policy: the best-scoring candidate other than STOP (STOP only when nothing else
/// is selectable), so episodes last `max_action_len` decisions whatever the weights.
struct Walk;

impl vln_nav::Policy for Walk {
    fn choose(&mut self, s: &vln_nav::StepView<'_>) -> Result<usize, vln_nav::NavError> {
        let logits: Vec<f32> = s
            .fused_logits
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .map_err(|source| vln_nav::NavError::Tensor {
                instr_id: s.episode.instr_id.clone(),
                source: Box::new(source),
            })?;
        let best = (1..logits.len())
            .filter(|&a| logits[a].is_finite())
            .max_by(|&a, &b| logits[a].total_cmp(&logits[b]).then(b.cmp(&a)));
        Ok(best.unwrap_or(0))
    }
}

/// One variant's timed passes.
struct Timed {
    variant: Variant,
    best_s: f64,
    decisions: usize,
    paths: Vec<Vec<String>>,
}

fn episodes(ctx: &Ctx, a: &BenchEpisodesArgs) -> anyhow::Result<()> {
    let data = DataDir::locate(ctx.data.as_deref())?;
    let all = vln_tasks::load_split(&data, a.task, &a.split)?;
    let step = (all.len() / a.episodes.max(1)).max(1);
    let eps: Vec<_> = all
        .into_iter()
        .step_by(step)
        .take(a.episodes.max(1))
        .collect();
    let enc = vln_data::locate_text_encoder(None)?;
    let tok = vln_tasks::tokenize::InstructionTokenizer::from_file(&enc.join("tokenizer.json"))
        .with_context(|| format!("tokenizer of {}", enc.display()))?;
    let scans = Arc::new(vln_scans::ScanSet::new(data.connectivity_dir()));
    let mut cfg = if a.tiny {
        gridmm::GridMMConfig::tiny()
    } else if a.task == Task::Reverie {
        gridmm::GridMMConfig::full_reverie()
    } else {
        gridmm::GridMMConfig::full()
    };
    // The real tokenizer's ids need the full BERT vocabulary.
    cfg.vocab_size = cfg.vocab_size.max(30522);
    cfg.max_position_embeddings = cfg.max_position_embeddings.max(128);
    let dev = candle_core::Device::Cpu;
    let model = gridmm::bench::seeded_model(&cfg, &dev, 5)?;
    let obs = vln_observe::synthetic::SyntheticObservations {
        scans: scans.clone(),
        view_dim: cfg.image_feat_size,
        grid_dim: cfg.grid_feat_size,
        obj_dim: cfg.has_objects().then_some(cfg.obj_feat_size),
        seed: 3,
    };
    let mut rows: Vec<Timed> = Vec::new();
    for &v in &a.variants {
        let nav = vln_nav::Navigator {
            stop_head: None,
            model: &model,
            members: &[],
            scans: &scans,
            observations: &obs,
            tokenizer: &tok,
            text_features: None,
            cfg: vln_nav::NavConfig {
                dart: DartConfig::for_variant(v),
                ..vln_nav::NavConfig::default()
            },
        };
        let texts = eps
            .iter()
            .map(|e| nav.encode_text(e))
            .collect::<Result<Vec<_>, _>>()?;
        let mut best = f64::INFINITY;
        let (mut decisions, mut paths) = (0, Vec::new());
        for _ in 0..a.runs.max(1) {
            let t0 = Instant::now();
            let mut d = 0;
            let mut p = Vec::new();
            for (e, t) in eps.iter().zip(&texts) {
                let r = nav.run_with(e, t, Some(&mut Walk))?;
                d += r.decisions;
                p.push(r.path);
            }
            best = best.min(t0.elapsed().as_secs_f64());
            (decisions, paths) = (d, p);
        }
        tracing::info!("{v}: {decisions} decisions in {best:.2} s");
        rows.push(Timed {
            variant: v,
            best_s: best,
            decisions,
            paths,
        });
    }
    println!(
        "{} {} episodes of {} {} (hidden {}, {}/{}/{} language/panorama/cross layers), synthetic features (588 patches per viewpoint), min of {} runs",
        eps.len(),
        if a.tiny { "tiny" } else { "full-size" },
        a.task,
        a.split,
        cfg.hidden_size,
        cfg.num_l_layers,
        cfg.num_pano_layers,
        cfg.num_x_layers,
        a.runs.max(1)
    );
    println!("| variant | decisions | wall (s) | ms per decision | trajectories as the first variant |\n|---|---|---|---|---|");
    for r in &rows {
        let same = r
            .paths
            .iter()
            .zip(&rows[0].paths)
            .filter(|(x, y)| x == y)
            .count();
        println!(
            "| {} | {} | {:.2} | {:.1} | {same}/{} |",
            r.variant,
            r.decisions,
            r.best_s,
            1e3 * r.best_s / r.decisions.max(1) as f64,
            r.paths.len()
        );
    }
    Ok(())
}
