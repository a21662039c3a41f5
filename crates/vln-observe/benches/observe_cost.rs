//! Cost of reading upstream HDF5 features: open, index, first and repeated `observe` over 200
//! viewpoints (contiguous, with 10,000 extra keys per file, chunked + gzip), and the split of one
//! `observe` into its parts. Writes ~470 MB of fixtures to a temporary folder.
//!
//! `cargo bench -p vln-observe --bench observe_cost`

#[path = "../tests/fixture/mod.rs"]
mod fixture;
use fixture::*;
use vln_observe::hdf5::UpstreamOptions;
use vln_observe::ObservationSource;

fn main() {
    observe_cost();
    observe_cost_parts();
}

fn observe_cost() {
    fn sp(n: usize) -> Vec<(&'static str, &'static str, [f64; 3])> {
        (0..n)
            .map(|i| {
                let vp: &'static str = Box::leak(format!("{i:032x}").into_boxed_str());
                ("17DRP5sb8fy", vp, [i as f64 * 0.1, 1.0, 1.5])
            })
            .collect()
    }
    for (label, chunked, extra) in [
        ("contiguous", false, 0),
        ("contiguous", false, 10_000),
        ("chunked+gzip", true, 0),
    ] {
        let n = 200;
        let spec = Spec {
            vps: sp(n),
            objects: Some(vec![Some(20); n]),
            chunked,
            extra_keys: extra,
            ..Spec::new()
        };
        let t = std::time::Instant::now();
        let (dir, _) = setup(&spec);
        let write_s = t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        let src = open(dir.path(), with_objects());
        let open_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = std::time::Instant::now();
        let indexed = open(
            dir.path(),
            UpstreamOptions {
                index_on_open: true,
                ..with_objects()
            },
        );
        let index_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = std::time::Instant::now();
        for &(scan, vp, _) in &spec.vps {
            std::hint::black_box(indexed.observe(scan, vp).unwrap());
        }
        let indexed_first = t.elapsed().as_secs_f64() * 1e3 / n as f64;
        drop(indexed);
        let mut first = Vec::new();
        for &(scan, vp, _) in &spec.vps {
            let t = std::time::Instant::now();
            let obs = src.observe(scan, vp).unwrap();
            first.push(t.elapsed().as_secs_f64() * 1e3);
            std::hint::black_box(obs);
        }
        let t = std::time::Instant::now();
        let reps = 3;
        for _ in 0..reps {
            for &(scan, vp, _) in &spec.vps {
                std::hint::black_box(src.observe(scan, vp).unwrap());
            }
        }
        let again = t.elapsed().as_secs_f64() * 1e3 / (reps * n) as f64;
        first.sort_by(f64::total_cmp);
        let mean = first.iter().sum::<f64>() / n as f64;
        println!(
            "{label}: {n} vps (+{extra} dummy keys per file), write {write_s:.1} s, open {open_ms:.2} ms; \
             first observe mean {mean:.3} ms (median {:.3}, max {:.3}); repeat observe {again:.3} ms; \
             index_on_open: open {index_ms:.1} ms, first observe {indexed_first:.3} ms",
            first[n / 2],
            first[n - 1]
        );
    }
}

fn observe_cost_parts() {
    let n = 50;
    let vps: Vec<(&'static str, &'static str, [f64; 3])> = (0..n)
        .map(|i| {
            (
                "S",
                &*Box::leak(format!("{i:032x}").into_boxed_str()),
                [0.0, 0.0, 0.0],
            )
        })
        .collect();
    let spec = Spec {
        vps,
        objects: Some(vec![Some(20); n]),
        ..Spec::new()
    };
    let (dir, _) = setup(&spec);
    let src = open(dir.path(), with_objects());
    for &(s, v, _) in &spec.vps {
        src.observe(s, v).unwrap();
    }
    let time = |name: &str, f: &dyn Fn(&str)| {
        let t = std::time::Instant::now();
        for _ in 0..5 {
            for &(s, v, _) in &spec.vps {
                f(&key(s, v));
            }
        }
        println!(
            "{name}: {:.3} ms",
            t.elapsed().as_secs_f64() * 1e3 / (5 * n) as f64
        );
    };
    time("views", &|k| drop(src.view_features(k).unwrap()));
    time("grid", &|k| drop(src.grid_features(k).unwrap()));
    time("depth", &|k| drop(src.depth_samples(k).unwrap()));
    time("objects", &|k| drop(src.objects(k).unwrap()));
}
