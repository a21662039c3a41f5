//! What the SVG pictures (`show`, the figures of a results folder) share: escaping, and the
//! width a label takes, so boxes and margins fit their text.
//!
//! Text is set in DejaVu Sans (the pictures name it first); widths come from its advance
//! widths, since an SVG file cannot measure its own text. A font-metrics crate would need the
//! font file at run time, which a results folder on a cluster may not have.

/// `s` with the five XML special characters escaped.
pub fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
        .replace('\'', "&#39;")
}

/// The font every picture asks for first, with the fallbacks after it.
pub const FONT: &str = "DejaVu Sans, Arial, Helvetica, sans-serif";

/// Advance width of `c` in DejaVu Sans, in em (rounded up to 0.01). Characters outside the
/// table count 1 em, so an estimate is never short.
fn advance(c: char) -> f64 {
    match c {
        ' ' => 0.32,
        'i' | 'j' | 'l' | '\'' => 0.28,
        'f' | 't' => 0.40,
        'r' => 0.42,
        '.' | ',' | ':' | ';' | '|' => 0.34,
        '(' | ')' | '[' | ']' | '{' | '}' | '/' | '\\' | '-' => 0.40,
        's' | 'c' | 'z' => 0.56,
        'k' | 'v' | 'x' | 'y' => 0.60,
        'm' => 0.98,
        'w' => 0.82,
        'a' | 'e' | 'o' => 0.62,
        'a'..='z' => 0.64,
        '0'..='9' => 0.64,
        'I' | 'J' => 0.30,
        'L' => 0.56,
        'F' | 'E' | 'T' | 'P' | 'S' => 0.64,
        'M' => 0.87,
        'W' => 0.99,
        'A'..='Z' => 0.79,
        '+' | '=' | '<' | '>' | '~' | '×' => 0.84,
        '_' | '*' | '"' | '–' => 0.52,
        '%' => 0.96,
        '#' | '$' | '&' => 0.84,
        '—' | '…' => 1.0,
        'Δ' | 'λ' | 'α' | 'β' | 'ρ' => 0.70,
        '±' | '≥' | '≤' | '−' => 0.84,
        _ => 1.0,
    }
}

/// Width in pixels of `s` set at `px` pixels.
pub fn text_width(s: &str, px: f64) -> f64 {
    s.chars().map(advance).sum::<f64>() * px
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn widths_add_up_and_unknown_characters_count_wide() {
        assert_eq!(text_width("", 13.0), 0.0);
        assert!((text_width("mi", 10.0) - 12.6).abs() < 1e-9);
        assert!(text_width("WWW", 12.0) > text_width("iii", 12.0) * 3.0);
        assert_eq!(text_width("漢", 10.0), 10.0);
        assert_eq!(esc("a<b & \"c\"'"), "a&lt;b &amp; &quot;c&quot;&#39;");
    }
}
