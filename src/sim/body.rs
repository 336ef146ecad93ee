//! The vehicle body on its suspension. A car's sensors do not ride the road
//! rigidly: the body stands on four wheels (so it follows the road averaged
//! over its wheelbase and track), rolls outwards in a turn and pitches
//! under braking and acceleration (a damped spring–mass mode of about
//! 1.5 Hz), and vibrates by hundredths of a degree at 1–3 Hz.

use super::ground::Ground;
use super::rng::Rng;
use crate::geometry::iso_from_xyzrpy;
use nalgebra::{Isometry3, Translation3};

/// How the simulated body moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyParams {
    /// The first simulator's vehicle: attitude from the road's gradient at
    /// one point, no suspension.
    pub rigid: bool,
    /// Body roll per lateral acceleration (deg per m/s², outwards).
    pub roll_gain_deg: f64,
    /// Body pitch per longitudinal acceleration (deg per m/s², nose down
    /// under braking).
    pub pitch_gain_deg: f64,
    /// Amplitude of the vibration in roll and in pitch (deg) at 10 m/s;
    /// it grows with speed.
    pub vibration_deg: f64,
    /// Amplitude of the vertical vibration (m) at 10 m/s.
    pub heave_m: f64,
    /// Wheelbase (m).
    pub wheelbase_m: f64,
    /// Track (m).
    pub track_m: f64,
    /// Natural frequency of the body's roll and pitch mode (Hz).
    pub natural_hz: f64,
    /// Damping ratio of that mode.
    pub damping: f64,
    /// Height of the axis the body rolls and pitches about (m above the road).
    pub roll_centre_m: f64,
}

impl Default for BodyParams {
    fn default() -> Self {
        BodyParams {
            rigid: false,
            roll_gain_deg: 0.4,
            pitch_gain_deg: 0.3,
            vibration_deg: 0.03,
            heave_m: 0.003,
            wheelbase_m: 2.8,
            track_m: 1.6,
            natural_hz: 1.5,
            damping: 0.5,
            roll_centre_m: 0.5,
        }
    }
}

impl BodyParams {
    /// The bounds `is_valid` checks, as a user reads them.
    pub const BOUNDS: &'static str =
        "0 ≤ roll and pitch gains ≤ 5°/(m/s²), 0 ≤ vibration ≤ 1°, 0 ≤ heave ≤ 0.05 m, 0.5 ≤ wheelbase ≤ 10 m, 0.5 ≤ track ≤ 4 m";

    /// Whether the body is one a drive can be simulated with.
    pub fn is_valid(&self) -> bool {
        (0.0..=5.0).contains(&self.roll_gain_deg)
            && (0.0..=5.0).contains(&self.pitch_gain_deg)
            && (0.0..=1.0).contains(&self.vibration_deg)
            && (0.0..=0.05).contains(&self.heave_m)
            && (0.5..=10.0).contains(&self.wheelbase_m)
            && (0.5..=4.0).contains(&self.track_m)
            && self.natural_hz > 0.0
            && self.damping > 0.0
    }
}

/// Step of the suspension's integration and of its table (s).
const DT: f64 = 0.002;
/// The table starts this long before t = 0 (s), so that the first scans
/// see a settled body.
const LEAD_S: f64 = 2.0;
/// Vibration modes per axis.
const VIB_MODES: usize = 2;
/// Speed at which the vibration has its nominal amplitude (m/s).
const VIB_REF_SPEED: f64 = 10.0;

/// The body's deflection on its springs over a drive.
pub struct Body {
    p: BodyParams,
    /// (roll, pitch) in rad every `DT` from `-LEAD_S`.
    table: Vec<(f64, f64)>,
    /// (amplitude scale, frequency Hz, phase) per axis: roll, pitch, heave.
    vib: [[(f64, f64, f64); VIB_MODES]; 3],
}

impl Body {
    /// The body over a drive of `duration` seconds, driven by the lateral
    /// and longitudinal accelerations `accel(t)` (m/s², left and forward
    /// positive), with vibration phases from `rng`.
    pub fn new(p: BodyParams, duration: f64, accel: impl Fn(f64) -> (f64, f64), rng: &mut Rng) -> Body {
        let vib =
            [0, 1, 2].map(|_| [0; VIB_MODES].map(|_| (rng.range(0.5, 1.0), rng.range(1.0, 3.0), rng.range(0.0, std::f64::consts::TAU))));
        if p.rigid {
            return Body { p, table: Vec::new(), vib };
        }
        let w = std::f64::consts::TAU * p.natural_hz;
        // Steady state: outwards in a turn (a left turn rolls the right
        // side down: positive roll), nose down under braking (positive pitch).
        let target = |t: f64| {
            let (lat, lon) = accel(t);
            (p.roll_gain_deg.to_radians() * lat, -p.pitch_gain_deg.to_radians() * lon)
        };
        let n = ((duration + 2.0 * LEAD_S) / DT).ceil() as usize + 1;
        let mut table = Vec::with_capacity(n);
        let (mut x, mut v) = (target(-LEAD_S), (0.0, 0.0));
        for i in 0..n {
            table.push(x);
            let s = target(-LEAD_S + i as f64 * DT);
            // x'' = ω² (s − x) − 2ζω x', semi-implicit Euler (stable at ωΔt ≪ 1).
            v.0 += DT * (w * w * (s.0 - x.0) - 2.0 * p.damping * w * v.0);
            v.1 += DT * (w * w * (s.1 - x.1) - 2.0 * p.damping * w * v.1);
            x.0 += DT * v.0;
            x.1 += DT * v.1;
        }
        Body { p, table, vib }
    }

