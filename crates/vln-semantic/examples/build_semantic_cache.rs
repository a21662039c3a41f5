//! Builds the full semantic feature cache and prints statistics:
//! `cargo run -p vln-semantic --release --example build_semantic_cache -- OUT.safetensors [SCAN...]`
use vln_observe::ObservationSource;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = std::path::PathBuf::from(
        args.next()
            .ok_or("usage: build_semantic_cache OUT [SCAN...]")?,
    );
    let scans: Vec<String> = args.collect();
    let data = vln_data::DataDir::locate(None)?;
    let enc = vln_data::locate_text_encoder(None)?;
    let opts = vln_semantic::BuildOptions {
        scans: (!scans.is_empty()).then_some(scans),
        ..Default::default()
    };
    let rep = vln_semantic::build_cache(&data, &enc, &out, &opts)?;
    println!("{}", serde_json::to_string_pretty(&rep)?);
    let t = std::time::Instant::now();
    let f = vln_semantic::SemanticFeatures::open(&rep.path)?;
    println!("open: {:.3} s", t.elapsed().as_secs_f64());
    let all: Vec<(String, String)> = f
        .scans()
        .flat_map(|s| {
            f.viewpoints(s)
                .unwrap()
                .iter()
                .map(move |v| (s.to_string(), v.clone()))
        })
        .collect();
    let t = std::time::Instant::now();
    let (mut slots, mut objs, mut nonempty_views) = (0usize, 0usize, 0usize);
    for (s, v) in &all {
        let o = f.observe(s, v)?;
        slots += o.patches.len();
        objs += o.objects.as_ref().map_or(0, |x| x.len());
        nonempty_views += (0..36)
            .filter(|ix| o.views[ix * o.view_dim + 768] > 0.0)
            .count();
    }
    let n = all.len() as f64;
    println!(
        "observe: {:.1} µs/call over {} viewpoints; {:.1} slots, {:.2} REVERIE objects, {:.1}/36 views with ≥1 object per viewpoint",
        t.elapsed().as_secs_f64() * 1e6 / n,
        all.len(),
        slots as f64 / n,
        objs as f64 / n,
        nonempty_views as f64 / n
    );
    Ok(())
}
