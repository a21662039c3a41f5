//! Fused CPU kernels for inference (no autograd tape): linear layers that write bias, residual
//! and GELU in the GEMM's output pass, a two-pass LayerNorm over rows, and multi-head attention
//! that reads the heads straight out of the projected `(B, L, H)` tensors (strided views of a
//! fused projection included) and writes the merged heads, with no split/merge copies.
//!
//! Every entry point returns `Ok(None)` when it does not apply (a tensor on the tape, not f32,
//! not on the CPU, or a layout it does not handle); callers then fall back to the composed
//! candle ops, which stay differentiable. Arithmetic is the same as the composed ops up to
//! summation order (f32 throughout).

use candle_core::{CpuStorage, DType, Device, Layout, Result, Storage, Tensor};
use rayon::prelude::*;

/// Activation applied in the output pass of [`linear`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    None,
    /// Exact GELU, `0.5·x·(1 + erf(x/√2))` (candle's `gelu_erf`).
    GeluErf,
}

/// Threads the kernels use: candle's (which follows `RAYON_NUM_THREADS`).
fn threads() -> usize {
    candle_core::utils::get_num_threads()
}

thread_local! {
    /// Set while [`with_composed`] runs: every entry point then declines.
    static COMPOSED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether [`with_composed`] is running on this thread (the custom autograd ops decline too).
pub(crate) fn composed() -> bool {
    COMPOSED.with(|c| c.get())
}

/// Runs `f` with the fast paths (and the custom autograd ops) off on this thread, so only
/// candle's own ops run; restored afterwards, also on panic.
pub fn with_composed<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            COMPOSED.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(COMPOSED.with(|c| c.replace(true)));
    f()
}

/// True when `t` can take the fast path: f32 on the CPU, not on the autograd tape, and not
/// inside [`with_composed`].
fn eligible(t: &Tensor) -> bool {
    !t.track_op() && t.dtype() == DType::F32 && matches!(t.device(), Device::Cpu) && !composed()
}

/// Runs `f` on the f32 storage of `t` (whole buffer) and its layout.
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32], &Layout) -> Result<R>) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(CpuStorage::F32(data)) => f(data, layout),
        _ => candle_core::bail!("fast path: expected f32 CPU storage"),
    }
}

/// The contiguous f32 data of `t` (a view into its storage).
fn with_contig<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    with_f32(t, |data, layout| match layout.contiguous_offsets() {
        Some((a, b)) => f(&data[a..b]),
        None => candle_core::bail!("fast path: expected a contiguous tensor"),
    })
}

fn from_vec(v: Vec<f32>, dims: &[usize]) -> Result<Tensor> {
    Tensor::from_vec(v, dims, &Device::Cpu)
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// Through a method, so that closures capture the whole (Send) wrapper.
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// `e^x` in f32 (Cephes `expf`: range reduction by ln 2, degree-6 polynomial; ≈1 ulp), written
/// branch-free so that loops over it vectorise. Below −87.3 it returns 0.
#[inline(always)]
fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5·2^23: adding it rounds to the nearest integer
    let xc = x.clamp(-87.3, 88.7);
    let n = (xc * LOG2E + ROUND) - ROUND;
    let r = xc - n * C1 - n * C2;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    let scale = f32::from_bits(((n as i32 + 127) << 23) as u32);
    if x < -87.3 {
        0.0
    } else {
        y * scale
    }
}

/// `erf(x)` by Abramowitz & Stegun 7.1.26 (|error| ≤ 1.5e-7), the formula of PyTorch's
/// vectorised CPU `erf`; branch-free.
#[inline(always)]
fn erf_f32(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly = ((((1.061_405_4 * t - 1.453_152) * t + 1.421_413_7) * t - 0.284_496_74) * t
        + 0.254_829_6)
        * t;
    let y = 1.0 - poly * exp_f32(-a * a);
    y.copysign(x)
}

#[inline(always)]
fn gelu_erf(v: f32) -> f32 {
    (erf_f32(v * std::f32::consts::FRAC_1_SQRT_2) + 1.) * 0.5 * v
}

macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($xs:ident: &mut [f32] $(, $a:ident: $t:ty)*) $body:block) => {
        $(#[$m])*
        $vis fn $name($xs: &mut [f32] $(, $a: $t)*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn v4($xs: &mut [f32] $(, $a: $t)*) $body
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v3($xs: &mut [f32] $(, $a: $t)*) $body
                if std::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the features the function is compiled for.
                    return unsafe { v4($xs $(, $a)*) };
                }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: as above.
                    return unsafe { v3($xs $(, $a)*) };
                }
            }
            $body
        }
    };
}

multiversion! {
    /// In-place exact-form GELU, `0.5·x·(1 + erf(x/√2))`, erf by Abramowitz & Stegun 7.1.26.
    pub fn gelu_erf_inplace(xs: &mut [f32]) {
        for x in xs.iter_mut() {
            *x = gelu_erf(*x);
        }
    }
}

/// Rows normalised together by [`layer_norm_rows`]: independent running sums, so the adds of
/// different rows overlap instead of waiting on one another.
const LN_ROWS: usize = 8;

multiversion! {
    /// LayerNorm of the `h`-wide rows of `src` into `dst` (`h = w.len()`). Each row's mean and
    /// variance are sequential sums in index order, exactly as `iter().sum()` adds them (from
    /// −0.0), so the result is bit-identical to a row-by-row loop; [`LN_ROWS`] rows at a time
    /// only interleave the sums of different rows.
    fn layer_norm_rows(dst: &mut [f32], src: &[f32], w: &[f32], b: &[f32], eps: f64) {
        let h = w.len();
        let finish = |d: &mut [f32], s: &[f32], mean: f32, var: f32| {
            let inv = 1.0 / ((var as f64 + eps).sqrt() as f32);
            for (((d, s), w), b) in d.iter_mut().zip(s).zip(w).zip(b) {
                *d = (s - mean) * inv * w + b;
            }
        };
        let mut blocks_d = dst.chunks_exact_mut(LN_ROWS * h);
        let mut blocks_s = src.chunks_exact(LN_ROWS * h);
        for (d, s) in (&mut blocks_d).zip(&mut blocks_s) {
            let mut sum = [-0.0f32; LN_ROWS];
            for j in 0..h {
                for (r, acc) in sum.iter_mut().enumerate() {
                    *acc += s[r * h + j];
                }
            }
            let mean = sum.map(|v| v / h as f32);
            let mut sq = [-0.0f32; LN_ROWS];
            for j in 0..h {
                for (r, acc) in sq.iter_mut().enumerate() {
                    let c = s[r * h + j] - mean[r];
                    *acc += c * c;
                }
            }
            for (r, (d, s)) in d.chunks_exact_mut(h).zip(s.chunks_exact(h)).enumerate() {
                finish(d, s, mean[r], sq[r] / h as f32);
            }
        }
        let rest = blocks_d.into_remainder().chunks_exact_mut(h).zip(blocks_s.remainder().chunks_exact(h));
        for (d, s) in rest {
            let mean = s.iter().sum::<f32>() / h as f32;
            let var = s.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / h as f32;
            finish(d, s, mean, var);
        }
    }
}

multiversion! {
    /// In-place softmax of one row: `e^(x − max) / Σ`.
    pub fn softmax_row(xs: &mut [f32]) {
        let mut m = [f32::NEG_INFINITY; 16];
        let mut chunks = xs.chunks_exact(16);
        for c in &mut chunks {
            for (m, x) in m.iter_mut().zip(c) {
                *m = m.max(*x);
            }
        }
        let max = chunks.remainder().iter().chain(m.iter()).copied().fold(f32::NEG_INFINITY, f32::max);
        let mut s = [0f32; 16];
        let mut chunks = xs.chunks_exact_mut(16);
        for c in &mut chunks {
            for (s, x) in s.iter_mut().zip(c.iter_mut()) {
                *x = exp_f32(*x - max);
                *s += *x;
            }
        }
        let mut sum: f32 = 0.0;
        for x in chunks.into_remainder() {
            *x = exp_f32(*x - max);
            sum += *x;
        }
        let sum = sum + s.iter().sum::<f32>();
        let inv = 1.0 / sum;
        for x in xs.iter_mut() {
            *x *= inv;
        }
    }
}

/// Column blocks below this many multiply-adds per thread are not worth a thread of their own.
const MIN_MACS_PER_THREAD: usize = 1 << 21;

