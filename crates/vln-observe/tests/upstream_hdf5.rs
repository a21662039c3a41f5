//! `UpstreamFeatures` over small HDF5 files of the real shapes, written with hdf5-pure.

mod fixture;
use fixture::*;
use hdf5_pure::{AttrValue, FileBuilder};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use vln_observe::hdf5::{project_patches, UpstreamFeatures, UpstreamOptions, DEFAULT_OBJECT_FILE};
use vln_observe::{ObservationSource, ObserveError};
use vln_scans::{ScanError, ScanSet};

// ---------------------------------------------------------------------------------------------
// Content

#[test]
fn views_keep_the_first_768_columns() {
    let spec = Spec::new();
    let (dir, truth) = setup(&spec);
    let src = open(dir.path(), UpstreamOptions::default());
    assert_eq!(src.view_dim(), 768);
    for &(scan, vp, _) in &spec.vps {
        let obs = src.observe(scan, vp).unwrap();
        let t = &truth.views[&key(scan, vp)];
        assert_eq!(obs.view_dim, 768);
        assert_eq!(obs.views.len(), 36 * 768);
        for v in 0..36 {
            assert_eq!(
                &obs.views[v * 768..(v + 1) * 768],
                &t[v * 1768..v * 1768 + 768],
                "{scan}_{vp} view {v}"
            );
        }
    }
    // A configurable width.
    let src = open(
        dir.path(),
        UpstreamOptions {
            view_dim: 16,
            ..UpstreamOptions::default()
        },
    );
    let obs = src.observe("scanA", "vp1").unwrap();
    let t = &truth.views["scanA_vp1"];
    assert_eq!(obs.views.len(), 36 * 16);
    assert_eq!(&obs.views[35 * 16..], &t[35 * 1768..35 * 1768 + 16]);
}

#[test]
fn grid_drops_cls_and_orders_patches_view_major() {
    let spec = Spec::new();
    assert!(spec.grid_f16, "upstream clip_p32 is float16");
    let (dir, truth) = setup(&spec);
    let src = open(dir.path(), UpstreamOptions::default());
    let obs = src.observe("scanA", "vp2").unwrap();
    let t = &truth.grid["scanA_vp2"];
    let p = &obs.patches;
    assert_eq!((p.len(), p.dim, p.feats.len()), (588, 768, 588 * 768));
    assert!(
        !p.feats.contains(&100.0),
        "a CLS token leaked into the patches"
    );
    for v in 0..12 {
        for r in 0..7 {
            for c in 0..7 {
                let i = v * 49 + r * 7 + c;
                let token = 1 + r * 7 + c;
                let want = &t[(v * 50 + token) * 768..(v * 50 + token + 1) * 768];
                assert_eq!(
                    &p.feats[i * 768..(i + 1) * 768],
                    want,
                    "view {v} patch ({r},{c})"
                );
            }
        }
    }
}

#[test]
fn f32_grid_features_and_narrow_grid_dim() {
    let spec = Spec {
        grid_f16: false,
        grid_width: 800,
        ..Spec::new()
    };
    let (dir, truth) = setup(&spec);
    let src = open(
        dir.path(),
        UpstreamOptions {
            grid_dim: 768,
            ..UpstreamOptions::default()
        },
    );
    let obs = src.observe("scanB", "vp0").unwrap();
    let t = &truth.grid["scanB_vp0"];
    // Patch (view 11, row 6, col 6) = token 49 of view 11.
    let i = 11 * 49 + 48;
    assert_eq!(
        &obs.patches.feats[i * 768..(i + 1) * 768],
        &t[(11 * 50 + 49) * 800..(11 * 50 + 49) * 800 + 768]
    );
}

