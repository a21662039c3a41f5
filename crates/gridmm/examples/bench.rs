//! Times the full-size GridMM on this machine: `cargo run --release -p gridmm --example bench`
//! (optional args: `runs`).
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut opts = gridmm::bench::BenchOptions::default();
    if let Some(r) = std::env::args().nth(1) {
        opts.runs = r.parse()?;
    }
    let report = gridmm::bench::run_bench(&opts)?;
    print!("{}", report.table());
    Ok(())
}
