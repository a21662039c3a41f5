//! Training kernels: LayerNorm, bias add, GELU (erf) and last-dim softmax as single candle custom
//! ops with hand-written backward passes.
//!
//! Composed from candle primitives, a LayerNorm records ~8 tape nodes and its gain/bias
//! gradients (and every Linear bias gradient) reduce over *leading* dims, which candle's CPU
//! backend does element by element with a div/mod per element; in profiles of `dart-vln train`
//! that reduction alone took ~16 % of the time. One node per op with a direct row loop removes
//! both costs. Forward results equal the composed ops up to float rounding (tests below check
//! values and gradients against them). CPU and f32 only: anything else falls back to the
//! composed ops in [`crate::nn`].

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Device, Layout, Result, Shape, Tensor,
};

fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(d) => d.as_slice(),
        _ => candle_core::bail!("{what}: f32 expected"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what}: contiguous input expected"),
    }
}

fn cpu_vec(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// True when the fused training kernels apply (CPU f32 tensors).
pub fn applies(ts: &[&Tensor]) -> bool {
    !crate::fast::composed()
        && ts
            .iter()
            .all(|t| t.dtype() == DType::F32 && matches!(t.device(), Device::Cpu))
}

/// `x + b` with `b` `(N,)` broadcast over the rows of `x` `(.., N)`.
struct BiasAdd;

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "dart-bias-add"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, "bias_add x")?;
        let b = slice(s2, l2, "bias_add b")?;
        let n = b.len();
        if n == 0 || x.len() % n != 0 {
            candle_core::bail!("bias_add: {} values for bias {n}", x.len());
        }
        let mut y = x.to_vec();
        y.chunks_mut(n)
            .for_each(|r| r.iter_mut().zip(b).for_each(|(v, b)| *v += b));
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
    fn bwd(
        &self,
        _x: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let n = b.elem_count();
        let g = cpu_vec(grad)?;
        let mut db = vec![0f32; n];
        g.chunks(n)
            .for_each(|r| db.iter_mut().zip(r).for_each(|(d, g)| *d += g));
        Ok((
            Some(grad.clone()),
            Some(Tensor::from_vec(db, n, b.device())?),
        ))
    }
}

/// `x (.., N) + b (N,)` on one tape node.
pub fn bias_add(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&b.contiguous()?, BiasAdd)
}

/// LayerNorm over the last dim (two-pass variance, as PyTorch).
struct LayerNormOp {
    eps: f32,
}

fn ln_row(x: &[f32], eps: f32) -> (f32, f32) {
    let h = x.len() as f32;
    let mean = x.iter().sum::<f32>() / h;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / h;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "dart-layer-norm"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, "layer_norm x")?;
        let w = slice(s2, l2, "layer_norm weight")?;
        let b = slice(s3, l3, "layer_norm bias")?;
        let h = w.len();
        if h == 0 || b.len() != h || x.len() % h != 0 {
            candle_core::bail!(
                "layer_norm: x {:?}, weight {h}, bias {}",
                l1.shape(),
                b.len()
            );
        }
        let mut y = vec![0f32; x.len()];
        for (xr, yr) in x.chunks(h).zip(y.chunks_mut(h)) {
            let (mean, rstd) = ln_row(xr, self.eps);
            for k in 0..h {
                yr[k] = (xr[k] - mean) * rstd * w[k] + b[k];
            }
        }
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let h = w.elem_count();
        let xv = cpu_vec(x)?;
        let wv = cpu_vec(w)?;
        let g = cpu_vec(grad)?;
        let mut dx = vec![0f32; xv.len()];
        let mut dw = vec![0f32; h];
        let mut db = vec![0f32; h];
        let mut xhat = vec![0f32; h];
        for ((xr, gr), dxr) in xv.chunks(h).zip(g.chunks(h)).zip(dx.chunks_mut(h)) {
            let (mean, rstd) = ln_row(xr, self.eps);
            let (mut s1, mut s2) = (0f32, 0f32);
            for k in 0..h {
                xhat[k] = (xr[k] - mean) * rstd;
                dw[k] += gr[k] * xhat[k];
                db[k] += gr[k];
                let gh = gr[k] * wv[k];
                s1 += gh;
                s2 += gh * xhat[k];
            }
            let (m1, m2) = (s1 / h as f32, s2 / h as f32);
            for k in 0..h {
                dxr[k] = rstd * (gr[k] * wv[k] - m1 - xhat[k] * m2);
            }
        }
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dw, w.shape(), dev)?),
            Some(Tensor::from_vec(db, b.shape(), dev)?),
        ))
    }
}

/// LayerNorm of `x (.., H)` with gain `w (H,)` and bias `b (H,)` on one tape node.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &w.contiguous()?,
        &b.contiguous()?,
        LayerNormOp { eps: eps as f32 },
    )
}

/// Exact GELU `0.5·x·(1 + erf(x/√2))`.
struct GeluErf;

const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;

