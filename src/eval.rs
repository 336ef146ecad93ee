//! Error metrics: KITTI-style relative odometry errors, and (for
//! calibration results) per-DoF and projection errors.

use crate::geometry::{se2_of_iso, wrap_angle, Se2};
use crate::recording::tum::TimedPose;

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
    /// Segments evaluated.
    pub segments: usize,
    /// Poses matched by stamp.
    pub matched: usize,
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
