//! A thin, fast reader over one HDF5 feature file keyed by `{scan}_{vp}`.
//!
//! Metadata (the dataset's shape, element type and storage location) is resolved through
//! `hdf5-pure` once per key and memoised. Contiguous datasets — what h5py writes by default and
//! what the upstream feature files hold — are then read with one positioned read of exactly the
//! byte range needed; chunked or compressed datasets fall back to `hdf5-pure` row-window reads.

use crate::ObserveError;
use hdf5_pure::{
    ChunkCacheConfig, Datatype, DatatypeByteOrder, FileAccessProperties, Layout,
    MetadataCacheConfig,
};
use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};

/// Element type of a dataset, as far as the feature readers care.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Elem {
    F16,
    F32,
    F64,
    U16,
    /// Anything else; the string is the name reported in errors.
    Other(&'static str),
}

impl Elem {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Elem::F16 => "float16",
            Elem::F32 => "float32",
            Elem::F64 => "float64",
            Elem::U16 => "uint16",
            Elem::Other(s) => s,
        }
    }

    pub(crate) fn is_float(self) -> bool {
        matches!(self, Elem::F16 | Elem::F32 | Elem::F64)
    }
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct ElemType {
    pub elem: Elem,
    pub size: usize,
    pub big_endian: bool,
}

enum Storage {
    /// Absolute file offset of the first element.
    Contiguous(u64),
    /// No storage allocated: every element is the fill value (zero here).
    Unallocated,
    /// Chunked, compact or anything else: read through `hdf5-pure`.
    Handle(hdf5_pure::Dataset),
}

/// One resolved dataset.
pub(crate) struct Entry {
    pub shape: Vec<usize>,
    pub ty: ElemType,
    storage: Storage,
    dataset: Option<hdf5_pure::Dataset>,
}

pub(crate) struct H5File {
    pub path: PathBuf,
    h5: hdf5_pure::File,
    raw: std::fs::File,
    len: u64,
    entries: RwLock<HashMap<String, Arc<Entry>>>,
    /// Keep each dataset's handle (for attribute reads) in its entry.
    keep_handles: bool,
    /// Whether `entries` holds every dataset of the file (after [`H5File::index_all`]).
    indexed: RwLock<bool>,
}

fn io_err(path: &Path, msg: impl std::fmt::Display) -> ObserveError {
    ObserveError::Io {
        path: path.to_path_buf(),
        msg: msg.to_string(),
    }
}

fn classify(dt: &Datatype) -> ElemType {
    match dt {
        Datatype::FloatingPoint {
            size,
            byte_order,
            layout,
        } => {
            let big_endian = matches!(byte_order, DatatypeByteOrder::BigEndian);
            let vax = matches!(byte_order, DatatypeByteOrder::Vax);
            // IEEE binary16/32/64 only: exponent/mantissa placement as the standard has it.
            let ieee = |e_loc, e_size, m_size, bias| {
                layout.bit_offset == 0
                    && layout.exponent_location == e_loc
                    && layout.exponent_size == e_size
                    && layout.mantissa_location == 0
                    && layout.mantissa_size == m_size
                    && layout.exponent_bias == bias
            };
            let elem = match size {
                2 if !vax && ieee(10, 5, 10, 15) => Elem::F16,
                4 if !vax && ieee(23, 8, 23, 127) => Elem::F32,
                8 if !vax && ieee(52, 11, 52, 1023) => Elem::F64,
                _ => Elem::Other("non-IEEE float"),
            };
            ElemType {
                elem,
                size: *size as usize,
                big_endian,
            }
        }
        Datatype::FixedPoint {
            size,
            byte_order,
            layout,
        } => {
            let big_endian = matches!(byte_order, DatatypeByteOrder::BigEndian);
            let elem = match (size, layout.signed) {
                (2, false) if layout.bit_offset == 0 && layout.bit_precision == 16 => Elem::U16,
                (1, false) => Elem::Other("uint8"),
                (1, true) => Elem::Other("int8"),
                (2, true) => Elem::Other("int16"),
                (4, false) => Elem::Other("uint32"),
                (4, true) => Elem::Other("int32"),
                (8, false) => Elem::Other("uint64"),
                (8, true) => Elem::Other("int64"),
                _ => Elem::Other("integer"),
            };
            ElemType {
                elem,
                size: *size as usize,
                big_endian,
            }
        }
        other => {
            let name = match other {
                Datatype::String { .. } | Datatype::VariableLength { .. } => "string",
                Datatype::Compound { .. } => "compound",
                _ => "unsupported type",
            };
            ElemType {
                elem: Elem::Other(name),
                size: other.type_size().max(1) as usize,
                big_endian: false,
            }
        }
    }
}

