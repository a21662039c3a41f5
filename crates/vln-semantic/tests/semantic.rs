//! Tests on the real data (../shared): cache determinism, observe(), errors.
//! They fail, not skip, when the shared files are missing.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use vln_observe::ObservationSource;
use vln_semantic::{build_cache, BuildOptions, SemanticFeatures, GRID_DIM, OBJ_DIM, VIEW_DIM};

const SCAN: &str = "17DRP5sb8fy";

mod common;
use common::{data, encoder_dir};

fn opts() -> BuildOptions {
    BuildOptions {
        scans: Some(vec![SCAN.into()]),
        ..Default::default()
    }
}

/// One cache of the test scan, built once per test binary.
fn cache() -> &'static (tempfile::TempDir, PathBuf) {
    static C: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    C.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let rep = build_cache(&data(), &encoder_dir(), dir.path(), &opts()).unwrap();
        eprintln!("{}", serde_json::to_string_pretty(&rep).unwrap());
        let p = rep.path.clone();
        (dir, p)
    })
}

#[test]
fn build_is_deterministic() {
    let (_, first) = cache();
    let dir = tempfile::tempdir().unwrap();
    let again = build_cache(
        &data(),
        &encoder_dir(),
        &dir.path().join("again.safetensors"),
        &opts(),
    )
    .unwrap();
    let (a, b) = (
        std::fs::read(first).unwrap(),
        std::fs::read(&again.path).unwrap(),
    );
    assert!(
        a == b,
        "two builds differ ({} vs {} bytes)",
        a.len(),
        b.len()
    );
}

#[test]
fn observe_real_scan() {
    let (_, path) = cache();
    let f = SemanticFeatures::open(path).unwrap();
    assert!(f.setting().contains("semantic perception"));
    assert_eq!(
        (f.view_dim(), f.grid_dim(), f.obj_dim()),
        (VIEW_DIM, GRID_DIM, Some(OBJ_DIM))
    );
    let vps = f.viewpoints(SCAN).unwrap().to_vec();
    let scan = vln_scans::Scan::load(&data().connectivity_file(SCAN), SCAN).unwrap();
    assert_eq!(vps.len(), scan.len());
    let (mut with_slots, mut slots, mut objs, mut with_nav_view) = (0, 0, 0, 0);
    let t = std::time::Instant::now();
    let mut obs = Vec::new();
    for vp in &vps {
        obs.push(f.observe(SCAN, vp).unwrap());
    }
    let per_call = t.elapsed().as_secs_f64() * 1e6 / vps.len() as f64;
    for (i, (vp, o)) in vps.iter().zip(&obs).enumerate() {
        assert_eq!(o.views.len(), 36 * VIEW_DIM);
        assert!(o
            .views
            .iter()
            .chain(&o.patches.feats)
            .all(|x| x.is_finite()));
        assert_eq!(o.patches.feats.len(), o.patches.len() * GRID_DIM);
        assert!(o.patches.valid.iter().all(|&v| v));
        let ob = o.objects.as_ref().unwrap();
        assert_eq!(ob.feats.len(), ob.len() * OBJ_DIM);
        assert!(ob.len() <= 20 && o.patches.len() <= 40);
        with_slots += usize::from(!o.patches.is_empty());
        slots += o.patches.len();
        objs += ob.len();
        // Every navigable neighbour's view is flagged navigable with the right distance.
        let idx = scan.index_of(vp).unwrap();
        assert_eq!(idx, i);
        for c in scan.candidates(idx) {
            let row = &o.views[c.view * VIEW_DIM + 768..(c.view + 1) * VIEW_DIM];
            assert_eq!(row[3], 1.0, "{vp}: view {} navigable", c.view);
            assert!(row[4] <= c.distance as f32 + 1e-4);
        }
        with_nav_view += usize::from(!scan.candidates(idx).is_empty());
    }
    let n = vps.len();
    eprintln!(
        "{SCAN}: {n} viewpoints, {with_slots} with slots, {:.1} slots, {:.1} REVERIE objects per viewpoint, observe {per_call:.1} µs/call",
        slots as f64 / n as f64,
        objs as f64 / n as f64
    );
    assert!(
        with_slots * 10 >= n * 9,
        "only {with_slots}/{n} viewpoints have a slot"
    );
    assert_eq!(with_nav_view, n);
    // Grid slot of a known object sits at its objpos xy; the pooled view holds its embedding.
    let o = &obs[0];
    let k = o.patches.len();
    assert!(k > 0);
    let cam = f.camera_position(SCAN, &vps[0]).unwrap();
    let d = o.patches.feats[GRID_DIM - 1];
    let xy = o.patches.xy[0];
    let horiz = ((xy[0] - cam[0]).powi(2) + (xy[1] - cam[1]).powi(2)).sqrt();
    assert!(
        horiz <= d + 1e-4,
        "slot xy is within its distance of the camera"
    );
    // Reading twice gives the same observation.
    assert_eq!(f.observe(SCAN, &vps[3]).unwrap(), obs[3]);
}

#[test]
fn errors_name_the_item() {
    let (_, path) = cache();
    let f = SemanticFeatures::open(path).unwrap();
    let e = f.observe("NOSCAN", "x").unwrap_err().to_string();
    assert!(e.contains("NOSCAN"), "{e}");
    let e = f.observe(SCAN, "deadbeef").unwrap_err().to_string();
    assert!(e.contains("deadbeef") && e.contains(SCAN), "{e}");

    let e = SemanticFeatures::open(Path::new("/nonexistent/cache.safetensors"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("/nonexistent/cache.safetensors"), "{e}");

    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"not a safetensors file at all").unwrap();
    let e = SemanticFeatures::open(&junk).err().unwrap().to_string();
    assert!(e.contains("junk.safetensors"), "{e}");

    // A safetensors file without the index.
    let other = dir.path().join("other.safetensors");
    let x = [0u8; 4];
    let v = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![1], &x).unwrap();
    std::fs::write(&other, safetensors::serialize([("x", v)], None).unwrap()).unwrap();
    let e = SemanticFeatures::open(&other).err().unwrap().to_string();
    assert!(
        e.contains("other.safetensors") && e.contains("dart_vln.semantic"),
        "{e}"
    );

    // A NaN in the name embeddings.
    let mut bytes = std::fs::read(path).unwrap();
    let (n, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let start = 8 + n + meta.info("names.emb").unwrap().data_offsets.0 + 4 * 5;
    bytes[start..start + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let nan = dir.path().join("nan.safetensors");
    std::fs::write(&nan, &bytes).unwrap();
    let e = SemanticFeatures::open(&nan).err().unwrap().to_string();
    assert!(e.contains("names.emb") && e.contains("non-finite"), "{e}");

    // Truncated file.
    let cut = dir.path().join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    assert!(SemanticFeatures::open(&cut).is_err());

    // Detections are refused with a reason.
    let e = build_cache(
        &data(),
        &encoder_dir(),
        dir.path(),
        &BuildOptions {
            detections: true,
            ..opts()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("detections"), "{e}");
}
