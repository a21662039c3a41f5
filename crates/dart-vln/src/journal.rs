//! Per-variant episode journals: finished episodes survive a crash, and a rerun resumes.
//!
//! One JSON line per finished [`EpisodeResult`], appended and flushed as soon as the episode
//! ends. A line cut short by a kill is dropped on resume (the journal is rewritten without it,
//! through a temporary file). The first line, `{"run": ID}`, names what made the results (see
//! `Session::run_id`): a journal of another model, variant or setting is refused instead of
//! being resumed into the wrong numbers.

use anyhow::{bail, Context};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use vln_nav::EpisodeResult;
use vln_tasks::Episode;

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    run: String,
}

/// Whether `line` is a journal's `{"run": ID}` header (not an episode).
pub fn is_header(line: &str) -> bool {
    serde_json::from_str::<Header>(line).is_ok()
}

/// The run id in the header of the journal at `path`; `None` when its first line is not a header.
pub fn run_of(path: &Path) -> anyhow::Result<Option<String>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let first = text.lines().find(|l| !l.trim().is_empty()).unwrap_or("");
    Ok(serde_json::from_str::<Header>(first).ok().map(|h| h.run))
}

/// The header line that [`Appender::open`] writes first, with its newline.
pub fn header_line(run_id: &str) -> String {
    let mut line = serde_json::to_string(&Header {
        run: run_id.to_string(),
    })
    .expect("header json");
    line.push('\n');
    line
}

/// Reads the finished episodes of `path` that belong to `episodes` (none if it does not exist).
/// With `run_id`, a journal whose header names another run is an error.
pub fn resume(
    path: &Path,
    episodes: &[Episode],
    run_id: Option<&str>,
) -> anyhow::Result<HashMap<String, EpisodeResult>> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(HashMap::new());
    };
    let wanted: std::collections::HashSet<&str> =
        episodes.iter().map(|e| e.instr_id.as_str()).collect();
    let lines: Vec<&str> = text.split('\n').collect();
    let mut done = HashMap::new();
    let mut kept = String::new();
    for (k, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        if k == 0 {
            if let Ok(h) = serde_json::from_str::<Header>(line) {
                if let Some(want) = run_id.filter(|w| *w != h.run) {
                    bail!(
                        "{}: made by another run (id {}, this run is {want}: another model, variant or setting); use another results folder or remove the file",
                        path.display(),
                        h.run
                    );
                }
                kept.push_str(line);
                kept.push('\n');
                continue;
            }
            if run_id.is_some() && serde_json::from_str::<EpisodeResult>(line).is_ok() {
                bail!("{}: has no run header (written by an older dart-vln), so it cannot be told apart from another run's; use another results folder or remove the file", path.display());
            }
        }
        match serde_json::from_str::<EpisodeResult>(line) {
            Ok(r) => {
                if !wanted.contains(r.instr_id.as_str()) {
                    bail!("{}: line {}: episode {} is not part of this run (another split or --limit?); use another results folder", path.display(), k + 1, r.instr_id);
                }
                if !done.contains_key(&r.instr_id) {
                    kept.push_str(line);
                    kept.push('\n');
                    done.insert(r.instr_id.clone(), r);
                }
            }
            // Only the last line can be cut short by a kill.
            Err(_) if k + 1 == lines.len() => {}
            Err(e) => bail!(
                "{}: line {}: not an episode result: {e}",
                path.display(),
                k + 1
            ),
        }
    }
    vln_data::io::write_atomic(path, kept.as_bytes())?;
    Ok(done)
}

/// Appends results as JSON lines, one write + flush per episode.
pub struct Appender {
    path: PathBuf,
    file: Mutex<std::fs::File>,
}

impl Appender {
    /// Opens `path` for appending; a new or empty journal gets the `{"run": run_id}` header first.
    pub fn open(path: &Path, run_id: &str) -> anyhow::Result<Self> {
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        if file.metadata().map(|m| m.len()).unwrap_or(0) == 0 {
            let line = header_line(run_id);
            file.write_all(line.as_bytes())
                .and_then(|_| file.flush())
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        Ok(Appender {
            path: path.to_path_buf(),
            file: Mutex::new(file),
        })
    }

    pub fn append(&self, r: &EpisodeResult) -> anyhow::Result<()> {
        let mut line = serde_json::to_string(r)?;
        line.push('\n');
        let mut f = self.file.lock().expect("journal lock poisoned");
        f.write_all(line.as_bytes())
            .and_then(|_| f.flush())
            .with_context(|| format!("cannot append to {}", self.path.display()))
    }
}
