//! [`MiniLmText`]: frozen MiniLM-L6 `last_hidden_state` features of instructions, computed once
//! per (instruction, max_len) and cached in memory as f16 (optionally on disk).

use crate::{MiniLm, TextError, TextFeatures};
use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Tensor};
use rayon::prelude::*;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::RwLock;
use vln_tasks::Task;

/// A [`TextFeatures`] over the frozen MiniLM encoder with an in-memory cache keyed by
/// instruction text and token limit. Ids are `[CLS] … [SEP]` cut to `max_len` (upstream's
/// `ids[:max_instr_len]`), encoded alone (no padding), so features depend on the text only.
pub struct MiniLmText {
    encoder: MiniLm,
    cache: RwLock<HashMap<(usize, String), Tensor>>,
}

/// A disk cache written by [`MiniLmText::save_disk`], memory-mapped: a run reads the entries it
/// wants, not a copy of the whole file (train's is hundreds of MB).
struct DiskCache<'a> {
    path: &'a Path,
    map: MmapedSafetensors,
    /// The entries' names, read once from the header (a lookup of a missing name in the map
    /// would build an error each time).
    names: HashSet<String>,
}

impl<'a> DiskCache<'a> {
    fn open(path: &'a Path) -> Result<Self, TextError> {
        // SAFETY: cache files are only ever replaced by an atomic rename (`save_disk`), never
        // written in place, so the mapped bytes stay as they were while they are read.
        let map = unsafe { MmapedSafetensors::new(path) }.map_err(|e| malformed(path, e))?;
        let names = map.tensors().into_iter().map(|(name, _)| name).collect();
        Ok(Self { path, map, names })
    }

    fn contains(&self, name: &str) -> bool {
        self.names.contains(name)
    }

    fn load(&self, name: &str) -> Result<Tensor, TextError> {
        self.map
            .load(name, &Device::Cpu)
            .map_err(|e| malformed(self.path, format!("entry {name}: {e}")))
    }
}

fn malformed(path: &Path, e: impl std::fmt::Display) -> TextError {
    TextError::Malformed {
        path: path.to_path_buf(),
        msg: e.to_string(),
    }
}

/// The disk cache of one split's instruction features,
/// `<cache>/text-<task>-<split file>-<encoder sha256 prefix>.safetensors`: keyed by the encoder's
/// weights, so features of another encoder are never read, and by the split file
/// ([`vln_tasks::source_split`]), so the parts of train share train's. `eval`, `compare`,
/// `train` and the critic's rollouts all name it here.
pub fn split_cache_file(task: Task, split: &str, encoder_dir: &Path) -> Result<PathBuf, TextError> {
    let sha = vln_data::io::sha256_file(&encoder_dir.join("model.safetensors"))?;
    Ok(vln_data::cache_dir().join(format!(
        "text-{}-{}-{}.safetensors",
        task.name(),
        vln_tasks::source_split(split),
        &sha[..12]
    )))
}

