//! `dart-vln features build`: the semantic-perception feature cache (derived, never committed).

use crate::Ctx;
use anyhow::Context;
use std::path::{Path, PathBuf};

/// Default location of the semantic feature cache.
pub fn default_semantic_cache() -> PathBuf {
    vln_data::cache_dir().join("semantic-features.safetensors")
}

#[derive(clap::Subcommand)]
pub enum FeaturesCmd {
    /// Build the semantic feature cache (REVERIE line-of-sight objects, geometry, MiniLM names) for all scans.
    Build(BuildArgs),
}

#[derive(clap::Args)]
pub struct BuildArgs {
    /// Output file (default: the cache folder, see README).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Only these scans (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub scans: Option<Vec<String>>,
    /// Text-encoder folder (default: $DART_VLN_TEXT_ENCODER or ../shared/models/minilm-l6).
    #[arg(long)]
    pub text_encoder: Option<PathBuf>,
}

pub fn run(ctx: &Ctx, cmd: FeaturesCmd) -> anyhow::Result<()> {
    match cmd {
        FeaturesCmd::Build(a) => {
            let out = a.out.unwrap_or_else(default_semantic_cache);
            let r = build(ctx, &out, a.scans, a.text_encoder.as_deref())?;
            println!(
                "{}: {} scans, {} viewpoints, {:.1} MB in {:.1} s ({})",
                r.path.display(),
                r.stats.scans,
                r.stats.viewpoints,
                r.bytes as f64 / 1e6,
                r.build_secs,
                r.setting
            );
            Ok(())
        }
    }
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
pub fn open_semantic(
    ctx: &Ctx,
    path: Option<&Path>,
) -> anyhow::Result<vln_semantic::SemanticFeatures> {
    let path = path
        .map(Path::to_path_buf)
        .unwrap_or_else(default_semantic_cache);
    if !path.exists() {
        build(ctx, &path, None, None)?;
    }
    vln_semantic::SemanticFeatures::open(&path)
        .with_context(|| format!("opening semantic features {}", path.display()))
}
