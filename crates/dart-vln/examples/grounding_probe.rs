//! How much of REVERIE grounding a model-free name match already solves on semantic
//! observations: at the goal viewpoint of each reference path, the object candidates are the
//! objects annotated there; pick the one whose name embedding is closest to the instruction
//! (sentence embedding) or to its best-matching word. Prints the accuracy of each rule, the
//! random level (mean 1/n), and the ceiling set by duplicate names.
//!
//! `cargo run --release -p dart-vln --example grounding_probe -- [SPLIT=val_unseen] [EPISODES=500]`

use std::collections::HashMap;
use vln_data::{DataDir, Task};
use vln_observe::ObservationSource;

fn cos(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn main() -> anyhow::Result<()> {
    let split = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "val_unseen".into());
    let n: usize = std::env::args()
        .nth(2)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(500);
    let data = DataDir::locate(None)?;
    let eps = vln_tasks::load_split(&data, Task::Reverie, &split)?;
    let obs = vln_semantic::SemanticFeatures::open(
        &vln_data::cache_dir().join("semantic-features.safetensors"),
    )?;
    let enc = vln_text::MiniLm::load(&vln_data::locate_text_encoder(None)?)?;
    let d = vln_text::MINILM_DIM;
    let mut words: HashMap<String, Vec<f32>> = HashMap::new();
    let (mut used, mut with_target, mut inv_n, mut sent_ok, mut word_ok, mut name_ceiling) =
        (0usize, 0usize, 0f64, 0usize, 0usize, 0f64);
    let (mut sent_name_ok, mut word_name_ok) = (0usize, 0usize);
    for ep in eps.iter().step_by((eps.len() / n.max(1)).max(1)).take(n) {
        let Some(target) = ep.obj_id.as_deref() else {
            continue;
        };
        let o = obs.observe(&ep.scan, ep.path.last().expect("non-empty path"))?;
        let Some(objs) = o.objects else { continue };
        used += 1;
        let Some(k) = objs.ids.iter().position(|i| i == target) else {
            continue;
        };
        with_target += 1;
        let m = objs.len();
        inv_n += 1.0 / m as f64;
        let name = |j: usize| &objs.feats[j * objs.dim..j * objs.dim + d];
        let same_name = (0..m).filter(|&j| name(j) == name(k)).count();
        name_ceiling += 1.0 / same_name as f64;
        let s = enc
            .sentence_embeddings(&[ep.instruction.as_str()])?
            .remove(0);
        let toks: Vec<String> = ep
            .instruction
            .to_lowercase()
            .split(|c: char| !c.is_alphanumeric())
            .filter(|w| w.len() > 2)
            .map(String::from)
            .collect();
        for w in &toks {
            if !words.contains_key(w) {
                let e = enc.sentence_embeddings(&[w.as_str()])?.remove(0);
                words.insert(w.clone(), e);
            }
        }
        let word_score = |j: usize| {
            toks.iter()
                .map(|w| cos(&words[w], name(j)))
                .fold(f32::NEG_INFINITY, f32::max)
        };
        let best =
            |f: &dyn Fn(usize) -> f32| (0..m).fold(0, |b, j| if f(j) > f(b) { j } else { b });
        let bs = best(&|j| cos(&s, name(j)));
        let bw = best(&word_score);
        sent_ok += (bs == k) as usize;
        word_ok += (bw == k) as usize;
        sent_name_ok += (name(bs) == name(k)) as usize;
        word_name_ok += (name(bw) == name(k)) as usize;
    }
    let pct = |x: f64| 100.0 * x / with_target.max(1) as f64;
    println!(
        "{split}: {used} episodes, target among the goal viewpoint's candidates in {with_target}"
    );
    println!("random (mean 1/n)            {:.1} %", pct(inv_n));
    println!("ceiling given duplicate names {:.1} %", pct(name_ceiling));
    println!(
        "sentence cosine               {:.1} % (right name {:.1} %)",
        pct(sent_ok as f64),
        pct(sent_name_ok as f64)
    );
    println!(
        "best word cosine              {:.1} % (right name {:.1} %)",
        pct(word_ok as f64),
        pct(word_name_ok as f64)
    );
    Ok(())
}
