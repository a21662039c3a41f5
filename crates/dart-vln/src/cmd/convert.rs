//! `dart-vln convert`: an official `.pt` checkpoint to safetensors (inference weights only).

use anyhow::Context;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct ConvertArgs {
    /// Official zip-format PyTorch checkpoint ({"vln_bert": {"state_dict": …}}).
    pub input: PathBuf,
    /// Output .safetensors with the inference weights only.
    pub output: PathBuf,
}

pub fn run(a: ConvertArgs) -> anyhow::Result<()> {
    let mut report = None;
    vln_data::io::write_atomic_with(&a.output, |tmp| {
        report = Some(
            gridmm::convert(&a.input, tmp)
                .with_context(|| format!("converting {}", a.input.display()))?,
        );
        anyhow::Ok(())
    })?;
    let r = report.expect("written");
    println!(
        "wrote {} tensors ({:.2} M parameters) to {}",
        r.tensors,
        r.parameters as f64 / 1e6,
        a.output.display()
    );
    Ok(())
}
