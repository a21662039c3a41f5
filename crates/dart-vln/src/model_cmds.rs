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
    let report = gridmm::parity::run_parity(&a.fixture, a.weights.as_deref())
        .with_context(|| format!("parity check on {}", a.fixture.display()))?;
    print!("{}", report.table());
    if !report.passed() {
        bail!("parity failed: some outputs differ from upstream by more than {:e}", report.tolerance);
    }
    Ok(())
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
    let r = gridmm::convert(&a.input, &tmp).with_context(|| format!("converting {}", a.input.display()));
    if r.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    let r = r?;
    std::fs::rename(&tmp, &a.output).with_context(|| format!("cannot write {}", a.output.display()))?;
    println!("wrote {} tensors ({:.2} M parameters) to {}", r.tensors, r.parameters as f64 / 1e6, a.output.display());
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
            let config = if a.tiny { gridmm::GridMMConfig::tiny() } else { gridmm::GridMMConfig::full() };
            let opts = gridmm::bench::BenchOptions { config, batches: a.batch, steps: a.steps, runs: a.runs.max(1), ..Default::default() };
            let report = gridmm::bench::run_bench(&opts)?;
            print!("{}", report.table());
            Ok(())
        }
    }
}
