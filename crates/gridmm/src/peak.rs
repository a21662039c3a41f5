//! The host's f32 multiply-add peak, measured: every thread runs independent chains of vector
//! FMAs on registers (no memory traffic), so the figure is what the cores can reach at best
//! and a call's GFLOP/s can be read as a share of it. Hand-written because no crate measures
//! this; it is a few lines of intrinsics behind runtime feature detection.

use std::time::Instant;

/// Independent accumulator chains: enough to cover the FMA latency (4 cycles) on two pipes.
const CHAINS: usize = 12;

/// Best f32 FMA rate in GFLOP/s (2 FLOP per multiply-add) over `repeats` rounds of about
/// `round_secs` each, `threads` threads at once (each its own OS thread, as the model's
/// worker pool uses one per core).
pub fn fma_peak_gflops(threads: usize, round_secs: f64, repeats: usize) -> f64 {
    let threads = threads.max(1);
    // Calibrate the iteration count on one thread, then time all threads together.
    let mut iters = 1u64 << 16;
    loop {
        let t = Instant::now();
        std::hint::black_box(fma_loop(iters));
        if t.elapsed().as_secs_f64() > round_secs / 4.0 || iters > 1 << 34 {
            break;
        }
        iters *= 2;
    }
    let flop_per_iter = 2.0 * CHAINS as f64 * lanes() as f64;
    let mut best = 0f64;
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        std::thread::scope(|s| {
            for _ in 0..threads {
                s.spawn(|| std::hint::black_box(fma_loop(iters)));
            }
        });
        let secs = t.elapsed().as_secs_f64();
        best = best.max(flop_per_iter * iters as f64 * threads as f64 / secs / 1e9);
    }
    best
}

/// f32 lanes of the widest FMA this CPU runs.
fn lanes() -> usize {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return 16;
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return 8;
        }
    }
    1
}

/// `iters` rounds of `CHAINS` FMAs of `lanes()` f32 each; returns a value that depends on all.
fn fma_loop(iters: u64) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { x86::fma512(iters) };
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA.
            return unsafe { x86::fma256(iters) };
        }
    }
    let mut acc = [0f32; CHAINS];
    for (i, a) in acc.iter_mut().enumerate() {
        *a = i as f32;
    }
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = a.mul_add(0.999_999, 1e-7);
        }
    }
    acc.iter().sum()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::CHAINS;
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn fma512(iters: u64) -> f32 {
        let (b, c) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
        let mut acc = [_mm512_setzero_ps(); CHAINS];
        for (i, a) in acc.iter_mut().enumerate() {
            *a = _mm512_set1_ps(i as f32);
        }
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm512_fmadd_ps(*a, b, c);
            }
        }
        acc.iter().map(|&a| _mm512_reduce_add_ps(a)).sum()
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn fma256(iters: u64) -> f32 {
        let (b, c) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
        let mut acc = [_mm256_setzero_ps(); CHAINS];
        for (i, a) in acc.iter_mut().enumerate() {
            *a = _mm256_set1_ps(i as f32);
        }
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm256_fmadd_ps(*a, b, c);
            }
        }
        let mut out = [0f32; 8];
        let mut s = 0f32;
        for a in acc {
            _mm256_storeu_ps(out.as_mut_ptr(), a);
            s += out.iter().sum::<f32>();
        }
        s
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_peak_is_a_positive_rate_of_a_loop_that_really_runs() {
        let one = super::fma_peak_gflops(1, 0.02, 2);
        assert!(one.is_finite() && one > 0.1, "peak {one}");
        // The loop's result moves with its length, so its work is not optimised away.
        assert_ne!(super::fma_loop(0), super::fma_loop(1000));
    }
}
