//! The latency bench harness on the tiny config; the full-size figures come from
//! `dart-vln bench model` (a benchmark, not a timed test).
use gridmm::bench::{run_bench, BenchOptions};
use gridmm::GridMMConfig;

#[test]
fn bench_runs_on_tiny_config() {
    let opts = BenchOptions {
        config: GridMMConfig::tiny(),
        batches: vec![1, 2],
        steps: vec![1, 3],
        runs: 1,
        txt_len: 10,
        pano_len: 6,
    };
    let r = run_bench(&opts).unwrap();
    assert_eq!(r.rows.len(), 2 * (2 + 2 * 2), "{}", r.table());
    assert!(
        r.rows
            .iter()
            .all(|row| row.median_ms.is_finite() && row.median_ms > 0.0),
        "{}",
        r.table()
    );
    assert!(r.get("navigation t=3 cached", 2).is_some());
}