fn is_missing(e: &hdf5_pure::Error) -> bool {
    matches!(
        e,
        hdf5_pure::Error::Format(hdf5_pure::FormatError::PathNotFound(_))
            | hdf5_pure::Error::NotADataset(_)
    )
}

#[cfg(unix)]
fn pread(file: &std::fs::File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
}

#[cfg(windows)]
fn pread(file: &std::fs::File, mut buf: &mut [u8], mut offset: u64) -> std::io::Result<()> {
    use std::os::windows::fs::FileExt;
    while !buf.is_empty() {
        match file.seek_read(buf, offset)? {
            0 => return Err(std::io::ErrorKind::UnexpectedEof.into()),
            n => {
                buf = &mut buf[n..];
                offset += n as u64;
            }
        }
    }
    Ok(())
}

impl H5File {
    pub(crate) fn open(path: &Path, keep_handles: bool) -> Result<H5File, ObserveError> {
        if !path.is_file() {
            return Err(io_err(path, "no such file"));
        }
        let raw = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
        let len = raw.metadata().map_err(|e| io_err(path, e))?.len();
        // Metadata cache on: every lookup walks the root group's link storage. Decompressed
        // chunks are not retained (each viewpoint's dataset is read once per observation).
        let props = FileAccessProperties::new()
            .with_metadata_cache(MetadataCacheConfig::new(32 << 20).with_max_entry_bytes(1 << 20))
            .with_chunk_cache(ChunkCacheConfig::disabled().with_index_cache(true));
        let h5 = hdf5_pure::File::open_streaming_with_options(path, props)
            .map_err(|e| io_err(path, format!("not a readable HDF5 file: {e}")))?;
        Ok(H5File {
            path: path.to_path_buf(),
            h5,
            raw,
            len,
            entries: RwLock::new(HashMap::new()),
            keep_handles,
            indexed: RwLock::new(false),
        })
    }

    fn h5_err(&self, key: &str, e: hdf5_pure::Error) -> ObserveError {
        ObserveError::Invalid {
            path: self.path.clone(),
            key: key.to_string(),
            msg: format!("HDF5 read failed: {e}"),
        }
    }

    /// The dataset `key`, or `None` if the file has no such dataset.
    pub(crate) fn find(&self, key: &str) -> Result<Option<Arc<Entry>>, ObserveError> {
        if let Some(e) = self.entries.read().expect("entry cache poisoned").get(key) {
            return Ok(Some(e.clone()));
        }
        if *self.indexed.read().expect("entry cache poisoned") {
            return Ok(None);
        }
        let ds = match self.h5.dataset(key) {
            Ok(ds) => ds,
            Err(e) if is_missing(&e) => return Ok(None),
            Err(e) => return Err(self.h5_err(key, e)),
        };
        let entry = Arc::new(self.make_entry(key, ds)?);
        self.entries
            .write()
            .expect("entry cache poisoned")
            .insert(key.to_string(), entry.clone());
        Ok(Some(entry))
    }

    /// Resolves every dataset of the root group in one walk of its links (a lookup by name
    /// walks them all again, so this is the cheaper way to reach most keys of a big file).
    /// Returns the number of datasets indexed.
    pub(crate) fn index_all(&self) -> Result<usize, ObserveError> {
        let all = self
            .h5
            .root()
            .iter_datasets()
            .map_err(|e| self.h5_err("/", e))?;
        let mut map = HashMap::with_capacity(all.len());
        for (name, ds) in all {
            let entry = self.make_entry(&name, ds)?;
            map.insert(name, Arc::new(entry));
        }
        let n = map.len();
        self.entries
            .write()
            .expect("entry cache poisoned")
            .extend(map);
        *self.indexed.write().expect("entry cache poisoned") = true;
        Ok(n)
    }

