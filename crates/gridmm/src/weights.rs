//! Checkpoint reading and weight-name mapping (kept apart from the model math).
//!
//! * Zip-format torch `.pt` files as `agent_base.save()` writes them:
//!   `{"vln_bert": {"epoch", "state_dict", "optimizer"}, "critic": {...}}`, keys
//!   `module.vln_bert.*` (DDP), `vln_bert.*` or bare. The pickle is parsed with
//!   `candle_core::pickle::Stack` (which only builds a value tree; it never runs code) and every
//!   GLOBAL it meets is checked against the torch tensor-rebuild/storage allow-list before
//!   anything else happens, so a checkpoint naming e.g. `os.system` is refused outright.
//!   Tensor bytes are read from the zip entries directly.
//! * `.safetensors` files holding the stripped state dict (what [`convert`] writes).
//!
//! Matching against a config goes through a checking `VarBuilder` backend that records every
//! missing, unexpected, wrongly shaped or non-float weight, so one error lists all problems.

use std::collections::{HashMap, HashSet};
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::pickle::{Object, Stack};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;

use crate::error::{GridMMError, Result, ShapeMismatch, WeightReport};
use crate::{GridMM, GridMMConfig};

/// The GLOBALs a torch state-dict pickle legitimately needs. Anything else is refused.
const ALLOWED_GLOBALS: &[(&str, &str)] = &[
    ("collections", "OrderedDict"),
    ("torch._utils", "_rebuild_tensor_v2"),
    ("torch._utils", "_rebuild_tensor"),
    ("torch._utils", "_rebuild_parameter"),
    ("torch._utils", "_rebuild_parameter_with_state"),
    ("torch._tensor", "_rebuild_from_type_v2"),
    ("torch", "Tensor"),
    ("torch._tensor", "Tensor"),
    ("torch.nn.parameter", "Parameter"),
    ("torch", "FloatStorage"),
    ("torch", "DoubleStorage"),
    ("torch", "HalfStorage"),
    ("torch", "BFloat16Storage"),
    ("torch", "LongStorage"),
    ("torch", "IntStorage"),
    ("torch", "ShortStorage"),
    ("torch", "CharStorage"),
    ("torch", "ByteStorage"),
    ("torch", "BoolStorage"),
];

/// Prefixes stripped from state-dict keys, longest first.
const PREFIXES: &[&str] = &[
    "module.vln_bert.",
    "vln_bert.module.",
    "vln_bert.",
    "module.",
];

/// On-disk format of a checkpoint, recognised from its first bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointFormat {
    TorchZip,
    Safetensors,
}

/// Tells the format from the magic bytes; explains legacy pickles and unknown files.
pub fn detect_format(path: &Path) -> Result<CheckpointFormat> {
    let mut f = std::fs::File::open(path).map_err(|e| GridMMError::io(path, e))?;
    let mut head = [0u8; 9];
    let n = read_up_to(&mut f, &mut head).map_err(|e| GridMMError::io(path, e))?;
    let head = &head[..n];
    if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
        return Ok(CheckpointFormat::TorchZip);
    }
    if head.first() == Some(&0x80) {
        return Err(GridMMError::LegacyPickle {
            path: path.to_path_buf(),
        });
    }
    if n == 9 && head[8] == b'{' {
        return Ok(CheckpointFormat::Safetensors);
    }
    if n < 9 {
        return Err(GridMMError::corrupt(
            path,
            format!("file is only {n} bytes long"),
        ));
    }
    Err(GridMMError::UnknownFormat {
        path: path.to_path_buf(),
    })
}

fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        let k = r.read(&mut buf[n..])?;
        if k == 0 {
            break;
        }
        n += k;
    }
    Ok(n)
}

/// Strips `module.vln_bert.` / `vln_bert.` / `module.` from a state-dict key.
pub fn strip_prefix(name: &str) -> &str {
    for p in PREFIXES {
        if let Some(rest) = name.strip_prefix(p) {
            return rest;
        }
    }
    name
}

