//! Reading and writing the project's files: JSON with the position of a syntax error, writes
//! that never leave a half-written file, and SHA-256 checksums. Every crate that reads a data
//! file or writes a result goes through here, so each error names the file in one wording.

use sha2::{Digest, Sha256};
use std::io::Read;
use std::path::{Path, PathBuf};

/// A file that could not be read, parsed or written, with its path.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: malformed JSON at line {line}, column {column}: {msg}")]
    Json {
        path: PathBuf,
        line: usize,
        column: usize,
        msg: String,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl FileError {
    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            FileError::Read { path, .. }
            | FileError::Json { path, .. }
            | FileError::Write { path, .. } => path,
        }
    }
}

/// Reads `path` whole.
pub fn read(path: &Path) -> Result<Vec<u8>, FileError> {
    std::fs::read(path).map_err(|source| FileError::Read {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads and parses the JSON file at `path`.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, FileError> {
    parse_json(&read(path)?, path)
}

/// Parses JSON `bytes`; `path` names the source in the error (line and column of the fault).
pub fn parse_json<T: serde::de::DeserializeOwned>(
    bytes: &[u8],
    path: &Path,
) -> Result<T, FileError> {
    serde_json::from_slice(bytes).map_err(|e| FileError::Json {
        path: path.to_path_buf(),
        line: e.line(),
        column: e.column(),
        msg: e.to_string(),
    })
}

/// The temporary file beside `path` that [`write_atomic`] and [`write_atomic_with`] write first:
/// `<path>.<ext>.tmp`.
/// `<path>.<pid>-<n>.tmp`: unique per process and call, so processes writing the same file at
/// once (test runs, shards sharing a cache) never write into each other's temporary file, and
/// the last complete rename wins.
fn tmp_path(path: &Path) -> PathBuf {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".{}-{n}.tmp", std::process::id()));
    path.with_file_name(name)
}

/// Writes `bytes` to `path` through a temporary file beside it and a rename, so a reader (or a run
/// killed half-way) never sees a partial file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), FileError> {
    write_atomic_with(path, |tmp| {
        std::fs::write(tmp, bytes).map_err(|source| FileError::Write {
            path: tmp.to_path_buf(),
            source,
        })
    })
}

/// [`write_atomic`] for writers that open the file themselves (candle's safetensors `save`,
/// a checkpoint converter): `write` gets the temporary path; on success it is renamed to
/// `path`, on failure it is removed and the writer's error returned.
pub fn write_atomic_with<E: From<FileError>>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), E> {
    let tmp = tmp_path(path);
    if let Err(e) = write(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(|source| {
        E::from(FileError::Write {
            path: path.to_path_buf(),
            source,
        })
    })
}

/// Lower-case hex SHA-256 of the file at `path`, read in 1 MiB blocks.
pub fn sha256_file(path: &Path) -> Result<String, FileError> {
    let read_err = |source| FileError::Read {
        path: path.to_path_buf(),
        source,
    };
    let mut f = std::fs::File::open(path).map_err(read_err)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(read_err)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_errors_name_the_file_line_and_column() {
        let e = parse_json::<Vec<u32>>(b"[1,\n 2,, 3]", Path::new("x/a.json")).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.starts_with("x/a.json: malformed JSON at line 2, column 4"),
            "{msg}"
        );
        assert_eq!(e.path(), Path::new("x/a.json"));
    }

    fn temp_files(dir: &Path) -> usize {
        std::fs::read_dir(dir)
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .ends_with(".tmp")
            })
            .count()
    }

    #[test]
    fn concurrent_writers_of_one_file_leave_a_complete_one() {
        let dir = std::env::temp_dir().join(format!("vln-data-io-race-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("shared.json");
        std::thread::scope(|s| {
            for k in 0..8u32 {
                let p = &p;
                s.spawn(move || {
                    let body = serde_json::to_vec(&vec![k; 50_000]).unwrap();
                    for _ in 0..5 {
                        write_atomic(p, &body).unwrap();
                    }
                });
            }
        });
        let v: Vec<u32> = read_json(&p).unwrap();
        assert!(v.len() == 50_000 && v.iter().all(|&x| x == v[0]));
        assert_eq!(temp_files(&dir), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn atomic_write_replaces_and_leaves_no_temp_file() {
        let dir = std::env::temp_dir().join(format!("vln-data-io-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("out.json");
        write_atomic(&p, b"[1]").unwrap();
        write_atomic(&p, b"[2]").unwrap();
        assert_eq!(read_json::<Vec<u32>>(&p).unwrap(), vec![2]);
        assert_eq!(temp_files(&dir), 0);
        // sha256("[2]")
        assert_eq!(
            sha256_file(&p).unwrap(),
            "038966de9f6b9a901b20b4c6ca8b2a46009feebe031babc842d43690c0bc222b"
        );
        let missing = dir.join("nope.json");
        let e = read_json::<Vec<u32>>(&missing).unwrap_err();
        assert!(e.to_string().contains("nope.json"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn atomic_write_with_a_failing_writer_leaves_neither_file() {
        let dir = std::env::temp_dir().join(format!("vln-data-io-with-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("w.safetensors");
        write_atomic_with::<FileError>(&p, |tmp| {
            let name = tmp.file_name().unwrap().to_string_lossy().into_owned();
            assert!(
                name.starts_with("w.safetensors.") && name.ends_with(".tmp"),
                "{name}"
            );
            assert_eq!(tmp.parent(), Some(dir.as_path()));
            write_atomic(tmp, b"ok")
        })
        .unwrap();
        assert_eq!(read(&p).unwrap(), b"ok");
        let q = dir.join("bad.safetensors");
        let e = write_atomic_with::<FileError>(&q, |tmp| {
            std::fs::write(tmp, b"half").unwrap();
            Err(FileError::Write {
                path: tmp.to_path_buf(),
                source: std::io::Error::other("disk full"),
            })
        })
        .unwrap_err();
        assert!(e.to_string().contains("disk full"), "{e}");
        assert!(!q.exists() && temp_files(&dir) == 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
