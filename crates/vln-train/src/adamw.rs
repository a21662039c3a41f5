//! AdamW (decoupled weight decay, PyTorch defaults) whose moments can be saved and restored,
//! so `--resume` continues with the optimizer state of the last checkpoint.

use candle_core::{Result, Tensor, Var};
use std::collections::HashMap;
use std::path::Path;

pub struct AdamW {
    /// (name, parameter, first moment, second moment), sorted by name.
    vars: Vec<(String, Var, Tensor, Tensor)>,
    pub step_t: usize,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl AdamW {
    pub fn new(named: Vec<(String, Var)>, lr: f64, weight_decay: f64) -> Result<Self> {
        let mut opt = AdamW {
            vars: Vec::new(),
            step_t: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
        };
        opt.add(named)?;
        Ok(opt)
    }

    /// Adds parameters (zero moments) before the first step, keeping the name order.
    pub fn add(&mut self, named: Vec<(String, Var)>) -> Result<()> {
        for (n, v) in named {
            let z = v.as_tensor().zeros_like()?;
            self.vars.push((n, v, z.clone(), z));
        }
        self.vars.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(())
    }

    pub fn vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.vars.iter().map(|(n, v, _, _)| (n.as_str(), v))
    }

    pub fn len(&self) -> usize {
        self.vars.len()
    }

    pub fn is_empty(&self) -> bool {
        self.vars.is_empty()
    }

    /// One update with `grads[i]` for the i-th parameter (in [`Self::vars`] order; `None` = no
    /// gradient, parameter and moments untouched).
    pub fn step(&mut self, grads: &[Option<Tensor>]) -> Result<()> {
        self.step_t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let scale_m = 1.0 / (1.0 - b1.powi(self.step_t as i32));
        let scale_v = 1.0 / (1.0 - b2.powi(self.step_t as i32));
        for ((_, var, m, v), g) in self.vars.iter_mut().zip(grads) {
            let Some(g) = g else { continue };
            let nm = ((&*m * b1)? + (g * (1.0 - b1))?)?;
            let nv = ((&*v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let upd = ((&nm * scale_m)? / ((&nv * scale_v)?.sqrt()? + self.eps)?)?;
            let theta =
                ((var.as_tensor() * (1.0 - self.lr * self.weight_decay))? - (upd * self.lr)?)?;
            var.set(&theta)?;
            *m = nm;
            *v = nv;
        }
        Ok(())
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let mut map = HashMap::new();
        for (n, _, m, v) in &self.vars {
            map.insert(format!("m.{n}"), m.clone());
            map.insert(format!("v.{n}"), v.clone());
        }
        candle_core::safetensors::save(&map, path)
    }

    pub fn load(&mut self, path: &Path) -> Result<()> {
        let map = candle_core::safetensors::load(path, &candle_core::Device::Cpu)?;
        for (n, _, m, v) in self.vars.iter_mut() {
            match (map.get(&format!("m.{n}")), map.get(&format!("v.{n}"))) {
                (Some(a), Some(b)) if a.dims() == m.dims() && b.dims() == v.dims() => {
                    *m = a.clone();
                    *v = b.clone();
                }
                _ => candle_core::bail!("{}: no moments for {n}", path.display()),
            }
        }
        Ok(())
    }
}
