//! Poses and frame conventions.
//!
//! Vehicle frame: x forward, y left, z up. Rotations from roll/pitch/yaw are
//! `R = Rz(yaw) · Ry(pitch) · Rx(roll)` and `p_parent = R · p_child + t`.
//! Degrees at every interface (files, messages, logs), radians inside.

use nalgebra::{Isometry2, Isometry3, Matrix2, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let mut r = a.rem_euclid(std::f64::consts::TAU);
    if r > std::f64::consts::PI {
        r -= std::f64::consts::TAU;
    }
    r
}

/// 2-D rotation matrix.
pub fn rot2(theta: f64) -> Matrix2<f64> {
    let (s, c) = theta.sin_cos();
    Matrix2::new(c, -s, s, c)
}

/// A planar pose (x, y, yaw) in metres and radians.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Se2 {
    /// Translation x (m).
    pub x: f64,
    /// Translation y (m).
    pub y: f64,
    /// Heading (rad).
    pub theta: f64,
}

impl Se2 {
    /// The identity.
    pub const IDENTITY: Se2 = Se2 {
        x: 0.0,
        y: 0.0,
        theta: 0.0,
    };

    /// Builds a pose; the angle is wrapped.
    pub fn new(x: f64, y: f64, theta: f64) -> Self {
        Se2 {
            x,
            y,
            theta: wrap_angle(theta),
        }
    }

    /// Translation part.
    pub fn t(&self) -> Vector2<f64> {
        Vector2::new(self.x, self.y)
    }

    /// Rotation matrix.
    pub fn r(&self) -> Matrix2<f64> {
        rot2(self.theta)
    }

    /// `self ∘ other`.
    pub fn compose(&self, o: &Se2) -> Se2 {
        let t = self.r() * o.t() + self.t();
        Se2::new(t.x, t.y, self.theta + o.theta)
    }

    /// The inverse pose.
    pub fn inverse(&self) -> Se2 {
        let t = -(self.r().transpose() * self.t());
        Se2::new(t.x, t.y, -self.theta)
    }

    /// Applies the pose to a point.
    pub fn apply(&self, p: &Vector2<f64>) -> Vector2<f64> {
        self.r() * p + self.t()
    }

    /// Interpolates linearly in translation and along the shortest arc in yaw.
    pub fn lerp(&self, o: &Se2, s: f64) -> Se2 {
        let dth = wrap_angle(o.theta - self.theta);
        Se2::new(self.x + s * (o.x - self.x), self.y + s * (o.y - self.y), self.theta + s * dth)
    }

    /// The SE(2) exponential of a twist (vx, vy, ω) applied for unit time:
    /// motion along a circular arc.
    pub fn exp(vx: f64, vy: f64, w: f64) -> Se2 {
        let (a, b) = if w.abs() < 1e-9 {
            (1.0, 0.0)
        } else {
            (w.sin() / w, (1.0 - w.cos()) / w)
        };
        Se2::new(a * vx - b * vy, b * vx + a * vy, w)
    }

    /// The twist whose exponential is this pose.
    pub fn log(&self) -> (f64, f64, f64) {
        let w = self.theta;
        let (a, b) = if w.abs() < 1e-9 {
            (1.0, 0.0)
        } else {
            (w.sin() / w, (1.0 - w.cos()) / w)
        };
        // Inverse of [[a, −b], [b, a]].
        let det = a * a + b * b;
        ((a * self.x + b * self.y) / det, (-b * self.x + a * self.y) / det, w)
    }

    /// Geodesic interpolation: constant twist from `self` (s = 0) to `o`
    /// (s = 1). A vehicle's path between two scans is an arc, not a chord.
    pub fn interpolate(&self, o: &Se2, s: f64) -> Se2 {
        let (vx, vy, w) = self.inverse().compose(o).log();
        self.compose(&Se2::exp(vx * s, vy * s, w * s))
    }

