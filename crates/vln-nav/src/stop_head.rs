//! The STOP critic: a small MLP beside the frozen navigator that reads its states at a decision
//! and estimates whether stopping *here* would succeed (R2R: within 3 m of the goal; REVERIE: at
//! a goal viewpoint).
//!
//! Why: the navigator's own STOP score is one softmax entry trained against the expert's moves,
//! and many episodes walk through the goal without ever giving it much mass (on R2R val seen the
//! episodes that never STOP reach a best STOP probability of 0.17, median). The critic is
//! trained on the navigator's own argmax rollouts (`dart-vln train-stop-head`), i.e. on exactly
//! the states where it fails to stop, with a dense label at every decision.
//!
//! Input ([`stop_features`]): the [STOP] token of the graph map and the current viewpoint's
//! [CLS] token after the fusion encoder, the navigator's STOP probability (now and its best so
//! far), progress cues and how well the views here match the instruction ([`StopContext`]); or
//! a part of that ([`StopInputs`]): the scalars alone do not depend on the houses the
//! navigator has seen. Standardised, then `Linear → ReLU → Linear → sigmoid`. One file owns the weights
//! ([`STOP_HEAD_FILE`], read and written only here); the math is small enough that plain loops
//! are faster than tensor calls at batch 1.

use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The critic's weights inside a navigator package.
pub const STOP_HEAD_FILE: &str = "stop-head.safetensors";

/// Scalar inputs after the two token states ([`StopContext::scalars`]).
pub const SCALAR_FEATURES: usize = 7;

/// Instruction-match inputs after the scalars ([`StopContext::here_match`]).
pub const MATCH_FEATURES: usize = crate::text_match::HERE_COLS;

/// Which parts of a [`stop_features`] input (token states, scalars, match columns) a critic
/// reads. A critic's input count says which ([`StopInputs::of`]), so a package needs no
/// further field and critics fitted before the match columns existed read as they did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopInputs {
    /// Token states and scalars.
    All,
    /// The scalars alone.
    Scalars,
    /// Token states, scalars and the match columns.
    AllMatch,
    /// The scalars and the match columns.
    ScalarsMatch,
}

impl StopInputs {
    /// Every kind, in the order of [`StopInputs::NAMES`].
    pub const ALL: [Self; 4] = [Self::All, Self::Scalars, Self::AllMatch, Self::ScalarsMatch];

