//! The latency bench: a quick run on the tiny config (always), the full-size one on demand:
//! `CARGO_TARGET_DIR=/work/tgt-gridmm cargo test -p gridmm --release --test bench -- --ignored --nocapture`
use gridmm::bench::{run_bench, BenchOptions};
use gridmm::GridMMConfig;

#[test]
fn bench_runs_on_tiny_config() {
    let opts = BenchOptions { config: GridMMConfig::tiny(), batches: vec![1, 2], steps: vec![1, 3], runs: 1, txt_len: 10, pano_len: 6 };
    let r = run_bench(&opts).unwrap();
    assert_eq!(r.rows.len(), 2 * (2 + 2 * 2), "{}", r.table());
    assert!(r.rows.iter().all(|row| row.median_ms.is_finite() && row.median_ms > 0.0), "{}", r.table());
    assert!(r.get("navigation t=3 cached", 2).is_some());
}

#[test]
#[ignore = "full-size model: slow, run in release"]
fn bench_full_size() {
    let r = run_bench(&BenchOptions::default()).unwrap();
    println!("{}", r.table());
    assert!(r.get("navigation t=7 cached", 1).is_some());
}
