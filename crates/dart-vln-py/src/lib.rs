//! `dart_vln._native`: the Python face of the workspace's crates. Every function here converts
//! arguments, calls one crate function and converts the result back; the Python layer
//! (`python/dart_vln/__init__.py`) turns JSON into dicts and lists into NumPy arrays. Errors
//! become `dart_vln.DartVlnError` with the message the command line prints.

use dart::{AntiLoop, AntiLoopState, DartConfig, ExploredGraph, Variant};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use vln_data::{DataDir, Task};
use vln_metrics::{EpisodeScore, ScoreOptions};

create_exception!(
    _native,
    DartVlnError,
    PyException,
    "An error of dart-vln: bad input, a missing or malformed file, an unknown id."
);

/// The error as the command line prints it (`error: …` without the prefix).
fn err(e: impl Into<anyhow::Error>) -> PyErr {
    DartVlnError::new_err(dart_vln::error_text(&e.into()))
}

fn task(name: &str) -> PyResult<Task> {
    Task::from_str(name).map_err(|e| err(anyhow::anyhow!("{e}")))
}

fn json(v: &impl serde::Serialize) -> PyResult<String> {
    serde_json::to_string(v).map_err(err)
}

/// Scores `trajectories` (JSON text of a trajectory file, read as if from `source`) against
/// `split`; returns `{"summary": …, "episodes": […]}` as JSON.
fn score_bytes(
    bytes: &[u8],
    source: &Path,
    task_name: &str,
    split: &str,
    data: Option<PathBuf>,
    allow_partial: bool,
) -> anyhow::Result<String> {
    let task = Task::from_str(task_name).map_err(|e| anyhow::anyhow!("{e}"))?;
    let data = DataDir::locate(data.as_deref())?;
    let episodes = vln_tasks::load_split(&data, task, split)?;
    let trajs = vln_metrics::parse_trajectories(bytes, source)?;
    let scans = vln_scans::ScanSet::new(data.connectivity_dir());
    let ev = vln_metrics::score(
        task,
        &episodes,
        &trajs,
        &scans,
        &source.display().to_string(),
        &ScoreOptions { allow_partial },
    )?;
    Ok(serde_json::to_string(&serde_json::json!({
        "summary": ev.summary.to_json(),
        "episodes": ev.per_episode,
    }))?)
}

#[pyfunction]
#[pyo3(signature = (path, task, split, data=None, allow_partial=false))]
fn score_file(
    py: Python<'_>,
    path: PathBuf,
    task: String,
    split: String,
    data: Option<PathBuf>,
    allow_partial: bool,
) -> PyResult<String> {
    py.detach(|| {
        let bytes = vln_data::io::read(&path)?;
        score_bytes(&bytes, &path, &task, &split, data, allow_partial)
    })
    .map_err(err)
}

#[pyfunction]
#[pyo3(signature = (trajectories_json, task, split, data=None, allow_partial=false))]
fn score_json(
    py: Python<'_>,
    trajectories_json: String,
    task: String,
    split: String,
    data: Option<PathBuf>,
    allow_partial: bool,
) -> PyResult<String> {
    py.detach(|| {
        score_bytes(
            trajectories_json.as_bytes(),
            Path::new("<trajectories>"),
            &task,
            &split,
            data,
            allow_partial,
        )
    })
    .map_err(err)
}

/// Paired bootstrap of `compare`'s statistics between two per-episode score lists (JSON).
#[pyfunction]
fn paired_bootstrap(
    base_json: &str,
    variant_json: &str,
    task_name: &str,
    resamples: usize,
    seed: u64,
) -> PyResult<String> {
    let t = task(task_name)?;
    let rows = |s: &str, what: &str| -> PyResult<Vec<EpisodeScore>> {
        serde_json::from_str(s).map_err(|e| err(anyhow::anyhow!("{what} episodes: {e}")))
    };
    let (b, v) = (rows(base_json, "base")?, rows(variant_json, "variant")?);
    let deltas = vln_metrics::bootstrap::paired_bootstrap(
        &b,
        &v,
        &vln_metrics::bootstrap::standard_stats(t),
        vln_metrics::bootstrap::Resampling { resamples, seed },
    )
    .map_err(|e| err(anyhow::anyhow!(e)))?;
    json(&deltas)
}

/// The full configuration of `variant` with `overrides` (a JSON object of field → value),
/// validated; unknown field names are refused with the valid ones.
fn config_from(variant: &str, overrides_json: &str) -> anyhow::Result<DartConfig> {
    let v = Variant::from_str(variant)?;
    let mut cfg = serde_json::to_value(DartConfig::for_variant(v))?;
    let overrides: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(overrides_json)?;
    let fields = cfg.as_object_mut().expect("DartConfig is a JSON object");
    for (k, val) in overrides {
        if !fields.contains_key(&k) {
            let valid: Vec<&str> = fields.keys().map(String::as_str).collect();
            anyhow::bail!("unknown DART parameter {k:?}; valid: {}", valid.join(", "));
        }
        fields.insert(k, val);
    }
    let cfg: DartConfig =
        serde_json::from_value(cfg).map_err(|e| anyhow::anyhow!("DART parameters: {e}"))?;
    cfg.validate()?;
    Ok(cfg)
}

