//! The figures of a results folder, drawn from its `summary.json`: each variant's difference
//! from the reference with its 95 % interval, one panel per metric (`deltas.svg`), and the
//! model-loop time per decision step by step index (`ms_per_step.svg`). Plain SVG text, so a
//! results folder needs no plotting stack to be looked at.

use crate::summary::{CompareSummary, VariantReport};
use crate::svg::{esc, text_width, FONT};
use std::fmt::Write as _;

/// One colour per variant (Okabe–Ito, readable by colour-blind readers), in `compare` order.
const COLOURS: [&str; 7] = [
    "#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000",
];

/// The metrics drawn, with their axis label (unit) — in the order of the tables.
const METRICS: [(&str, &str); 6] = [
    ("SR", "SR (points)"),
    ("SPL", "SPL (points)"),
    ("TL", "TL (m)"),
    ("NE", "NE (m)"),
    ("backtrack_rate", "backtrack rate (points)"),
    ("RGSPL", "RGSPL (points)"),
];

/// Tick step of about `span / 4` from 1, 2, 2.5, 5 × 10^k.
fn tick_step(span: f64) -> f64 {
    let raw = (span / 4.0).max(1e-9);
    let mag = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag)
}

fn ticks(lo: f64, hi: f64) -> Vec<f64> {
    let s = tick_step(hi - lo);
    let mut t = (lo / s).ceil() * s;
    let mut out = Vec::new();
    while t <= hi + 1e-9 * s {
        out.push(if t.abs() < 1e-9 * s { 0.0 } else { t });
        t += s;
    }
    out
}

fn tick_label(t: f64) -> String {
    let s = format!("{t:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if t > 0.0 {
        format!("+{s}")
    } else {
        s.to_string()
    }
}

