//! Error metrics: KITTI-style relative odometry errors, and (for
//! calibration results) per-DoF and projection errors.

use crate::geometry::{se2_of_iso, wrap_angle, Se2};
use crate::recording::tum::TimedPose;
use nalgebra::Isometry3;

/// Relative odometry errors of an estimated trajectory against the truth.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct OdometryErrors {
    /// Mean relative translation error over segments of 10..100 m (%).
    pub trans_pct: f64,
    /// Mean relative rotation error over the same segments (deg / 100 m).
    pub rot_deg_per_100m: f64,
    /// RMS yaw error of relative motions over 1 s (deg).
    pub yaw_rms_1s_deg: f64,
    /// RMS translation error of relative motions over 1 s (m).
    pub trans_rms_1s_m: f64,
    /// Mean relative translation error of the full 3-D poses over the same
    /// segments (%): height and attitude over time count too.
    pub trans3d_pct: f64,
    /// Mean relative rotation error of the full 3-D poses (deg / 100 m).
    pub rot3d_deg_per_100m: f64,
    /// Segments evaluated.
    pub segments: usize,
    /// Poses matched by stamp.
    pub matched: usize,
}

/// Pairs estimated and true poses by stamp (within 1 ms).
fn associate3(est: &[TimedPose], gt: &[TimedPose]) -> Vec<(f64, Isometry3<f64>, Isometry3<f64>)> {
    let mut out = Vec::new();
    let mut j = 0;
    for (t, p) in est {
        while j + 1 < gt.len() && gt[j + 1].0 <= *t + 1e-3 {
            j += 1;
        }
        if let Some((tg, g)) = gt.get(j) {
            if (tg - t).abs() < 1e-3 {
                out.push((*t, *p, *g));
            }
        }
    }
    out
}

/// Pairs estimated and true poses by stamp (within 1 ms), planar parts.
fn associate(est: &[TimedPose], gt: &[TimedPose]) -> Vec<(f64, Se2, Se2)> {
    let mut out = Vec::new();
    let mut j = 0;
    for (t, p) in est {
        while j + 1 < gt.len() && gt[j + 1].0 <= *t + 1e-3 {
            j += 1;
        }
        if let Some((tg, g)) = gt.get(j) {
            if (tg - t).abs() < 1e-3 {
                out.push((*t, se2_of_iso(p), se2_of_iso(g)));
            }
        }
    }
    out
}

/// KITTI-style relative errors on the planar components (x, y, yaw): the
/// odometry is planar by construction, and a road's grade changes the
/// horizontal distance by less than 1e-4 relative.
pub fn odometry_errors(est: &[TimedPose], gt: &[TimedPose]) -> OdometryErrors {
    let pairs = associate(est, gt);
    let n = pairs.len();
    let mut dist = vec![0.0; n];
    for i in 1..n {
        dist[i] = dist[i - 1] + (pairs[i].2.t() - pairs[i - 1].2.t()).norm();
    }
    let rel_err = |i: usize, j: usize| {
        let g = pairs[i].2.inverse().compose(&pairs[j].2);
        let e = pairs[i].1.inverse().compose(&pairs[j].1);
        g.inverse().compose(&e)
    };
    let (mut te, mut re, mut segs) = (0.0, 0.0, 0usize);
    // First frames every 1 s-ish (10 frames), as the KITTI devkit does.
    for i in (0..n).step_by(10) {
        for len in (10..=100).step_by(10) {
            let len = len as f64;
            let Some(j) = (i..n).find(|&j| dist[j] - dist[i] >= len) else {
                break;
            };
            let e = rel_err(i, j);
            let d = dist[j] - dist[i];
            te += e.t().norm() / d;
            re += wrap_angle(e.theta).abs().to_degrees() / d;
            segs += 1;
        }
    }
    // The same segments on the full poses (the first frames of both
    // trajectories need not agree: relative motions only).
    let full = associate3(est, gt);
    let (mut te3, mut re3, mut segs3) = (0.0, 0.0, 0usize);
    if full.len() == n {
        for i in (0..n).step_by(10) {
            for len in (10..=100).step_by(10) {
                let Some(j) = (i..n).find(|&j| dist[j] - dist[i] >= len as f64) else {
                    break;
                };
                let g = full[i].2.inverse() * full[j].2;
                let e = full[i].1.inverse() * full[j].1;
                let err = g.inverse() * e;
                let d = dist[j] - dist[i];
                te3 += err.translation.vector.norm() / d;
                re3 += err.rotation.angle().to_degrees() / d;
                segs3 += 1;
            }
        }
    }
    let (mut y2, mut t2, mut k) = (0.0, 0.0, 0usize);
    for i in 0..n {
        let Some(j) = (i + 1..n).find(|&j| pairs[j].0 - pairs[i].0 >= 1.0 - 1e-3) else {
            break;
        };
        let e = rel_err(i, j);
        y2 += wrap_angle(e.theta).to_degrees().powi(2);
        t2 += e.t().norm_squared();
        k += 1;
    }
    OdometryErrors {
        trans_pct: if segs > 0 { 100.0 * te / segs as f64 } else { f64::NAN },
        rot_deg_per_100m: if segs > 0 { 100.0 * re / segs as f64 } else { f64::NAN },
        yaw_rms_1s_deg: if k > 0 { (y2 / k as f64).sqrt() } else { f64::NAN },
        trans_rms_1s_m: if k > 0 { (t2 / k as f64).sqrt() } else { f64::NAN },
        trans3d_pct: if segs3 > 0 { 100.0 * te3 / segs3 as f64 } else { f64::NAN },
        rot3d_deg_per_100m: if segs3 > 0 { 100.0 * re3 / segs3 as f64 } else { f64::NAN },
        segments: segs,
        matched: n,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::iso_from_xyzrpy;

    #[test]
    fn perfect_and_scaled_trajectories() {
        let gt: Vec<TimedPose> = (0..600)
            .map(|i| (i as f64 * 0.1, iso_from_xyzrpy(i as f64 * 0.8, 0.0, 0.0, 0.0, 0.0, 0.0)))
            .collect();
        let e = odometry_errors(&gt, &gt);
        assert!(e.trans_pct < 1e-9 && e.segments > 0);
        let scaled: Vec<TimedPose> = gt
            .iter()
            .map(|(t, p)| (*t, iso_from_xyzrpy(p.translation.vector.x * 1.01, 0.0, 0.0, 0.0, 0.0, 0.0)))
            .collect();
        let e = odometry_errors(&scaled, &gt);
        assert!((e.trans_pct - 1.0).abs() < 1e-6, "{e:?}");
    }
}

/// Calibration errors against the ground truth (the paper's metrics).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CalibrationErrors {
    /// Error per DoF: estimate − truth (m, deg).
    pub delta: crate::geometry::PoseDeg,
    /// Horizontal (x, y) error (m).
    pub planar_m: f64,
    /// Mean backward–forward projection error of control points from the reference's scans (m).
    pub projection_m: f64,
    /// The same for the control points' directions at 100 m range (m).
    pub projection_100m_m: f64,
    /// Control points used.
    pub control_points: usize,
}