/// `variant`'s configuration with `overrides`, as JSON.
#[pyfunction]
fn dart_config(variant: &str, overrides_json: &str) -> PyResult<String> {
    json(&config_from(variant, overrides_json).map_err(err)?)
}

fn parse_config(config_json: &str) -> PyResult<DartConfig> {
    let cfg: DartConfig = serde_json::from_str(config_json)
        .map_err(|e| err(anyhow::anyhow!("DART parameters: {e}")))?;
    cfg.validate().map_err(err)?;
    Ok(cfg)
}

/// Read-side decay weight of each slot (`dart::memory_weight`).
#[pyfunction]
fn memory_weights(
    ages: Vec<u32>,
    visit_counts: Vec<u32>,
    novelty: Vec<f32>,
    config_json: &str,
) -> PyResult<Vec<f32>> {
    if ages.len() != visit_counts.len() || ages.len() != novelty.len() {
        return Err(err(anyhow::anyhow!(
            "ages, visit_counts and novelty must have one entry per slot: {}, {}, {}",
            ages.len(),
            visit_counts.len(),
            novelty.len()
        )));
    }
    let cfg = parse_config(config_json)?;
    Ok(ages
        .iter()
        .zip(&visit_counts)
        .zip(&novelty)
        .map(|((&a, &c), &n)| dart::memory_weight(a, c, n, &cfg))
        .collect())
}

/// `dart::SlotMemory`: the per-episode slot memory, its write gate (update modes) and
/// metadata.
#[pyclass(name = "SlotMemory", module = "dart_vln._native")]
struct PySlotMemory(dart::SlotMemory);

#[pymethods]
impl PySlotMemory {
    #[new]
    fn new(dim: usize, config_json: &str) -> PyResult<Self> {
        Ok(Self(
            dart::SlotMemory::new(dim, &parse_config(config_json)?).map_err(err)?,
        ))
    }

    /// Records one observation: `features` little-endian f32 bytes of P × dim, `positions`
    /// P × 2 world xy, `valid` P flags. Returns the stats as JSON.
    fn observe(
        &mut self,
        features: &[u8],
        positions: Vec<[f32; 2]>,
        valid: Vec<bool>,
    ) -> PyResult<String> {
        if !features.len().is_multiple_of(4) {
            return Err(err(anyhow::anyhow!(
                "features: {} bytes is not a whole number of float32 values",
                features.len()
            )));
        }
        let feats: Vec<f32> = features
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let stats = self.0.observe(&feats, &positions, &valid).map_err(err)?;
        json(&stats)
    }

    fn reset(&mut self) {
        self.0.reset()
    }
    fn __len__(&self) -> usize {
        self.0.len()
    }
    #[getter]
    fn dim(&self) -> usize {
        self.0.dim()
    }
    #[getter]
    fn step(&self) -> u32 {
        self.0.step()
    }
    #[getter]
    fn features(&self) -> Vec<f32> {
        self.0.features().to_vec()
    }
    #[getter]
    fn positions(&self) -> Vec<[f32; 2]> {
        self.0.positions().to_vec()
    }
    #[getter]
    fn valid(&self) -> Vec<bool> {
        self.0.valid().to_vec()
    }
    #[getter]
    fn ages(&self) -> Vec<u32> {
        self.0.ages()
    }
    #[getter]
    fn visit_counts(&self) -> Vec<u32> {
        self.0.visit_counts().to_vec()
    }
    #[getter]
    fn novelty_ema(&self) -> Vec<f32> {
        self.0.novelty_ema().to_vec()
    }
    fn decay_weights(&self) -> Vec<f32> {
        self.0.decay_weights()
    }
    fn read_log_priors(&self) -> Option<Vec<f32>> {
        self.0.read_log_priors()
    }
}

/// `dart::FloydGraph` over viewpoint ids: the DUET/GridMM explored-graph shortest paths.
#[pyclass(name = "FloydGraph", module = "dart_vln._native")]
#[derive(Default)]
struct PyFloydGraph(dart::FloydGraph<String>);

#[pymethods]
impl PyFloydGraph {
    /// An empty graph.
    #[new]
    fn new() -> Self {
        Self::default()
    }
    /// Adds (or shortens) the directed edge `a → b` of length `distance` metres, as the agent
    /// observes it; call for both directions of a navigable pair.
    fn add_edge(&mut self, a: String, b: String, distance: f64) {
        self.0.add_edge(&a, &b, distance)
    }
    /// Relaxes every pair through `node` (the node just visited), as DUET/GridMM do after
    /// each observation; marks it visited.
    fn update(&mut self, node: String) {
        self.0.update(&node)
    }
    /// The nodes after `a` up to and including `b` on the best known path; `[]` when
    /// `a == b`, `None` when `b` is unknown or unreachable.
    fn path(&self, a: String, b: String) -> Option<Vec<String>> {
        self.0.path(&a, &b)
    }
    /// Length of the best known path `a → b` in metres, `None` when unknown.
    fn distance(&self, a: String, b: String) -> Option<f64> {
        self.0.distance(&a, &b)
    }
    /// Whether `node` was passed to `update`.
    fn visited(&self, node: String) -> bool {
        self.0.visited(&node)
    }
    /// Every node seen, in order of first appearance.
    #[getter]
    fn nodes(&self) -> Vec<String> {
        self.0.nodes().to_vec()
    }
}

