//! Repeats one cached navigation call of upstream size (for profilers):
//! `cargo run --release -p gridmm --example nav_step -- [t] [batch] [runs]`.
//! Prints wall and CPU time (all threads, from /proc/self/task/*/schedstat) of each call and
//! the minima. On a loaded machine the CPU time with `RAYON_NUM_THREADS=1` is the steadier metric.
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let arg = |i: usize, d: usize| {
        std::env::args()
            .nth(i)
            .map(|s| s.parse::<usize>())
            .transpose()
            .map(|v| v.unwrap_or(d))
    };
    let (t, b, runs) = (arg(1, 7)?, arg(2, 1)?, arg(3, 10)?);
    let cfg = gridmm::GridMMConfig::full();
    let (model, _) = gridmm::bench::random_model(&cfg, &candle_core::Device::Cpu)?;
    let (text, pano) = gridmm::bench::bench_context(&model, b, 80, 40)?;
    let case = gridmm::bench::NavCase::new(&model, &text, &pano, t)?;
    let (mut best, mut best_cpu) = (f64::INFINITY, f64::INFINITY);
    for r in 0..runs {
        if r == 1 {
            gridmm::bench::reset_profile();
        }
        let (s, c) = (Instant::now(), gridmm::bench::cpu_ns());
        case.run_cached(&model, &text)?;
        let ms = s.elapsed().as_secs_f64() * 1e3;
        let cpu = (gridmm::bench::cpu_ns() - c) as f64 / 1e6;
        if r > 0 {
            best = best.min(ms);
            best_cpu = best_cpu.min(cpu);
        }
        println!("run {r}: {ms:.1} ms wall, {cpu:.1} ms cpu");
    }
    for (name, t) in gridmm::bench::profile_report() {
        println!(
            "  {name:<28} {:>8.2} ms/call ({} spans)",
            t.ms / (runs - 1).max(1) as f64,
            t.count
        );
    }
    println!(
        "navigation t={t} cached, batch {b}, {} threads: min {best:.1} ms wall, {best_cpu:.1} ms cpu over {} runs",
        candle_core::utils::get_num_threads(),
        runs.saturating_sub(1)
    );
    Ok(())
}
