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