/// Any Python object with `path(a, b)`: the nodes after `a` up to and including `b`, `[]`
/// when `a == b`, `None` when unreachable. The first error it raises is kept and re-raised.
struct PyPaths<'py> {
    obj: Bound<'py, PyAny>,
    error: RefCell<Option<PyErr>>,
}

impl ExploredGraph<String> for PyPaths<'_> {
    fn path(&self, from: &String, to: &String) -> Option<Vec<String>> {
        if self.error.borrow().is_some() {
            return None;
        }
        let r = self
            .obj
            .call_method1("path", (from, to))
            .and_then(|p| p.extract::<Option<Vec<String>>>());
        r.unwrap_or_else(|e| {
            *self.error.borrow_mut() = Some(e);
            None
        })
    }
}

/// `dart::AntiLoop::apply` on one decision: `probs` with index 0 = STOP, `candidates[j]` the
/// viewpoint of entry j (`None` for STOP/padding), the agent at `cur`, `prev` the node it came
/// through, `visits` decision-step visit counts. Returns the outcome as JSON.
#[pyfunction]
#[pyo3(signature = (probs, candidates, graph, cur, prev, visits, t, selectable, config_json))]
#[allow(clippy::too_many_arguments)]
fn anti_loop(
    probs: Vec<f32>,
    candidates: Vec<Option<String>>,
    graph: &Bound<'_, PyAny>,
    cur: String,
    prev: Option<String>,
    visits: Vec<(String, u32)>,
    t: usize,
    selectable: Option<Vec<bool>>,
    config_json: &str,
) -> PyResult<String> {
    let al = AntiLoop::from_config(&parse_config(config_json)?);
    let state = AntiLoopState::from_counts(prev, visits);
    let selectable = selectable.unwrap_or_else(|| probs.iter().map(|p| p.is_finite()).collect());
    let o = if let Ok(g) = graph.cast::<PyFloydGraph>() {
        let g = g.borrow();
        al.apply(&probs, &selectable, &candidates, &g.0, &cur, &state, t)
    } else {
        let g = PyPaths {
            obj: graph.clone(),
            error: RefCell::new(None),
        };
        let o = al.apply(&probs, &selectable, &candidates, &g, &cur, &state, t);
        if let Some(e) = g.error.into_inner() {
            return Err(e);
        }
        o
    }
    .map_err(err)?;
    json(&serde_json::json!({
        "probs": o.probs,
        "action": o.action,
        "original_action": o.original_action,
        "applied": o.applied,
        "triggered": o.triggered,
        "backtrack_hits": o.backtrack_hits,
        "revisit_hits": o.revisit_hits,
    }))
}

/// `dart-vln compare` with `flags` (the words after `compare`); returns summary.json, tables.md,
/// the results folder and each variant's per-episode scores as JSON.
#[pyfunction]
#[pyo3(signature = (flags, data=None, quiet=true))]
fn compare(
    py: Python<'_>,
    flags: Vec<String>,
    data: Option<PathBuf>,
    quiet: bool,
) -> PyResult<String> {
    let c = py
        .detach(|| dart_vln::compare(&flags, data, quiet))
        .map_err(err)?;
    let per_episode: serde_json::Map<String, serde_json::Value> = c
        .per_episode
        .iter()
        .map(|(v, rows)| Ok((v.clone(), serde_json::to_value(rows)?)))
        .collect::<Result<_, serde_json::Error>>()
        .map_err(err)?;
    json(&serde_json::json!({
        "summary": c.summary,
        "tables": c.tables,
        "out_dir": c.out_dir,
        "per_episode": per_episode,
    }))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("DartVlnError", m.py().get_type::<DartVlnError>())?;
    m.add(
        "VARIANTS",
        Variant::all_default()
            .iter()
            .map(|v| v.name())
            .collect::<Vec<_>>(),
    )?;
    m.add_function(wrap_pyfunction!(score_file, m)?)?;
    m.add_function(wrap_pyfunction!(score_json, m)?)?;
    m.add_function(wrap_pyfunction!(paired_bootstrap, m)?)?;
    m.add_function(wrap_pyfunction!(dart_config, m)?)?;
    m.add_function(wrap_pyfunction!(memory_weights, m)?)?;
    m.add_function(wrap_pyfunction!(anti_loop, m)?)?;
    m.add_function(wrap_pyfunction!(compare, m)?)?;
    m.add_class::<PySlotMemory>()?;
    m.add_class::<PyFloydGraph>()?;
    Ok(())
}