#[test]
fn patches_are_projected_with_depth() {
    let spec = Spec::new();
    let (dir, _) = setup(&spec);
    let src = open(dir.path(), UpstreamOptions::default());
    let (x0, y0) = (1.5, -2.0);
    let obs = src.observe("scanA", "vp0").unwrap();
    let p = &obs.patches;
    let at = |v: usize, r: usize, c: usize| (p.xy[v * 49 + r * 7 + c], p.valid[v * 49 + r * 7 + c]);
    // View 12+3 faces east: the centre column at 2 m is 2 m east of the viewpoint, on every row.
    for r in 0..7 {
        let (xy, ok) = at(3, r, 3);
        assert!(ok);
        assert!(
            close(xy[0], x0 + 2.0) && close(xy[1], y0),
            "east centre r={r}: {xy:?}"
        );
    }
    // View 12+0 faces north (+y).
    let (xy, _) = at(0, 0, 3);
    assert!(close(xy[0], x0) && close(xy[1], y0 + 2.0), "{xy:?}");
    // View 12+6 faces south.
    let (xy, _) = at(6, 4, 3);
    assert!(close(xy[0], x0) && close(xy[1], y0 - 2.0), "{xy:?}");
    // Off-centre: lateral = 2·(6/7)·tan 30° for column 6 (right-hand edge).
    let lat = 2.0 * (6.0 / 7.0) * (30f64).to_radians().tan();
    let (xy, _) = at(0, 1, 6); // facing north, right is east
    assert!(close(xy[0], x0 + lat) && close(xy[1], y0 + 2.0), "{xy:?}");
    let (xy, _) = at(3, 1, 6); // facing east, right is south
    assert!(close(xy[0], x0 + 2.0) && close(xy[1], y0 - lat), "{xy:?}");
    let (xy, _) = at(3, 1, 0); // facing east, left (column 0) is north
    assert!(close(xy[0], x0 + 2.0) && close(xy[1], y0 + lat), "{xy:?}");
    // View 12+1 (30°): centre at (2 sin 30°, 2 cos 30°).
    let (xy, _) = at(1, 5, 3);
    assert!(
        close(xy[0], x0 + 1.0) && close(xy[1], y0 + 3f64.sqrt()),
        "{xy:?}"
    );
}

#[test]
fn zero_depth_patches_are_invalid() {
    let spec = Spec::new();
    let (dir, _) = setup(&spec);
    let src = open(dir.path(), UpstreamOptions::default());
    let obs = src.observe("scanA", "vp1").unwrap();
    let invalid: Vec<usize> = (0..588).filter(|&i| !obs.patches.valid[i]).collect();
    // Only horizon view 5, patch row 2, column 4 (pixel row 45, col 81) has depth 0 at a sample.
    assert_eq!(invalid, vec![5 * 49 + 2 * 7 + 4]);
    // Its position is the viewpoint itself (d = 0), as upstream computes it.
    assert_eq!(obs.patches.xy[5 * 49 + 2 * 7 + 4], [10.0, 20.0]);
}

/// Depth that grows with the pixel row and is constant along columns, so the row/column roles
/// of the sample are visible in the projected distance.
fn depth_by_row(w_abs: usize, row: usize, col: usize) -> u16 {
    if (12..24).contains(&w_abs) {
        4000 + 100 * row as u16
    } else {
        let _ = col;
        1
    }
}

#[test]
fn depth_rows_and_columns_follow_the_spec() {
    let spec = Spec {
        depth_fn: depth_by_row,
        ..Spec::new()
    };
    let (dir, _) = setup(&spec);
    let src = open(dir.path(), UpstreamOptions::default());
    let obs = src.observe("scanB", "vp0").unwrap();
    for r in 0..7 {
        let d = (4000.0 + 100.0 * (9 + 18 * r) as f64) / 4000.0;
        let xy = obs.patches.xy[r * 7 + 3]; // view 0 faces north, centre column
        assert!(
            close(xy[0], 0.0) && close(xy[1], d),
            "patch row {r}: {xy:?}, want d = {d}"
        );
        // And the lateral offset of column 0 scales with the same row's depth.
        let xy = obs.patches.xy[r * 7];
        let lat = d * (-6.0 / 7.0) * (30f64).to_radians().tan();
        assert!(
            close(xy[0], lat) && close(xy[1], d),
            "patch row {r} col 0: {xy:?}"
        );
    }
}

