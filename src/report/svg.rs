//! Plain SVG figures: a frame mapping data to pixels, axes with ticks,
//! dot clouds as one path per series (a few bytes a point), polylines.

use std::fmt::Write as _;

/// Escapes text for HTML and SVG.
pub fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Data bounds drawn into a `w` × `h` pixel box with a margin for axes.
#[derive(Debug, Clone, Copy)]
pub struct Frame {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    w: f64,
    h: f64,
}

const MARGIN: f64 = 48.0;

impl Frame {
    /// A frame over the points given (at least a small span), widened so
    /// that one metre is as long across as up when `equal` (a map).
    pub fn around(pts: impl Iterator<Item = (f64, f64)>, w: f64, h: f64, equal: bool) -> Frame {
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for (x, y) in pts.filter(|(x, y)| x.is_finite() && y.is_finite()) {
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        }
        if x0 > x1 {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        let pad = |a: f64, b: f64| {
            let p = ((b - a) * 0.04).max(1e-6);
            (a - p, b + p)
        };
        let ((mut x0, mut x1), (mut y0, mut y1)) = (pad(x0, x1), pad(y0, y1));
        if equal {
            let (sx, sy) = ((x1 - x0) / (w - 2.0 * MARGIN), (y1 - y0) / (h - 2.0 * MARGIN));
            let s = sx.max(sy);
            let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
            let (hw, hh) = (s * (w - 2.0 * MARGIN) / 2.0, s * (h - 2.0 * MARGIN) / 2.0);
            (x0, x1, y0, y1) = (cx - hw, cx + hw, cy - hh, cy + hh);
        }
        Frame { x0, x1, y0, y1, w, h }
    }

    /// Pixel position of a data point (y up).
    pub fn px(&self, x: f64, y: f64) -> (f64, f64) {
        (
            MARGIN + (x - self.x0) / (self.x1 - self.x0) * (self.w - 2.0 * MARGIN),
            self.h - MARGIN - (y - self.y0) / (self.y1 - self.y0) * (self.h - 2.0 * MARGIN),
        )
    }

    /// The opening tag, a white background, the box, five ticks on each
    /// axis and the axis labels.
    pub fn open(&self, title: &str, xlabel: &str, ylabel: &str) -> String {
        let mut s = format!(
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="11"><rect width="{w}" height="{h}" fill="white"/><text x="{tx}" y="16" font-size="13" text-anchor="middle">{t}</text>"#,
            w = self.w,
            h = self.h,
            tx = self.w / 2.0,
            t = esc(title)
        );
        let (l, b) = (MARGIN, self.h - MARGIN);
        let (r, t) = (self.w - MARGIN, MARGIN);
        let _ = write!(
            s,
            r##"<rect x="{l}" y="{t}" width="{}" height="{}" fill="none" stroke="#888"/>"##,
            r - l,
            b - t
        );
        for k in 0..=4 {
            let f = k as f64 / 4.0;
            let (x, y) = (self.x0 + f * (self.x1 - self.x0), self.y0 + f * (self.y1 - self.y0));
            let (px, _) = self.px(x, self.y0);
            let (_, py) = self.px(self.x0, y);
            let _ = write!(
                s,
                r##"<line x1="{px:.1}" y1="{b}" x2="{px:.1}" y2="{}" stroke="#888"/><text x="{px:.1}" y="{}" text-anchor="middle">{}</text><line x1="{l}" y1="{py:.1}" x2="{}" y2="{py:.1}" stroke="#888"/><text x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
                b + 4.0,
                b + 16.0,
                tick(x),
                l - 4.0,
                l - 6.0,
                py + 4.0,
                tick(y)
            );
        }
        let _ = write!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle">{}</text><text x="14" y="{}" text-anchor="middle" transform="rotate(-90 14 {})">{}</text>"#,
            self.w / 2.0,
            self.h - 10.0,
            esc(xlabel),
            self.h / 2.0,
            self.h / 2.0,
            esc(ylabel)
        );
        s
    }

    /// Dots, one path for the series: every point a zero-length segment
    /// drawn with round caps.
    pub fn dots(&self, pts: &[(f64, f64)], color: &str, size: f64) -> String {
        let mut d = String::with_capacity(pts.len() * 14);
        for &(x, y) in pts {
            let (px, py) = self.px(x, y);
            let _ = write!(d, "M{px:.1} {py:.1}h0");
        }
        format!(r#"<path d="{d}" stroke="{color}" stroke-width="{size}" stroke-linecap="round" fill="none"/>"#)
    }

    /// A polyline through the points.
    pub fn line(&self, pts: &[(f64, f64)], color: &str, width: f64) -> String {
        let mut d = String::with_capacity(pts.len() * 14);
        for (i, &(x, y)) in pts.iter().enumerate() {
            let (px, py) = self.px(x, y);
            let _ = write!(d, "{}{px:.1} {py:.1}", if i == 0 { "M" } else { "L" });
        }
        format!(r#"<path d="{d}" stroke="{color}" stroke-width="{width}" fill="none"/>"#)
    }

    /// A legend in the top-left corner: (colour, label) per series.
    pub fn legend(&self, items: &[(&str, &str)]) -> String {
        let mut s = String::new();
        for (i, (color, label)) in items.iter().enumerate() {
            let y = MARGIN + 14.0 + 15.0 * i as f64;
            let _ = write!(
                s,
                r#"<rect x="{}" y="{}" width="10" height="10" fill="{color}"/><text x="{}" y="{}">{}</text>"#,
                MARGIN + 8.0,
                y - 9.0,
                MARGIN + 22.0,
                y,
                esc(label)
            );
        }
        s
    }
}

/// A tick label with as many decimals as its size needs.
fn tick(v: f64) -> String {
    match v.abs() {
        a if a >= 100.0 => format!("{v:.0}"),
        a if a >= 1.0 => format!("{v:.1}"),
        _ => format!("{v:.3}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_map_frame_keeps_metres_square_and_points_inside() {
        let f = Frame::around([(0.0, 0.0), (100.0, 10.0)].into_iter(), 600.0, 400.0, true);
        let (a, b) = (f.px(0.0, 0.0), f.px(10.0, 10.0));
        assert!(((b.0 - a.0) - (a.1 - b.1)).abs() < 1e-9, "{a:?} {b:?}");
        for (x, y) in [(0.0, 0.0), (100.0, 10.0)] {
            let (px, py) = f.px(x, y);
            assert!((MARGIN..=600.0 - MARGIN).contains(&px) && (MARGIN..=400.0 - MARGIN).contains(&py));
        }
        assert_eq!(esc("<a&\"b\">"), "&lt;a&amp;&quot;b&quot;&gt;");
    }
}
