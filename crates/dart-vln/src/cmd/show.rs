//! `dart-vln show`: a top-down SVG of one episode — the floor's navigation graph, the reference
//! path, each variant's path, start, goal(s) with the 3 m success radius, and a legend.
//!
//! Paths come from running the navigator on that one episode (default), or from the
//! leaderboard files `<variant>.json` of a `compare` results folder (`--results`), so a picture
//! always shows what a run actually did.

use crate::args::{DartArgs, ModelArgs};
use crate::ctx::Ctx;
use crate::svg::{esc, text_width, FONT};
use anyhow::{bail, Context};
use dart::Variant;
use std::fmt::Write as _;
use std::path::PathBuf;
use vln_data::io::write_atomic;
use vln_data::Task;
use vln_scans::Scan;

#[derive(clap::Args)]
pub struct ShowArgs {
    /// Benchmark: r2r or reverie.
    #[arg(long, default_value = "r2r")]
    pub task: Task,
    /// Split: val_seen, val_unseen, train, or a part of train by scan: train-heldout-N (the N
    /// scans `train --holdout-scans N` holds out) or train-kept-N (the rest).
    #[arg(long, default_value = "val_unseen")]
    pub split: String,
    /// The episode's instr_id.
    #[arg(long, value_name = "ID")]
    pub instr: String,
    /// Variants whose paths are drawn (comma-separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "baseline,decay+anti-loop"
    )]
    pub variants: Vec<Variant>,
    /// Take the paths from a `compare` results folder (`<variant>.json`) instead of running.
    #[arg(long, value_name = "DIR")]
    pub results: Option<PathBuf>,
    #[command(flatten)]
    pub m: ModelArgs,
    /// SVG file to write.
    #[arg(long, value_name = "FILE.svg")]
    pub out: PathBuf,
    #[command(flatten)]
    pub dart: DartArgs,
}

/// Colours of the variants' paths, in `--variants` order (colour-blind-safe Okabe–Ito).
const COLOURS: [&str; 6] = [
    "#0072B2", "#D55E00", "#CC79A7", "#E69F00", "#56B4E9", "#000000",
];
const SUCCESS_RADIUS_M: f64 = 3.0;

pub fn run(ctx: &Ctx, a: ShowArgs) -> anyhow::Result<()> {
    if a.variants.is_empty() {
        bail!("--variants: name at least one variant");
    }
    let data = ctx.data_dir()?;
    let episodes = vln_tasks::load_split(&data, a.task, &a.split)?;
    let Some(ep) = episodes.iter().find(|e| e.instr_id == a.instr).cloned() else {
        bail!("unknown instr_id {:?} in {} {}", a.instr, a.task, a.split);
    };
    let scans = vln_scans::ScanSet::new(data.connectivity_dir());
    let scan = scans.get(&ep.scan)?;

    let mut paths: Vec<(Variant, Vec<String>)> = Vec::new();
    if let Some(dir) = &a.results {
        for &v in &a.variants {
            let f = dir.join(format!("{v}.json"));
            let trajs = vln_metrics::read_trajectories(&f)?;
            let Some(t) = trajs.into_iter().find(|t| t.instr_id == ep.instr_id) else {
                bail!(
                    "{}: no trajectory for instr_id {:?}",
                    f.display(),
                    ep.instr_id
                );
            };
            paths.push((v, t.path));
        }
    } else {
        let mut session = a.m.session(ctx, a.task, &a.split, Some(0), None)?;
        session.episodes = vec![ep.clone()];
        for &v in &a.variants {
            let nav = session.navigator(a.dart.config(v)?);
            let text = nav.encode_text(&ep)?;
            paths.push((v, nav.run(&ep, &text)?.path));
        }
    }
    for (v, p) in &paths {
        for vp in p {
            scan.index_of(vp)
                .with_context(|| format!("{v} path of {}", ep.instr_id))?;
        }
    }
    let svg = render(&scan, &ep, &paths)?;
    write_atomic(&a.out, svg.as_bytes())?;
    tracing::info!(
        "{} ({}, {} variants) drawn into {}",
        ep.instr_id,
        ep.scan,
        paths.len(),
        a.out.display()
    );
    Ok(())
}

