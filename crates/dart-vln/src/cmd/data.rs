//! `dart-vln data fetch` / `data verify`: get the benchmark files from their canonical sources
//! (`data/SOURCES`, pinned commits) or a mirror, and check a data folder against the checksum
//! manifest kept in this repository (`data/SHA256SUMS`), naming every missing or altered file.
//!
//! Downloads go to `<file>.part` and are renamed only after the checksum matches, so a folder
//! never holds a wrong file under its real name; an interrupted fetch resumes from the `.part`
//! (HTTP `Range`, or a seek in a local mirror).
//!
//! A file that exists upstream only as one file per viewpoint (`REVERIE/BBoxes.json`) has a
//! `merge:` rule: every included viewpoint's `<scan>_<vp>.json` is downloaded into
//! `<file>.parts/` (kept across runs, so an interrupted fetch resumes there), and the merge —
//! keys `<scan>_<vp>` sorted, each file's value as it is, compact JSON — must match the
//! manifest checksum before it takes the real name. A file that exists upstream only inside an
//! archive (`REVERIE/REVERIE_train.json`) has a `zip:` rule: the archive is downloaded (resumably)
//! beside the target and the member with the file's name is extracted and checked.

use anyhow::{bail, Context};
use sha2::{Digest, Sha256};
use std::io::Read;
use std::path::{Path, PathBuf};
use vln_data::io::sha256_file;

/// The manifest shipped with dart-vln (checksums only; the data itself is never committed).
pub const MANIFEST: &str = include_str!("../../../../data/SHA256SUMS");

#[derive(clap::Subcommand)]
pub enum DataCmd {
    /// Download every file of the manifest (canonical sources or --mirror), verify, resume.
    Fetch(FetchArgs),
    /// Check every file of a data folder against the checksum manifest.
    Verify(VerifyArgs),
    /// List where `fetch` takes each manifest file from (canonical URL or mirror only).
    Sources,
}

#[derive(clap::Args)]
pub struct FetchArgs {
    /// Destination data folder (created if missing).
    #[arg(long, value_name = "DIR")]
    pub dest: PathBuf,
    /// Take the files from a local folder or an HTTP(S) base URL with the data folder's layout
    /// instead of the canonical sources.
    #[arg(long, value_name = "DIR_OR_URL")]
    pub mirror: Option<String>,
    /// Another manifest (`<sha256>  <relative path>` per line).
    #[arg(long)]
    pub manifest: Option<PathBuf>,
    /// Only the files whose path starts with one of these prefixes (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Another sources table in the format of `data/SOURCES` (e.g. pointing at an internal
    /// mirror of the upstream repositories).
    #[arg(long, value_name = "FILE")]
    pub sources: Option<PathBuf>,
}

/// Canonical sources shipped with dart-vln (see the file's header).
pub const SOURCES: &str = include_str!("../../../../data/SOURCES");

/// How the canonical sources provide one manifest file.
#[derive(Debug, Clone, PartialEq)]
pub enum Canonical {
    /// A single file at this URL.
    File(String),
    /// Merged from `<base><scan>_<vp>.json`, one per included viewpoint of the connectivity
    /// graphs (which the same fetch gets first).
    PerViewpoint(String),
    /// The member with the file's name inside the zip archive at this URL.
    InZip(String),
}

/// Canonical source of `rel`: [`canonical_url`] read with `merge:` rules.
pub fn canonical_source(rules: &str, rel: &str) -> Result<Canonical, String> {
    canonical_url(rules, rel).map(|u| {
        if let Some(base) = u.strip_prefix("merge:") {
            Canonical::PerViewpoint(base.to_string())
        } else if let Some(url) = u.strip_prefix("zip:") {
            Canonical::InZip(url.to_string())
        } else {
            Canonical::File(u)
        }
    })
}