/// Reads the model state dict of a checkpoint (either format), keys stripped of prefixes,
/// tensors in their stored dtype.
pub fn read_state_dict(path: &Path) -> Result<HashMap<String, Tensor>> {
    let raw = match detect_format(path)? {
        CheckpointFormat::TorchZip => read_torch_state_dict(path)?,
        CheckpointFormat::Safetensors => candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| GridMMError::corrupt(path, format!("cannot read safetensors: {e}")))?,
    };
    let mut out = HashMap::with_capacity(raw.len());
    for (k, v) in raw {
        let s = strip_prefix(&k).to_string();
        if out.insert(s.clone(), v).is_some() {
            return Err(GridMMError::corrupt(
                path,
                format!("two keys map to `{s}` after stripping prefixes"),
            ));
        }
    }
    Ok(out)
}

/// Parses `data.pkl` of a zip-format torch checkpoint into a value tree, refusing GLOBALs
/// outside the allow-list as soon as they are read.
fn parse_pickle(path: &Path, bytes: &[u8]) -> Result<Object> {
    let mut r = BufReader::new(bytes);
    let mut stack = Stack::empty();
    loop {
        let done = stack
            .read(&mut r)
            .map_err(|e| GridMMError::corrupt(path, format!("bad pickle in data.pkl: {e}")))?;
        if let Some(Object::Class {
            module_name,
            class_name,
        }) = stack.stack().last()
        {
            if !ALLOWED_GLOBALS
                .iter()
                .any(|(m, c)| m == module_name && c == class_name)
            {
                return Err(GridMMError::ForbiddenGlobal {
                    path: path.to_path_buf(),
                    module: module_name.clone(),
                    name: class_name.clone(),
                });
            }
        }
        if done {
            break;
        }
    }
    stack
        .finalize()
        .map_err(|e| GridMMError::corrupt(path, format!("bad pickle in data.pkl: {e}")))
}

fn dict_get<'a>(d: &'a [(Object, Object)], key: &str) -> Option<&'a Object> {
    d.iter()
        .find(|(k, _)| matches!(k, Object::Unicode(s) if s == key))
        .map(|(_, v)| v)
}

/// Finds the state dict inside a checkpoint object: `vln_bert.state_dict`, `state_dict`, or
/// the object itself when it is a flat dict of tensors.
fn locate_state_dict<'a>(path: &Path, obj: &'a Object) -> Result<&'a [(Object, Object)]> {
    let Object::Dict(top) = obj else {
        return Err(GridMMError::NoStateDict {
            path: path.to_path_buf(),
            reason: "top-level object is not a dict".into(),
        });
    };
    if let Some(Object::Dict(vb)) = dict_get(top, "vln_bert") {
        return match dict_get(vb, "state_dict") {
            Some(Object::Dict(sd)) => Ok(sd),
            _ => Err(GridMMError::NoStateDict {
                path: path.to_path_buf(),
                reason: "`vln_bert` has no `state_dict` dict".into(),
            }),
        };
    }
    if let Some(Object::Dict(sd)) = dict_get(top, "state_dict") {
        return Ok(sd);
    }
    if top
        .iter()
        .any(|(k, v)| matches!(k, Object::Unicode(_)) && matches!(v, Object::Reduce { .. }))
    {
        return Ok(top);
    }
    let keys: Vec<String> = top
        .iter()
        .filter_map(|(k, _)| {
            if let Object::Unicode(s) = k {
                Some(s.clone())
            } else {
                None
            }
        })
        .collect();
    Err(GridMMError::NoStateDict {
        path: path.to_path_buf(),
        reason: format!("top-level keys are {keys:?}"),
    })
}

/// Where a tensor's bytes live and how to view them.
struct TensorRef {
    storage_key: String,
    dtype: Option<DType>,
    storage_class: String,
    offset: usize,
    size: Vec<usize>,
    stride: Vec<usize>,
}

fn as_usize_tuple(o: &Object) -> Option<Vec<usize>> {
    match o {
        Object::Tuple(v) => v
            .iter()
            .map(|x| match x {
                Object::Int(i) if *i >= 0 => Some(*i as usize),
                Object::Long(i) if *i >= 0 => Some(*i as usize),
                _ => None,
            })
            .collect(),
        _ => None,
    }
}

fn as_usize(o: &Object) -> Option<usize> {
    match o {
        Object::Int(i) if *i >= 0 => Some(*i as usize),
        Object::Long(i) if *i >= 0 => Some(*i as usize),
        _ => None,
    }
}

