//! `dart-vln bench model`: latency of the full-size GridMM per call.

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

pub fn run(cmd: BenchCmd) -> anyhow::Result<()> {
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
