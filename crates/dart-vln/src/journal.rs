//! Per-variant episode journals: finished episodes survive a crash, and a rerun resumes.
//!
//! One JSON line per finished [`EpisodeResult`], appended and flushed as soon as the episode
//! ends. A line cut short by a kill is dropped on resume (the journal is rewritten without it,
//! through a temporary file).

use anyhow::{bail, Context};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use vln_nav::EpisodeResult;
use vln_tasks::Episode;

/// Reads the finished episodes of `path` that belong to `episodes` (none if it does not exist).
pub fn resume(path: &Path, episodes: &[Episode]) -> anyhow::Result<HashMap<String, EpisodeResult>> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(HashMap::new());
    };
    let wanted: std::collections::HashSet<&str> = episodes.iter().map(|e| e.instr_id.as_str()).collect();
    let lines: Vec<&str> = text.split('\n').collect();
    let mut done = HashMap::new();
    let mut kept = String::new();
    for (k, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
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
            Err(e) => bail!("{}: line {}: not an episode result: {e}", path.display(), k + 1),
        }
    }
    crate::score::write_atomic(path, kept.as_bytes())?;
    Ok(done)
}

/// Appends results as JSON lines, one write + flush per episode.
pub struct Appender {
    path: PathBuf,
    file: Mutex<std::fs::File>,
}

impl Appender {
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("cannot open {}", path.display()))?;
        Ok(Appender { path: path.to_path_buf(), file: Mutex::new(file) })
    }

    pub fn append(&self, r: &EpisodeResult) -> anyhow::Result<()> {
        let mut line = serde_json::to_string(r)?;
        line.push('\n');
        let mut f = self.file.lock().expect("journal lock poisoned");
        f.write_all(line.as_bytes()).and_then(|_| f.flush()).with_context(|| format!("cannot append to {}", self.path.display()))
    }
}