/// The SVG text. The floor is the set of viewpoints within 1.5 m of the start's height, plus
/// every viewpoint on a drawn path (paths that change floor stay whole).
pub fn render(
    scan: &Scan,
    ep: &vln_tasks::Episode,
    paths: &[(Variant, Vec<String>)],
) -> anyhow::Result<String> {
    let idx = |vp: &str| {
        scan.index_of(vp)
            .with_context(|| format!("episode {}", ep.instr_id))
    };
    let start = idx(ep.start())?;
    let reference: Vec<usize> = ep
        .path
        .iter()
        .map(|v| idx(v))
        .collect::<anyhow::Result<_>>()?;
    let goals: Vec<usize> = ep
        .goals
        .iter()
        .map(|v| idx(v))
        .collect::<anyhow::Result<_>>()?;
    let drawn: Vec<Vec<usize>> = paths
        .iter()
        .map(|(_, p)| p.iter().map(|v| idx(v)).collect::<anyhow::Result<_>>())
        .collect::<anyhow::Result<_>>()?;
    let z0 = scan.viewpoint(start).pos.z;
    let mut on_floor: Vec<bool> = scan
        .viewpoints()
        .iter()
        .map(|v| (v.pos.z - z0).abs() < 1.5)
        .collect();
    for &i in reference.iter().chain(&goals).chain(drawn.iter().flatten()) {
        on_floor[i] = true;
    }
    let pts: Vec<usize> = (0..scan.len()).filter(|&i| on_floor[i]).collect();
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &i in &pts {
        let p = scan.viewpoint(i).pos;
        x0 = x0.min(p.x);
        x1 = x1.max(p.x);
        y0 = y0.min(p.y);
        y1 = y1.max(p.y);
    }
    for &g in &goals {
        let p = scan.viewpoint(g).pos;
        x0 = x0.min(p.x - SUCCESS_RADIUS_M);
        x1 = x1.max(p.x + SUCCESS_RADIUS_M);
        y0 = y0.min(p.y - SUCCESS_RADIUS_M);
        y1 = y1.max(p.y + SUCCESS_RADIUS_M);
    }
    // Legend labels first: the legend box is sized to the longest.
    let mut labels = vec![format!("reference ({:.1} m)", path_len(scan, &reference))];
    for ((v, _), path) in paths.iter().zip(&drawn) {
        let ne = scan.distance_to_nearest(*path.last().unwrap_or(&start), &goals);
        labels.push(format!(
            "{v} ({:.1} m, NE {:.1} m)",
            path_len(scan, path),
            ne
        ));
    }
    labels.extend([
        "start".to_string(),
        "goal".to_string(),
        format!("{SUCCESS_RADIUS_M:.0} m success radius"),
    ]);
    // Swatch column (44 px) + the widest label + 12 px padding.
    let legend_w = labels
        .iter()
        .map(|l| text_width(l, 13.0))
        .fold(text_width("scale: 00 px = 1 m", 11.0), f64::max)
        + 56.0;
    // Pixels per metre so that the map is ~800 px on its long side; north (+y) is up.
    let (map_w, margin, header) = (800.0, 20.0, 60.0);
    let span = (x1 - x0).max(y1 - y0).max(1.0);
    let s = map_w / span;
    let width = margin * 3.0 + (x1 - x0) * s + legend_w;
    let height = header + margin * 2.0 + ((y1 - y0) * s).max(240.0);
    let tx = |i: usize| margin + (scan.viewpoint(i).pos.x - x0) * s;
    let ty = |i: usize| header + margin + (y1 - scan.viewpoint(i).pos.y) * s;

    let mut o = String::new();
    writeln!(
        o,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0}" height="{height:.0}" viewBox="0 0 {width:.1} {height:.1}" font-family="{FONT}">"#
    )?;
    writeln!(o, r##"<rect width="100%" height="100%" fill="#ffffff"/>"##)?;
    let instr: String = ep.instruction.chars().take(110).collect();
    let more = if ep.instruction.chars().count() > 110 {
        "…"
    } else {
        ""
    };
    writeln!(
        o,
        r#"<text x="{margin}" y="22" font-size="15" font-weight="bold">{} — scan {}</text>"#,
        esc(&ep.instr_id),
        esc(&ep.scan)
    )?;
    writeln!(
        o,
        r##"<text x="{margin}" y="44" font-size="12" fill="#333">{}{more}</text>"##,
        esc(&instr)
    )?;
    // Graph edges and nodes of the floor.
    writeln!(o, r##"<g id="graph" stroke="#c8c8c8" stroke-width="1.2">"##)?;
    for &i in &pts {
        for j in scan.neighbours(i) {
            if j > i && on_floor[j] {
                writeln!(
                    o,
                    r#"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}"/>"#,
                    tx(i),
                    ty(i),
                    tx(j),
                    ty(j)
                )?;
            }
        }
    }
    writeln!(o, "</g>")?;
    writeln!(o, r##"<g id="nodes" fill="#9a9a9a">"##)?;
    for &i in &pts {
        writeln!(o, r#"<circle cx="{:.1}" cy="{:.1}" r="3"/>"#, tx(i), ty(i))?;
    }
    writeln!(o, "</g>")?;
    // Goals with their success radius.
    for &g in &goals {
        writeln!(
            o,
            r##"<circle class="success-radius" cx="{:.1}" cy="{:.1}" r="{:.1}" fill="#009E73" fill-opacity="0.08" stroke="#009E73" stroke-dasharray="6 4"/>"##,
            tx(g),
            ty(g),
            SUCCESS_RADIUS_M * s
        )?;
    }
    let polyline = |o: &mut String,
                    id: &str,
                    path: &[usize],
                    colour: &str,
                    w: f64,
                    dash: &str,
                    off: f64|
     -> std::fmt::Result {
        let pts: Vec<String> = path
            .iter()
            .map(|&i| format!("{:.1},{:.1}", tx(i) + off, ty(i) + off))
            .collect();
        writeln!(
            o,
            r#"<polyline id="{id}" points="{}" fill="none" stroke="{colour}" stroke-width="{w}" stroke-linejoin="round" stroke-linecap="round"{dash}/>"#,
            pts.join(" ")
        )?;
        if let Some(&last) = path.last() {
            writeln!(
                o,
                r#"<circle cx="{:.1}" cy="{:.1}" r="4.5" fill="{colour}"/>"#,
                tx(last) + off,
                ty(last) + off
            )
        } else {
            Ok(())
        }
    };
    polyline(
        &mut o,
        "reference",
        &reference,
        "#009E73",
        7.0,
        r#" stroke-opacity="0.55""#,
        0.0,
    )?;
    for (k, ((v, _), path)) in paths.iter().zip(&drawn).enumerate() {
        let off = (k as f64 - (paths.len() as f64 - 1.0) / 2.0) * 3.0;
        polyline(
            &mut o,
            &format!("path-{v}"),
            path,
            COLOURS[k % COLOURS.len()],
            3.0,
            if k % 2 == 1 {
                r#" stroke-dasharray="8 4""#
            } else {
                ""
            },
            off,
        )?;
    }
    // Start (square) and goal (diamond) markers on top.
    let (sx, sy) = (tx(start), ty(start));
    writeln!(
        o,
        r##"<rect id="start" x="{:.1}" y="{:.1}" width="14" height="14" fill="#ffffff" stroke="#000" stroke-width="2.5"/>"##,
        sx - 7.0,
        sy - 7.0
    )?;
    for &g in &goals {
        let (gx, gy) = (tx(g), ty(g));
        writeln!(
            o,
            r##"<polygon class="goal" points="{:.1},{:.1} {:.1},{:.1} {:.1},{:.1} {:.1},{:.1}" fill="#009E73" stroke="#000" stroke-width="1.5"/>"##,
            gx,
            gy - 9.0,
            gx + 9.0,
            gy,
            gx,
            gy + 9.0,
            gx - 9.0,
            gy
        )?;
    }
    // Legend.
    let lx = width - legend_w - margin;
    let mut ly = header + margin;
    writeln!(
        o,
        r##"<g id="legend" font-size="13"><rect x="{:.1}" y="{:.1}" width="{legend_w:.1}" height="{:.1}" fill="#f7f7f7" stroke="#bbb"/>"##,
        lx,
        ly,
        40.0 + 22.0 * (paths.len() as f64 + 4.0)
    )?;
    ly += 24.0;
    // (swatch drawn at row height y, label) per legend row.
    type Swatch = Box<dyn Fn(f64) -> String>;
    let line = move |c: &'static str, w: f64, dash: &'static str| -> Swatch {
        Box::new(move |y| {
            format!(
                r#"<line x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="{c}" stroke-width="{w}"{dash}/>"#,
                lx + 10.0,
                lx + 36.0
            )
        })
    };
    let mut swatches: Vec<Swatch> = vec![line("#009E73", 7.0, r#" stroke-opacity="0.55""#)];
    for k in 0..paths.len() {
        let dash = if k % 2 == 1 {
            r#" stroke-dasharray="8 4""#
        } else {
            ""
        };
        swatches.push(line(COLOURS[k % COLOURS.len()], 3.0, dash));
    }
    swatches.push(Box::new(move |y| format!(r##"<rect x="{:.1}" y="{:.1}" width="12" height="12" fill="#fff" stroke="#000" stroke-width="2"/>"##, lx + 17.0, y - 6.0)));
    swatches.push(Box::new(move |y| format!(r##"<polygon points="{0:.1},{1:.1} {2:.1},{3:.1} {0:.1},{4:.1} {5:.1},{3:.1}" fill="#009E73" stroke="#000"/>"##, lx + 23.0, y - 8.0, lx + 31.0, y, y + 8.0, lx + 15.0)));
    swatches.push(Box::new(move |y| format!(r##"<circle cx="{:.1}" cy="{y:.1}" r="8" fill="#009E73" fill-opacity="0.08" stroke="#009E73" stroke-dasharray="3 2"/>"##, lx + 23.0)));
    let rows: Vec<(Swatch, String)> = swatches.into_iter().zip(labels).collect();
    for (swatch, label) in &rows {
        writeln!(o, "{}", swatch(ly))?;
        writeln!(
            o,
            r#"<text x="{:.1}" y="{:.1}">{}</text>"#,
            lx + 44.0,
            ly + 4.5,
            esc(label)
        )?;
        ly += 22.0;
    }
    writeln!(
        o,
        r##"<text x="{:.1}" y="{:.1}" font-size="11" fill="#555">scale: {:.0} px = 1 m</text></g>"##,
        lx + 10.0,
        ly + 6.0,
        s
    )?;
    writeln!(o, "</svg>")?;
    Ok(o)
}

fn path_len(scan: &Scan, p: &[usize]) -> f64 {
    p.windows(2).map(|w| scan.distance(w[0], w[1])).sum()
}
