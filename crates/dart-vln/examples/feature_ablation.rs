//! What a caption-setting navigator uses: the same trained model scored on a fixed subset of a
//! split with one group of its inputs blanked at test time (view columns set to 0, or grid slots
//! of one kind left out). A group whose removal costs nothing is a group the model ignores.
//!
//! Groups (layout in the vln-semantic crate docs): the semantic view columns, split into the
//! REVERIE object names (0..768), the nearest object's scalars (768..771) and the navigable
//! neighbour columns (771..775); the view caption (776..1160), the crop-caption mean (1160..1544), the
//! COCO class bag (1544..1624), both room one-hots (1624..1684); and the grid slots of REVERIE
//! objects, of detections, of view captions.
//!
//! `cargo run --release -p dart-vln --example feature_ablation -- MODEL_DIR [SPLIT=val_seen] [EPISODES=300]`
//! (the caches at their default places, `dart-vln features build --setting captions`)

use std::ops::Range;
use std::path::PathBuf;
use vln_data::{DataDir, Task};
use vln_observe::{Observation, Rewrite};
use vln_semantic::{CaptionFeatures, CAPTION_GRID_DIM, CAPTION_VIEW_DIM, GRID_DIM, VIEW_DIM};
use vln_text::MINILM_DIM;

/// Sets view columns `cols` to 0 and leaves out the grid slots of kind `slot_kind` (0 REVERIE
/// object, 1 detection, 2 view caption).
fn blank(cols: Range<usize>, slot_kind: Option<usize>, o: &mut Observation) {
    for row in o.views.chunks_mut(CAPTION_VIEW_DIM) {
        row[cols.clone()].iter_mut().for_each(|x| *x = 0.0);
    }
    if let Some(kind) = slot_kind {
        let p = &mut o.patches;
        let keep: Vec<usize> = (0..p.valid.len())
            .filter(|&k| p.feats[k * CAPTION_GRID_DIM + GRID_DIM + kind] != 1.0)
            .collect();
        p.feats = keep
            .iter()
            .flat_map(|&k| p.feats[k * CAPTION_GRID_DIM..(k + 1) * CAPTION_GRID_DIM].to_vec())
            .collect();
        p.xy = keep.iter().map(|&k| p.xy[k]).collect();
        p.valid = keep.iter().map(|&k| p.valid[k]).collect();
    }
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(args.next().ok_or_else(|| {
        anyhow::anyhow!("usage: feature_ablation MODEL_DIR [SPLIT=val_seen] [EPISODES=300]")
    })?);
    let split = args.next().unwrap_or_else(|| "val_seen".into());
    let n: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(300);
    let pkg = vln_nav::ModelPackage::open(&dir)?;
    let setting = pkg.features.clone().unwrap_or_default();
    let parts = vln_semantic::CaptionParts::from_name(&setting).ok_or_else(|| {
        anyhow::anyhow!(
            "{}: setting {setting:?} is not a caption setting",
            dir.display()
        )
    })?;
    let task = if pkg.model.obj_feat_size > 0 {
        Task::Reverie
    } else {
        Task::R2r
    };
    let model = pkg.load_model(&dir, &candle_core::Device::Cpu)?;
    let cache = vln_data::cache_dir();
    let obs = CaptionFeatures::open(
        &cache.join(vln_semantic::CACHE_FILE),
        &cache.join(vln_semantic::CAPTION_CACHE_FILE),
    )?
    .with_parts(parts);
    let data = DataDir::locate(None)?;
    let eps = vln_train::fixed_subset(&vln_tasks::load_split(&data, task, &split)?, n);
    let scans = vln_scans::ScanSet::new(data.connectivity_dir());
    let tok = vln_train::zero_id_tokenizer()?;
    let text = vln_text::MiniLmText::load(&vln_data::locate_text_encoder(None)?)?;
    let cap = VIEW_DIM..VIEW_DIM + MINILM_DIM;
    let crops = cap.end..cap.end + MINILM_DIM;
    let classes = crops.end..crops.end + vln_semantic::captions::COCO_CLASSES.len();
    let rooms = classes.end..classes.end + 2 * vln_semantic::captions::NUM_ROOMS;
    let groups: Vec<(&str, Range<usize>, Option<usize>)> = vec![
        ("nothing blanked", 0..0, None),
        ("object-name columns", 0..2 * MINILM_DIM, None),
        ("object scalars", 2 * MINILM_DIM..2 * MINILM_DIM + 3, None),
        ("navigable columns", 2 * MINILM_DIM + 3..VIEW_DIM - 1, None),
        ("view caption", cap, None),
        ("crop-caption mean", crops, None),
        ("class bag", classes, None),
        ("room one-hots", rooms, None),
        ("REVERIE object slots", 0..0, Some(0)),
        ("detection slots", 0..0, Some(1)),
        ("view-caption slots", 0..0, Some(2)),
    ];
    println!(
        "{}: {setting}, {task:?} {split}, {} episodes, baseline, argmax",
        dir.display(),
        eps.len()
    );
    println!(
        "{:<24} {:>6} {:>6} {:>6} {:>6} {:>6}",
        "blanked", "SR", "SPL", "OSR", "NE", "RGS"
    );
    for (name, cols, slot_kind) in groups {
        let b = Rewrite::new(&obs, move |_: &str, _: &str, o: &mut Observation| {
            blank(cols.clone(), slot_kind, o);
            Ok(())
        });
        let nav = vln_nav::Navigator {
            model: &model,
            members: &[],
            scans: &scans,
            observations: &b,
            tokenizer: &tok,
            text_features: Some(&text),
            cfg: pkg.nav_config(dart::DartConfig::default()),
            stop_head: None,
        };
        let v = vln_train::validate(&nav, task, &eps)?;
        println!(
            "{name:<24} {:>6.2} {:>6.2} {:>6.2} {:>6.2} {:>6.2}",
            v.sr, v.spl, v.osr, v.ne, v.rgs
        );
    }
    Ok(())
}