/// Errors of an estimated T_ref_target given the true one; control points
/// are points of the reference's scans (reference frame).
pub fn calibration_errors(
    est: &nalgebra::Isometry3<f64>,
    truth: &nalgebra::Isometry3<f64>,
    control: &[nalgebra::Point3<f64>],
) -> CalibrationErrors {
    use crate::geometry::{wrap_angle, PoseDeg};
    let e = PoseDeg::from_iso(est);
    let g = PoseDeg::from_iso(truth);
    let delta = PoseDeg {
        x: e.x - g.x,
        y: e.y - g.y,
        z: e.z - g.z,
        roll_deg: wrap_angle((e.roll_deg - g.roll_deg).to_radians()).to_degrees(),
        pitch_deg: wrap_angle((e.pitch_deg - g.pitch_deg).to_radians()).to_degrees(),
        yaw_deg: wrap_angle((e.yaw_deg - g.yaw_deg).to_radians()).to_degrees(),
    };
    // Backward with the estimate into the target frame, forward with the truth.
    let round = truth * est.inverse();
    let (mut s, mut s100) = (0.0, 0.0);
    for p in control {
        s += (round * p - p).norm();
        let d = p.coords.norm();
        if d > 1e-6 {
            let q = nalgebra::Point3::from(p.coords * (100.0 / d));
            s100 += (round * q - q).norm();
        }
    }
    let n = control.len().max(1) as f64;
    CalibrationErrors {
        delta,
        planar_m: delta.x.hypot(delta.y),
        projection_m: s / n,
        projection_100m_m: s100 / n,
        control_points: control.len(),
    }
}

/// Up to `n` control points drawn evenly from a recording sensor's scans.
pub fn control_points(rec: &crate::recording::Recording, si: usize, n: usize) -> crate::error::Result<Vec<nalgebra::Point3<f64>>> {
    let scans = &rec.scans[si];
    let mut out = Vec::with_capacity(n);
    let gate = crate::scan::RangeGate::default();
    let per = n.div_ceil(scans.len().clamp(1, 40));
    for sc in scans.iter().step_by((scans.len() / 40).max(1)) {
        let pts = rec.read_scan(si, sc)?;
        let valid: Vec<_> = pts.iter().filter(|p| gate.check(p).is_ok()).collect();
        for p in valid.iter().step_by((valid.len() / per).max(1)).take(per) {
            out.push(nalgebra::Point3::new(p.x as f64, p.y as f64, p.z as f64));
        }
        if out.len() >= n {
            break;
        }
    }
    out.truncate(n);
    Ok(out)
}
