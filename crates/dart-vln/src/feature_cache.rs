//! The derived perception caches (semantic features; caption features): where they live,
//! building them on first use, opening them. Used by the sessions of `eval`/`compare`/`show`,
//! by `train` and by `features build`.
//!
//! One process builds a cache at a time: a build holds `<cache file>.lock` (an advisory lock),
//! and a process that finds the cache lacking waits for it, then looks again, so shards of one
//! job started together on an empty cache build it once instead of each embedding the same
//! sentences and overwriting each other's files.

use crate::ctx::Ctx;
use anyhow::Context;
use std::path::{Path, PathBuf};

/// Default location of the semantic feature cache.
pub fn default_path() -> PathBuf {
    vln_data::cache_dir().join("semantic-features.safetensors")
}

/// An exclusive hold on the build of the cache at a path, released when dropped.
struct BuildLock {
    _file: std::fs::File,
}

impl BuildLock {
    /// Waits (saying so) until no other process builds the cache at `cache`. Where the file
    /// system has no locks, it goes on without one.
    fn acquire(cache: &Path) -> anyhow::Result<Self> {
        let mut name = cache.file_name().unwrap_or_default().to_os_string();
        name.push(".lock");
        let path = cache.with_file_name(name);
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .with_context(|| format!("opening the build lock {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                tracing::info!(
                    "waiting for another process that builds {} ...",
                    cache.display()
                );
                file.lock()
                    .with_context(|| format!("waiting for the build lock {}", path.display()))?;
            }
            Err(std::fs::TryLockError::Error(e)) if e.kind() == std::io::ErrorKind::Unsupported => {
                tracing::warn!(
                    "{}: this file system has no file locks; building without one",
                    path.display()
                );
            }
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("taking the build lock {}", path.display()))
            }
        }
        Ok(BuildLock { _file: file })
    }
}

/// Builds the semantic cache at `out` (the builder writes it atomically, so a failed build
/// leaves nothing), one process at a time.
pub fn build(
    ctx: &Ctx,
    out: &Path,
    scans: Option<Vec<String>>,
    text_encoder: Option<&Path>,
) -> anyhow::Result<vln_semantic::CacheReport> {
    let _lock = BuildLock::acquire(out)?;
    build_locked(ctx, out, scans, text_encoder)
}

fn build_locked(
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

/// Builds the semantic cache (all scans) at `path` unless it is there.
pub fn ensure(ctx: &Ctx, path: &Path) -> anyhow::Result<()> {
    if path.exists() {
        return Ok(());
    }
    let _lock = BuildLock::acquire(path)?;
    if !path.exists() {
        build_locked(ctx, path, None, None)?;
    }
    Ok(())
}

/// Opens the semantic cache at `path` (default location if `None`), building it on first use.
pub fn open(ctx: &Ctx, path: Option<&Path>) -> anyhow::Result<vln_semantic::SemanticFeatures> {
    let path = path.map(Path::to_path_buf).unwrap_or_else(default_path);
    ensure(ctx, &path)?;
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
/// One process at a time.
pub fn build_captions(
    ctx: &Ctx,
    out: &Path,
    scans: Option<Vec<String>>,
    text_encoder: Option<&Path>,
) -> anyhow::Result<vln_semantic::CaptionReport> {
    let _lock = BuildLock::acquire(out)?;
    build_captions_locked(ctx, out, scans, text_encoder)
}

fn build_captions_locked(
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

/// Builds the caption cache at `path` for the scans of `needed` (every scan of the benchmark
/// if `None`) that it lacks, keeping those it holds; nothing when it has them all.
pub fn ensure_captions(ctx: &Ctx, path: &Path, needed: Option<&[String]>) -> anyhow::Result<()> {
    let all;
    let needed = match needed {
        Some(n) => n,
        None => {
            all = vln_scans::ScanSet::new(ctx.data_dir()?.connectivity_dir()).list()?;
            &all[..]
        }
    };
    let lacks = || {
        let have = vln_semantic::caption_cache_scans(path).unwrap_or_default();
        needed.iter().any(|s| !have.contains(s))
    };
    if !lacks() {
        return Ok(());
    }
    let _lock = BuildLock::acquire(path)?;
    if lacks() {
        build_captions_locked(ctx, path, Some(needed.to_vec()), None)?;
    }
    Ok(())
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
    ensure(ctx, &sem)?;
    let cap = captions
        .map(Path::to_path_buf)
        .unwrap_or_else(default_caption_path);
    ensure_captions(ctx, &cap, Some(needed))?;
    vln_semantic::CaptionFeatures::open(&sem, &cap)
        .with_context(|| format!("opening caption features {}", cap.display()))
}

#[cfg(test)]
mod tests {
    use super::BuildLock;
    use std::sync::mpsc;
    use std::time::Duration;

    /// A second build of the same cache waits until the first one's lock is dropped; a build
    /// of another cache does not.
    #[test]
    fn a_build_waits_for_the_one_before_it() {
        let dir = std::env::temp_dir().join(format!("dart-vln-lock-{}", std::process::id()));
        let cache = dir.join("sub").join("captions.safetensors");
        let first = BuildLock::acquire(&cache).unwrap();
        assert!(dir.join("sub").join("captions.safetensors.lock").is_file());
        let _other = BuildLock::acquire(&dir.join("semantic.safetensors")).unwrap();
        let (tx, rx) = mpsc::channel();
        let waiter = {
            let cache = cache.clone();
            std::thread::spawn(move || {
                let _second = BuildLock::acquire(&cache).unwrap();
                tx.send(()).unwrap();
            })
        };
        assert!(
            rx.recv_timeout(Duration::from_millis(300)).is_err(),
            "the second build did not wait"
        );
        drop(first);
        rx.recv_timeout(Duration::from_secs(10))
            .expect("the second build never started");
        waiter.join().unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