/// `dst (m×n) (+)= lhs (m×k) · rhs (k×n)`, all row-major. With several threads the columns are
/// split into one block per thread, each a single-threaded GEMM over its slice of `rhs` (gemm's
/// own threading scales poorly on these skinny shapes, e.g. 70 × 768 × 3072). Every output
/// element is computed by the same kernel either way.
///
/// # Safety
/// The pointers must address live, non-overlapping buffers of the stated sizes.
unsafe fn par_gemm_rowmajor(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    read_dst: bool,
    lhs: *const f32,
    rhs: *const f32,
) {
    let t = threads().min((m * n * k / MIN_MACS_PER_THREAD).max(1));
    // Blocks of whole 16-float vectors.
    let block = n.div_ceil(t).div_ceil(16) * 16;
    let blocks = n.div_ceil(block.max(1));
    if blocks <= 1 {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            n as isize,
            read_dst,
            lhs,
            1,
            k as isize,
            rhs,
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
        return;
    }
    let (dst, lhs, rhs) = (
        SendPtr(dst),
        SendPtr(lhs as *mut f32),
        SendPtr(rhs as *mut f32),
    );
    (0..blocks).into_par_iter().for_each(|j| {
        let j0 = j * block;
        let w = block.min(n - j0);
        gemm::gemm(
            m,
            w,
            k,
            dst.get().add(j0),
            1,
            n as isize,
            read_dst,
            lhs.get(),
            1,
            k as isize,
            rhs.get().add(j0),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    });
}

/// `act(x · wt + bias + residual)` over the last dim of `x`, where `wt` is the `(K, N)`
/// row-major (pre-transposed) weight. `residual` has the output's shape.
pub fn linear(
    x: &Tensor,
    wt: &Tensor,
    bias: Option<&Tensor>,
    residual: Option<&Tensor>,
    act: Act,
) -> Result<Option<Tensor>> {
    if !eligible(x) || !eligible(wt) || !bias.is_none_or(eligible) || !residual.is_none_or(eligible)
    {
        return Ok(None);
    }
    if !x.is_contiguous()
        || !wt.is_contiguous()
        || bias.is_some_and(|b| !b.is_contiguous())
        || residual.is_some_and(|r| !r.is_contiguous())
    {
        return Ok(None);
    }
    let (k, n) = wt.dims2()?;
    let dims = x.dims();
    let k_x = *dims.last().unwrap_or(&0);
    if k_x != k || dims.is_empty() || n == 0 {
        return Ok(None);
    }
    let m: usize = dims[..dims.len() - 1].iter().product();
    let mut out_dims = dims.to_vec();
    *out_dims.last_mut().expect("rank >= 1") = n;
    if residual.is_some_and(|r| r.dims() != out_dims.as_slice())
        || bias.is_some_and(|b| b.dims() != [n])
    {
        return Ok(None);
    }
    // Output pre-filled with bias (+ residual); the GEMM accumulates on top of it.
    let sp = crate::prof::span("fast.linear.fill");
    let mut dst: Vec<f32> = Vec::with_capacity(m * n);
    let read_dst = bias.is_some() || residual.is_some();
    match (bias, residual) {
        (Some(b), Some(r)) => with_contig(b, |b| {
            with_contig(r, |r| {
                for row in r.chunks_exact(n) {
                    dst.extend(row.iter().zip(b).map(|(x, y)| x + y));
                }
                Ok(())
            })
        })?,
        (Some(b), None) => with_contig(b, |b| {
            for _ in 0..m {
                dst.extend_from_slice(b);
            }
            Ok(())
        })?,
        (None, Some(r)) => with_contig(r, |r| {
            dst.extend_from_slice(r);
            Ok(())
        })?,
        (None, None) => dst.resize(m * n, 0.0),
    }
    drop(sp);
    let sp = crate::prof::span(if m > 128 {
        "fast.linear.gemm(m>128)"
    } else {
        "fast.linear.gemm(m<=128)"
    });
    crate::flops::gemm(m, n, k);
    if m > 0 && n > 0 {
        with_contig(x, |xs| {
            with_contig(wt, |ws| {
                // SAFETY: dst is m×n row-major, xs m×k row-major, ws k×n row-major; all live.
                unsafe {
                    par_gemm_rowmajor(
                        m,
                        n,
                        k,
                        dst.as_mut_ptr(),
                        read_dst,
                        xs.as_ptr(),
                        ws.as_ptr(),
                    )
                };
                Ok(())
            })
        })?;
    }
    drop(sp);
    if act == Act::GeluErf {
        let _sp = crate::prof::span("fast.linear.act");
        let chunk = (dst.len() / (4 * threads().max(1))).max(4096);
        dst.par_chunks_mut(chunk).for_each(gelu_erf_inplace);
    }
    Ok(Some(from_vec(dst, &out_dims)?))
}

/// LayerNorm over the last dim, two-pass (centred) variance as PyTorch computes it.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Option<Tensor>> {
    if !eligible(x)
        || !eligible(w)
        || !eligible(b)
        || !x.is_contiguous()
        || !w.is_contiguous()
        || !b.is_contiguous()
    {
        return Ok(None);
    }
    let h = *x.dims().last().unwrap_or(&0);
    if h == 0 || w.dims() != [h] || b.dims() != [h] {
        return Ok(None);
    }
    let _sp = crate::prof::span("fast.layer_norm");
    let mut dst = vec![0f32; x.elem_count()];
    with_contig(x, |xs| {
        with_contig(w, |ws| {
            with_contig(b, |bs| {
                let rows_per_job = (16384 / h).max(1);
                dst.par_chunks_mut(rows_per_job * h)
                    .zip(xs.par_chunks(rows_per_job * h))
                    .for_each(|(d, s)| layer_norm_rows(d, s, ws, bs, eps));
                Ok(())
            })
        })
    })?;
    Ok(Some(from_vec(dst, x.dims())?))
}