/// Interprets `_rebuild_tensor_v2(storage, offset, size, stride, ...)` (possibly wrapped in
/// `_rebuild_parameter` or `_rebuild_from_type_v2`). `Err(why)` for anything else.
fn tensor_ref(obj: &Object) -> std::result::Result<TensorRef, String> {
    let Object::Reduce { callable, args } = obj else {
        return Err("value is not a tensor".into());
    };
    let Object::Class {
        module_name,
        class_name,
    } = callable.as_ref()
    else {
        return Err("value is not a tensor".into());
    };
    let Object::Tuple(args) = args.as_ref() else {
        return Err("tensor rebuild arguments are not a tuple".into());
    };
    match (module_name.as_str(), class_name.as_str()) {
        ("torch._utils", "_rebuild_parameter")
        | ("torch._utils", "_rebuild_parameter_with_state") => args
            .first()
            .ok_or_else(|| "empty _rebuild_parameter args".to_string())
            .and_then(tensor_ref),
        ("torch._tensor", "_rebuild_from_type_v2") => {
            // (func, type, args, state): rebuild `func(*args)`.
            match (args.first(), args.get(2)) {
                (Some(func), Some(inner)) => tensor_ref(&Object::Reduce {
                    callable: Box::new(func.clone()),
                    args: Box::new(inner.clone()),
                }),
                _ => Err("short _rebuild_from_type_v2 args".into()),
            }
        }
        ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
            if args.len() < 4 {
                return Err(format!(
                    "_rebuild_tensor_v2 has {} args, need >= 4",
                    args.len()
                ));
            }
            let Object::PersistentLoad(pid) = &args[0] else {
                return Err("tensor storage is not a persistent id".into());
            };
            let Object::Tuple(pid) = pid.as_ref() else {
                return Err("storage persistent id is not a tuple".into());
            };
            // ('storage', StorageClass, key, location, numel)
            if pid.len() < 5 {
                return Err(format!("storage id has {} fields, need 5", pid.len()));
            }
            let storage_class = match &pid[1] {
                Object::Class { class_name, .. } => class_name.clone(),
                _ => return Err("storage type is not a class".into()),
            };
            let storage_key = match &pid[2] {
                Object::Unicode(s) => s.clone(),
                _ => return Err("storage key is not a string".into()),
            };
            let dtype = match storage_class.as_str() {
                "FloatStorage" => Some(DType::F32),
                "DoubleStorage" => Some(DType::F64),
                "HalfStorage" => Some(DType::F16),
                "BFloat16Storage" => Some(DType::BF16),
                "LongStorage" => Some(DType::I64),
                "ByteStorage" | "BoolStorage" => Some(DType::U8),
                _ => None,
            };
            let offset = as_usize(&args[1]).ok_or("bad storage offset")?;
            let size = as_usize_tuple(&args[2]).ok_or("bad tensor size")?;
            let stride = as_usize_tuple(&args[3]).ok_or("bad tensor stride")?;
            if size.len() != stride.len() {
                return Err("size and stride ranks differ".into());
            }
            Ok(TensorRef {
                storage_key,
                dtype,
                storage_class,
                offset,
                size,
                stride,
            })
        }
        (m, c) => Err(format!("value is built by {m}.{c}, not a tensor rebuild")),
    }
}

