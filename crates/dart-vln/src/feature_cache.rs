//! The derived perception caches (semantic features; caption features): where they live,
//! building them on first use, opening them. Used by the sessions of `eval`/`compare`/`show`,
//! by `train` and by `features build`.

use crate::ctx::Ctx;
use anyhow::Context;
use std::path::{Path, PathBuf};

/// Default location of the semantic feature cache.
pub fn default_path() -> PathBuf {
    vln_data::cache_dir().join("semantic-features.safetensors")
}

/// Builds the semantic cache at `out` (the builder writes it atomically, so a failed build
/// leaves nothing).
pub fn build(
    ctx: &Ctx,
    out: &Path,
    scans: Option<Vec<String>>,
    text_encoder: Option<&Path>,
) -> anyhow::Result<vln_semantic::CacheReport> {
    let data = ctx.data_dir()?;
    let enc = vln_data::locate_text_encoder(text_encoder)?;
    let opts = vln_semantic::BuildOptions {
        scans,
        ..Default::default()
    };
    tracing::info!("building semantic features into {} ...", out.display());
    vln_semantic::build_cache(&data, &enc, out, &opts)
        .context("building the semantic feature cache")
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

/// Default location of the caption feature cache.
pub fn default_caption_path() -> PathBuf {
    vln_data::cache_dir().join(vln_semantic::CAPTION_CACHE_FILE)
}

/// Builds the caption cache at `out`, with a progress bar over the sentence embedding. Given
/// `scans`, it covers those and the scans the cache at `out` already holds: a build never drops
/// scans that a later run would have to embed again (the embeddings of those it has are reused).
pub fn build_captions(
    ctx: &Ctx,
    out: &Path,
    scans: Option<Vec<String>>,
    text_encoder: Option<&Path>,
) -> anyhow::Result<vln_semantic::CaptionReport> {
    let data = ctx.data_dir()?;
    let enc = vln_data::locate_text_encoder(text_encoder)?;
    let scans = scans.map(|mut s| {
        s.extend(vln_semantic::caption_cache_scans(out).unwrap_or_default());
        s.sort();
        s.dedup();
        s
    });
    tracing::info!(
        "building caption features into {} (one MiniLM embedding per distinct sentence) ...",
        out.display()
    );
    let bar = if ctx.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(0)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "sentences {bar:40} {pos}/{len} [{elapsed_precise} < {eta_precise}]",
        )
        .expect("valid template"),
    );
    let mut last_log = std::time::Instant::now();
    let mut progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
        if bar.is_hidden() && last_log.elapsed().as_secs() >= 60 {
            tracing::info!("caption features: {done}/{total} sentences embedded");
            last_log = std::time::Instant::now();
        }
    };
    let r = vln_semantic::build_caption_cache(&data, &enc, out, scans.as_deref(), &mut progress)
        .context("building the caption feature cache")?;
    bar.finish_and_clear();
    Ok(r)
}

/// Opens the caption setting (the default semantic cache, built on first use, and the caption
/// cache at `captions`, default location if `None`). The caption cache is built when it lacks
/// a scan of `needed`, so a short run builds only what it reads (embedding the sentences takes
/// most of the time).
pub fn open_captions(
    ctx: &Ctx,
    captions: Option<&Path>,
    needed: &[String],
) -> anyhow::Result<vln_semantic::CaptionFeatures> {
    let sem = default_path();
    if !sem.exists() {
        build(ctx, &sem, None, None)?;
    }
    let cap = captions
        .map(Path::to_path_buf)
        .unwrap_or_else(default_caption_path);
    let have = vln_semantic::caption_cache_scans(&cap).unwrap_or_default();
    if needed.iter().any(|s| !have.contains(s)) {
        build_captions(ctx, &cap, Some(needed.to_vec()), None)?;
    }
    vln_semantic::CaptionFeatures::open(&sem, &cap)
        .with_context(|| format!("opening caption features {}", cap.display()))
}