/// Canonical URL of `rel` by the longest matching prefix rule: `Ok(url)` (`merge:<base>` for a
/// per-viewpoint merge), or `Err(reason)` when the file exists upstream only in another form.
pub fn canonical_url(rules: &str, rel: &str) -> Result<String, String> {
    let mut best: Option<(&str, &str, &str)> = None;
    for line in rules
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
    {
        let mut f = line.split('\t');
        let (Some(prefix), Some(base)) = (f.next(), f.next()) else {
            continue;
        };
        if rel.starts_with(prefix) && best.is_none_or(|(p, _, _)| prefix.len() > p.len()) {
            best = Some((prefix, base.trim(), f.next().unwrap_or("").trim()));
        }
    }
    match best {
        Some((_, "-", why)) => Err(format!(
            "no single-file canonical source ({why}); fetch it with --mirror"
        )),
        Some((_, base, _)) if base.starts_with("merge:") || base.starts_with("zip:") => {
            Ok(base.to_string())
        }
        Some((prefix, base, _)) => Ok(format!("{base}{}", &rel[prefix.len()..])),
        None => Err("no rule in data/SOURCES".into()),
    }
}

enum Source {
    /// The rules table (`data/SOURCES` or `--sources`).
    Canonical(String),
    Local(PathBuf),
    Http(String),
}

impl Source {
    fn parse(mirror: Option<&str>, rules: String) -> Self {
        match mirror {
            None => Source::Canonical(rules),
            Some(m) if m.starts_with("http://") || m.starts_with("https://") => {
                Source::Http(if m.ends_with('/') {
                    m.to_string()
                } else {
                    format!("{m}/")
                })
            }
            Some(m) => Source::Local(PathBuf::from(m)),
        }
    }
}

enum Outcome {
    Present,
    Fetched { resumed_from: u64 },
}

/// Appends the rest of `rel` (from byte `have` of `part`) from `src`; returns the offset it
/// resumed from (0 = from scratch).
fn download(src: &Source, rel: &str, part: &Path, have: u64) -> anyhow::Result<u64> {
    match src {
        Source::Local(dir) => {
            let from = dir.join(rel);
            let mut f = std::fs::File::open(&from)
                .with_context(|| format!("{rel}: not in mirror {}", dir.display()))?;
            let len = f.metadata()?.len();
            let start = if have > 0 && have <= len { have } else { 0 };
            use std::io::Seek;
            f.seek(std::io::SeekFrom::Start(start))?;
            copy_into(
                Box::new(f),
                part,
                start > 0,
                rel,
                &from.display().to_string(),
            )?;
            Ok(start)
        }
        Source::Http(base) => http_get(&format!("{base}{rel}"), rel, part, have),
        Source::Canonical(rules) => {
            match canonical_source(rules, rel).map_err(|e| anyhow::anyhow!("{rel}: {e}"))? {
                Canonical::File(url) => http_get(&url, rel, part, have),
                Canonical::PerViewpoint(_) | Canonical::InZip(_) => {
                    bail!("{rel}: a merge or an archive member, not one download")
                }
            }
        }
    }
}

/// Copies `r` into `part` (appending, or from scratch).
fn copy_into(
    mut r: Box<dyn Read>,
    part: &Path,
    append: bool,
    rel: &str,
    from: &str,
) -> anyhow::Result<()> {
    use std::io::Write;
    let f = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(append)
        .truncate(!append)
        .open(part);
    let mut w = f.with_context(|| format!("cannot write {}", part.display()))?;
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = r.read(&mut buf).with_context(|| {
            format!("{rel}: reading {from} (partial download kept; run again to resume)")
        })?;
        if n == 0 {
            break;
        }
        w.write_all(&buf[..n])
            .with_context(|| format!("cannot write {}", part.display()))?;
    }
    w.flush()?;
    Ok(())
}

fn agent() -> ureq::Agent {
    ureq::AgentBuilder::new()
        .timeout_connect(std::time::Duration::from_secs(30))
        .timeout_read(std::time::Duration::from_secs(120))
        .build()
}

/// GET `url` into `part`, continuing from byte `have` where the server honours `Range`;
/// returns the offset it resumed from.
fn http_get(url: &str, rel: &str, part: &Path, have: u64) -> anyhow::Result<u64> {
    let mut req = agent().get(url);
    if have > 0 {
        req = req.set("Range", &format!("bytes={have}-"));
    }
    match req.call() {
        Ok(resp) if resp.status() == 206 && have > 0 => {
            copy_into(Box::new(resp.into_reader()), part, true, rel, url)?;
            Ok(have)
        }
        Ok(resp) => {
            copy_into(Box::new(resp.into_reader()), part, false, rel, url)?;
            Ok(0)
        }
        // The part is already whole (the server has no bytes past it): verify it as is.
        Err(ureq::Error::Status(416, _)) if have > 0 => Ok(have),
        Err(ureq::Error::Status(code, _)) => bail!("{rel}: HTTP {code} from {url}"),
        Err(e) => bail!("{rel}: cannot download {url}: {e} (run again to resume)"),
    }
}