impl CustomOp1 for GeluErf {
    fn name(&self) -> &'static str {
        "dart-gelu-erf"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, "gelu x")?;
        let y = x
            .iter()
            .map(|&v| 0.5 * v * (1.0 + candle_core::cpu::erf::erf_f32(v * FRAC_1_SQRT_2)))
            .collect();
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }
    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let xv = cpu_vec(x)?;
        let g = cpu_vec(grad)?;
        let c = 1.0 / (2.0 * std::f32::consts::PI).sqrt();
        let dx: Vec<f32> = xv
            .iter()
            .zip(&g)
            .map(|(&v, &g)| {
                g * (0.5 * (1.0 + candle_core::cpu::erf::erf_f32(v * FRAC_1_SQRT_2))
                    + v * c * (-0.5 * v * v).exp())
            })
            .collect();
        Ok(Some(Tensor::from_vec(dx, x.shape(), x.device())?))
    }
}

pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(GeluErf)
}

/// Softmax over the last dim; rows that are all −∞ give zeros (as the composed ops give NaN,
/// which no caller relies on).
struct SoftmaxLast;

impl CustomOp1 for SoftmaxLast {
    fn name(&self) -> &'static str {
        "dart-softmax-last"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, "softmax x")?;
        let n = *l.dims().last().unwrap_or(&1);
        let mut y = vec![0f32; x.len()];
        if n > 0 {
            for (xr, yr) in x.chunks(n).zip(y.chunks_mut(n)) {
                let m = xr.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                if m == f32::NEG_INFINITY {
                    continue;
                }
                let mut z = 0f32;
                for (o, &v) in yr.iter_mut().zip(xr) {
                    *o = (v - m).exp();
                    z += *o;
                }
                yr.iter_mut().for_each(|o| *o /= z);
            }
        }
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }
    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let n = *res.dims().last().unwrap_or(&1);
        let y = cpu_vec(res)?;
        let g = cpu_vec(grad)?;
        let mut dx = vec![0f32; y.len()];
        if n > 0 {
            for ((yr, gr), dr) in y.chunks(n).zip(g.chunks(n)).zip(dx.chunks_mut(n)) {
                let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
                for k in 0..n {
                    dr[k] = yr[k] * (gr[k] - dot);
                }
            }
        }
        Ok(Some(Tensor::from_vec(dx, res.shape(), res.device())?))
    }
}

pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(SoftmaxLast)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Var, D};

    fn data(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| {
                (((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) % 1000) as f32
                    / 250.0
                    - 2.0
            })
            .collect()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// Value and gradients of each fused op against the composed candle ops, under a loss that
    /// weights every output differently (so that a wrong reduction axis shows).
    #[test]
    fn fused_ops_match_composed_ops_and_their_gradients() -> Result<()> {
        let dev = Device::Cpu;
        let (r, h) = (6, 5);
        let x = Var::from_vec(data(2 * r * h, 1), (2, r, h), &dev)?;
        let w = Var::from_vec(data(h, 7), h, &dev)?;
        let b = Var::from_vec(data(h, 9), h, &dev)?;
        let mix = Tensor::from_vec(data(2 * r * h, 3), (2, r, h), &dev)?;
        let check = |fused: Tensor, composed: Tensor, vars: &[&Var], what: &str| -> Result<()> {
            assert!(max_diff(&fused, &composed) < 1e-5, "{what}: values differ");
            let gf = (&fused * &mix)?.sum_all()?.backward()?;
            let gc = (&composed * &mix)?.sum_all()?.backward()?;
            for (i, v) in vars.iter().enumerate() {
                let d = max_diff(
                    gf.get(v.as_tensor()).expect("fused grad"),
                    gc.get(v.as_tensor()).expect("composed grad"),
                );
                assert!(d < 1e-4, "{what}: gradient of input {i} differs by {d}");
            }
            Ok(())
        };
        check(
            bias_add(x.as_tensor(), b.as_tensor())?,
            x.as_tensor().broadcast_add(b.as_tensor())?,
            &[&x, &b],
            "bias_add",
        )?;
        let xt = x.as_tensor();
        let mean = xt.mean_keepdim(D::Minus1)?;
        let xc = xt.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let ln = xc
            .broadcast_div(&(var + 1e-5)?.sqrt()?)?
            .broadcast_mul(w.as_tensor())?
            .broadcast_add(b.as_tensor())?;
        check(
            layer_norm(xt, w.as_tensor(), b.as_tensor(), 1e-5)?,
            ln,
            &[&x, &w, &b],
            "layer_norm",
        )?;
        check(gelu_erf(xt)?, xt.gelu_erf()?, &[&x], "gelu")?;
        check(
            softmax_last(xt)?,
            candle_nn::ops::softmax(xt, D::Minus1)?,
            &[&x],
            "softmax",
        )?;
        // Non-contiguous input (a transposed view) is made contiguous first.
        let xtt = xt.transpose(1, 2)?;
        assert!(
            max_diff(
                &softmax_last(&xtt)?,
                &candle_nn::ops::softmax(&xtt, D::Minus1)?
            ) < 1e-6
        );
        Ok(())
    }

    #[test]
    fn softmax_masked_entries_get_zero() -> Result<()> {
        let x = Tensor::new(&[[0f32, f32::NEG_INFINITY, 1.0]], &Device::Cpu)?;
        let y: Vec<Vec<f32>> = softmax_last(&x)?.to_vec2()?;
        assert_eq!(y[0][1], 0.0);
        assert!((y[0][0] + y[0][2] - 1.0).abs() < 1e-6);
        Ok(())
    }
}