/// `deltas.svg`: per metric, every non-reference variant's Δ (dot) and 95 % CI (bar) on an
/// axis through zero; a filled dot and `*` mark an interval that excludes 0.
pub fn deltas_svg(s: &CompareSummary) -> String {
    let others: Vec<&VariantReport> = s
        .variants
        .iter()
        .filter(|v| v.variant != s.reference)
        .collect();
    let metrics: Vec<(&str, &str)> = METRICS
        .iter()
        .copied()
        .filter(|(m, _)| {
            others
                .iter()
                .any(|v| v.deltas.iter().any(|d| d.metric == *m))
        })
        .collect();
    let name_w = others
        .iter()
        .map(|v| text_width(&v.variant, 12.0))
        .fold(60.0, f64::max)
        + 12.0;
    let value = |d: &vln_metrics::bootstrap::Delta| {
        format!(
            "{:+.2} [{:+.2}, {:+.2}]{}",
            d.delta,
            d.ci_low,
            d.ci_high,
            if d.significant { " *" } else { "" }
        )
    };
    let value_w = others
        .iter()
        .flat_map(|v| v.deltas.iter())
        .map(|d| text_width(&value(d), 11.0))
        .fold(60.0, f64::max)
        + 20.0;
    let (plot_w, row_h, pad) = (300.0, 26.0, 16.0);
    let panel_w = name_w + plot_w + value_w + 2.0 * pad;
    let panel_h = 58.0 + row_h * others.len().max(1) as f64;
    let cols = 2usize;
    let rows = metrics.len().div_ceil(cols).max(1);
    let (header, footer) = (64.0, 26.0);
    let width = pad + cols as f64 * (panel_w + pad);
    let height = header + rows as f64 * (panel_h + pad) + footer;
    let mut o = String::new();
    let _ = writeln!(
        o,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0}" height="{height:.0}" viewBox="0 0 {width:.1} {height:.1}" font-family="{FONT}">
<rect width="100%" height="100%" fill="#ffffff"/>
<text x="{pad}" y="26" font-size="17" font-weight="bold">{} {} — {} episodes: Δ vs {} with 95 % paired-bootstrap CI</text>
<text x="{pad}" y="48" font-size="12" fill="#333">dot = Δ, bar = 95 % interval ({} resamples); filled dot and * = the interval excludes 0. Model: {}</text>"##,
        esc(&s.task.to_uppercase()),
        esc(&s.split),
        s.episodes,
        esc(&s.reference),
        s.bootstrap["resamples"],
        esc(&s.model),
    );
    for (k, (metric, label)) in metrics.iter().enumerate() {
        let (px, py) = (
            pad + (k % cols) as f64 * (panel_w + pad),
            header + (k / cols) as f64 * (panel_h + pad),
        );
        let ds: Vec<Option<&vln_metrics::bootstrap::Delta>> = others
            .iter()
            .map(|v| v.deltas.iter().find(|d| d.metric == *metric))
            .collect();
        let m = ds
            .iter()
            .flatten()
            .map(|d| d.ci_low.abs().max(d.ci_high.abs()).max(d.delta.abs()))
            .fold(0.0, f64::max);
        let half = if m > 0.0 { m * 1.15 } else { 1.0 };
        let (x0, x1) = (px + pad + name_w, px + pad + name_w + plot_w);
        let x = |v: f64| x0 + (v + half) / (2.0 * half) * plot_w;
        let (top, bottom) = (py + 34.0, py + panel_h - 24.0);
        let _ = writeln!(
            o,
            r##"<g class="panel" id="panel-{metric}"><rect x="{px:.1}" y="{py:.1}" width="{panel_w:.1}" height="{panel_h:.1}" fill="#fafafa" stroke="#cccccc"/>
<text x="{:.1}" y="{:.1}" font-size="14" font-weight="bold">Δ {}</text>"##,
            px + pad,
            py + 22.0,
            esc(label)
        );
        for t in ticks(-half, half) {
            let _ = writeln!(
                o,
                r##"<line x1="{0:.1}" y1="{top:.1}" x2="{0:.1}" y2="{bottom:.1}" stroke="#e2e2e2"/><text x="{0:.1}" y="{1:.1}" font-size="11" fill="#444" text-anchor="middle">{2}</text>"##,
                x(t),
                bottom + 15.0,
                tick_label(t)
            );
        }
        let _ = writeln!(
            o,
            r##"<line class="zero" x1="{0:.1}" y1="{1:.1}" x2="{0:.1}" y2="{bottom:.1}" stroke="#222222" stroke-width="1.5"/>"##,
            x(0.0),
            top - 4.0
        );
        for (i, (v, d)) in others.iter().zip(&ds).enumerate() {
            let cy = top + row_h * (i as f64 + 0.5);
            let c = COLOURS[(i + 1) % COLOURS.len()];
            let _ = writeln!(
                o,
                r#"<text x="{:.1}" y="{:.1}" font-size="12" text-anchor="end">{}</text>"#,
                x0 - 8.0,
                cy + 4.0,
                esc(&v.variant)
            );
            let Some(d) = d else { continue };
            let fill = if d.significant { c } else { "#ffffff" };
            let _ = writeln!(
                o,
                r##"<g class="ci" data-variant="{}"><line x1="{:.1}" y1="{cy:.1}" x2="{:.1}" y2="{cy:.1}" stroke="{c}" stroke-width="2.5"/><line x1="{1:.1}" y1="{:.1}" x2="{1:.1}" y2="{:.1}" stroke="{c}" stroke-width="2"/><line x1="{2:.1}" y1="{3:.1}" x2="{2:.1}" y2="{4:.1}" stroke="{c}" stroke-width="2"/><circle cx="{:.1}" cy="{cy:.1}" r="5" fill="{fill}" stroke="{c}" stroke-width="2"/></g>
<text x="{:.1}" y="{:.1}" font-size="11" fill="#222">{}</text>"##,
                esc(&v.variant),
                x(d.ci_low),
                x(d.ci_high),
                cy - 6.0,
                cy + 6.0,
                x(d.delta),
                x1 + 10.0,
                cy + 4.0,
                value(d)
            );
        }
        let _ = writeln!(o, "</g>");
    }
    let _ = writeln!(
        o,
        r##"<text x="{pad}" y="{:.1}" font-size="11" fill="#555">Observations: {}</text>
</svg>"##,
        height - 10.0,
        esc(&s.observations)
    );
    o
}

