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

/// Default location of the caption feature cache.
pub fn default_caption_path() -> PathBuf {
    vln_data::cache_dir().join(vln_semantic::CAPTION_CACHE_FILE)
}

/// Builds the caption cache at `out`, with a progress bar over the sentence embedding.
pub fn build_captions(
    ctx: &Ctx,
    out: &Path,
    scans: Option<Vec<String>>,
    text_encoder: Option<&Path>,
) -> anyhow::Result<vln_semantic::CaptionReport> {
    let data = ctx.data_dir()?;
    let enc = vln_data::locate_text_encoder(text_encoder)?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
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

/// Opens the caption setting (semantic cache + caption cache, default locations if `None`),
/// building the semantic cache on first use. The caption cache is (re)built when it lacks
/// any scan of `needed` (every scan of the data folder if `None`), for those scans and the ones
/// it has: a short run builds only what it reads (embedding the sentences takes most of the
/// time), and a rebuild embeds only the new sentences.
pub fn open_captions(
    ctx: &Ctx,
    semantic: Option<&Path>,
    captions: Option<&Path>,
    needed: Option<&[String]>,
) -> anyhow::Result<vln_semantic::CaptionFeatures> {
    let sem = semantic.map(Path::to_path_buf).unwrap_or_else(default_path);
    if !sem.exists() {
        build(ctx, &sem, None, None)?;
    }
    let cap = captions
        .map(Path::to_path_buf)
        .unwrap_or_else(default_caption_path);
    let have = vln_semantic::caption_cache_scans(&cap).unwrap_or_default();
    let needed: Vec<String> = match needed {
        Some(n) => n.to_vec(),
        None => vln_scans::ScanSet::new(ctx.data_dir()?.connectivity_dir()).list()?,
    };
    if needed.iter().any(|s| !have.contains(s)) {
        let mut scans = have;
        scans.extend(needed);
        scans.sort();
        scans.dedup();
        build_captions(ctx, &cap, Some(scans), None)?;
    }
    vln_semantic::CaptionFeatures::open(&sem, &cap)
        .with_context(|| format!("opening caption features {}", cap.display()))
}