    fn make_entry(&self, key: &str, ds: hdf5_pure::Dataset) -> Result<Entry, ObserveError> {
        let shape: Vec<usize> = ds
            .shape()
            .map_err(|e| self.h5_err(key, e))?
            .into_iter()
            .map(|d| d as usize)
            .collect();
        let ty = classify(&ds.datatype().map_err(|e| self.h5_err(key, e))?);
        let bytes = shape.iter().product::<usize>() as u64 * ty.size as u64;
        let storage = match ds.layout().map_err(|e| self.h5_err(key, e))? {
            Layout::Contiguous {
                address: Some(a),
                size,
            } if ds.filters().is_empty() => {
                if size < bytes || a.checked_add(bytes).is_none_or(|end| end > self.len) {
                    return Err(ObserveError::Invalid {
                        path: self.path.clone(),
                        key: key.to_string(),
                        msg: format!("contiguous storage at {a} (+{size} bytes) does not hold {bytes} bytes of data"),
                    });
                }
                Storage::Contiguous(a)
            }
            Layout::Contiguous { address: None, .. } => Storage::Unallocated,
            _ => Storage::Handle(ds.clone()),
        };
        // The handle holds the parsed header; keep it only where attributes will be read.
        let dataset = self.keep_handles.then_some(ds);
        Ok(Entry {
            shape,
            ty,
            storage,
            dataset,
        })
    }

    /// The dataset `key`, or a `MissingKey` error naming the file and the key.
    pub(crate) fn entry(&self, key: &str) -> Result<Arc<Entry>, ObserveError> {
        self.find(key)?.ok_or_else(|| ObserveError::MissingKey {
            path: self.path.clone(),
            key: key.to_string(),
        })
    }

    /// Calls `f` with the raw (file byte order) bytes of the leading-dimension rows `rows` of a
    /// dataset. Contiguous data is read into a per-thread scratch buffer that is reused across
    /// calls (a fresh megabyte allocation per read costs more than the read itself).
    pub(crate) fn with_rows<T>(
        &self,
        key: &str,
        entry: &Entry,
        rows: Range<usize>,
        f: impl FnOnce(&[u8]) -> T,
    ) -> Result<T, ObserveError> {
        thread_local! {
            static SCRATCH: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
        }
        if let Storage::Contiguous(addr) = &entry.storage {
            let row_bytes = entry.shape.iter().skip(1).product::<usize>() * entry.ty.size;
            let n0 = entry.shape.first().copied().unwrap_or(1);
            if rows.start <= rows.end && rows.end <= n0 {
                let len = (rows.end - rows.start) * row_bytes;
                let offset = addr + (rows.start * row_bytes) as u64;
                return SCRATCH.with(|cell| {
                    // A re-entrant call (none today) falls back to a fresh buffer.
                    let mut fresh = Vec::new();
                    let mut guard = cell.try_borrow_mut();
                    let buf = match guard.as_mut() {
                        Ok(b) => &mut **b,
                        Err(_) => &mut fresh,
                    };
                    buf.resize(len, 0);
                    pread(&self.raw, &mut buf[..len], offset)
                        .map_err(|e| io_err(&self.path, format!("{key}: {e}")))?;
                    Ok(f(&buf[..len]))
                });
            }
        }
        Ok(f(&self.read_rows(key, entry, rows)?))
    }

    /// Raw (file byte order) bytes of the leading-dimension rows `rows` of a dataset.
    pub(crate) fn read_rows(
        &self,
        key: &str,
        entry: &Entry,
        rows: Range<usize>,
    ) -> Result<Vec<u8>, ObserveError> {
        let n0 = entry.shape.first().copied().unwrap_or(1);
        if rows.start > rows.end || rows.end > n0 {
            return Err(ObserveError::Invalid {
                path: self.path.clone(),
                key: key.to_string(),
                msg: format!("rows {rows:?} out of range 0..{n0}"),
            });
        }
        let row_bytes = entry.shape.iter().skip(1).product::<usize>() * entry.ty.size;
        let len = (rows.end - rows.start) * row_bytes;
        match &entry.storage {
            Storage::Contiguous(addr) => {
                let mut buf = vec![0u8; len];
                pread(&self.raw, &mut buf, addr + (rows.start * row_bytes) as u64)
                    .map_err(|e| io_err(&self.path, format!("{key}: {e}")))?;
                Ok(buf)
            }
            Storage::Unallocated => Ok(vec![0u8; len]),
            Storage::Handle(ds) => {
                let buf = ds
                    .read_raw_rows(rows.start as u64, (rows.end - rows.start) as u64)
                    .map_err(|e| self.h5_err(key, e))?;
                if buf.len() != len {
                    return Err(ObserveError::Invalid {
                        path: self.path.clone(),
                        key: key.to_string(),
                        msg: format!("row read returned {} bytes, expected {len}", buf.len()),
                    });
                }
                Ok(buf)
            }
        }
    }