    /// As a nalgebra isometry.
    pub fn to_iso(&self) -> Isometry2<f64> {
        Isometry2::new(self.t(), self.theta)
    }
}

/// A 6-DoF pose in the units used at interfaces: metres and degrees.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseDeg {
    /// x (m).
    pub x: f64,
    /// y (m).
    pub y: f64,
    /// z (m).
    pub z: f64,
    /// Roll (deg).
    pub roll_deg: f64,
    /// Pitch (deg).
    pub pitch_deg: f64,
    /// Yaw (deg).
    pub yaw_deg: f64,
}

impl PoseDeg {
    /// Converts to an isometry, `R = Rz(yaw)·Ry(pitch)·Rx(roll)`.
    pub fn to_iso(&self) -> Isometry3<f64> {
        iso_from_xyzrpy(
            self.x,
            self.y,
            self.z,
            self.roll_deg.to_radians(),
            self.pitch_deg.to_radians(),
            self.yaw_deg.to_radians(),
        )
    }

    /// Converts from an isometry.
    pub fn from_iso(iso: &Isometry3<f64>) -> Self {
        let (r, p, y) = iso.rotation.euler_angles();
        let t = iso.translation.vector;
        PoseDeg {
            x: t.x,
            y: t.y,
            z: t.z,
            roll_deg: r.to_degrees(),
            pitch_deg: p.to_degrees(),
            yaw_deg: y.to_degrees(),
        }
    }

    /// (x, y, z, roll, pitch, yaw), the order of every per-DoF array.
    pub fn to_array(&self) -> [f64; 6] {
        [self.x, self.y, self.z, self.roll_deg, self.pitch_deg, self.yaw_deg]
    }

    /// The inverse of `to_array`.
    pub fn from_array(v: [f64; 6]) -> Self {
        let [x, y, z, roll_deg, pitch_deg, yaw_deg] = v;
        PoseDeg {
            x,
            y,
            z,
            roll_deg,
            pitch_deg,
            yaw_deg,
        }
    }

    /// True when every field is finite.
    pub fn is_finite(&self) -> bool {
        [self.x, self.y, self.z, self.roll_deg, self.pitch_deg, self.yaw_deg]
            .iter()
            .all(|v| v.is_finite())
    }

    /// True for a sensor mount: finite, within 1 km of the vehicle's
    /// origin, angles within ±360°. (A yaw of 1e300° is finite, and its
    /// sine is noise.)
    pub fn is_plausible_mount(&self) -> bool {
        self.is_finite()
            && [self.x, self.y, self.z].iter().all(|v| v.abs() <= 1000.0)
            && [self.roll_deg, self.pitch_deg, self.yaw_deg].iter().all(|v| v.abs() <= 360.0)
    }
}

/// Builds an isometry from x, y, z and roll, pitch, yaw in radians.
pub fn iso_from_xyzrpy(x: f64, y: f64, z: f64, roll: f64, pitch: f64, yaw: f64) -> Isometry3<f64> {
    // nalgebra's from_euler_angles is exactly Rz(yaw)·Ry(pitch)·Rx(roll).
    let q = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
    Isometry3::from_parts(Translation3::new(x, y, z), q)
}

/// Roll and pitch (rad) of the rotation that takes the unit `up` vector of a
/// frame to its own z axis: the tilt of a sensor whose ground normal, seen
/// in the sensor frame, is `up`.
pub fn tilt_from_up(up: &Vector3<f64>) -> (f64, f64) {
    // Sensor with attitude R = Ry(pitch)·Rx(roll) over level ground sees the
    // world up vector as Rᵀ·e_z = (-sin p, sin r cos p, cos r cos p).
    let u = up.normalize();
    let pitch = (-u.x).clamp(-1.0, 1.0).asin();
    let roll = u.y.atan2(u.z);
    (roll, pitch)
}

