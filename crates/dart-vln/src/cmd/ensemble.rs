//! `dart-vln ensemble`: packages of one model (other training seeds) gathered into one ensemble
//! package (`vln_train::ensemble_packages`): every model runs, decisions read their mean score.

use std::path::PathBuf;

#[derive(clap::Args)]
pub struct EnsembleArgs {
    /// Folder of the ensemble package (the first package's config.json and weights, the others'
    /// weights as member-K.safetensors).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Packages of one model (model config, observation setting and instruction length alike);
    /// the first one's loop and decoding settings are the ensemble's, and no STOP critic is kept.
    #[arg(required = true, num_args = 2.., value_name = "PACKAGE")]
    pub packages: Vec<PathBuf>,
}

pub fn run(a: EnsembleArgs) -> anyhow::Result<()> {
    let p = vln_train::ensemble_packages(&a.packages, &a.out)?;
    tracing::info!(
        "an ensemble of {} models in {} (members: {})",
        1 + p.ensemble.len(),
        a.out.display(),
        p.ensemble.join(", ")
    );
    Ok(())
}
