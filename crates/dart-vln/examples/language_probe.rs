//! How much a trained navigator follows its instruction: the same model scored on a split with
//! each episode's own instruction and with another episode's (episode `i` of the split gets the
//! instruction of episode `(i + n/2) mod n`, a fixed derangement, so the path, start and goal
//! stay and only the words change). A model that reads the instruction loses most of its SR;
//! what it keeps is what it reaches by walking the houses' priors alone.
//!
//! `cargo run --release -p dart-vln --example language_probe -- MODEL_DIR [SPLIT=val_seen] [EPISODES=all]`
//! (the feature caches at their default places: `dart-vln features build`, and
//! `dart-vln features build --setting captions` for a caption model)

use std::path::PathBuf;
use vln_data::{DataDir, Task};
use vln_observe::ObservationSource;
use vln_semantic::{CaptionFeatures, CaptionParts, SemanticFeatures};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(args.next().ok_or_else(|| {
        anyhow::anyhow!("usage: language_probe MODEL_DIR [SPLIT=val_seen] [EPISODES=all]")
    })?);
    let split = args.next().unwrap_or_else(|| "val_seen".into());
    let n: Option<usize> = args.next().map(|s| s.parse()).transpose()?;
    let pkg = vln_nav::ModelPackage::open(&dir)?;
    let setting = pkg.features.clone().unwrap_or_default();
    let cache = vln_data::cache_dir();
    let semantic = cache.join(vln_semantic::CACHE_FILE);
    let obs: Box<dyn ObservationSource> = if setting == "semantic" {
        Box::new(SemanticFeatures::open(&semantic)?)
    } else if let Some(parts) = CaptionParts::from_name(&setting) {
        Box::new(
            CaptionFeatures::open(&semantic, &cache.join(vln_semantic::CAPTION_CACHE_FILE))?
                .with_parts(parts),
        )
    } else {
        anyhow::bail!("{}: setting {setting:?} is not a cached one", dir.display());
    };
    let task = if pkg.model.obj_feat_size > 0 {
        Task::Reverie
    } else {
        Task::R2r
    };
    let model = pkg.load_model(&dir, &candle_core::Device::Cpu)?;
    let data = DataDir::locate(None)?;
    let all = vln_tasks::load_split(&data, task, &split)?;
    let eps = match n {
        Some(n) => vln_train::fixed_subset(&all, n),
        None => all,
    };
    let mut swapped = eps.clone();
    let half = eps.len() / 2;
    for (i, e) in swapped.iter_mut().enumerate() {
        e.instruction = eps[(i + half) % eps.len()].instruction.clone();
    }
    let scans = vln_scans::ScanSet::new(data.connectivity_dir());
    let tok = vln_train::zero_id_tokenizer()?;
    let text = vln_text::MiniLmText::load(&vln_data::locate_text_encoder(None)?)?;
    println!(
        "{}: {setting}, {task:?} {split}, {} episodes, baseline, argmax",
        dir.display(),
        eps.len()
    );
    println!(
        "{:<28} {:>6} {:>6} {:>6} {:>6}",
        "instruction", "SR", "SPL", "OSR", "NE"
    );
    let nav = vln_nav::Navigator {
        model: &model,
        members: &[],
        scans: &scans,
        observations: obs.as_ref(),
        tokenizer: &tok,
        text_features: Some(&text),
        cfg: pkg.nav_config(dart::DartConfig::default()),
        stop_head: None,
    };
    for (name, set) in [("its own", &eps), ("another episode's", &swapped)] {
        let v = vln_train::validate(&nav, task, set)?;
        println!(
            "{name:<28} {:>6.2} {:>6.2} {:>6.2} {:>6.2}",
            v.sr, v.spl, v.osr, v.ne
        );
    }
    Ok(())
}