/// A rank-3 f32 view `(B, L, H)` with unit stride on the last dim.
fn view3(t: &Tensor) -> Option<([usize; 3], [usize; 2], usize)> {
    let l = t.layout();
    let d = l.dims();
    let s = l.stride();
    if d.len() != 3 || (s[2] != 1 && d[2] > 1) {
        return None;
    }
    Some(([d[0], d[1], d[2]], [s[0], s[1]], l.start_offset()))
}

/// Multi-head scaled dot-product attention over `(B, L, H)` projections (heads = contiguous
/// `H/heads` slices of the last dim), additive `mask` `(B, 1, 1, Lk)`; returns the merged
/// heads `(B, Lq, H)`. `q`, `k`, `v` may be strided views (e.g. slices of a fused projection).
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    heads: usize,
) -> Result<Option<Tensor>> {
    if !eligible(q) || !eligible(k) || !eligible(v) || !mask.is_none_or(eligible) {
        return Ok(None);
    }
    let (Some((qd, qs, qo)), Some((kd, ks, ko)), Some((vd, vs, vo))) =
        (view3(q), view3(k), view3(v))
    else {
        return Ok(None);
    };
    let [b, lq, h] = qd;
    let lk = kd[1];
    if heads == 0 || h % heads != 0 || kd != [b, lk, h] || vd != [b, lk, h] {
        return Ok(None);
    }
    if let Some(m) = mask {
        if m.dims() != [b, 1, 1, lk] || !m.is_contiguous() {
            return Ok(None);
        }
    }
    let _sp = crate::prof::span("fast.attention");
    let d = h / heads;
    // scores (lq × d · d × lk) and the weighted values (lq × lk · lk × d), per batch and head.
    crate::flops::gemm(b * heads * lq, lk, d);
    crate::flops::gemm(b * heads * lq, d, lk);
    let scale = 1.0 / (d as f32).sqrt();
    let mut out = vec![0f32; b * lq * h];
    if b == 0 || lq == 0 || h == 0 {
        return Ok(Some(from_vec(out, &[b, lq, h])?));
    }
    let out_ptr = SendPtr(out.as_mut_ptr());
    let run = |qdata: &[f32], kdata: &[f32], vdata: &[f32], mdata: Option<&[f32]>| -> Result<()> {
        (0..b * heads).into_par_iter().for_each_init(
            || (vec![0f32; lq * lk], vec![0f32; d * lk]),
            |(scores, kt), job| {
                let (bi, hi) = (job / heads, job % heads);
                // k_hᵀ as a row-major (d × lk) block: the GEMM then streams rows of both
                // operands instead of gathering a column per key.
                let kb = ko + bi * ks[0] + hi * d;
                for j in 0..lk {
                    let row = &kdata[kb + j * ks[1]..kb + j * ks[1] + d];
                    for (i, &x) in row.iter().enumerate() {
                        kt[i * lk + j] = x;
                    }
                }
                // SAFETY: offsets stay inside each view (checked dims/strides of live tensors);
                // each job writes its own (batch, head) block of `out`.
                unsafe {
                    let qp = qdata.as_ptr().add(qo + bi * qs[0] + hi * d);
                    let vp = vdata.as_ptr().add(vo + bi * vs[0] + hi * d);
                    if lk > 0 {
                        // scores = scale · q_h k_hᵀ  (lq × lk)
                        gemm::gemm(
                            lq,
                            lk,
                            d,
                            scores.as_mut_ptr(),
                            1,
                            lk as isize,
                            false,
                            qp,
                            1,
                            qs[1] as isize,
                            kt.as_ptr(),
                            1,
                            lk as isize,
                            0.0,
                            scale,
                            false,
                            false,
                            false,
                            gemm::Parallelism::None,
                        );
                    }
                    for row in scores.chunks_exact_mut(lk.max(1)).take(lq) {
                        if let Some(m) = mdata {
                            let m = &m[bi * lk..(bi + 1) * lk];
                            row.iter_mut().zip(m).for_each(|(s, m)| *s += m);
                        }
                        softmax_row(row);
                    }
                    let op = out_ptr.get().add(bi * lq * h + hi * d);
                    if lk > 0 {
                        // out_h = P v_h  (lq × d), written into the merged rows.
                        gemm::gemm(
                            lq,
                            d,
                            lk,
                            op,
                            1,
                            h as isize,
                            false,
                            scores.as_ptr(),
                            1,
                            lk as isize,
                            vp,
                            1,
                            vs[1] as isize,
                            0.0,
                            1.0,
                            false,
                            false,
                            false,
                            gemm::Parallelism::None,
                        );
                    }
                }
            },
        );
        Ok(())
    };
    with_f32(q, |qdata, _| {
        with_f32(k, |kdata, _| {
            with_f32(v, |vdata, _| match mask {
                Some(m) => with_contig(m, |md| run(qdata, kdata, vdata, Some(md))),
                None => run(qdata, kdata, vdata, None),
            })
        })
    })?;
    Ok(Some(from_vec(out, &[b, lq, h])?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_erf_match_libm() {
        let mut worst_exp = 0f64;
        let mut worst_erf = 0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 4.4e-4; // [-88, 88]
            let e = exp_f32(x) as f64;
            let want = (x as f64).exp();
            if want > 1e-37 {
                worst_exp = worst_exp.max((e - want).abs() / want);
            }
            let xe = i as f32 * 3e-5; // [-6, 6]
            worst_erf = worst_erf
                .max((erf_f32(xe) as f64 - candle_core::cpu::erf::erf_f64(xe as f64)).abs());
        }
        assert!(worst_exp < 3e-7, "exp rel error {worst_exp}");
        assert!(worst_erf < 1e-6, "erf abs error {worst_erf}");
        assert_eq!(exp_f32(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_f32(-1e4), 0.0);
    }

    #[test]
    fn layer_norm_rows_are_bit_identical_to_a_row_by_row_loop() {
        let h = 37;
        let rows = 2 * LN_ROWS + 5;
        let src: Vec<f32> = (0..rows * h)
            .map(|i| ((i as f32 * 0.37).sin() * 40.0).powi(3) * 1e-3 + (i % 7) as f32)
            .collect();
        let w: Vec<f32> = (0..h).map(|k| 0.5 + k as f32 * 0.01).collect();
        let b: Vec<f32> = (0..h).map(|k| k as f32 * -0.02).collect();
        let eps = 1e-12;
        let mut want = vec![0f32; src.len()];
        for (d, s) in want.chunks_exact_mut(h).zip(src.chunks_exact(h)) {
            let mean = s.iter().sum::<f32>() / h as f32;
            let var = s.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / h as f32;
            let inv = 1.0 / ((var as f64 + eps).sqrt() as f32);
            for k in 0..h {
                d[k] = (s[k] - mean) * inv * w[k] + b[k];
            }
        }
        let mut got = vec![0f32; src.len()];
        layer_norm_rows(&mut got, &src, &w, &b, eps);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want));
    }

    #[test]
    fn vector_kernels_match_scalar_formulas() {
        let mut xs: Vec<f32> = (0..1000).map(|i| (i as f32 - 500.0) * 0.013).collect();
        let want: Vec<f32> = xs
            .iter()
            .map(|&x| {
                0.5 * x * (1.0 + candle_core::cpu::erf::erf_f32(x / std::f32::consts::SQRT_2))
            })
            .collect();
        gelu_erf_inplace(&mut xs);
        for (g, w) in xs.iter().zip(&want) {
            assert!((g - w).abs() < 1e-6, "{g} vs {w}");
        }
        let mut row: Vec<f32> = (0..37).map(|i| (i as f32 * 0.7).sin() * 5.0).collect();
        row[3] = f32::NEG_INFINITY;
        row[4] = -10000.0;
        let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let z: f64 = row.iter().map(|&x| ((x - m) as f64).exp()).sum();
        let want: Vec<f64> = row.iter().map(|&x| ((x - m) as f64).exp() / z).collect();
        softmax_row(&mut row);
        for (g, w) in row.iter().zip(&want) {
            assert!((*g as f64 - w).abs() < 1e-7, "{g} vs {w}");
        }
    }

    /// Fused linear / LayerNorm / attention against the composed candle ops.
    #[test]
    fn fused_ops_match_composed_ops() -> Result<()> {
        let dev = Device::Cpu;
        let (b, l, lk, h, heads, n) = (2, 7, 9, 32, 4, 48);
        let x = Tensor::randn(0f32, 1.0, (b, l, h), &dev)?;
        let w = Tensor::randn(0f32, 0.2, (n, h), &dev)?;
        let bias = Tensor::randn(0f32, 0.2, n, &dev)?;
        let res = Tensor::randn(0f32, 1.0, (b, l, n), &dev)?;
        let max_diff = |a: &Tensor, b: &Tensor| -> Result<f32> {
            (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
        };
        let got = linear(
            &x,
            &w.t()?.contiguous()?,
            Some(&bias),
            Some(&res),
            Act::GeluErf,
        )?
        .expect("fast path");
        let want = (x.broadcast_matmul(&w.t()?)?.broadcast_add(&bias)? + &res)?.gelu_erf()?;
        assert!(max_diff(&got, &want)? < 1e-5);

        let g = Tensor::randn(1f32, 0.1, h, &dev)?;
        let be = Tensor::randn(0f32, 0.1, h, &dev)?;
        let got = layer_norm(&x, &g, &be, 1e-12)?.expect("fast path");
        let mean = x.mean_keepdim(2)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(2)?;
        let want = xc
            .broadcast_div(&(var + 1e-12)?.sqrt()?)?
            .broadcast_mul(&g)?
            .broadcast_add(&be)?;
        assert!(max_diff(&got, &want)? < 1e-5);

        // q from a fused projection (strided view), k/v contiguous, a −10000 mask.
        let qkv = Tensor::randn(0f32, 1.0, (b, l, 3 * h), &dev)?;
        let q = qkv.narrow(2, h, h)?;
        let k = Tensor::randn(0f32, 1.0, (b, lk, h), &dev)?;
        let v = Tensor::randn(0f32, 1.0, (b, lk, h), &dev)?;
        let keep: Vec<f32> = (0..b * lk)
            .map(|i| if i % 5 == 4 { -10000.0 } else { 0.0 })
            .collect();
        let mask = Tensor::from_vec(keep, (b, 1, 1, lk), &dev)?;
        let got = attention(&q, &k, &v, Some(&mask), heads)?.expect("fast path");
        let split = |t: &Tensor, n: usize| {
            t.reshape((b, n, heads, h / heads))
                .and_then(|t| t.transpose(1, 2))
                .and_then(|t| t.contiguous())
        };
        let (qs, ks, vs) = (split(&q.contiguous()?, l)?, split(&k, lk)?, split(&v, lk)?);
        let s = (qs.matmul(&ks.t()?)? / ((h / heads) as f64).sqrt())?.broadcast_add(&mask)?;
        let want = candle_nn::ops::softmax_last_dim(&s)?
            .matmul(&vs)?
            .transpose(1, 2)?
            .reshape((b, l, h))?;
        assert!(max_diff(&got, &want)? < 1e-5);
        Ok(())
    }
}