    /// The `--inputs` names, in the order of [`StopInputs::ALL`].
    pub const NAMES: [&'static str; 4] = ["all", "scalars", "all-match", "scalars-match"];

    pub fn parse(name: &str) -> Option<Self> {
        Self::NAMES
            .iter()
            .position(|n| *n == name)
            .map(|k| Self::ALL[k])
    }

    /// Where this kind's part lies in a `features`-long [`stop_features`] input.
    fn range(self, features: usize) -> std::ops::Range<usize> {
        let tokens = features.saturating_sub(SCALAR_FEATURES + MATCH_FEATURES);
        let scalars_end = tokens + SCALAR_FEATURES;
        match self {
            Self::All => 0..scalars_end,
            Self::Scalars => tokens..scalars_end,
            Self::AllMatch => 0..features,
            Self::ScalarsMatch => tokens..features,
        }
    }

    /// The part of `x`, a [`stop_features`] input, this kind reads.
    pub fn select(self, x: &[f32]) -> &[f32] {
        &x[self.range(x.len())]
    }

    /// The kind whose part of a `features`-long input has `inputs` entries; `None` if none
    /// has, or two have (token states as wide as the match columns, which no model has).
    pub fn of(inputs: usize, features: usize) -> Option<Self> {
        if features < SCALAR_FEATURES + MATCH_FEATURES {
            return None;
        }
        let mut kinds = Self::ALL
            .into_iter()
            .filter(|k| k.range(features).len() == inputs);
        match (kinds.next(), kinds.next()) {
            (Some(k), None) => Some(k),
            _ => None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum StopHeadError {
    #[error("{path}: {msg}")]
    Format { path: PathBuf, msg: String },
    #[error("{path}: {source}")]
    Tensor {
        path: PathBuf,
        source: candle_core::Error,
    },
}

/// Where the episode stands at a decision: what the critic reads besides the token states.
/// Progress cues (walk so far against the instruction's length) are ones the navigator sees
/// only implicitly.
#[derive(Debug, Clone, Copy)]
pub struct StopContext {
    /// The navigator's STOP probability now.
    pub stop_prob: f32,
    /// Its best STOP probability at the earlier decisions (0 at the first).
    pub best_stop_prob_before: f32,
    /// 0-based decision index and the decision limit.
    pub t: usize,
    pub max_len: usize,
    /// Metres walked so far along the trajectory.
    pub walked: f64,
    /// Straight-line metres from the start.
    pub from_start: f64,
    /// Graph nodes visited so far.
    pub visited: usize,
    /// Words of the instruction.
    pub instr_words: usize,
    /// The instruction-match columns summarised over the views here
    /// ([`crate::text_match::here_columns`]; zeros for a model without them).
    pub here_match: [f32; MATCH_FEATURES],
}

impl StopContext {
    /// The scalar inputs, each brought near unit scale (R2R paths are about 10 m, instructions
    /// about 30 words).
    pub fn scalars(&self) -> [f32; SCALAR_FEATURES] {
        let len = self.max_len.max(1) as f32;
        [
            self.stop_prob,
            self.best_stop_prob_before,
            self.t as f32 / len,
            (self.walked / 10.0) as f32,
            (self.from_start / 10.0) as f32,
            self.visited as f32 / len,
            self.instr_words as f32 / 30.0,
        ]
    }
}

/// What a critic can read at one decision: the two token states, then
/// [`StopContext::scalars`], then [`StopContext::here_match`].
pub fn stop_features(stop_token: &[f32], cur_token: &[f32], ctx: &StopContext) -> Vec<f32> {
    let mut x =
        Vec::with_capacity(stop_token.len() + cur_token.len() + SCALAR_FEATURES + MATCH_FEATURES);
    x.extend_from_slice(stop_token);
    x.extend_from_slice(cur_token);
    x.extend_from_slice(&ctx.scalars());
    x.extend_from_slice(&ctx.here_match);
    x
}

/// `sigmoid(w2 · relu(W1 · (x − mean) / std + b1) + b2)`.
#[derive(Debug, Clone, PartialEq)]
pub struct StopHead {
    /// Input standardisation (train-set mean and standard deviation per feature).
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    /// `(hidden, inputs)`, row-major, as a `Linear` weight.
    pub w1: Vec<f32>,
    pub b1: Vec<f32>,
    pub w2: Vec<f32>,
    pub b2: f32,
}

impl StopHead {
    pub fn inputs(&self) -> usize {
        self.mean.len()
    }

    pub fn hidden(&self) -> usize {
        self.b1.len()
    }

    /// Whether it reads the token states too, or only the scalars (and match columns).
    pub fn reads_tokens(&self) -> bool {
        ![SCALAR_FEATURES, SCALAR_FEATURES + MATCH_FEATURES].contains(&self.inputs())
    }

    /// The standardised input (what the first layer sees); also the training side's input.
    pub fn standardise(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(self.mean.iter().zip(&self.std))
            .map(|(v, (m, s))| (v - m) / s)
            .collect()
    }

    /// What this critic reads of a [`stop_features`] input ([`StopInputs::of`]); `None` when
    /// no part of it has this critic's input count (a critic of another model).
    pub fn input_of<'x>(&self, features: &'x [f32]) -> Option<&'x [f32]> {
        StopInputs::of(self.inputs(), features.len()).map(|k| k.select(features))
    }

    /// The probability that stopping here succeeds. `x` must have [`Self::inputs`] entries.
    pub fn prob(&self, x: &[f32]) -> f32 {
        let z = self.standardise(x);
        let d = self.inputs();
        let mut logit = self.b2;
        for (j, (row, b)) in self.w1.chunks_exact(d).zip(&self.b1).enumerate() {
            let a: f32 = row.iter().zip(&z).map(|(w, v)| w * v).sum::<f32>() + b;
            logit += self.w2[j] * a.max(0.0);
        }
        1.0 / (1.0 + (-logit).exp())
    }

    /// Reads `path`, checking every tensor's shape.
    pub fn load(path: &Path) -> Result<Self, StopHeadError> {
        let terr = |source| StopHeadError::Tensor {
            path: path.to_path_buf(),
            source,
        };
        let ferr = |msg: String| StopHeadError::Format {
            path: path.to_path_buf(),
            msg,
        };
        let ts = candle_core::safetensors::load(path, &Device::Cpu).map_err(terr)?;
        let get = |name: &str| -> Result<Vec<f32>, StopHeadError> {
            let t = ts
                .get(name)
                .ok_or_else(|| ferr(format!("no tensor {name:?}")))?;
            t.to_dtype(DType::F32)
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(terr)
        };
        let head = StopHead {
            mean: get("norm.mean")?,
            std: get("norm.std")?,
            w1: get("fc1.weight")?,
            b1: get("fc1.bias")?,
            w2: get("fc2.weight")?,
            b2: {
                let b = get("fc2.bias")?;
                if b.len() != 1 {
                    return Err(ferr(format!("fc2.bias has {} values, expected 1", b.len())));
                }
                b[0]
            },
        };
        let (d, h) = (head.inputs(), head.hidden());
        if d == 0 || h == 0 {
            return Err(ferr("empty layers".into()));
        }
        for (name, len, want) in [
            ("norm.std", head.std.len(), d),
            ("fc1.weight", head.w1.len(), h * d),
            ("fc2.weight", head.w2.len(), h),
        ] {
            if len != want {
                return Err(ferr(format!(
                    "{name} has {len} values, expected {want} ({d} inputs, {h} hidden)"
                )));
            }
        }
        if head.std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(ferr("norm.std must be positive".into()));
        }
        Ok(head)
    }

    /// Writes the weights to `path` (the format [`Self::load`] reads).
    pub fn save(&self, path: &Path) -> Result<(), StopHeadError> {
        let terr = |source| StopHeadError::Tensor {
            path: path.to_path_buf(),
            source,
        };
        let (d, h) = (self.inputs(), self.hidden());
        let dev = Device::Cpu;
        let mut ts = HashMap::new();
        let mut put = |name: &str, v: &[f32], shape: &[usize]| -> Result<(), StopHeadError> {
            let t = Tensor::from_slice(v, shape, &dev).map_err(terr)?;
            ts.insert(name.to_string(), t);
            Ok(())
        };
        put("norm.mean", &self.mean, &[d])?;
        put("norm.std", &self.std, &[d])?;
        put("fc1.weight", &self.w1, &[h, d])?;
        put("fc1.bias", &self.b1, &[h])?;
        put("fc2.weight", &self.w2, &[1, h])?;
        put("fc2.bias", &[self.b2], &[1])?;
        candle_core::safetensors::save(&ts, path).map_err(terr)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn head() -> StopHead {
        StopHead {
            mean: vec![1.0, -1.0, 0.0],
            std: vec![2.0, 1.0, 0.5],
            w1: vec![1.0, 0.0, 0.0, 0.0, -1.0, 2.0],
            b1: vec![0.5, -0.25],
            w2: vec![1.5, -2.0],
            b2: 0.1,
        }
    }

    #[test]
    fn each_kind_reads_its_part_and_the_input_count_names_the_kind() {
        // Two 4-wide token states, 7 scalars, the match columns.
        let n = 8 + SCALAR_FEATURES + MATCH_FEATURES;
        let x: Vec<f32> = (0..n).map(|k| k as f32).collect();
        let scalars: Vec<f32> = (8..8 + SCALAR_FEATURES).map(|k| k as f32).collect();
        assert_eq!(StopInputs::Scalars.select(&x), &scalars[..]);
        assert_eq!(StopInputs::All.select(&x), &x[..8 + SCALAR_FEATURES]);
        assert_eq!(StopInputs::AllMatch.select(&x), &x[..]);
        assert_eq!(StopInputs::ScalarsMatch.select(&x), &x[8..]);
        // Token states as wide as the match columns: two kinds read as many, so neither.
        let m = MATCH_FEATURES;
        assert_eq!(
            StopInputs::of(m + SCALAR_FEATURES, 2 * m + SCALAR_FEATURES),
            None
        );
        for (k, name) in StopInputs::NAMES.iter().enumerate() {
            let kind = StopInputs::parse(name).unwrap();
            assert_eq!(StopInputs::of(kind.select(&x).len(), n), Some(kind), "{k}");
        }
        assert_eq!(StopInputs::parse("tokens"), None);
        assert_eq!(StopInputs::of(5, n), None);
        let mut h = head();
        assert_eq!(h.input_of(&x), None, "3 inputs: no part of these features");
        h.mean = vec![0.0; SCALAR_FEATURES];
        assert_eq!(h.input_of(&x), Some(&scalars[..]));
    }

    #[test]
    fn prob_is_the_mlp_written_out() {
        let h = head();
        let x = [3.0, 0.0, 0.25];
        // z = (1, 1, 0.5); a1 = relu(1 + 0.5) = 1.5; a2 = relu(-1 + 1 - 0.25) = 0.
        let logit: f32 = 0.1 + 1.5 * 1.5;
        let want = 1.0 / (1.0 + (-logit).exp());
        assert!((h.prob(&x) - want).abs() < 1e-6, "{} vs {want}", h.prob(&x));
    }

    #[test]
    fn saves_what_it_loads_and_names_the_file_of_bad_weights() {
        let dir = std::env::temp_dir().join(format!("vln-nav-stop-head-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(STOP_HEAD_FILE);
        head().save(&path).unwrap();
        assert_eq!(StopHead::load(&path).unwrap(), head());

        // fc2.weight with one value too many.
        let mut ts = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
        let w2 = Tensor::from_slice(&[1.5f32, -2.0, 1.0], (1, 3), &Device::Cpu).unwrap();
        ts.insert("fc2.weight".into(), w2);
        candle_core::safetensors::save(&ts, &path).unwrap();
        let e = StopHead::load(&path).unwrap_err().to_string();
        assert!(
            e.contains(STOP_HEAD_FILE) && e.contains("fc2.weight"),
            "{e}"
        );

        std::fs::write(&path, b"not safetensors").unwrap();
        let e = StopHead::load(&path).unwrap_err().to_string();
        assert!(e.contains(STOP_HEAD_FILE), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