#[test]
fn both_depth_layouts_agree() {
    let mut got = Vec::new();
    for layout in [DepthLayout::V36x4, DepthLayout::V12x3, DepthLayout::V36Flat] {
        let spec = Spec {
            depth: layout,
            ..Spec::new()
        };
        let (dir, _) = setup(&spec);
        let src = open(dir.path(), UpstreamOptions::default());
        let obs = src.observe("scanA", "vp0").unwrap();
        // Every valid patch is exactly 2 m from the viewpoint along the view axis (horizon
        // views; the non-horizon 1 m would show here).
        let p = &obs.patches;
        for v in 0..12 {
            let a = (v as f64 * 30.0).to_radians();
            let (xy, ok) = (p.xy[v * 49 + 3], p.valid[v * 49 + 3]);
            assert!(ok);
            assert!(
                close(xy[0], 1.5 + 2.0 * a.sin()) && close(xy[1], -2.0 + 2.0 * a.cos()),
                "view {v}: {xy:?}"
            );
        }
        got.push((p.xy.clone(), p.valid.clone()));
    }
    assert_eq!(got[0], got[1]);
    assert_eq!(got[0], got[2]);
}

#[test]
fn project_patches_by_hand() {
    let mut depth = vec![8000u16; 588];
    depth[3 * 49 + 3] = 4000; // view 3 (east), row 0, column 3: 1 m
    depth[7] = 0;
    let (xy, valid) = project_patches(&depth, [5.0, 6.0]);
    assert!(close(xy[3 * 49 + 3][0], 6.0) && close(xy[3 * 49 + 3][1], 6.0));
    assert!(close(xy[3 * 49 + 10][0], 7.0) && close(xy[3 * 49 + 10][1], 6.0)); // row 1, col 3: 2 m
    assert!(!valid[7] && valid.iter().filter(|v| !**v).count() == 1);
}

#[test]
fn chunked_gzip_files_read_the_same() {
    let (d1, _) = setup(&Spec::new());
    let (d2, _) = setup(&Spec {
        chunked: true,
        ..Spec::new()
    });
    let a = open(d1.path(), with_objects());
    let b = open(d2.path(), with_objects());
    let lazy = UpstreamOptions {
        index_on_open: false,
        ..with_objects()
    };
    let (a_lazy, b_lazy) = (open(d1.path(), lazy.clone()), open(d2.path(), lazy));
    for &(scan, vp, _) in &Spec::new().vps {
        let want = a.observe(scan, vp).unwrap();
        assert_eq!(want, b.observe(scan, vp).unwrap(), "{scan}_{vp}");
        assert_eq!(want, a_lazy.observe(scan, vp).unwrap(), "{scan}_{vp}");
        assert_eq!(want, b_lazy.observe(scan, vp).unwrap(), "{scan}_{vp}");
    }
    assert_eq!(a.index_all().unwrap(), [4, 4, 4, 3]);
}

#[test]
fn objects_and_their_attributes() {
    let spec = Spec::new();
    let (dir, truth) = setup(&spec);
    let src = open(dir.path(), with_objects());
    assert_eq!(src.obj_dim(), Some(768));
    assert!(src.setting().contains("REVERIE objects"));
    // 25 objects on file, 20 kept.
    let o = src.observe("scanA", "vp0").unwrap().objects.unwrap();
    let (feats, dirs, sizes, ids) = &truth.objects["scanA_vp0"];
    assert_eq!((o.len(), o.dim, o.feats.len()), (20, 768, 20 * 768));
    for j in 0..20 {
        assert_eq!(
            &o.feats[j * 768..(j + 1) * 768],
            &feats[j * 1768..j * 1768 + 768],
            "object {j}"
        );
        assert_eq!(
            o.directions[j],
            [dirs[2 * j] as f32, dirs[2 * j + 1] as f32]
        );
        assert_eq!(o.sizes[j], [sizes[2 * j] as f32, sizes[2 * j + 1] as f32]);
    }
    assert_eq!(o.ids, ids[..20].to_vec());
    // Fewer than the cap: all kept.
    let o = src.observe("scanA", "vp1").unwrap().objects.unwrap();
    assert_eq!(o.ids, vec!["100", "101", "102"]);
    // No entry in the object file: no objects (upstream ObjectFeatureDB gives zero rows).
    let o = src.observe("scanA", "vp2").unwrap().objects.unwrap();
    assert!(o.is_empty() && o.feats.is_empty() && o.dim == 768);
    // A smaller cap.
    let src = open(
        dir.path(),
        UpstreamOptions {
            max_objects: 2,
            ..with_objects()
        },
    );
    assert_eq!(
        src.observe("scanA", "vp0").unwrap().objects.unwrap().ids,
        vec!["100", "101"]
    );
    // Without an object file configured, no objects at all.
    let src = open(dir.path(), UpstreamOptions::default());
    assert_eq!(src.obj_dim(), None);
    assert!(src.observe("scanA", "vp0").unwrap().objects.is_none());
    assert!(!src.setting().contains("objects"));
    assert!(src
        .setting()
        .starts_with("image features (upstream GridMM HDF5"));
}

