//! `dart-vln average`: checkpoint weight averaging (SWA) of packages of one model into a new
//! package (`vln_train::average_packages`).

use std::path::PathBuf;

#[derive(clap::Args)]
pub struct AverageArgs {
    /// Folder of the averaged package (config.json + model.safetensors).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Packages to average (e.g. the kept `epoch-NN` folders of one `train --keep-checkpoints`
    /// run): one model (model config, observation setting), the same tensors; the loop and
    /// decoding settings are the first package's.
    #[arg(required = true, num_args = 2.., value_name = "PACKAGE")]
    pub packages: Vec<PathBuf>,
}

pub fn run(a: AverageArgs) -> anyhow::Result<()> {
    vln_train::average_packages(&a.packages, &a.out)?;
    tracing::info!(
        "the weights of {} packages averaged into {}",
        a.packages.len(),
        a.out.display()
    );
    Ok(())
}