/// `dest/rel` when it still has to be fetched (its folder created), `None` when it is already
/// there with the manifest checksum.
fn pending_target(dest: &Path, rel: &str, hash: &str) -> anyhow::Result<Option<PathBuf>> {
    let target = dest.join(rel);
    if target.is_file() && sha256_file(&target).ok().as_deref() == Some(hash) {
        return Ok(None);
    }
    if let Some(dir) = target.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    Ok(Some(target))
}

/// Extracts `rel` from the zip archive at `url` (the member whose file name is `rel`'s): the
/// archive is downloaded to `<target>.zip.part` (resumable) and removed once the member matches.
fn from_zip(url: &str, rel: &str, hash: &str, dest: &Path) -> anyhow::Result<Outcome> {
    let Some(target) = pending_target(dest, rel, hash)? else {
        return Ok(Outcome::Present);
    };
    let archive = PathBuf::from(format!("{}.zip", target.display()));
    let mut resumed_from = 0;
    if !archive.is_file() {
        let part = PathBuf::from(format!("{}.zip.part", target.display()));
        let have = std::fs::metadata(&part).map(|m| m.len()).unwrap_or(0);
        resumed_from = http_get(url, rel, &part, have)?;
        std::fs::rename(&part, &archive)
            .with_context(|| format!("cannot move into {}", archive.display()))?;
    }
    let name = Path::new(rel)
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or(rel);
    let f = std::fs::File::open(&archive)
        .with_context(|| format!("cannot open {}", archive.display()))?;
    let mut zip = match zip::ZipArchive::new(f) {
        Ok(z) => z,
        Err(e) => {
            let _ = std::fs::remove_file(&archive);
            bail!(
                "{rel}: {url} is not a zip archive ({e}); removed, run again to download it anew"
            );
        }
    };
    let member = (0..zip.len()).find_map(|i| {
        let m = zip.by_index(i).ok()?;
        let n = m.name().ok()?.to_string();
        (Path::new(&n).file_name().and_then(|x| x.to_str()) == Some(name) && !m.is_dir())
            .then_some(i)
    });
    let Some(i) = member else {
        bail!(
            "{rel}: no member named {name} in {url} (kept as {})",
            archive.display()
        )
    };
    let part = PathBuf::from(format!("{}.part", target.display()));
    {
        let mut m = zip
            .by_index(i)
            .with_context(|| format!("{rel}: cannot read member {i} of {}", archive.display()))?;
        let mut out = std::fs::File::create(&part)
            .with_context(|| format!("cannot write {}", part.display()))?;
        std::io::copy(&mut m, &mut out)
            .with_context(|| format!("{rel}: cannot extract from {}", archive.display()))?;
    }
    let got = sha256_file(&part)?;
    if got != hash {
        let _ = std::fs::remove_file(&part);
        bail!("{rel}: the archive member has checksum {got}, the manifest has {hash}; nothing written (archive kept as {})", archive.display());
    }
    std::fs::rename(&part, &target)
        .with_context(|| format!("cannot move into {}", target.display()))?;
    std::fs::remove_file(&archive)
        .with_context(|| format!("cannot remove {}", archive.display()))?;
    Ok(Outcome::Fetched { resumed_from })
}