#[test]
fn integer_object_ids() {
    let dir = tempfile::tempdir().unwrap();
    let spec = Spec {
        objects: None,
        ..Spec::new()
    };
    write_fixture(dir.path(), &spec);
    let mut fo = FileBuilder::new();
    put(
        &mut fo,
        "scanA_vp0",
        &[2, 768],
        Data::F32(&[0.5; 2 * 768]),
        false,
    )
    .set_attr("directions", AttrValue::F64Array(vec![0.1, 0.2, 0.3, 0.4]))
    .set_attr("sizes", AttrValue::F64Array(vec![10.0, 20.0, 30.0, 40.0]))
    .set_attr("obj_ids", AttrValue::I64Array(vec![7, 1234]));
    fo.write(dir.path().join("objs.h5")).unwrap();
    let src = open(
        dir.path(),
        UpstreamOptions {
            object_file: Some("objs.h5".into()),
            ..Default::default()
        },
    );
    let o = src.observe("scanA", "vp0").unwrap().objects.unwrap();
    assert_eq!(o.ids, vec!["7", "1234"]);
    assert_eq!(o.sizes, vec![[10.0, 20.0], [30.0, 40.0]]);
    assert_eq!(o.directions, vec![[0.1, 0.2], [0.3, 0.4]]);
}

#[test]
fn positions_from_the_connectivity_graph() {
    let spec = Spec {
        info: false,
        ..Spec::new()
    };
    let (dir, _) = setup(&spec);
    let conn = tempfile::tempdir().unwrap();
    write_connectivity(conn.path(), &spec);
    // No viewpoint_info.json and no graph: refused at open, naming the file.
    let err = UpstreamFeatures::open(dir.path(), UpstreamOptions::default()).unwrap_err();
    assert!(
        matches!(&err, ObserveError::Io { path, .. } if path.ends_with("viewpoint_info.json")),
        "{err}"
    );
    let scans = Arc::new(ScanSet::new(conn.path()));
    let src = open(
        dir.path(),
        UpstreamOptions {
            scans: Some(scans),
            ..Default::default()
        },
    );
    assert_eq!(src.position("scanA", "vp1").unwrap(), [10.0, 20.0, 0.0]);
    let obs = src.observe("scanA", "vp1").unwrap();
    assert!(
        close(obs.patches.xy[3 * 49 + 3][0], 12.0) && close(obs.patches.xy[3 * 49 + 3][1], 20.0)
    );
    // Unknown viewpoint / scan in the graph.
    let err = src.observe("scanA", "nope").unwrap_err();
    assert!(
        matches!(&err, ObserveError::Scan(ScanError::UnknownViewpoint { viewpoint, .. }) if viewpoint == "nope"),
        "{err}"
    );
    assert!(err.to_string().contains("nope"));
    let err = src.observe("scanZ", "vp0").unwrap_err();
    assert!(
        matches!(&err, ObserveError::Scan(ScanError::UnknownScan { scan, .. }) if scan == "scanZ"),
        "{err}"
    );
}

