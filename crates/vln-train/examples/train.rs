//! Stand-in for `dart-vln train` until the CLI is wired:
//! `cargo run --release -p vln-train --example train -- --task r2r --out DIR --features FILE [--epochs N] ...`

use std::path::PathBuf;
use vln_train::{train, TrainOptions};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let get = |k: &str| {
        args.iter()
            .position(|a| a == k)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let has = |k: &str| args.iter().any(|a| a == k);
    let task = get("--task")
        .unwrap_or_else(|| "r2r".into())
        .parse()
        .expect("--task r2r|reverie");
    let out = PathBuf::from(get("--out").expect("--out DIR"));
    let features =
        PathBuf::from(get("--features").unwrap_or_else(|| "/tmp/sem-cache.safetensors".into()));
    let mut o = TrainOptions::new(task, out, features);
    macro_rules! opt {
        ($k:literal, $f:ident) => {
            if let Some(v) = get($k) {
                o.$f = v.parse().unwrap_or_else(|_| panic!("bad {} {v}", $k));
            }
        };
    }
    opt!("--epochs", epochs);
    opt!("--lr", lr);
    opt!("--seed", seed);
    opt!("--teacher-ratio", teacher_ratio);
    opt!("--batch-size", batch_size);
    opt!("--val-episodes", val_episodes);
    opt!("--threads", threads);
    opt!("--max-action-len", max_action_len);
    opt!("--max-instr-len", max_instr_len);
    opt!("--log-every", log_every);
    opt!("--clip-norm", clip_norm);
    opt!("--weight-decay", weight_decay);
    if let Some(v) = get("--epoch-size") {
        o.epoch_size = Some(v.parse().expect("--epoch-size N"));
    }
    if let Some(v) = get("--limit") {
        o.limit = Some(v.parse().expect("--limit N"));
    }
    if let Some(v) = get("--text-cache") {
        o.text_cache = Some(PathBuf::from(v));
    }
    if let Some(v) = get("--hidden") {
        let h: usize = v.parse().expect("--hidden N");
        let mut c = vln_train::small_config(task);
        c.hidden_size = h;
        c.intermediate_size = 4 * h;
        o.model = Some(c);
    }
    o.resume = has("--resume");
    o.precompute_text = !has("--lazy-text");
    o.progress_bar = !has("--no-progress");
    let t0 = std::time::Instant::now();
    match train(&o, &mut |s: &str| {
        eprintln!("[{:>7.1}s] {s}", t0.elapsed().as_secs_f64())
    }) {
        Ok(r) => println!("{}", serde_json::to_string_pretty(&r).unwrap()),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}