/// The rotation `Ry(pitch)·Rx(roll)`.
pub fn tilt_rotation(roll: f64, pitch: f64) -> Rotation3<f64> {
    Rotation3::from_euler_angles(roll, pitch, 0.0)
}

/// Planar part (x, y, yaw) of a 3-D pose.
pub fn se2_of_iso(iso: &Isometry3<f64>) -> Se2 {
    let (_, _, yaw) = iso.rotation.euler_angles();
    Se2::new(iso.translation.vector.x, iso.translation.vector.y, yaw)
}

/// Lifts a planar pose to 3-D (z = roll = pitch = 0).
pub fn iso_of_se2(p: &Se2) -> Isometry3<f64> {
    iso_from_xyzrpy(p.x, p.y, 0.0, 0.0, 0.0, p.theta)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_is_in_range() {
        for k in -20..20 {
            let a = k as f64 * 0.7;
            let w = wrap_angle(a);
            assert!(w > -std::f64::consts::PI - 1e-12 && w <= std::f64::consts::PI);
            assert!(((a - w) / std::f64::consts::TAU).fract().abs() < 1e-9 || ((a - w) / std::f64::consts::TAU).fract().abs() > 1.0 - 1e-9);
        }
    }

    #[test]
    fn se2_compose_inverse() {
        let a = Se2::new(1.0, -2.0, 0.4);
        let b = Se2::new(-0.3, 0.5, -1.2);
        let c = a.compose(&b).compose(&b.inverse());
        assert!((c.x - a.x).abs() < 1e-12 && (c.y - a.y).abs() < 1e-12 && (c.theta - a.theta).abs() < 1e-12);
        let iso = a.to_iso() * b.to_iso();
        let ab = a.compose(&b);
        assert!((iso.translation.vector.x - ab.x).abs() < 1e-12);
        assert!((iso.rotation.angle() - ab.theta).abs() < 1e-12);
    }

    #[test]
    fn exp_log_and_arc_interpolation() {
        let p = Se2::new(0.8, 0.13, 0.066);
        let (vx, vy, w) = p.log();
        let q = Se2::exp(vx, vy, w);
        assert!((q.x - p.x).abs() < 1e-12 && (q.y - p.y).abs() < 1e-12 && (q.theta - p.theta).abs() < 1e-12);
        // Half-way along a circle of radius 10 is on the circle.
        let a = Se2::new(10.0, 0.0, std::f64::consts::FRAC_PI_2);
        let b = Se2::new(0.0, 10.0, std::f64::consts::PI);
        let m = a.interpolate(&b, 0.5);
        assert!((m.t().norm() - 10.0).abs() < 1e-9);
    }

    #[test]
    fn rpy_roundtrip_and_convention() {
        let p = PoseDeg {
            x: -1.2,
            y: 0.05,
            z: 1.88,
            roll_deg: 0.3,
            pitch_deg: -0.2,
            yaw_deg: 179.2,
        };
        let q = PoseDeg::from_iso(&p.to_iso());
        for (a, b) in [
            (p.x, q.x),
            (p.roll_deg, q.roll_deg),
            (p.pitch_deg, q.pitch_deg),
            (p.yaw_deg, q.yaw_deg),
        ] {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
        // R = Rz·Ry·Rx
        let (r, pi, y) = (0.1, -0.2, 0.3);
        let m = Rotation3::from_axis_angle(&Vector3::z_axis(), y)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), pi)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), r);
        let iso = iso_from_xyzrpy(0.0, 0.0, 0.0, r, pi, y);
        assert!((iso.rotation.to_rotation_matrix().matrix() - m.matrix()).norm() < 1e-12);
    }

    #[test]
    fn tilt_from_up_inverts_attitude() {
        let (r, p) = (0.02, -0.015);
        let att = tilt_rotation(r, p);
        let up = att.transpose() * Vector3::z();
        let (r2, p2) = tilt_from_up(&up);
        assert!((r - r2).abs() < 1e-12 && (p - p2).abs() < 1e-12);
    }
}