#[test]
fn viewpoint_info_wins_and_the_graph_fills_gaps() {
    let spec = Spec::new();
    let (dir, _) = setup(&spec);
    // The graph places scanA_vp1 elsewhere; the info file must win.
    let moved = Spec {
        vps: vec![
            ("scanA", "vp1", [99.0, 99.0, 9.0]),
            ("scanA", "extra", [7.0, 8.0, 9.0]),
        ],
        ..Spec::new()
    };
    let conn = tempfile::tempdir().unwrap();
    write_connectivity(conn.path(), &moved);
    let src = open(
        dir.path(),
        UpstreamOptions {
            scans: Some(Arc::new(ScanSet::new(conn.path()))),
            ..Default::default()
        },
    );
    assert_eq!(src.position("scanA", "vp1").unwrap(), [10.0, 20.0, 0.0]);
    assert_eq!(src.position("scanA", "extra").unwrap(), [7.0, 8.0, 9.0]);
    // The observation says where its patches were placed from: the navigator centres the
    // egocentric grid there, not on the graph's pose.
    assert_eq!(
        src.observe("scanA", "vp1").unwrap().origin,
        Some([10.0, 20.0, 0.0])
    );
    // Info only: an unknown viewpoint is named.
    let src = open(dir.path(), UpstreamOptions::default());
    let err = src.observe("scanA", "ghost").unwrap_err();
    assert!(
        matches!(&err, ObserveError::Scan(ScanError::UnknownViewpoint { scan, viewpoint }) if scan == "scanA" && viewpoint == "ghost"),
        "{err}"
    );
}

// ---------------------------------------------------------------------------------------------
// Errors

fn expect_names(err: &ObserveError, items: &[&str]) {
    let msg = err.to_string();
    for it in items {
        assert!(msg.contains(it), "error {msg:?} does not name {it:?}");
    }
}

#[test]
fn missing_files_are_named() {
    for (file, opts) in [
        (
            "pth_vit_base_patch16_224_imagenet.hdf5",
            UpstreamOptions::default(),
        ),
        ("clip_p32.hdf5", UpstreamOptions::default()),
        ("depth.hdf5", UpstreamOptions::default()),
        (DEFAULT_OBJECT_FILE, with_objects()),
    ] {
        let (dir, _) = setup(&Spec::new());
        std::fs::remove_file(dir.path().join(file)).unwrap();
        let err = UpstreamFeatures::open(dir.path(), opts).unwrap_err();
        assert!(matches!(err, ObserveError::Io { .. }), "{err}");
        expect_names(&err, &[file]);
    }
    // Overridden names are the ones looked for.
    let (dir, _) = setup(&Spec::new());
    let err = UpstreamFeatures::open(
        dir.path(),
        UpstreamOptions {
            depth_file: "my_depth.h5".into(),
            ..Default::default()
        },
    )
    .unwrap_err();
    expect_names(&err, &["my_depth.h5"]);
    // Not an HDF5 file.
    std::fs::write(dir.path().join("clip_p32.hdf5"), b"not hdf5 at all").unwrap();
    let err = UpstreamFeatures::open(dir.path(), UpstreamOptions::default()).unwrap_err();
    expect_names(&err, &["clip_p32.hdf5", "HDF5"]);
}

#[test]
fn renamed_files_are_read() {
    let (dir, truth) = setup(&Spec::new());
    std::fs::rename(dir.path().join("depth.hdf5"), dir.path().join("d.h5")).unwrap();
    std::fs::rename(
        dir.path().join("viewpoint_info.json"),
        dir.path().join("pos.json"),
    )
    .unwrap();
    let src = open(
        dir.path(),
        UpstreamOptions {
            depth_file: "d.h5".into(),
            viewpoint_info: "pos.json".into(),
            ..Default::default()
        },
    );
    let obs = src.observe("scanA", "vp0").unwrap();
    assert_eq!(obs.views[..768], truth.views["scanA_vp0"][..768]);
}

