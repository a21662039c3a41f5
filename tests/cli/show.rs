//! `dart-vln show`: the SVG of one episode renders (resvg) to a non-empty picture in which the
//! reference path, every variant's path and the goal radius are visible; bad ids are refused.

use crate::common::{dart_vln, tmp};

fn first_val_unseen_id() -> String {
    let data = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/R2R/R2R_val_unseen.json");
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&data).expect("../shared/data (R2R val_unseen)"))
            .unwrap();
    format!("{}_0", v[0]["path_id"])
}

/// Pixels of `png` within 40 (per channel) of `rgb`.
fn count_colour(px: &resvg::tiny_skia::Pixmap, rgb: [u8; 3]) -> usize {
    px.pixels()
        .iter()
        .filter(|p| {
            let c = p.demultiply();
            [c.red(), c.green(), c.blue()]
                .iter()
                .zip(rgb)
                .all(|(a, b)| (*a as i32 - b as i32).abs() <= 40)
                && c.alpha() > 200
        })
        .count()
}

/// `show` of R2R val unseen episode `instr` with baseline and decay+anti-loop into `dir/ep.svg`.
fn show_two_variants(dir: &std::path::Path, instr: &str) -> std::path::PathBuf {
    let svg = dir.join("ep.svg");
    let (ok, _, err) = dart_vln(&[
        "show",
        "--task",
        "r2r",
        "--split",
        "val_unseen",
        "--instr",
        instr,
        "--variants",
        "baseline,decay+anti-loop",
        "--out",
        svg.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    svg
}

#[test]
fn show_draws_every_path_and_renders_to_png() {
    let dir = tmp("show");
    let svg = show_two_variants(&dir, &first_val_unseen_id());
    let text = std::fs::read_to_string(&svg).unwrap();
    for id in [
        "id=\"reference\"",
        "id=\"path-baseline\"",
        "id=\"path-decay+anti-loop\"",
        "class=\"success-radius\"",
        "id=\"start\"",
        "class=\"goal\"",
        "id=\"legend\"",
    ] {
        assert!(text.contains(id), "SVG lacks {id}");
    }
    let mut opt = resvg::usvg::Options::default();
    opt.fontdb_mut().load_system_fonts();
    opt.fontdb_mut().set_sans_serif_family("DejaVu Sans");
    let tree = resvg::usvg::Tree::from_str(&text, &opt).expect("valid SVG");
    let size = tree.size().to_int_size();
    assert!(size.width() > 300 && size.height() > 200, "{size:?}");
    let mut px = resvg::tiny_skia::Pixmap::new(size.width(), size.height()).unwrap();
    resvg::render(
        &tree,
        resvg::tiny_skia::Transform::default(),
        &mut px.as_mut(),
    );
    let png = dir.join("ep.png");
    px.save_png(&png).unwrap();
    assert!(std::fs::metadata(&png).unwrap().len() > 2000);
    let non_white = px
        .pixels()
        .iter()
        .filter(|p| p.red() < 240 || p.green() < 240 || p.blue() < 240)
        .count();
    assert!(non_white > 2000, "only {non_white} drawn pixels");
    // First variant (blue), second (vermillion) and the reference/goal green are all drawn.
    assert!(
        count_colour(&px, [0x00, 0x72, 0xB2]) > 50,
        "baseline path not visible"
    );
    assert!(
        count_colour(&px, [0xD5, 0x5E, 0x00]) > 50,
        "decay+anti-loop path not visible"
    );
    assert!(
        count_colour(&px, [0x00, 0x9E, 0x73]) > 50,
        "goal not visible"
    );
}

#[test]
fn show_names_an_unknown_instr_id_and_writes_nothing() {
    let dir = tmp("show-bad");
    let svg = dir.join("x.svg");
    let (ok, _, err) = dart_vln(&[
        "show",
        "--instr",
        "no_such_id_9",
        "--out",
        svg.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(err.contains("no_such_id_9"), "{err}");
    assert!(!svg.exists());
}

/// The legend box is as wide as its longest entry (it used to cut "decay+anti-loop (15.4 m,
/// NE 2." on this episode): every legend text, as rendered with the system fonts, lies inside
/// the box, and so inside the picture.
#[test]
fn show_legend_fits_its_text() {
    let svg = show_two_variants(&tmp("show-legend"), "4332_0");
    let (tree, _) = crate::compare::render_svg(&svg);
    let Some(resvg::usvg::Node::Group(legend)) = tree.node_by_id("legend") else {
        panic!("no legend group");
    };
    let mut boxr = None;
    let mut texts = Vec::new();
    for n in legend.children() {
        match n {
            resvg::usvg::Node::Path(p) if boxr.is_none() => boxr = Some(p.abs_bounding_box()),
            resvg::usvg::Node::Text(t) => texts.push(t.abs_bounding_box()),
            _ => {}
        }
    }
    let b = boxr.expect("legend box");
    assert!(texts.len() >= 6, "{} legend texts", texts.len());
    for t in &texts {
        assert!(
            t.left() >= b.left() && t.right() <= b.right() - 4.0,
            "legend text {t:?} runs out of its box {b:?}"
        );
    }
    assert!(b.right() <= tree.size().width());
}
