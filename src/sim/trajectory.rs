//! Smooth vehicle paths, driven at a constant speed and parametrised by arc
//! length. Curvature changes along clothoid ramps (linear in arc length), as
//! a steered vehicle's must: a real yaw rate cannot jump from 0 to 38°/s
//! between two scans.

use crate::geometry::{wrap_angle, Se2};

/// The shape of the drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PathKind {
    /// A rounded rectangle (urban block loop) with four 90° turns.
    Loop,
    /// Two 270° loops joined by crossing straights.
    FigureEight,
    /// A straight road.
    Straight,
}

/// Length of a curvature ramp (m).
const RAMP: f64 = 8.0;
/// Integration step of the pose table (m).
const DS: f64 = 0.02;

#[derive(Debug, Clone, Copy)]
enum Piece {
    Line(f64),
    /// Turn by an angle (rad, left positive) at a radius, with ramps.
    Turn(f64, f64),
}

impl Piece {
    /// (length, ramp, peak curvature)
    fn shape(self) -> (f64, f64, f64) {
        match self {
            Piece::Line(l) => (l, 0.0, 0.0),
            Piece::Turn(angle, r) => {
                let k = angle.signum() / r;
                // ∫κ ds = κ (L_arc + ramp) = angle. A turn too short for two
                // full ramps is a clothoid pair reaching 1/r at its middle
                // (with full ramps a 4.5 m corner turned 102°, and a short
                // loop did not close).
                let ramp = RAMP.min(angle.abs() * r);
                let arc = angle.abs() * r - ramp;
                (arc + 2.0 * ramp, ramp, k)
            }
        }
    }

    fn curvature(self, s: f64) -> f64 {
        let (len, ramp, k) = self.shape();
        if ramp == 0.0 {
            return 0.0;
        }
        if s < ramp {
            k * s / ramp
        } else if s > len - ramp {
            k * (len - s) / ramp
        } else {
            k
        }
    }
}

/// A path starting at the origin heading +x, sampled every `DS` metres.
#[derive(Debug, Clone)]
pub struct Path {
    table: Vec<(Se2, f64)>, // pose, curvature
    length: f64,
    closed: bool,
}

impl Path {
    /// Builds a path of `kind` about `length` metres long.
    pub fn new(kind: PathKind, length: f64) -> Path {
        let q = std::f64::consts::FRAC_PI_2;
        let pieces = match kind {
            PathKind::Straight => vec![Piece::Line(length)],
            PathKind::Loop => {
                let r = 12.0f64.min(length / 40.0);
                let turn_len = Piece::Turn(q, r).shape().0;
                // Straights a = 2b with a + b = (length − 4·turn)/2.
                let b = ((length - 4.0 * turn_len) / 6.0).max(1.0);
                let a = 2.0 * b;
                let mut v = Vec::new();
                for side in [a, b, a, b] {
                    v.push(Piece::Line(side));
                    v.push(Piece::Turn(q, r));
                }
                v
            }
            PathKind::FigureEight => {
                // Without ramps the loops close for l = r; with them, solve
                // for the l that brings the first loop's exit onto the
                // crossing diagonal (y = −x), by secant steps.
                let r = ((length - 2.0 * RAMP) / (4.0 + 3.0 * std::f64::consts::PI)).max(5.0);
                let start = Se2::new(0.0, 0.0, q / 2.0);
                let miss = |l: f64| {
                    let e = integrate(&[Piece::Line(l), Piece::Turn(3.0 * q, r)], start, false)
                        .last()
                        .map(|x| x.0)
                        .unwrap_or(start);
                    e.x + e.y
                };
                let (mut l0, mut l1) = (r, r * 1.1);
                let (mut f0, mut f1) = (miss(l0), miss(l1));
                for _ in 0..20 {
                    if (f1 - f0).abs() < 1e-12 {
                        break;
                    }
                    let l2 = l1 - f1 * (l1 - l0) / (f1 - f0);
                    (l0, f0) = (l1, f1);
                    l1 = l2.max(0.5);
                    f1 = miss(l1);
                }
                vec![
                    Piece::Line(l1),
                    Piece::Turn(3.0 * q, r),
                    Piece::Line(2.0 * l1),
                    Piece::Turn(-3.0 * q, r),
                    Piece::Line(l1),
                ]
            }
        };
        // The figure-eight starts at the crossing heading 45°.
        let start = if kind == PathKind::FigureEight {
            Se2::new(0.0, 0.0, q / 2.0)
        } else {
            Se2::IDENTITY
        };
        let table = integrate(&pieces, start, true);
        let n = table.len() - 1;
        Path {
            table,
            length: n as f64 * DS,
            closed: kind != PathKind::Straight,
        }
    }

