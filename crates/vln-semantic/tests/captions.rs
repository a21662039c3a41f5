//! The caption setting on the real data (../shared) of one scan: what `observe` gives against
//! the caption and room files themselves, rebuild reuse, and errors naming the file and item.
//! They fail, not skip, when the shared files are missing.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use vln_data::DataDir;
use vln_observe::ObservationSource;
use vln_semantic::captions::{RoomLabels, ScanCaptions, COCO_CLASSES, NUM_ROOMS};
use vln_semantic::{
    build_cache, build_caption_cache, BuildOptions, CaptionFeatures, CAPTION_GRID_DIM,
    CAPTION_VIEW_DIM, GRID_DIM, VIEW_DIM,
};
use vln_text::{MiniLm, MINILM_DIM};

const SCAN: &str = "17DRP5sb8fy";

mod common;
use common::{data, encoder_dir};

/// Semantic and caption caches of the test scan, built once per test binary.
fn caches() -> &'static (tempfile::TempDir, PathBuf, PathBuf) {
    static C: OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> = OnceLock::new();
    C.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let opts = BuildOptions {
            scans: Some(vec![SCAN.into()]),
            ..Default::default()
        };
        let sem = build_cache(&data(), &encoder_dir(), dir.path(), &opts)
            .unwrap()
            .path;
        let cap_path = dir.path().join("captions.safetensors");
        let mut calls = 0;
        let rep = build_caption_cache(
            &data(),
            &encoder_dir(),
            &cap_path,
            Some(&[SCAN.into()]),
            &mut |_, _| calls += 1,
        )
        .unwrap();
        assert!(calls > 0, "progress is reported");
        assert_eq!(rep.reused, 0);
        assert_eq!(rep.stats.viewpoints, 44);
        (dir, sem, cap_path)
    })
}

fn cos(a: &[f32], b: &[f32]) -> f32 {
    let d: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    d / (a.iter().map(|x| x * x).sum::<f32>().sqrt() * b.iter().map(|x| x * x).sum::<f32>().sqrt())
}

