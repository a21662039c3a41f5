//! `dart-vln bench episodes` (tiny config, so it runs in CI): one row per variant, the same
//! episodes for each, and a variant that cannot differ from the first agrees with it.

use crate::common::dart_vln;

#[test]
fn bench_episodes_times_each_variant_on_the_same_episodes() {
    let (ok, out, err) = dart_vln(&[
        "bench",
        "episodes",
        "--tiny",
        "--episodes",
        "4",
        "--runs",
        "1",
        "--variants",
        "decay-only,baseline,decay-prune,decay-only",
    ]);
    assert!(ok, "{err}");
    assert!(
        out.starts_with("4 tiny episodes of r2r val_unseen"),
        "{out}"
    );
    let rows: Vec<Vec<&str>> = out
        .lines()
        .filter(|l| l.starts_with("| decay") || l.starts_with("| baseline"))
        .map(|l| l.trim_matches('|').split('|').map(str::trim).collect())
        .collect();
    assert_eq!(rows.len(), 4, "{out}");
    let names: Vec<&str> = rows.iter().map(|r| r[0]).collect();
    assert_eq!(
        names,
        ["decay-only", "baseline", "decay-prune", "decay-only"]
    );
    for r in &rows {
        let decisions: usize = r[1].parse().unwrap();
        let wall: f64 = r[2].parse().unwrap();
        assert!(decisions >= 4 && wall > 0.0, "{r:?}");
    }
    // The same variant twice: the same decisions and trajectories.
    assert_eq!(rows[3][1], rows[0][1]);
    assert_eq!(rows[3][4], "4/4");
}