    /// Total length (m).
    pub fn length(&self) -> f64 {
        self.length
    }

    /// Pose and signed curvature at arc length `s` (wrapping for closed paths).
    pub fn at(&self, s: f64) -> (Se2, f64) {
        let s = if self.closed {
            s.rem_euclid(self.length)
        } else {
            s.clamp(0.0, self.length)
        };
        let f = s / DS;
        let i = (f.floor() as usize).min(self.table.len() - 2);
        let u = f - i as f64;
        let (a, ka) = self.table[i];
        let (b, kb) = self.table[i + 1];
        (a.lerp(&b, u), ka + u * (kb - ka))
    }
}

/// Integrates the pieces' curvature into a pose table every `DS` metres
/// (midpoint rule on the heading).
fn integrate(pieces: &[Piece], start: Se2, with_curvature: bool) -> Vec<(Se2, f64)> {
    let total: f64 = pieces.iter().map(|p| p.shape().0).sum();
    let n = (total / DS).ceil() as usize;
    let mut table = Vec::with_capacity(n + 1);
    let mut pose = start;
    let (mut pi, mut s0) = (0usize, 0.0);
    let mut kappa = |s: f64| -> f64 {
        while pi + 1 < pieces.len() && s >= s0 + pieces[pi].shape().0 {
            s0 += pieces[pi].shape().0;
            pi += 1;
        }
        pieces[pi].curvature(s - s0)
    };
    table.push((pose, kappa(0.0)));
    for i in 0..n {
        let s = i as f64 * DS;
        let km = kappa(s + DS / 2.0);
        let th_mid = pose.theta + km * DS / 2.0;
        pose = Se2::new(
            pose.x + DS * th_mid.cos(),
            pose.y + DS * th_mid.sin(),
            wrap_angle(pose.theta + km * DS),
        );
        let k = if with_curvature { kappa(s + DS) } else { 0.0 };
        table.push((pose, k));
    }
    table
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_close_and_are_smooth() {
        // (kind, length, radius × ramp of its tightest turn): 180 m is the
        // 3 m/s loop, whose 4.5 m corners are too short for full ramps.
        let q = std::f64::consts::FRAC_PI_2;
        for (kind, len, r_ramp) in [
            (PathKind::Loop, 480.0, 12.0 * RAMP),
            (PathKind::Loop, 180.0, 4.5 * (4.5 * q)),
            (PathKind::Loop, 120.0, 3.0 * (3.0 * q)),
            (PathKind::FigureEight, 400.0, 12.0 * RAMP),
        ] {
            let p = Path::new(kind, len);
            assert!((p.length() - len).abs() < 0.05 * len, "{kind:?} length {}", p.length());
            let (end, _) = p.at(p.length() - 1e-9);
            let (st, _) = p.at(0.0);
            assert!(
                (end.t() - st.t()).norm() < 0.05 && wrap_angle(end.theta - st.theta).abs() < 1e-3,
                "{kind:?} closes: {end:?} vs {st:?}"
            );
            let mut prev = p.at(0.0);
            for i in 1..(p.length() * 10.0) as usize {
                let q = p.at(i as f64 * 0.1);
                assert!((q.0.t() - prev.0.t()).norm() < 0.1001);
                // Curvature is continuous: no step larger than a ramp allows.
                assert!((q.1 - prev.1).abs() < 0.1 / r_ramp + 1e-9, "{kind:?} curvature step at {i}");
                prev = q;
            }
        }
    }
}