/// A deterministic key for the disk cache (FNV-1a of max_len and the text).
fn disk_key(max_len: usize, text: &str) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in max_len.to_le_bytes().iter().chain(text.as_bytes()) {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

impl MiniLmText {
    pub fn new(encoder: MiniLm) -> Self {
        MiniLmText {
            encoder,
            cache: RwLock::new(HashMap::new()),
        }
    }

    /// Loads MiniLM from `dir` (config.json, model.safetensors, tokenizer.json).
    pub fn load(dir: &Path) -> Result<Self, TextError> {
        Ok(Self::new(MiniLm::load(dir)?))
    }

    pub fn cached(&self) -> usize {
        self.cache.read().expect("text cache lock").len()
    }

    /// Whether the features of `text` at `max_len` are in memory.
    pub fn contains(&self, text: &str, max_len: usize) -> bool {
        self.cache
            .read()
            .expect("text cache lock")
            .contains_key(&(max_len, text.to_string()))
    }

    fn compute(&self, text: &str, max_len: usize) -> Result<Tensor, TextError> {
        let mut ids = self.encoder.tokenize(text)?;
        ids.truncate(max_len.max(1));
        let n = ids.len();
        let dev = Device::Cpu;
        let e = |e: candle_core::Error| TextError::Encode(format!("{text:?}: {e}"));
        let idt = Tensor::from_vec(ids, (1, n), &dev).map_err(e)?;
        let mask = Tensor::ones((1, n), DType::F32, &dev).map_err(e)?;
        let h = self.encoder.encode(&idt, &mask)?;
        h.to_dtype(DType::F16).map_err(e)
    }

    /// Encodes every text not cached yet (in parallel on the current rayon pool); returns how
    /// many were computed.
    pub fn precompute(
        &self,
        texts: &[&str],
        max_len: usize,
        progress: &(dyn Fn(usize) + Sync),
    ) -> Result<usize, TextError> {
        let mut todo: Vec<&str> = {
            let c = self.cache.read().expect("text cache lock");
            texts
                .iter()
                .copied()
                .filter(|t| !c.contains_key(&(max_len, t.to_string())))
                .collect()
        };
        todo.sort_unstable();
        todo.dedup();
        let done = std::sync::atomic::AtomicUsize::new(0);
        let out: Vec<Result<(String, Tensor), TextError>> = todo
            .par_iter()
            .map(|t| {
                let r = self.compute(t, max_len).map(|x| (t.to_string(), x));
                progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
                r
            })
            .collect();
        let mut c = self.cache.write().expect("text cache lock");
        let n = out.len();
        for r in out {
            let (t, x) = r?;
            c.insert((max_len, t), x);
        }
        Ok(n)
    }

    /// Loads cached features of `texts` from a disk cache written by [`Self::save_disk`]
    /// (missing entries are left to compute); returns how many were found.
    pub fn load_disk(
        &self,
        path: &Path,
        texts: &[&str],
        max_len: usize,
    ) -> Result<usize, TextError> {
        if !path.is_file() {
            return Ok(0);
        }
        let disk = DiskCache::open(path)?;
        let mut c = self.cache.write().expect("text cache lock");
        let mut n = 0;
        for t in texts {
            let name = disk_key(max_len, t);
            if disk.contains(&name) {
                c.insert((max_len, t.to_string()), disk.load(&name)?);
                n += 1;
            }
        }
        Ok(n)
    }

    /// Writes every cached entry with `max_len` to `path` (atomically), keeping the entries
    /// the file already holds: a run that read only part of a shared file (a part of a
    /// split) adds to it and never drops the rest.
    pub fn save_disk(&self, path: &Path, max_len: usize) -> Result<(), TextError> {
        let c = self.cache.read().expect("text cache lock");
        let mut m: HashMap<String, Tensor> = c
            .iter()
            .filter(|((l, _), _)| *l == max_len)
            .map(|((l, t), x)| (disk_key(*l, t), x.clone()))
            .collect();
        if path.is_file() {
            let disk = DiskCache::open(path)?;
            for name in &disk.names {
                if !m.contains_key(name) {
                    let x = disk.load(name)?;
                    m.insert(name.clone(), x);
                }
            }
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| vln_data::io::FileError::Write {
                path: dir.to_path_buf(),
                source,
            })?;
        }
        vln_data::io::write_atomic_with(path, |tmp| {
            candle_core::safetensors::save(&m, tmp).map_err(|e| malformed(tmp, e))
        })
    }
}

impl TextFeatures for MiniLmText {
    fn features(&self, text: &str, max_len: usize) -> Result<Tensor, TextError> {
        let key = (max_len, text.to_string());
        let f32s = |x: &Tensor| {
            x.to_dtype(DType::F32)
                .map_err(|e| TextError::Encode(format!("{text:?}: {e}")))
        };
        if let Some(x) = self.cache.read().expect("text cache lock").get(&key) {
            return f32s(x);
        }
        let x = self.compute(text, max_len)?;
        let out = f32s(&x)?;
        self.cache.write().expect("text cache lock").insert(key, x);
        Ok(out)
    }
}