/// Reads the raw (unstripped) state dict of a zip-format torch checkpoint.
pub fn read_torch_state_dict(path: &Path) -> Result<HashMap<String, Tensor>> {
    let file = std::fs::File::open(path).map_err(|e| GridMMError::io(path, e))?;
    let mut zip = zip::ZipArchive::new(BufReader::new(file))
        .map_err(|e| GridMMError::corrupt(path, format!("cannot open zip archive: {e}")))?;
    let names: Vec<String> = zip
        .file_names()
        .filter_map(|n| n.ok().map(|n| n.into_owned()))
        .collect();
    let pkl = names
        .iter()
        .find(|n| n.as_str() == "data.pkl" || n.ends_with("/data.pkl"))
        .cloned()
        .ok_or_else(|| {
            GridMMError::corrupt(path, "zip has no data.pkl (not a torch checkpoint)")
        })?;
    let prefix = pkl.strip_suffix("data.pkl").unwrap_or("").to_string();
    if let Some(bo) = names
        .iter()
        .find(|n| **n == format!("{prefix}byteorder"))
        .cloned()
    {
        let s = read_entry(path, &mut zip, &bo)?;
        if s.as_slice() != b"little" {
            return Err(GridMMError::corrupt(
                path,
                format!("unsupported byte order {:?}", String::from_utf8_lossy(&s)),
            ));
        }
    }
    let pkl_bytes = read_entry(path, &mut zip, &pkl)?;
    let obj = parse_pickle(path, &pkl_bytes)?;
    let sd = locate_state_dict(path, &obj)?;

    let mut out = HashMap::with_capacity(sd.len());
    for (k, v) in sd {
        let Object::Unicode(name) = k else { continue };
        if name == "_metadata" {
            continue;
        }
        let tr = tensor_ref(v).map_err(|why| {
            GridMMError::corrupt(path, format!("state dict entry `{name}`: {why}"))
        })?;
        let dtype = tr.dtype.ok_or_else(|| {
            GridMMError::corrupt(
                path,
                format!(
                    "state dict entry `{name}`: unsupported storage type {}",
                    tr.storage_class
                ),
            )
        })?;
        let numel: usize = tr.size.iter().product();
        // Only row-major contiguous views (size-1 dims may have any stride).
        let mut expect = 1usize;
        for (d, (&sz, &st)) in tr.size.iter().zip(&tr.stride).enumerate().rev() {
            if sz != 1 && st != expect {
                return Err(GridMMError::corrupt(path, format!("state dict entry `{name}`: non-contiguous stride {:?} (dim {d}) for size {:?}", tr.stride, tr.size)));
            }
            expect *= sz;
        }
        let entry = format!("{prefix}data/{}", tr.storage_key);
        let bytes = read_entry(path, &mut zip, &entry)?;
        let es = dtype.size_in_bytes();
        let (start, len) = (tr.offset * es, numel * es);
        if bytes.len() < start + len {
            return Err(GridMMError::corrupt(
                path,
                format!(
                    "state dict entry `{name}`: storage {entry} has {} bytes, tensor {:?} needs {}",
                    bytes.len(),
                    tr.size,
                    start + len
                ),
            ));
        }
        let t = Tensor::from_raw_buffer(&bytes[start..start + len], dtype, &tr.size, &Device::Cpu)?;
        out.insert(name.clone(), t);
    }
    Ok(out)
}

fn read_entry<R: std::io::Read + std::io::Seek>(
    path: &Path,
    zip: &mut zip::ZipArchive<R>,
    name: &str,
) -> Result<Vec<u8>> {
    let mut f = zip
        .by_name(name)
        .map_err(|e| GridMMError::corrupt(path, format!("zip entry {name}: {e}")))?;
    let mut v = Vec::with_capacity(f.size() as usize);
    f.read_to_end(&mut v)
        .map_err(|e| GridMMError::corrupt(path, format!("zip entry {name}: {e}")))?;
    Ok(v)
}

fn is_float(d: DType) -> bool {
    matches!(d, DType::F32 | DType::F64 | DType::F16 | DType::BF16)
}

#[derive(Default)]
struct CheckState {
    used: HashSet<String>,
    report: WeightReport,
}

/// `VarBuilder` backend over a state dict that records problems instead of failing on the
/// first one (missing tensors are replaced by zeros so the build can finish and list them all).
struct CheckingBackend {
    tensors: Arc<HashMap<String, Tensor>>,
    state: Arc<Mutex<CheckState>>,
}

