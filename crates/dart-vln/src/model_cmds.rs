//! `dart-vln parity`, `convert` and `bench model`: checks and tools for GridMM weights.

use anyhow::{bail, Context};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct ParityArgs {
    /// Fixture folder with meta.json, io.safetensors and the checkpoint (e.g. ../shared/fixtures/gridmm-parity).
    pub fixture: PathBuf,
    /// Use these weights (.pt or .safetensors) instead of the fixture's checkpoint.
    #[arg(long)]
    pub weights: Option<PathBuf>,
}

/// Compares our GridMM with upstream PyTorch outputs; exits non-zero unless every tensor is within 1e-4.
pub fn parity(a: ParityArgs) -> anyhow::Result<()> {
    let dart_cfg = fixture_decay_config(&a.fixture)?;
    // DART's own read-side formula must reproduce upstream's per-patch weights too.
    let formula = |age: &[f32], visits: &[f32], novelty: &[f32]| -> Vec<f32> {
        age.iter()
            .zip(visits)
            .zip(novelty)
            .map(|((&a, &c), &n)| {
                dart::memory_weight(
                    a.max(0.0).round() as u32,
                    c.max(0.0).round() as u32,
                    n,
                    &dart_cfg,
                )
            })
            .collect()
    };
    let report = gridmm::parity::run_parity(&a.fixture, a.weights.as_deref(), Some(&formula))
        .with_context(|| format!("parity check on {}", a.fixture.display()))?;
    print!("{}", report.table());
    if !report.passed() {
        bail!(
            "parity failed: some outputs differ from upstream by more than {:e}",
            report.tolerance
        );
    }
    Ok(())
}

/// The decay hyper-parameters a fixture's `meta.json` config was made with (paper defaults otherwise).
fn fixture_decay_config(fixture: &std::path::Path) -> anyhow::Result<dart::DartConfig> {
    let path = fixture.join("meta.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let meta: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("{}: malformed JSON", path.display()))?;
    let c = &meta["config"];
    let mut d = dart::DartConfig::default();
    let f = |k: &str, default: f64| c[k].as_f64().unwrap_or(default);
    d.decay_lambda = f("dynamic_memory_decay_lambda", d.decay_lambda);
    d.repeat_weight = f("dynamic_memory_repeat_weight", d.repeat_weight);
    d.min_mem_weight = f("dynamic_memory_min_mem_weight", d.min_mem_weight);
    d.max_mem_weight = f("dynamic_memory_max_mem_weight", d.max_mem_weight);
    Ok(d)
}

#[derive(clap::Args)]
pub struct ConvertArgs {
    /// Official zip-format PyTorch checkpoint ({"vln_bert": {"state_dict": …}}).
    pub input: PathBuf,
    /// Output .safetensors with the inference weights only.
    pub output: PathBuf,
}

pub fn convert(a: ConvertArgs) -> anyhow::Result<()> {
    let tmp = a.output.with_extension("safetensors.tmp");
    let r = gridmm::convert(&a.input, &tmp)
        .with_context(|| format!("converting {}", a.input.display()));
    if r.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    let r = r?;
    std::fs::rename(&tmp, &a.output)
        .with_context(|| format!("cannot write {}", a.output.display()))?;
    println!(
        "wrote {} tensors ({:.2} M parameters) to {}",
        r.tensors,
        r.parameters as f64 / 1e6,
        a.output.display()
    );
    Ok(())
}

#[derive(clap::Subcommand)]
pub enum BenchCmd {
    /// Latency of the full-size GridMM (random weights) per language / panorama / navigation call.
    Model(BenchModelArgs),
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

pub fn bench(cmd: BenchCmd) -> anyhow::Result<()> {
    match cmd {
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
