//! The semantic feature cache: where it lives, building it on first use, opening it. Used by
//! the sessions of `eval`/`compare`/`show`, by `train` and by `features build`.

use crate::ctx::Ctx;
use anyhow::Context;
use std::path::{Path, PathBuf};

/// Default location of the semantic feature cache.
pub fn default_path() -> PathBuf {
    vln_data::cache_dir().join("semantic-features.safetensors")
}

/// Builds the cache at `out` (through a temporary file, so a failed build leaves nothing).
pub fn build(
    ctx: &Ctx,
    out: &Path,
    scans: Option<Vec<String>>,
    text_encoder: Option<&Path>,
) -> anyhow::Result<vln_semantic::CacheReport> {
    let data = ctx.data_dir()?;
    let enc = vln_data::locate_text_encoder(text_encoder)?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let tmp = out.with_extension("safetensors.tmp");
    let opts = vln_semantic::BuildOptions {
        scans,
        ..Default::default()
    };
    tracing::info!("building semantic features into {} ...", out.display());
    let mut r = match vln_semantic::build_cache(&data, &enc, &tmp, &opts) {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e).context("building the semantic feature cache");
        }
    };
    std::fs::rename(&tmp, out).with_context(|| format!("cannot write {}", out.display()))?;
    r.path = out.to_path_buf();
    Ok(r)
}

/// Opens the semantic cache at `path` (default location if `None`), building it on first use.
pub fn open(ctx: &Ctx, path: Option<&Path>) -> anyhow::Result<vln_semantic::SemanticFeatures> {
    let path = path.map(Path::to_path_buf).unwrap_or_else(default_path);
    if !path.exists() {
        build(ctx, &path, None, None)?;
    }
    vln_semantic::SemanticFeatures::open(&path)
        .with_context(|| format!("opening semantic features {}", path.display()))
}