    /// The body's pose at `t` over the vehicle's road position `(x, y,
    /// heading)` at speed `speed`: on the ground, and on its suspension
    /// unless rigid.
    pub fn pose(&self, ground: &Ground, x: f64, y: f64, heading: f64, t: f64, speed: f64) -> Isometry3<f64> {
        if self.p.rigid {
            let (gx, gy) = ground.grad(x, y);
            let (s, c) = heading.sin_cos();
            let along = gx * c + gy * s;
            let left = -gx * s + gy * c;
            // Nose up (rising ahead) is a negative pitch in R = Rz·Ry·Rx.
            return iso_from_xyzrpy(x, y, ground.z(x, y), left.atan(), -along.atan(), heading);
        }
        // The body's plane through its four contact patches.
        let (s, c) = heading.sin_cos();
        let (hl, hw) = (0.5 * self.p.wheelbase_m, 0.5 * self.p.track_m);
        let at = |a: f64, l: f64| ground.z(x + a * c - l * s, y + a * s + l * c);
        let (fl, fr, rl, rr) = (at(hl, hw), at(hl, -hw), at(-hl, hw), at(-hl, -hw));
        let z = 0.25 * (fl + fr + rl + rr);
        let along = 0.5 * (fl + fr - rl - rr) / self.p.wheelbase_m;
        let left = 0.5 * (fl + rl - fr - rr) / self.p.track_m;
        let road = iso_from_xyzrpy(x, y, z, left.atan(), -along.atan(), heading);
        let (roll, pitch) = self.deflection(t);
        let scale = (speed.abs() / VIB_REF_SPEED).min(1.5);
        let vib = |axis: usize, t: f64| -> f64 {
            self.vib[axis]
                .iter()
                .map(|&(a, f, ph)| a * (std::f64::consts::TAU * f * t + ph).sin())
                .sum::<f64>()
                * scale
                / VIB_MODES as f64
        };
        let vib_rad = self.p.vibration_deg.to_radians();
        let (roll, pitch) = (roll + vib_rad * vib(0, t), pitch + vib_rad * vib(1, t));
        let heave = self.p.heave_m * vib(2, t);
        let centre = Translation3::new(0.0, 0.0, self.p.roll_centre_m);
        road * centre * iso_from_xyzrpy(0.0, 0.0, heave, roll, pitch, 0.0) * centre.inverse()
    }

    /// (roll, pitch) of the springs at `t` (rad), without vibration.
    pub fn deflection(&self, t: f64) -> (f64, f64) {
        if self.table.is_empty() {
            return (0.0, 0.0);
        }
        let f = ((t + LEAD_S) / DT).clamp(0.0, (self.table.len() - 1) as f64);
        let i = (f.floor() as usize).min(self.table.len().saturating_sub(2));
        let u = f - i as f64;
        let (a, b) = (self.table[i], self.table[(i + 1).min(self.table.len() - 1)]);
        (a.0 + u * (b.0 - a.0), a.1 + u * (b.1 - a.1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// In a steady left turn the body settles rolled outwards by the gain
    /// times the lateral acceleration; braking pitches the nose down; with
    /// no acceleration the springs rest.
    #[test]
    fn the_body_rolls_out_of_a_turn_and_dives_under_braking() {
        let p = BodyParams::default();
        let accel = |t: f64| {
            if t < 10.0 {
                (0.0, 0.0)
            } else if t < 20.0 {
                (2.0, 0.0)
            } else {
                (0.0, -3.0)
            }
        };
        let b = Body::new(p, 30.0, accel, &mut Rng::new(1));
        let deg = f64::to_degrees;
        assert!(b.deflection(9.0).0.abs() < 1e-9);
        assert!((deg(b.deflection(19.0).0) - 0.8).abs() < 1e-3, "{:?}", b.deflection(19.0));
        assert!((deg(b.deflection(29.0).1) - 0.9).abs() < 1e-3, "{:?}", b.deflection(29.0));
        // The mode overshoots a step (ζ = 0.5): about 16 %.
        let peak = (0..500).map(|k| deg(b.deflection(10.0 + k as f64 * 0.002).0)).fold(0.0, f64::max);
        assert!(peak > 0.85 && peak < 1.0, "peak roll {peak}");
    }

    /// On a level road, a body standing on a crossfall is rolled by it, and
    /// a rigid body's attitude is the gradient at its reference point.
    #[test]
    fn the_body_stands_on_its_four_wheels() {
        let flat = Ground {
            sx: 0.0,
            sy: 0.02,
            waves: Vec::new(),
            crown: None,
        };
        let b = Body::new(BodyParams::default(), 1.0, |_| (0.0, 0.0), &mut Rng::new(1));
        let q = b.pose(&flat, 5.0, 0.0, 0.0, 0.5, 0.0);
        let (roll, pitch, _) = q.rotation.euler_angles();
        assert!((roll - 0.02f64.atan()).abs() < 1e-9 && pitch.abs() < 1e-9);
        let rigid = Body::new(
            BodyParams {
                rigid: true,
                ..BodyParams::default()
            },
            1.0,
            |_| (0.0, 0.0),
            &mut Rng::new(1),
        );
        let r = rigid.pose(&flat, 5.0, 0.0, 0.0, 0.5, 8.0);
        assert!((r.rotation.euler_angles().0 - roll).abs() < 1e-9);
    }
}