#[test]
fn missing_keys_name_file_and_key() {
    let (dir, _) = setup(&Spec::new());
    // A viewpoint with a position but no features.
    let mut info: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("viewpoint_info.json")).unwrap(),
    )
    .unwrap();
    info["scanA_lonely"] = serde_json::json!({"x": 0.0, "y": 0.0, "z": 0.0});
    std::fs::write(dir.path().join("viewpoint_info.json"), info.to_string()).unwrap();
    for index_on_open in [true, false] {
        let src = open(
            dir.path(),
            UpstreamOptions {
                index_on_open,
                ..Default::default()
            },
        );
        let err = src.observe("scanA", "lonely").unwrap_err();
        assert!(
            matches!(&err, ObserveError::MissingKey { key, .. } if key == "scanA_lonely"),
            "{err}"
        );
        expect_names(
            &err,
            &["pth_vit_base_patch16_224_imagenet.hdf5", "scanA_lonely"],
        );
    }
    // Present in the view file but not in the grid file.
    let spec = Spec::new();
    let (dir, _) = setup(&spec);
    let mut fg = FileBuilder::new();
    fg.create_dataset("other_key").with_u16_data(&[1]);
    fg.write(dir.path().join("clip_p32.hdf5")).unwrap();
    let err = open(dir.path(), UpstreamOptions::default())
        .observe("scanA", "vp0")
        .unwrap_err();
    expect_names(&err, &["clip_p32.hdf5", "scanA_vp0"]);
    assert!(matches!(err, ObserveError::MissingKey { .. }));
}

/// Rewrites one file of a fixture with a single dataset `scanA_vp0`.
fn replace(dir: &Path, file: &str, shape: &[usize], data: Data) -> PathBuf {
    let mut b = FileBuilder::new();
    put(&mut b, "scanA_vp0", shape, data, false);
    let p = dir.join(file);
    b.write(&p).unwrap();
    p
}

#[test]
fn wrong_shapes_say_expected_and_got() {
    let cases: Vec<(&str, Vec<usize>, &str)> = vec![
        (
            "pth_vit_base_patch16_224_imagenet.hdf5",
            vec![36, 512],
            "(36, >=768)",
        ),
        (
            "pth_vit_base_patch16_224_imagenet.hdf5",
            vec![12, 768],
            "(36, >=768)",
        ),
        ("clip_p32.hdf5", vec![12, 49, 768], "(12, >=50, >=768)"),
        ("clip_p32.hdf5", vec![36, 50, 768], "(12, >=50, >=768)"),
        (
            "depth.hdf5",
            vec![36, 64, 64],
            "(36 or 12, 128, 128[, 1]) or (36 or 12, 16384)",
        ),
        (
            "depth.hdf5",
            vec![24, 128, 128, 1],
            "(36 or 12, 128, 128[, 1]) or (36 or 12, 16384)",
        ),
        (
            "depth.hdf5",
            vec![36, 128, 128, 3],
            "(36 or 12, 128, 128[, 1]) or (36 or 12, 16384)",
        ),
        (DEFAULT_OBJECT_FILE, vec![5, 100], "(n_obj, >=768)"),
    ];
    for (file, shape, expected) in cases {
        let (dir, _) = setup(&Spec::new());
        let n: usize = shape.iter().product();
        if file == "depth.hdf5" {
            replace(dir.path(), file, &shape, Data::U16(&vec![8000; n]));
        } else {
            replace(dir.path(), file, &shape, Data::F32(&vec![0.25; n]));
        }
        let err = open(dir.path(), with_objects())
            .observe("scanA", "vp0")
            .unwrap_err();
        match &err {
            ObserveError::Shape {
                path,
                key,
                expected: e,
                got,
            } => {
                assert!(
                    path.ends_with(file) && key == "scanA_vp0" && e == expected && got == &shape,
                    "{err}"
                );
            }
            _ => panic!("{file} {shape:?}: expected a shape error, got {err}"),
        }
        expect_names(&err, &[file, "scanA_vp0", expected]);
    }
}