    /// The attributes of a dataset.
    pub(crate) fn attrs(
        &self,
        key: &str,
        entry: &Entry,
    ) -> Result<HashMap<String, hdf5_pure::AttrValue>, ObserveError> {
        match &entry.dataset {
            Some(ds) => ds.attrs(),
            None => self.h5.dataset(key).and_then(|ds| ds.attrs()),
        }
        .map_err(|e| self.h5_err(key, e))
    }
}

/// IEEE binary16 → binary32, exact (including subnormals, infinities and NaN).
pub(crate) fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h as u32) & 0x8000) << 16;
    let exp = ((h >> 10) & 0x1f) as u32;
    let man = (h & 0x3ff) as u32;
    let bits = match (exp, man) {
        (0, 0) => sign,
        (0, m) => {
            // Subnormal: value = m · 2^-24; normalise.
            let shift = m.leading_zeros() - 21; // bring the leading 1 to bit 10
            let m = (m << shift) & 0x3ff;
            let e = 127 - 15 + 1 - shift;
            sign | (e << 23) | (m << 13)
        }
        (0x1f, 0) => sign | 0x7f80_0000,
        (0x1f, m) => sign | 0x7f80_0000 | (m << 13),
        (e, m) => sign | ((e + 127 - 15) << 23) | (m << 13),
    };
    f32::from_bits(bits)
}

/// Binary16 → binary32 through a 256 KiB table built on first use (measured faster here than
/// branch-free arithmetic, which did not vectorise on baseline x86-64).
fn f16_table() -> &'static [f32] {
    static TABLE: std::sync::OnceLock<Box<[f32]>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| (0..=u16::MAX).map(f16_to_f32).collect())
}

/// Appends every element of the float buffer `src` to `out` as f32.
pub(crate) fn decode_floats(src: &[u8], ty: ElemType, out: &mut Vec<f32>) {
    out.reserve(src.len() / ty.size.max(1));
    match (ty.elem, ty.big_endian) {
        (Elem::F16, false) => {
            let t = f16_table();
            out.extend(
                src.chunks_exact(2)
                    .map(|b| t[u16::from_le_bytes([b[0], b[1]]) as usize]),
            )
        }
        (Elem::F16, true) => {
            let t = f16_table();
            out.extend(
                src.chunks_exact(2)
                    .map(|b| t[u16::from_be_bytes([b[0], b[1]]) as usize]),
            )
        }
        (Elem::F32, false) => out.extend(
            src.chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        ),
        (Elem::F32, true) => out.extend(
            src.chunks_exact(4)
                .map(|b| f32::from_be_bytes([b[0], b[1], b[2], b[3]])),
        ),
        (Elem::F64, false) => out.extend(
            src.chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap()) as f32),
        ),
        (Elem::F64, true) => out.extend(
            src.chunks_exact(8)
                .map(|b| f64::from_be_bytes(b.try_into().unwrap()) as f32),
        ),
        _ => out.extend(std::iter::repeat_n(f32::NAN, src.len() / ty.size.max(1))),
    }
}

/// Decodes element `i` of a uint16 buffer.
#[inline]
pub(crate) fn u16_at(buf: &[u8], ty: ElemType, i: usize) -> u16 {
    let o = i * 2;
    if ty.big_endian {
        u16::from_be_bytes([buf[o], buf[o + 1]])
    } else {
        u16::from_le_bytes([buf[o], buf[o + 1]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_decoding() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x3555), 0.333_251_95);
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x0200), 2f32.powi(-15));
        assert_eq!(f16_to_f32(0x8000).to_bits(), 0x8000_0000);
        assert_eq!(f16_to_f32(0x7c00), f32::INFINITY);
        assert_eq!(f16_to_f32(0xfc00), f32::NEG_INFINITY);
        assert!(f16_to_f32(0x7e00).is_nan());
    }

    #[test]
    fn fast_f16_path_matches_the_exact_one() {
        let ty = ElemType {
            elem: Elem::F16,
            size: 2,
            big_endian: false,
        };
        let src: Vec<u8> = (0..=u16::MAX).flat_map(|h| h.to_le_bytes()).collect();
        let mut out = Vec::new();
        decode_floats(&src, ty, &mut out);
        for (h, x) in (0..=u16::MAX).zip(&out) {
            assert_eq!(x.to_bits(), f16_to_f32(h).to_bits(), "{h:#06x}");
        }
        let be = ElemType {
            big_endian: true,
            ..ty
        };
        let mut out = Vec::new();
        decode_floats(&[0x3c, 0x00, 0xc0, 0x00], be, &mut out);
        assert_eq!(out, vec![1.0, -2.0]);
    }
}
