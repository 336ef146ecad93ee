//! Smooth vehicle paths: segments of lines and circular arcs, driven at a
//! constant speed, parametrised by arc length.

use crate::geometry::{wrap_angle, Se2};

/// The shape of the drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PathKind {
    /// A rounded rectangle (urban block loop) with four 90° turns.
    Loop,
    /// Two tangent circles, turning left then right.
    FigureEight,
    /// A straight road.
    Straight,
}

#[derive(Debug, Clone, Copy)]
enum Seg {
    Line { len: f64 },
    /// Signed curvature (1/m, left positive) and length.
    Arc { k: f64, len: f64 },
}

/// A path made of segments, starting at the origin heading +x.
#[derive(Debug, Clone)]
pub struct Path {
    segs: Vec<(Seg, Se2, f64)>, // segment, start pose, start arc length
    length: f64,
    closed: bool,
}

impl Path {
    /// Builds a path of `kind` whose length is `length` metres.
    pub fn new(kind: PathKind, length: f64) -> Path {
        let segs = match kind {
            PathKind::Straight => vec![Seg::Line { len: length }],
            PathKind::Loop => {
                // Sides a = 2b; corner radius r: P = 2(a+b) − 8r + 2πr.
                let r = 12.0f64.min(length / 40.0);
                let b = (length + 8.0 * r - std::f64::consts::TAU * r) / 6.0;
                let a = 2.0 * b;
                let q = std::f64::consts::FRAC_PI_2 * r;
                let mut v = Vec::new();
                for side in [a, b, a, b] {
                    v.push(Seg::Line { len: side - 2.0 * r });
                    v.push(Seg::Arc { k: 1.0 / r, len: q });
                }
                v
            }
            PathKind::FigureEight => {
                let r = length / (2.0 * std::f64::consts::TAU);
                let c = std::f64::consts::TAU * r;
                vec![Seg::Arc { k: 1.0 / r, len: c }, Seg::Arc { k: -1.0 / r, len: c }]
            }
        };
        let mut out = Vec::new();
        let mut pose = Se2::IDENTITY;
        let mut s0 = 0.0;
        for seg in segs {
            out.push((seg, pose, s0));
            let len = match seg {
                Seg::Line { len } | Seg::Arc { len, .. } => len,
            };
            pose = advance(&pose, seg, len);
            s0 += len;
        }
        Path { segs: out, length: s0, closed: kind != PathKind::Straight }
    }

    /// Total length (m).
    pub fn length(&self) -> f64 {
        self.length
    }

    /// Pose and signed curvature at arc length `s` (wrapping for closed paths).
    pub fn at(&self, s: f64) -> (Se2, f64) {
        let s = if self.closed { s.rem_euclid(self.length) } else { s.clamp(0.0, self.length) };
        let idx = self.segs.iter().rposition(|(_, _, s0)| *s0 <= s).unwrap_or(0);
        let (seg, start, s0) = self.segs[idx];
        let k = match seg {
            Seg::Arc { k, .. } => k,
            Seg::Line { .. } => 0.0,
        };
        (advance(&start, seg, s - s0), k)
    }
}

fn advance(p: &Se2, seg: Seg, ds: f64) -> Se2 {
    match seg {
        Seg::Line { .. } => Se2::new(p.x + ds * p.theta.cos(), p.y + ds * p.theta.sin(), p.theta),
        Seg::Arc { k, .. } => {
            let dth = k * ds;
            // Exact integration of a constant-curvature arc.
            let (x, y) = if dth.abs() < 1e-9 {
                (ds * p.theta.cos(), ds * p.theta.sin())
            } else {
                let r = 1.0 / k;
                (r * ((p.theta + dth).sin() - p.theta.sin()), -r * ((p.theta + dth).cos() - p.theta.cos()))
            };
            Se2::new(p.x + x, p.y + y, wrap_angle(p.theta + dth))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loop_closes_and_is_continuous() {
        let p = Path::new(PathKind::Loop, 480.0);
        assert!((p.length() - 480.0).abs() < 1e-6);
        let (end, _) = p.at(479.9999);
        assert!(end.x.abs() < 1e-3 && end.y.abs() < 1e-3 && end.theta.abs() < 1e-3);
        let mut prev = p.at(0.0).0;
        for i in 1..4800 {
            let q = p.at(i as f64 * 0.1).0;
            assert!(((q.x - prev.x).powi(2) + (q.y - prev.y).powi(2)).sqrt() < 0.1001);
            prev = q;
        }
        let f8 = Path::new(PathKind::FigureEight, 400.0);
        let (e, _) = f8.at(399.9999);
        assert!(e.x.abs() < 1e-3 && e.y.abs() < 1e-3);
    }
}