#[test]
fn wrong_dtypes_are_refused() {
    let (dir, _) = setup(&Spec::new());
    replace(
        dir.path(),
        "depth.hdf5",
        &[36, 128, 128, 1],
        Data::F32(&vec![2.0; 36 * 128 * 128]),
    );
    let err = open(dir.path(), UpstreamOptions::default())
        .observe("scanA", "vp0")
        .unwrap_err();
    assert!(matches!(err, ObserveError::Invalid { .. }), "{err}");
    expect_names(&err, &["depth.hdf5", "scanA_vp0", "uint16", "float32"]);

    let (dir, _) = setup(&Spec::new());
    replace(
        dir.path(),
        "pth_vit_base_patch16_224_imagenet.hdf5",
        &[36, 768],
        Data::U16(&vec![1; 36 * 768]),
    );
    let err = open(dir.path(), UpstreamOptions::default())
        .observe("scanA", "vp0")
        .unwrap_err();
    expect_names(
        &err,
        &[
            "pth_vit_base_patch16_224_imagenet.hdf5",
            "scanA_vp0",
            "uint16",
        ],
    );

    let (dir, _) = setup(&Spec::new());
    let mut b = FileBuilder::new();
    b.create_dataset("scanA_vp0")
        .with_i32_data(&vec![1; 12 * 50 * 768])
        .with_shape(&[12, 50, 768]);
    b.write(dir.path().join("clip_p32.hdf5")).unwrap();
    let err = open(dir.path(), UpstreamOptions::default())
        .observe("scanA", "vp0")
        .unwrap_err();
    expect_names(&err, &["clip_p32.hdf5", "scanA_vp0", "int32"]);
}

#[test]
fn non_finite_features_are_refused() {
    // NaN in a kept view column.
    let (dir, truth) = setup(&Spec::new());
    let mut v = truth.views["scanA_vp0"].clone();
    v[4 * 1768 + 10] = f32::NAN;
    replace(
        dir.path(),
        "pth_vit_base_patch16_224_imagenet.hdf5",
        &[36, 1768],
        Data::F32(&v),
    );
    let src = open(dir.path(), UpstreamOptions::default());
    let err = src.observe("scanA", "vp0").unwrap_err();
    assert!(matches!(err, ObserveError::Invalid { .. }), "{err}");
    expect_names(
        &err,
        &[
            "pth_vit_base_patch16_224_imagenet.hdf5",
            "scanA_vp0",
            "NaN",
            "view 4, column 10",
        ],
    );
    // ...but NaN in a discarded logit column is ignored.
    let mut v = truth.views["scanA_vp0"].clone();
    v[4 * 1768 + 1500] = f32::NAN;
    replace(
        dir.path(),
        "pth_vit_base_patch16_224_imagenet.hdf5",
        &[36, 1768],
        Data::F32(&v),
    );
    assert!(open(dir.path(), UpstreamOptions::default())
        .observe("scanA", "vp0")
        .is_ok());

    // Inf in an f16 grid patch; a NaN in the (dropped) CLS token is ignored.
    let (dir, truth) = setup(&Spec::new());
    let mut bits: Vec<u16> = truth.grid["scanA_vp0"]
        .iter()
        .map(|&x| f16_bits(x))
        .collect();
    bits[(2 * 50) * 768 + 5] = 0x7e00; // NaN in CLS of view 2
    replace(
        dir.path(),
        "clip_p32.hdf5",
        &[12, 50, 768],
        Data::F16Bits(&bits),
    );
    assert!(open(dir.path(), UpstreamOptions::default())
        .observe("scanA", "vp0")
        .is_ok());
    bits[(2 * 50 + 8) * 768 + 5] = 0x7c00; // +Inf in view 2, token 8 = patch 7
    replace(
        dir.path(),
        "clip_p32.hdf5",
        &[12, 50, 768],
        Data::F16Bits(&bits),
    );
    let err = open(dir.path(), UpstreamOptions::default())
        .observe("scanA", "vp0")
        .unwrap_err();
    expect_names(
        &err,
        &[
            "clip_p32.hdf5",
            "scanA_vp0",
            "inf",
            "view 2, patch 7, column 5",
        ],
    );

    // Objects.
    let (dir, truth) = setup(&Spec::new());
    let (mut feats, dirs, sizes, ids) = truth.objects["scanA_vp1"].clone();
    feats[1768 + 3] = f32::NEG_INFINITY;
    let mut b = FileBuilder::new();
    put(&mut b, "scanA_vp1", &[3, 1768], Data::F32(&feats), false)
        .set_attr("directions", AttrValue::F64Array(dirs))
        .set_attr("sizes", AttrValue::F64Array(sizes))
        .set_attr("obj_ids", AttrValue::StringArray(ids));
    b.write(dir.path().join(DEFAULT_OBJECT_FILE)).unwrap();
    let err = open(dir.path(), with_objects())
        .observe("scanA", "vp1")
        .unwrap_err();
    expect_names(
        &err,
        &[DEFAULT_OBJECT_FILE, "scanA_vp1", "object 1, column 3"],
    );
}