impl SimpleBackend for CheckingBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut st = self.state.lock().expect("weight check state poisoned");
        st.used.insert(name.to_string());
        match self.tensors.get(name) {
            None => {
                st.report
                    .missing
                    .push((name.to_string(), s.dims().to_vec()));
                Tensor::zeros(s, dtype, dev)
            }
            Some(t) if t.shape() != &s => {
                st.report.wrong_shape.push(ShapeMismatch {
                    name: name.to_string(),
                    expected: s.dims().to_vec(),
                    got: t.dims().to_vec(),
                });
                Tensor::zeros(s, dtype, dev)
            }
            Some(t) if !is_float(t.dtype()) => {
                st.report
                    .wrong_dtype
                    .push((name.to_string(), format!("{:?}", t.dtype())));
                Tensor::zeros(s, dtype, dev)
            }
            Some(t) => t.to_dtype(dtype)?.to_device(dev),
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.tensors.get(name) {
            Some(t) => t.to_dtype(dtype)?.to_device(dev),
            None => candle_core::bail!("no tensor named {name}"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// Names of weights with non-finite values (checked in f32).
fn non_finite(tensors: &HashMap<String, Tensor>, names: &HashSet<String>) -> Result<Vec<String>> {
    let mut bad = Vec::new();
    for n in names {
        if let Some(t) = tensors.get(n) {
            if !is_float(t.dtype()) {
                continue;
            }
            let v: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
            if v.iter().any(|x| !x.is_finite()) {
                bad.push(n.clone());
            }
        }
    }
    bad.sort();
    Ok(bad)
}

/// Builds the model from a (prefix-stripped) state dict, checking it exactly matches `cfg`:
/// every missing, unexpected, wrongly shaped or non-float key is reported in one error, then
/// NaN/Inf values are refused. Float weights of other widths are converted to f32.
pub fn model_from_state_dict(
    cfg: &GridMMConfig,
    tensors: HashMap<String, Tensor>,
    device: &Device,
) -> Result<GridMM> {
    let tensors = Arc::new(tensors);
    let state = Arc::new(Mutex::new(CheckState::default()));
    let backend = CheckingBackend {
        tensors: tensors.clone(),
        state: state.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone());
    let model = GridMM::new(cfg, vb)?;
    let mut st = std::mem::take(&mut *state.lock().expect("weight check state poisoned"));
    let mut unexpected: Vec<(String, Vec<usize>)> = tensors
        .iter()
        .filter(|(k, _)| !st.used.contains(*k))
        .map(|(k, t)| (k.clone(), t.dims().to_vec()))
        .collect();
    unexpected.sort();
    st.report.unexpected = unexpected;
    st.report.missing.sort();
    if !st.report.is_empty() {
        return Err(GridMMError::WeightMismatch(st.report));
    }
    let bad = non_finite(&tensors, &st.used)?;
    if !bad.is_empty() {
        return Err(GridMMError::NonFinite(bad));
    }
    Ok(model)
}

/// Loads a checkpoint (zip `.pt` or `.safetensors`) into a model of config `cfg`.
pub fn load_model(cfg: &GridMMConfig, path: &Path, device: &Device) -> Result<GridMM> {
    let sd = read_state_dict(path)?;
    model_from_state_dict(cfg, sd, device)
}

/// The weight names and shapes a config needs (upstream names without `vln_bert.`), sorted.
pub fn expected_weights(cfg: &GridMMConfig) -> Result<Vec<(String, Vec<usize>)>> {
    let state = Arc::new(Mutex::new(CheckState::default()));
    let backend = CheckingBackend {
        tensors: Arc::new(HashMap::new()),
        state: state.clone(),
    };
    // Built on an empty dict: every weight is reported missing with its expected shape.
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, Device::Cpu);
    GridMM::new(cfg, vb)?;
    let mut v = std::mem::take(
        &mut state
            .lock()
            .expect("weight check state poisoned")
            .report
            .missing,
    );
    v.sort();
    Ok(v)
}

/// Summary of a conversion.
#[derive(Debug, Clone)]
pub struct ConvertReport {
    pub input: PathBuf,
    pub output: PathBuf,
    pub tensors: usize,
    pub parameters: usize,
}

/// Converts a torch checkpoint to a safetensors file holding only the inference weights: the
/// `vln_bert` state dict with prefixes stripped (optimizer and critic are dropped). Values are
/// checked for NaN/Inf first.
pub fn convert(in_pt: &Path, out_safetensors: &Path) -> Result<ConvertReport> {
    let sd = read_state_dict(in_pt)?;
    let names: HashSet<String> = sd.keys().cloned().collect();
    let bad = non_finite(&sd, &names)?;
    if !bad.is_empty() {
        return Err(GridMMError::NonFinite(bad));
    }
    let parameters = sd.values().map(|t| t.elem_count()).sum();
    let tensors = sd.len();
    candle_core::safetensors::save(&sd, out_safetensors)?;
    Ok(ConvertReport {
        input: in_pt.to_path_buf(),
        output: out_safetensors.to_path_buf(),
        tensors,
        parameters,
    })
}