#[test]
fn observe_gives_each_views_caption_detections_and_rooms() {
    let (_, sem, cap) = caches();
    let f = CaptionFeatures::open(sem, cap).unwrap();
    assert_eq!(
        (f.view_dim(), f.grid_dim()),
        (CAPTION_VIEW_DIM, CAPTION_GRID_DIM)
    );
    let d = data();
    let caps = ScanCaptions::load(&d.captions_file(SCAN)).unwrap();
    let rooms = RoomLabels::load(&d.rooms_file()).unwrap();
    let scan = vln_scans::Scan::load(&d.connectivity_file(SCAN), SCAN).unwrap();
    let enc = MiniLm::load(&encoder_dir()).unwrap();
    let semantic = vln_semantic::SemanticFeatures::open(sem).unwrap();
    let mut checked_next_room = 0;
    for i in [0usize, 7, 21, 43] {
        let vp = &scan.viewpoint(i).id;
        let o = f.observe(SCAN, vp).unwrap();
        let s = semantic.observe(SCAN, vp).unwrap();
        let views = caps.views(vp).unwrap();
        let room = rooms.room(SCAN, vp).unwrap();
        for ix in [0usize, 13, 30] {
            let row = &o.views[ix * CAPTION_VIEW_DIM..(ix + 1) * CAPTION_VIEW_DIM];
            // The semantic view feature comes first, unchanged.
            assert_eq!(
                &row[..VIEW_DIM],
                &s.views[ix * VIEW_DIM..(ix + 1) * VIEW_DIM]
            );
            // Then the view's caption, as MiniLM embeds it (stored in f16).
            let want = enc
                .sentence_embeddings(&[views[ix].caption.as_str()])
                .unwrap()
                .remove(0);
            let got = &row[VIEW_DIM..VIEW_DIM + MINILM_DIM];
            let err = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(
                err < 1e-3,
                "vp {vp} view {ix}: caption embedding off by {err}"
            );
            // The class bag holds the best confidence of every detected class.
            let bag =
                &row[VIEW_DIM + 2 * MINILM_DIM..VIEW_DIM + 2 * MINILM_DIM + COCO_CLASSES.len()];
            for det in &views[ix].detections {
                assert!(bag[det.class] >= det.confidence - 1e-6);
            }
            let n_cls = bag.iter().filter(|&&x| x > 0.0).count();
            let mut classes: Vec<usize> = views[ix].detections.iter().map(|d| d.class).collect();
            classes.sort();
            classes.dedup();
            assert_eq!(n_cls, classes.len());
            // Room here: one-hot of the rooms file's label.
            let here = &row[VIEW_DIM + 2 * MINILM_DIM + COCO_CLASSES.len()..][..NUM_ROOMS];
            match room {
                Some(r) => assert!(here[r as usize] == 1.0 && here.iter().sum::<f32>() == 1.0),
                None => assert!(here.iter().all(|&x| x == 0.0)),
            }
        }
        // Room of the candidate each view leads to.
        for c in scan.candidates(i) {
            let row = &o.views[c.view * CAPTION_VIEW_DIM..(c.view + 1) * CAPTION_VIEW_DIM];
            let next =
                &row[VIEW_DIM + 2 * MINILM_DIM + COCO_CLASSES.len() + NUM_ROOMS..][..NUM_ROOMS];
            let nearest = scan
                .candidates(i)
                .into_iter()
                .filter(|d| d.view == c.view)
                .min_by(|a, b| a.distance.total_cmp(&b.distance))
                .unwrap();
            if let Some(r) = rooms
                .room(SCAN, &scan.viewpoint(nearest.viewpoint).id)
                .unwrap()
            {
                assert_eq!(next[r as usize], 1.0, "vp {vp} view {}", c.view);
                checked_next_room += 1;
            }
        }
        // Grid slots: the semantic slots first, then detections, then 12 view captions.
        let n_sem = s.patches.len();
        let n_det: usize = views.iter().map(|v| v.detections.len()).sum();
        assert_eq!(
            o.patches.len(),
            n_sem + n_det.min(vln_semantic::DETECTION_SLOTS) + 12
        );
        for k in 0..n_sem {
            let row = &o.patches.feats[k * CAPTION_GRID_DIM..(k + 1) * CAPTION_GRID_DIM];
            assert_eq!(
                &row[..GRID_DIM],
                &s.patches.feats[k * GRID_DIM..(k + 1) * GRID_DIM]
            );
            assert_eq!(&row[GRID_DIM..], &[1.0, 0.0, 0.0, 1.0]);
        }
        let pos = scan.viewpoint(i).pos;
        for k in n_sem..o.patches.len() {
            let row = &o.patches.feats[k * CAPTION_GRID_DIM..(k + 1) * CAPTION_GRID_DIM];
            let kind = &row[GRID_DIM..GRID_DIM + 3];
            assert!(kind == [0.0, 1.0, 0.0] || kind == [0.0, 0.0, 1.0]);
            let dist = row[MINILM_DIM + 1];
            let [x, y] = o.patches.xy[k];
            let r = ((x as f64 - pos.x).powi(2) + (y as f64 - pos.y).powi(2)).sqrt();
            assert!(
                (r - dist as f64).abs() < 1e-3 && (0.5..=8.0).contains(&dist),
                "slot {k}: {r} vs {dist}"
            );
        }
        // The last slot is view 23's caption, placed along heading 330°.
        let last = o.patches.len() - 1;
        let [x, y] = o.patches.xy[last];
        let heading = ((x as f64 - pos.x).atan2(y as f64 - pos.y)).to_degrees();
        assert!((heading + 30.0).abs() < 0.01, "heading {heading}");
        let e = &o.patches.feats[last * CAPTION_GRID_DIM..last * CAPTION_GRID_DIM + MINILM_DIM];
        let want = enc
            .sentence_embeddings(&[views[23].caption.as_str()])
            .unwrap()
            .remove(0);
        assert!(cos(e, &want) > 0.9999);
        assert_eq!(o.objects, s.objects);
    }
    assert!(checked_next_room > 0);
}