#[test]
fn bad_object_attributes_are_named() {
    for (drop, bad) in [
        (Some("directions"), None),
        (Some("obj_ids"), None),
        (None, Some(("sizes", 5usize))),
    ] {
        let (dir, _) = setup(&Spec {
            objects: None,
            ..Spec::new()
        });
        let mut b = FileBuilder::new();
        let ds = put(
            &mut b,
            "scanA_vp0",
            &[3, 768],
            Data::F32(&[0.5; 3 * 768]),
            false,
        );
        for name in ["directions", "sizes"] {
            if drop == Some(name) {
                continue;
            }
            let len = match bad {
                Some((n, len)) if n == name => len,
                _ => 6,
            };
            ds.set_attr(name, AttrValue::F64Array(vec![1.0; len]));
        }
        if drop != Some("obj_ids") {
            ds.set_attr(
                "obj_ids",
                AttrValue::StringArray(vec!["a".into(), "b".into(), "c".into()]),
            );
        }
        b.write(dir.path().join(DEFAULT_OBJECT_FILE)).unwrap();
        let err = open(dir.path(), with_objects())
            .observe("scanA", "vp0")
            .unwrap_err();
        let name = drop.or(bad.map(|b| b.0)).unwrap();
        expect_names(&err, &[DEFAULT_OBJECT_FILE, "scanA_vp0", name]);
    }
}

#[test]
fn malformed_viewpoint_info_gives_line_and_column() {
    let (dir, _) = setup(&Spec::new());
    std::fs::write(dir.path().join("viewpoint_info.json"), "{\n  \"scanA_vp0\": {\"x\": 1.0, \"y\": 2.0, \"z\": 3.0},\n  \"scanA_vp1\": {\"x\": 1.0, \"y\": oops}\n}\n").unwrap();
    let err = UpstreamFeatures::open(dir.path(), UpstreamOptions::default()).unwrap_err();
    match &err {
        ObserveError::Scan(ScanError::File(vln_data::io::FileError::Json {
            path,
            line,
            column,
            ..
        })) => {
            assert!(path.ends_with("viewpoint_info.json"));
            assert_eq!(*line, 3, "{err}");
            assert!(*column > 20, "{err}");
        }
        _ => panic!("expected a JSON error, got {err}"),
    }
    expect_names(&err, &["viewpoint_info.json", "line 3"]);
    // Structurally wrong (missing "z").
    std::fs::write(
        dir.path().join("viewpoint_info.json"),
        "{\"scanA_vp0\": {\"x\": 1.0, \"y\": 2.0}}",
    )
    .unwrap();
    let err = UpstreamFeatures::open(dir.path(), UpstreamOptions::default()).unwrap_err();
    expect_names(&err, &["viewpoint_info.json", "line 1", "z"]);
}

#[test]
fn many_keys_and_concurrent_observers() {
    let spec = Spec {
        extra_keys: 500,
        ..Spec::new()
    };
    let (dir, truth) = setup(&spec);
    let src = Arc::new(open(
        dir.path(),
        UpstreamOptions {
            index_on_open: false,
            ..with_objects()
        },
    ));
    std::thread::scope(|s| {
        for t in 0..2 {
            let src = src.clone();
            let truth = &truth;
            let spec = &spec;
            s.spawn(move || {
                for round in 0..3 {
                    for &(scan, vp, _) in spec.vps.iter().cycle().skip(t + round).take(4) {
                        let obs = src.observe(scan, vp).unwrap();
                        assert_eq!(obs.views[..768], truth.views[&key(scan, vp)][..768]);
                    }
                }
            });
        }
    });
}
