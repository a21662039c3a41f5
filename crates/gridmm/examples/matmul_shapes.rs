//! GEMM throughput of the linear shapes GridMM runs at navigation step 7, with the weight as
//! stored upstream (`x · Wᵀ`, a column-major rhs through candle's matmul) and through the
//! model's own [`gridmm::nn::Linear`] (pre-transposed row-major rhs, fused kernel):
//! `cargo run --release -p gridmm --example matmul_shapes`.
use candle_core::{Device, Tensor};
use std::time::Instant;

fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let shapes = [
        (225, 768, 3072),
        (225, 3072, 768),
        (225, 768, 768),
        (70, 768, 768),
        (70, 768, 3072),
        (70, 3072, 768),
        (140, 768, 3072),
        (35, 768, 3072),
        (588, 768, 768),
    ];
    println!(
        "{:>5} {:>5} {:>5} | {:>8} {:>8} | {:>8} {:>8}  (GFLOP/s by wall / cpu)",
        "m", "k", "n", "candle", "cpu", "fast", "cpu"
    );
    for (m, k, n) in shapes {
        let x = Tensor::randn(0f32, 1.0, (m, k), &dev)?;
        let w = Tensor::randn(0f32, 0.02, (n, k), &dev)?;
        let lin = gridmm::nn::Linear::from_parts(w.clone(), None)?;
        let flop = 2.0 * (m * k * n) as f64;
        let mut res = vec![];
        let rhs = w.t()?;
        for i in 0..2 {
            let f = |x: &Tensor| -> candle_core::Result<Tensor> {
                if i == 0 {
                    x.matmul(&rhs)
                } else {
                    candle_core::Module::forward(&lin, x)
                }
            };
            let _ = f(&x)?;
            let reps = (2e9 / flop).ceil() as usize;
            let (mut bw, mut bc) = (f64::INFINITY, f64::INFINITY);
            for _ in 0..5 {
                let (s, c) = (Instant::now(), gridmm::bench::cpu_ns());
                for _ in 0..reps {
                    let _ = f(&x)?;
                }
                bw = bw.min(s.elapsed().as_secs_f64() / reps as f64);
                bc = bc.min((gridmm::bench::cpu_ns() - c) as f64 / 1e9 / reps as f64);
            }
            res.push((flop / bw / 1e9, flop / bc / 1e9));
        }
        println!(
            "{m:>5} {k:>5} {n:>5} | {:>8.1} {:>8.1} | {:>8.1} {:>8.1}",
            res[0].0, res[0].1, res[1].0, res[1].1
        );
    }
    Ok(())
}