#[test]
fn a_rebuild_reuses_every_embedding_and_gives_the_same_bytes() {
    let (dir, _, cap) = caches();
    let copy = dir.path().join("copy.safetensors");
    std::fs::copy(cap, &copy).unwrap();
    let rep = build_caption_cache(
        &data(),
        &encoder_dir(),
        &copy,
        Some(&[SCAN.into()]),
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(rep.reused, rep.stats.sentences);
    assert!(std::fs::read(cap).unwrap() == std::fs::read(&copy).unwrap());
}

/// A data folder of symlinks to the shared one, with `captions/` and `rooms/` as given.
fn data_copy(dir: &Path, caption: &[u8], rooms: Option<&[u8]>) -> DataDir {
    let real = data();
    for sub in ["connectivity", "REVERIE", "R2R"] {
        std::os::unix::fs::symlink(real.root().join(sub), dir.join(sub)).unwrap();
    }
    std::fs::create_dir_all(dir.join("captions")).unwrap();
    std::fs::write(dir.join("captions").join(format!("{SCAN}.json")), caption).unwrap();
    std::fs::create_dir_all(dir.join("rooms")).unwrap();
    match rooms {
        Some(r) => std::fs::write(dir.join("rooms/vp2room_label.json"), r).unwrap(),
        None => std::os::unix::fs::symlink(real.rooms_file(), dir.join("rooms/vp2room_label.json"))
            .unwrap(),
    }
    DataDir::at(dir).unwrap()
}

#[test]
fn missing_truncated_or_garbled_files_are_named() {
    let real = std::fs::read(data().captions_file(SCAN)).unwrap();
    let build = |d: &DataDir| {
        build_caption_cache(
            d,
            &encoder_dir(),
            &d.root().join("c.safetensors"),
            Some(&[SCAN.into()]),
            &mut |_, _| {},
        )
        .expect_err("must fail")
        .to_string()
    };
    let t = tempfile::tempdir().unwrap();
    let e = build(&data_copy(t.path(), &real[..real.len() / 2], None));
    assert!(
        e.contains(&format!("captions/{SCAN}.json")) && e.contains("line"),
        "{e}"
    );

    let t = tempfile::tempdir().unwrap();
    let text = String::from_utf8(real.clone()).unwrap().replacen(
        "\"confidence\": \"",
        "\"confidence\": \"x",
        1,
    );
    let e = build(&data_copy(t.path(), text.as_bytes(), None));
    assert!(
        e.contains(&format!("captions/{SCAN}.json"))
            && e.contains("detection 0")
            && e.contains("confidence"),
        "{e}"
    );

    // A viewpoint of the graph without captions.
    let t = tempfile::tempdir().unwrap();
    let mut v: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&real).unwrap();
    let gone = v.keys().next().unwrap().clone();
    v.remove(&gone);
    let e = build(&data_copy(t.path(), &serde_json::to_vec(&v).unwrap(), None));
    assert!(
        e.contains(&format!("no captions for viewpoint {gone}")),
        "{e}"
    );

    let t = tempfile::tempdir().unwrap();
    let e = build(&data_copy(t.path(), &real, Some(br#"{"pano_info": {}}"#)));
    assert!(
        e.contains("vp2room_label.json") && e.contains(&format!("no room label for scan {SCAN}")),
        "{e}"
    );

    let t = tempfile::tempdir().unwrap();
    let d = data_copy(t.path(), &real, None);
    std::fs::remove_file(d.root().join("captions").join(format!("{SCAN}.json"))).unwrap();
    let e = build(&d);
    assert!(
        e.contains("per-view captions") && e.contains(&format!("captions/{SCAN}.json")),
        "{e}"
    );
}

#[test]
fn a_semantic_cache_missing_a_viewpoint_is_refused() {
    let (dir, _, cap) = caches();
    let other = build_cache(
        &data(),
        &encoder_dir(),
        &dir.path().join("other-sem.safetensors"),
        &BuildOptions {
            scans: Some(vec!["2azQ1b91cZZ".into()]),
            ..Default::default()
        },
    )
    .unwrap();
    let e = CaptionFeatures::open(&other.path, cap)
        .err()
        .expect("must fail")
        .to_string();
    assert!(
        e.contains(&format!("scan {SCAN}")) && e.contains("not in the semantic cache"),
        "{e}"
    );
}

#[test]
fn without_rooms_only_the_room_columns_are_zero() {
    let (_, sem, cap) = caches();
    let with = CaptionFeatures::open(sem, cap).unwrap();
    let without = CaptionFeatures::open(sem, cap).unwrap().without_rooms();
    assert_ne!(with.setting(), without.setting());
    let scan = vln_scans::Scan::load(&data().connectivity_file(SCAN), SCAN).unwrap();
    let rooms0 = VIEW_DIM + 2 * MINILM_DIM + COCO_CLASSES.len();
    let mut nonzero = 0;
    for i in 0..scan.len() {
        let vp = &scan.viewpoint(i).id;
        let (a, b) = (
            with.observe(SCAN, vp).unwrap(),
            without.observe(SCAN, vp).unwrap(),
        );
        assert_eq!(a.patches, b.patches);
        for ix in 0..36 {
            let (ra, rb) = (
                &a.views[ix * CAPTION_VIEW_DIM..(ix + 1) * CAPTION_VIEW_DIM],
                &b.views[ix * CAPTION_VIEW_DIM..(ix + 1) * CAPTION_VIEW_DIM],
            );
            assert_eq!(ra[..rooms0], rb[..rooms0]);
            assert_eq!(ra[rooms0 + 2 * NUM_ROOMS..], rb[rooms0 + 2 * NUM_ROOMS..]);
            assert!(rb[rooms0..rooms0 + 2 * NUM_ROOMS].iter().all(|&x| x == 0.0));
            nonzero += ra[rooms0..rooms0 + 2 * NUM_ROOMS]
                .iter()
                .filter(|&&x| x != 0.0)
                .count();
        }
    }
    assert!(nonzero > 0);
}

/// Observes every viewpoint of the test scan with the whole setting and with `without`, which
/// must differ from it exactly so: in each view row the columns of `zeroed` are 0 and the rest
/// equal; the grid slots of kind `kind` (0 REVERIE object, 1 detection, 2 view caption) are left
/// out and the others kept, in order; the object candidates are the same. Returns how many view
/// rows had a non-zero `zeroed` column and how many slots went, so a caller can check the
/// setting took something away.
fn check_left_out(
    without: &CaptionFeatures,
    zeroed: &[std::ops::Range<usize>],
    kind: usize,
) -> (usize, usize) {
    let (_, sem, cap) = caches();
    let with = CaptionFeatures::open(sem, cap).unwrap();
    assert_ne!(with.setting(), without.setting());
    let scan = vln_scans::Scan::load(&data().connectivity_file(SCAN), SCAN).unwrap();
    let slot_kind =
        |p: &vln_observe::Patches, k: usize| p.feats[k * CAPTION_GRID_DIM + GRID_DIM + kind];
    let is_zeroed = |c: usize| zeroed.iter().any(|r| r.contains(&c));
    let (mut dropped_cols, mut dropped_slots) = (0, 0);
    for i in 0..scan.len() {
        let vp = &scan.viewpoint(i).id;
        let (a, b) = (
            with.observe(SCAN, vp).unwrap(),
            without.observe(SCAN, vp).unwrap(),
        );
        for ix in 0..36 {
            let (ra, rb) = (
                &a.views[ix * CAPTION_VIEW_DIM..(ix + 1) * CAPTION_VIEW_DIM],
                &b.views[ix * CAPTION_VIEW_DIM..(ix + 1) * CAPTION_VIEW_DIM],
            );
            let mut any = false;
            for c in 0..CAPTION_VIEW_DIM {
                if is_zeroed(c) {
                    assert_eq!(rb[c], 0.0, "{vp} view {ix} column {c}");
                    any |= ra[c] != 0.0;
                } else {
                    assert_eq!(ra[c], rb[c], "{vp} view {ix} column {c}");
                }
            }
            dropped_cols += any as usize;
        }
        let na = a.patches.valid.len();
        let nb = b.patches.valid.len();
        let gone = (0..na).filter(|&k| slot_kind(&a.patches, k) == 1.0).count();
        assert!(
            (0..nb).all(|k| slot_kind(&b.patches, k) == 0.0),
            "{vp}: a slot of kind {kind} is left"
        );
        assert_eq!(nb, na - gone, "{vp}: only the slots of kind {kind} go");
        let keep: Vec<usize> = (0..na)
            .filter(|&k| slot_kind(&a.patches, k) == 0.0)
            .collect();
        for (kb, &ka) in keep.iter().enumerate() {
            assert_eq!(
                a.patches.feats[ka * CAPTION_GRID_DIM..(ka + 1) * CAPTION_GRID_DIM],
                b.patches.feats[kb * CAPTION_GRID_DIM..(kb + 1) * CAPTION_GRID_DIM]
            );
            assert_eq!(a.patches.xy[ka], b.patches.xy[kb]);
        }
        assert_eq!(a.objects, b.objects, "{vp}: object candidates");
        dropped_slots += gone;
    }
    (dropped_cols, dropped_slots)
}

#[test]
fn without_crop_captions_drops_the_crop_mean_and_the_detection_slots() {
    let (_, sem, cap) = caches();
    let without = CaptionFeatures::open(sem, cap)
        .unwrap()
        .without_crop_captions();
    let crops = VIEW_DIM + MINILM_DIM..VIEW_DIM + 2 * MINILM_DIM;
    let (cols, slots) = check_left_out(&without, &[crops], 1);
    assert!(cols > 0 && slots > 0);
}

#[test]
fn every_caption_setting_name_parses_back_to_its_parts() {
    use vln_semantic::CaptionParts;
    let names: Vec<&str> = CaptionParts::names().collect();
    assert_eq!(names.len(), 8);
    for n in &names {
        let p = CaptionParts::from_name(n).unwrap();
        assert_eq!(p.name(), *n);
    }
    assert_eq!(CaptionParts::from_name("captions"), Some(CaptionParts::ALL));
    assert_eq!(
        CaptionParts::from_name("captions-nocrops-noobjects"),
        Some(CaptionParts {
            rooms: true,
            crops: false,
            objects: false
        })
    );
    assert_eq!(CaptionParts::from_name("captions-noobjects-nocrops"), None);
    assert_eq!(CaptionParts::from_name("semantic"), None);
    assert_eq!(CaptionParts::from_name("captions-"), None);
}

#[test]
fn without_objects_drops_the_object_columns_and_slots_only() {
    use vln_semantic::CaptionParts;
    let (_, sem, cap) = caches();
    let without = CaptionFeatures::open(sem, cap)
        .unwrap()
        .with_parts(CaptionParts::from_name("captions-noobjects").unwrap());
    assert!(
        without.setting().contains("captions-noobjects"),
        "{}",
        without.setting()
    );
    // Object names and the nearest one's scalars, and the weight sum; the navigable columns
    // between them stay.
    let names = 0..2 * MINILM_DIM + 3;
    let (cols, slots) = check_left_out(&without, &[names, VIEW_DIM - 1..VIEW_DIM], 0);
    assert!(cols > 0 && slots > 0);
}
