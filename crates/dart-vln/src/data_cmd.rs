//! `dart-vln data verify`: check a benchmark data folder against the checksum manifest kept in
//! this repository (`data/SHA256SUMS`), naming every missing or altered file.

use anyhow::{bail, Context};
use sha2::{Digest, Sha256};
use std::io::Read;
use std::path::{Path, PathBuf};

/// The manifest shipped with dart-vln (checksums only; the data itself is never committed).
pub const MANIFEST: &str = include_str!("../../../data/SHA256SUMS");

#[derive(clap::Subcommand)]
pub enum DataCmd {
    /// Check every file of a data folder against the checksum manifest.
    Verify(VerifyArgs),
}

#[derive(clap::Args)]
pub struct VerifyArgs {
    /// Data folder (default: as --data).
    pub dir: Option<PathBuf>,
    /// Another manifest (`<sha256>  <relative path>` per line).
    #[arg(long)]
    pub manifest: Option<PathBuf>,
}

/// `(sha256 hex, relative path)` entries of a manifest.
pub fn parse_manifest(text: &str, name: &str) -> anyhow::Result<Vec<(String, String)>> {
    let mut out = Vec::new();
    for (k, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let Some((hash, path)) = line.split_once(char::is_whitespace) else { bail!("{name}: line {}: expected `<sha256>  <path>`", k + 1) };
        let path = path.trim().trim_start_matches('*').trim_start_matches("./");
        if hash.len() != 64 || !hash.bytes().all(|b| b.is_ascii_hexdigit()) || path.is_empty() || path.contains("..") {
            bail!("{name}: line {}: expected `<sha256>  <relative path>`, got {line:?}", k + 1);
        }
        out.push((hash.to_ascii_lowercase(), path.to_string()));
    }
    Ok(out)
}

pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Missing and altered files of `dir` (empty = all good).
pub fn verify(dir: &Path, entries: &[(String, String)]) -> (Vec<String>, Vec<String>) {
    let (mut missing, mut altered) = (Vec::new(), Vec::new());
    for (hash, rel) in entries {
        match sha256_file(&dir.join(rel)) {
            Err(_) => missing.push(rel.clone()),
            Ok(h) if h != *hash => altered.push(rel.clone()),
            Ok(_) => {}
        }
    }
    (missing, altered)
}

pub fn run(ctx: &crate::Ctx, cmd: DataCmd) -> anyhow::Result<()> {
    match cmd {
        DataCmd::Verify(a) => {
            let dir = match a.dir {
                Some(d) => d,
                None => ctx.data_dir()?.root().to_path_buf(),
            };
            let (text, name) = match &a.manifest {
                Some(m) => (std::fs::read_to_string(m).with_context(|| format!("cannot read {}", m.display()))?, m.display().to_string()),
                None => (MANIFEST.to_string(), "data/SHA256SUMS".to_string()),
            };
            let entries = parse_manifest(&text, &name)?;
            let (missing, altered) = verify(&dir, &entries);
            for m in &missing {
                eprintln!("missing: {m}");
            }
            for m in &altered {
                eprintln!("altered: {m}");
            }
            if missing.is_empty() && altered.is_empty() {
                println!("{}: all {} files match {name}", dir.display(), entries.len());
                Ok(())
            } else {
                bail!("{}: {} missing and {} altered of {} files", dir.display(), missing.len(), altered.len(), entries.len())
            }
        }
    }
}