/// Stroke width of the `i`-th of `n` lines: the first drawn is the widest, so lines that coincide
/// (variants with the same cost per step, the usual case) still show as nested bands.
fn line_width(i: usize, n: usize) -> f64 {
    2.0 + 2.5 * n.saturating_sub(i + 1) as f64
}

/// `ms_per_step.svg`: mean model-loop milliseconds per decision step, by 0-based step index,
/// one line per variant, with a legend sized to its labels.
pub fn ms_per_step_svg(s: &CompareSummary) -> String {
    let steps = s
        .variants
        .iter()
        .map(|v| v.ms_per_step.len())
        .max()
        .unwrap_or(0);
    let y_max = s
        .variants
        .iter()
        .flat_map(|v| v.ms_per_step.iter().copied())
        .fold(0.0, f64::max);
    let y_hi = if y_max > 0.0 { y_max * 1.1 } else { 1.0 };
    let legend_w = s
        .variants
        .iter()
        .map(|v| text_width(&v.variant, 12.0))
        .fold(0.0, f64::max)
        + 56.0;
    let (left, right, top, bottom) = (64.0, 24.0 + legend_w + 16.0, 64.0, 52.0);
    let (plot_w, plot_h) = (560.0, 300.0);
    let (width, height) = (left + plot_w + right, top + plot_h + bottom);
    let x = |k: f64| {
        left + if steps > 1 {
            k / (steps - 1) as f64 * plot_w
        } else {
            plot_w / 2.0
        }
    };
    let y = |ms: f64| top + plot_h - ms / y_hi * plot_h;
    let mut o = String::new();
    let _ = writeln!(
        o,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0}" height="{height:.0}" viewBox="0 0 {width:.1} {height:.1}" font-family="{FONT}">
<rect width="100%" height="100%" fill="#ffffff"/>
<text x="16" y="26" font-size="17" font-weight="bold">{} {} — model-loop time per decision step</text>
<text x="16" y="46" font-size="12" fill="#333">mean over the episodes that reached each step; text encoding excluded</text>
<rect x="{left}" y="{top}" width="{plot_w}" height="{plot_h}" fill="#fafafa" stroke="#cccccc"/>"##,
        esc(&s.task.to_uppercase()),
        esc(&s.split),
    );
    for t in ticks(0.0, y_hi) {
        let _ = writeln!(
            o,
            r##"<line x1="{left}" y1="{0:.1}" x2="{1:.1}" y2="{0:.1}" stroke="#e2e2e2"/><text x="{2:.1}" y="{3:.1}" font-size="11" fill="#444" text-anchor="end">{4}</text>"##,
            y(t),
            left + plot_w,
            left - 6.0,
            y(t) + 4.0,
            tick_label(t).trim_start_matches('+')
        );
    }
    let every = (steps / 10).max(1);
    for k in (0..steps).step_by(every) {
        let _ = writeln!(
            o,
            r##"<text x="{:.1}" y="{:.1}" font-size="11" fill="#444" text-anchor="middle">{k}</text>"##,
            x(k as f64),
            top + plot_h + 16.0
        );
    }
    let _ = writeln!(
        o,
        r##"<text x="{:.1}" y="{:.1}" font-size="12" text-anchor="middle">decision step (0-based)</text>
<text x="16" y="{:.1}" font-size="12" text-anchor="middle" transform="rotate(-90 16 {2:.1})">ms per step</text>"##,
        left + plot_w / 2.0,
        height - 12.0,
        top + plot_h / 2.0
    );
    for (i, v) in s.variants.iter().enumerate() {
        let c = COLOURS[i % COLOURS.len()];
        let pts: Vec<String> = v
            .ms_per_step
            .iter()
            .enumerate()
            .map(|(k, ms)| format!("{:.1},{:.1}", x(k as f64), y(*ms)))
            .collect();
        let dash = if i % 2 == 1 {
            r#" stroke-dasharray="7 4""#
        } else {
            ""
        };
        let _ = writeln!(
            o,
            r#"<polyline class="series" data-variant="{}" points="{}" fill="none" stroke="{c}" stroke-width="{:.1}"{dash}/>"#,
            esc(&v.variant),
            pts.join(" "),
            line_width(i, s.variants.len())
        );
    }
    let (lx, ly) = (left + plot_w + 16.0, top);
    let _ = writeln!(
        o,
        r##"<g id="legend"><rect x="{lx:.1}" y="{ly:.1}" width="{legend_w:.1}" height="{:.1}" fill="#f7f7f7" stroke="#bbbbbb"/>"##,
        16.0 + 22.0 * s.variants.len() as f64
    );
    for (i, v) in s.variants.iter().enumerate() {
        let c = COLOURS[i % COLOURS.len()];
        let yy = ly + 19.0 + 22.0 * i as f64;
        let dash = if i % 2 == 1 {
            r#" stroke-dasharray="7 4""#
        } else {
            ""
        };
        let _ = writeln!(
            o,
            r#"<line x1="{:.1}" y1="{yy:.1}" x2="{:.1}" y2="{yy:.1}" stroke="{c}" stroke-width="{:.1}"{dash}/><text x="{:.1}" y="{:.1}" font-size="12">{}</text>"#,
            lx + 8.0,
            lx + 36.0,
            line_width(i, s.variants.len()),
            lx + 44.0,
            yy + 4.0,
            esc(&v.variant)
        );
    }
    let _ = writeln!(o, "</g>\n</svg>");
    o
}

