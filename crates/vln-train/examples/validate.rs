//! Scores a model folder (config.json + model.safetensors, `"features": "semantic"`, MiniLM text
//! features) on a split with the DART baseline variant (argmax):
//! `validate --model DIR [--task r2r] [--split val_unseen] [--features FILE] [--limit N] [--threads 2]`

use std::path::PathBuf;
use vln_data::{DataDir, Task};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let get = |k: &str| {
        args.iter()
            .position(|a| a == k)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let dir = PathBuf::from(get("--model").expect("--model DIR"));
    let task: Task = get("--task")
        .unwrap_or_else(|| "r2r".into())
        .parse()
        .expect("task");
    let split = get("--split").unwrap_or_else(|| "val_unseen".into());
    let features =
        PathBuf::from(get("--features").unwrap_or_else(|| "/tmp/sem-cache.safetensors".into()));
    let threads: usize = get("--threads").map(|v| v.parse().unwrap()).unwrap_or(2);
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let mc = gridmm::GridMMConfig::from_json_value(&cfg["model"]).unwrap();
    let max_action_len = cfg["max_action_len"].as_u64().unwrap_or(15) as usize;
    let max_instr_len = cfg["max_instr_len"].as_u64().unwrap_or(200) as usize;
    let model = gridmm::GridMM::load(
        &mc,
        &dir.join("model.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let data = DataDir::locate(None).unwrap();
    let mut eps = vln_tasks::load_split(&data, task, &split).unwrap();
    if let Some(n) = get("--limit") {
        eps = vln_train::fixed_subset(&eps, n.parse().unwrap());
    }
    let scans = vln_scans::ScanSet::new(data.connectivity_dir());
    let obs = vln_semantic::SemanticFeatures::open(&features).unwrap();
    let tok = vln_train::zero_id_tokenizer().unwrap();
    let text = vln_text::MiniLmText::load(&vln_data::locate_text_encoder(None).unwrap()).unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let v = pool
        .install(|| {
            let nav = vln_nav::Navigator {
                model: &model,
                members: &[],
                scans: &scans,
                observations: &obs,
                tokenizer: &tok,
                text_features: Some(&text),
                cfg: vln_nav::NavConfig {
                    max_action_len,
                    max_instr_len,
                    stop_pos: vln_nav::env::StopPosFeature::Upstream,
                    ..Default::default()
                },
                stop_head: None,
            };
            vln_train::validate(&nav, task, &eps)
        })
        .unwrap();
    println!(
        "{}",
        serde_json::json!({"model": dir, "task": task.name(), "split": split, "variant": "baseline", "scores": v})
    );
}