/// Builds `rel` from one `<base><scan>_<vp>.json` per included viewpoint of the connectivity
/// graphs already in `dest`, then checks the merge against `hash`.
fn merge_per_viewpoint(
    base: &str,
    rel: &str,
    hash: &str,
    dest: &Path,
    bar: &indicatif::ProgressBar,
) -> anyhow::Result<Outcome> {
    let Some(target) = pending_target(dest, rel, hash)? else {
        return Ok(Outcome::Present);
    };
    let conn = dest.join("connectivity");
    let scans_txt = conn.join("scans.txt");
    let scans = std::fs::read_to_string(&scans_txt).with_context(|| {
        format!(
            "{rel}: merged per viewpoint, needs {} (fetch connectivity/ first)",
            scans_txt.display()
        )
    })?;
    let set = vln_scans::ScanSet::new(&conn);
    let mut keys = Vec::new();
    for scan in scans.split_whitespace() {
        let s = set
            .get(scan)
            .with_context(|| format!("{rel}: needs the connectivity graph of {scan}"))?;
        keys.extend(s.viewpoints().iter().map(|v| format!("{scan}_{}", v.id)));
    }
    keys.sort();
    let parts = PathBuf::from(format!("{}.parts", target.display()));
    std::fs::create_dir_all(&parts)
        .with_context(|| format!("cannot create {}", parts.display()))?;
    let mut merged = String::from("{");
    for (k, key) in keys.iter().enumerate() {
        bar.set_message(format!("{rel}: {}/{} viewpoint files", k + 1, keys.len()));
        let file = parts.join(format!("{key}.json"));
        let parse = |p: &Path| -> anyhow::Result<serde_json::Value> {
            let text = std::fs::read_to_string(p)?;
            Ok(serde_json::from_str(&text)?)
        };
        let value = match parse(&file) {
            Ok(v) => v,
            Err(_) => {
                let part = PathBuf::from(format!("{}.part", file.display()));
                let url = format!("{base}{key}.json");
                http_get(&url, &format!("{rel} ({key}.json)"), &part, 0)?;
                let v = parse(&part).with_context(|| format!("{rel}: {url} is not valid JSON"))?;
                std::fs::rename(&part, &file)
                    .with_context(|| format!("cannot move into {}", file.display()))?;
                v
            }
        };
        if k > 0 {
            merged.push(',');
        }
        merged.push_str(&serde_json::to_string(key)?);
        merged.push(':');
        merged.push_str(&serde_json::to_string(&value)?);
    }
    merged.push('}');
    let got: String = Sha256::digest(merged.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    if got != hash {
        bail!("{rel}: the merge of {} viewpoint files has checksum {got}, the manifest has {hash}; nothing written (the files are kept in {})", keys.len(), parts.display());
    }
    let part = PathBuf::from(format!("{}.part", target.display()));
    std::fs::write(&part, merged.as_bytes())
        .with_context(|| format!("cannot write {}", part.display()))?;
    std::fs::rename(&part, &target)
        .with_context(|| format!("cannot move into {}", target.display()))?;
    std::fs::remove_dir_all(&parts)
        .with_context(|| format!("cannot remove {}", parts.display()))?;
    Ok(Outcome::Fetched { resumed_from: 0 })
}

fn fetch_one(src: &Source, rel: &str, hash: &str, dest: &Path) -> anyhow::Result<Outcome> {
    let Some(target) = pending_target(dest, rel, hash)? else {
        return Ok(Outcome::Present);
    };
    let part = PathBuf::from(format!("{}.part", target.display()));
    let have = std::fs::metadata(&part).map(|m| m.len()).unwrap_or(0);
    let mut resumed_from = download(src, rel, &part, have)?;
    let mut got = sha256_file(&part)?;
    if got != hash && resumed_from > 0 {
        // A stale or foreign partial file: start that file again once.
        std::fs::remove_file(&part)?;
        resumed_from = download(src, rel, &part, 0)?;
        got = sha256_file(&part)?;
    }
    if got != hash {
        let _ = std::fs::remove_file(&part);
        bail!("{rel}: checksum mismatch (got {got}, manifest has {hash}); nothing written");
    }
    std::fs::rename(&part, &target)
        .with_context(|| format!("cannot move into {}", target.display()))?;
    Ok(Outcome::Fetched { resumed_from })
}

fn fetch(ctx: &crate::ctx::Ctx, a: FetchArgs) -> anyhow::Result<()> {
    let (text, name) = match &a.manifest {
        Some(m) => (
            std::fs::read_to_string(m).with_context(|| format!("cannot read {}", m.display()))?,
            m.display().to_string(),
        ),
        None => (MANIFEST.to_string(), "data/SHA256SUMS".to_string()),
    };
    let mut entries: Vec<(String, String)> = parse_manifest(&text, &name)?
        .into_iter()
        .filter(|(_, rel)| a.only.is_empty() || a.only.iter().any(|p| rel.starts_with(p.as_str())))
        .collect();
    if entries.is_empty() {
        bail!("{name}: no file matches --only {:?}", a.only);
    }
    std::fs::create_dir_all(&a.dest)
        .with_context(|| format!("cannot create {}", a.dest.display()))?;
    let rules = match &a.sources {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?
        }
        None => SOURCES.to_string(),
    };
    let special = |rel: &str| match (&a.mirror, canonical_source(&rules, rel)) {
        (None, Ok(c @ (Canonical::PerViewpoint(_) | Canonical::InZip(_)))) => Some(c),
        _ => None,
    };
    // Per-viewpoint merges read the connectivity graphs: fetch them last.
    entries.sort_by_key(|(_, rel)| matches!(special(rel), Some(Canonical::PerViewpoint(_))));
    let src = Source::parse(a.mirror.as_deref(), rules.clone());
    let bar = if ctx.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(entries.len() as u64)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("fetch [{bar:30}] {pos}/{len} {wide_msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let (mut present, mut fetched, mut resumed, mut failed) = (0, 0, 0, Vec::new());
    for (hash, rel) in &entries {
        bar.set_message(rel.clone());
        let got = match special(rel) {
            Some(Canonical::PerViewpoint(base)) => {
                merge_per_viewpoint(&base, rel, hash, &a.dest, &bar)
            }
            Some(Canonical::InZip(url)) => from_zip(&url, rel, hash, &a.dest),
            _ => fetch_one(&src, rel, hash, &a.dest),
        };
        match got {
            Ok(Outcome::Present) => present += 1,
            Ok(Outcome::Fetched { resumed_from }) => {
                fetched += 1;
                if resumed_from > 0 {
                    resumed += 1;
                    tracing::info!("{rel}: resumed at byte {resumed_from}");
                }
            }
            Err(e) => {
                bar.suspend(|| eprintln!("error: {}", crate::error_text(&e)));
                failed.push(rel.clone());
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    println!("{}: {fetched} fetched ({resumed} resumed), {present} already present, {} failed, of {} files in {name}", a.dest.display(), failed.len(), entries.len());
    if !failed.is_empty() {
        bail!("{} files not fetched: {}", failed.len(), failed.join(", "));
    }
    Ok(())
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
    for (k, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let Some((hash, path)) = line.split_once(char::is_whitespace) else {
            bail!("{name}: line {}: expected `<sha256>  <path>`", k + 1)
        };
        let path = path.trim().trim_start_matches('*').trim_start_matches("./");
        if hash.len() != 64
            || !hash.bytes().all(|b| b.is_ascii_hexdigit())
            || path.is_empty()
            || path.contains("..")
        {
            bail!(
                "{name}: line {}: expected `<sha256>  <relative path>`, got {line:?}",
                k + 1
            );
        }
        out.push((hash.to_ascii_lowercase(), path.to_string()));
    }
    Ok(out)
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

pub fn run(ctx: &crate::ctx::Ctx, cmd: DataCmd) -> anyhow::Result<()> {
    match cmd {
        DataCmd::Fetch(a) => fetch(ctx, a),
        DataCmd::Sources => {
            for (_, rel) in parse_manifest(MANIFEST, "data/SHA256SUMS")? {
                match canonical_url(SOURCES, &rel) {
                    Ok(url) if url.starts_with("merge:") => println!(
                        "{rel}\tmerged per viewpoint from {}<scan>_<vp>.json",
                        &url["merge:".len()..]
                    ),
                    Ok(url) if url.starts_with("zip:") => {
                        println!("{rel}\tfrom the archive {}", &url["zip:".len()..])
                    }
                    Ok(url) => println!("{rel}\t{url}"),
                    Err(why) if why.starts_with("no rule") => println!("{rel}\tno rule"),
                    Err(why) => println!("{rel}\tmirror only: {why}"),
                }
            }
            Ok(())
        }
        DataCmd::Verify(a) => {
            let dir = match a.dir {
                Some(d) => d,
                None => ctx.data_dir()?.root().to_path_buf(),
            };
            let (text, name) = match &a.manifest {
                Some(m) => (
                    std::fs::read_to_string(m)
                        .with_context(|| format!("cannot read {}", m.display()))?,
                    m.display().to_string(),
                ),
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
                println!(
                    "{}: all {} files match {name}",
                    dir.display(),
                    entries.len()
                );
                Ok(())
            } else {
                bail!(
                    "{}: {} missing and {} altered of {} files",
                    dir.display(),
                    missing.len(),
                    altered.len(),
                    entries.len()
                )
            }
        }
    }
}