/// `sweep.svg`: one horizontal bar per setting of a sweep (its `metric` on the tuning split),
/// the chosen one filled, the paper's defaults as a dashed line, each bar labelled with its
/// setting and value.
pub fn sweep_svg(
    title: &str,
    metric: &str,
    bars: &[(String, f64)],
    chosen: usize,
    defaults: f64,
) -> String {
    let label_w = bars
        .iter()
        .map(|(l, _)| text_width(l, 12.0))
        .fold(80.0, f64::max)
        + 16.0;
    let (plot_w, row_h, pad, header) = (360.0, 24.0, 16.0, 70.0);
    let value_w = 70.0;
    let width = pad + label_w + plot_w + value_w + pad;
    let height = header + row_h * bars.len().max(1) as f64 + 44.0;
    let finite = bars
        .iter()
        .map(|b| b.1)
        .chain([defaults])
        .filter(|v| v.is_finite());
    let hi = finite.clone().fold(0.0f64, f64::max);
    let lo = finite.fold(0.0f64, f64::min);
    let (lo, hi) = if hi > lo {
        (lo, hi * 1.05)
    } else {
        (lo, lo + 1.0)
    };
    let x0 = pad + label_w;
    let x = |v: f64| x0 + (v - lo) / (hi - lo) * plot_w;
    let (top, bottom) = (header, header + row_h * bars.len().max(1) as f64);
    let mut o = String::new();
    let _ = writeln!(
        o,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0}" height="{height:.0}" viewBox="0 0 {width:.1} {height:.1}" font-family="{FONT}">
<rect width="100%" height="100%" fill="#ffffff"/>
<text x="{pad}" y="26" font-size="16" font-weight="bold">{}</text>
<text x="{pad}" y="48" font-size="12" fill="#333">filled bar = chosen setting; dashed line = the paper's defaults ({})</text>"##,
        esc(title),
        if defaults.is_finite() {
            format!("{defaults:.2}")
        } else {
            "not run".into()
        }
    );
    for t in ticks(lo, hi) {
        let _ = writeln!(
            o,
            r##"<line x1="{0:.1}" y1="{top:.1}" x2="{0:.1}" y2="{bottom:.1}" stroke="#e2e2e2"/><text x="{0:.1}" y="{1:.1}" font-size="11" fill="#444" text-anchor="middle">{2}</text>"##,
            x(t),
            bottom + 15.0,
            tick_label(t).trim_start_matches('+')
        );
    }
    for (i, (label, v)) in bars.iter().enumerate() {
        let y = top + row_h * i as f64;
        let c = COLOURS[0];
        let fill = if i == chosen { c } else { "#ffffff" };
        let _ = writeln!(
            o,
            r#"<text x="{:.1}" y="{:.1}" font-size="12" text-anchor="end">{}</text>"#,
            x0 - 8.0,
            y + row_h * 0.5 + 4.0,
            esc(label)
        );
        if v.is_finite() {
            let _ = writeln!(
                o,
                r##"<rect class="bar" data-setting="{}" x="{x0:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="{fill}" stroke="{c}" stroke-width="1.5"/><text x="{:.1}" y="{:.1}" font-size="11" fill="#222">{v:.2}</text>"##,
                i + 1,
                y + 4.0,
                (x(*v) - x0).max(0.0),
                row_h - 8.0,
                x(*v) + 6.0,
                y + row_h * 0.5 + 4.0
            );
        }
    }
    if defaults.is_finite() {
        let _ = writeln!(
            o,
            r##"<line class="defaults" x1="{0:.1}" y1="{1:.1}" x2="{0:.1}" y2="{bottom:.1}" stroke="#D55E00" stroke-width="2" stroke-dasharray="6 4"/>"##,
            x(defaults),
            top - 6.0
        );
    }
    let _ = writeln!(
        o,
        r##"<text x="{:.1}" y="{:.1}" font-size="12" fill="#333" text-anchor="middle">{}</text>
</svg>"##,
        x0 + plot_w / 2.0,
        bottom + 34.0,
        esc(metric)
    );
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_include_zero() {
        assert_eq!(ticks(-1.15, 1.15), vec![-1.0, 0.0, 1.0]);
        assert_eq!(ticks(-0.9, 0.9), vec![-0.5, 0.0, 0.5]);
        assert_eq!(ticks(0.0, 9.0), vec![0.0, 2.5, 5.0, 7.5]);
        assert_eq!(tick_label(0.5), "+0.5");
        assert_eq!(tick_label(-2.0), "-2");
        assert_eq!(tick_label(0.0), "0");
    }

    /// Variants that cost the same per step draw coinciding lines; each must still show.
    #[test]
    fn coinciding_lines_all_stay_visible() {
        let variant = |name: &str| VariantReport {
            variant: name.into(),
            summary: serde_json::Value::Null,
            runtime_s: 1.0,
            episode_seconds_sum: 1.0,
            resumed_episodes: 0,
            anti_loop: Default::default(),
            endings: Default::default(),
            deltas: vec![],
            ms_per_step: vec![30.0, 31.0, 29.5, 30.2, 30.0, 28.0, 27.5, 30.0],
        };
        let s = CompareSummary {
            task: "r2r".into(),
            split: "val_unseen".into(),
            episodes: 8,
            observations: String::new(),
            model: String::new(),
            text_encoding_s: 0.0,
            reference: String::new(),
            shard: None,
            bootstrap: serde_json::Value::Null,
            variants: ["baseline", "decay-only", "decay+anti-loop"]
                .map(variant)
                .into(),
        };
        let svg = ms_per_step_svg(&s);
        // Hide the legend: its swatches would show every colour whatever the lines do.
        let svg = svg.replace("<g id=\"legend\">", "<g id=\"legend\" display=\"none\">");
        let tree = resvg::usvg::Tree::from_str(&svg, &Default::default()).unwrap();
        let size = tree.size().to_int_size();
        let mut px = resvg::tiny_skia::Pixmap::new(size.width(), size.height()).unwrap();
        resvg::render(&tree, Default::default(), &mut px.as_mut());
        for (i, c) in COLOURS[..3].iter().enumerate().rev() {
            let rgb: Vec<u8> = (0..3)
                .map(|k| u8::from_str_radix(&c[1 + 2 * k..3 + 2 * k], 16).unwrap())
                .collect();
            let n = px
                .pixels()
                .iter()
                .filter(|p| {
                    p.alpha() == 255
                        && [p.red(), p.green(), p.blue()]
                            .iter()
                            .zip(&rgb)
                            .all(|(a, b)| a.abs_diff(*b) < 12)
                })
                .count();
            assert!(n > 150, "line {i} ({c}) shows {n} px");
        }
    }
}
