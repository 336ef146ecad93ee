//! Map-level refinement of X (gpis-digest §8), scan by scan: each sensor's
//! scans localised in the other sensor's GPIS map, the map brought into the
//! scan's frame with the current X. Per scan: point-to-plane ICP on the
//! map's zero-level surface points, then Gauss–Newton on its GPIS field
//! (the odometry's own registration); the target's scans in the
//! reference's map and the reference's scans in the target's map
//! (symmetrised). The per-scan X are combined by a robust M-estimate, and
//! the mean's covariance comes from batch means over the drive: the scans'
//! errors are correlated over seconds, as the structure in view is, and
//! the odometry drift between the moments the two sensors saw it.
//!
//! Why scans against a map rather than map against map: a map is the
//! sensor's odometry over every moment it saw its surfaces, and two maps
//! aligned at one instant carry both tracks' drift since then (measured:
//! 9 mm planar on a clean loop against the hand-eye's 2.7 mm). A scan
//! carries none of its own sensor's drift, only the other map's between
//! its sight and this scan (seconds, not the map's age).
//!
//! Why the facing gate: two sensors looking opposite ways see opposite
//! faces of poles, trunks and cars. The reference's field of a pole is its
//! near face; the target's points on the far face would pull X along the
//! drive by the pole's width (measured: 11 mm planar on a clean loop without
//! the gate). A point is used only where the field's free side faces the
//! sensor that saw it.
//!
//! Frames: with P_R, P_T the two sensors' odometry poses at one instant,
//! X = P_R⁻¹ · Q, where Q is the target's pose in the reference's odometry
//! frame at that instant; the reverse direction gives X = Q'⁻¹ · P_T, with
//! Q' the reference's pose in the target's frame.

use crate::geometry::Se2;
use crate::gpis::cell::SurfacePoint;
use crate::gpis::map::{GpisMap, MapConfig};
use crate::handeye::TrajSample;
use crate::icp::Target;
use crate::odometry::{register, OdometryConfig};
use crate::preprocess::bev::BevPoint;
use nalgebra::{Matrix3, Vector2, Vector3};
use std::sync::Arc;

/// Refinement settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineConfig {
    /// ICP correspondence gate (m).
    pub gate_m: f64,
    /// ICP iterations at most.
    pub max_iterations: u32,
    /// Surface points farther than this from the vehicle are not kept in a
    /// snapshot (m).
    pub radius_m: f64,
    /// Fewer matched points than this: the scan says nothing.
    pub min_points: usize,
    /// χ²(3) bound for accepting a refinement against the hand-eye
    /// estimate (16.27 = 99.9 %).
    pub chi2_accept: f64,
    /// A refinement refused by that bound raises the hand-eye's σ per DoF
    /// to at least their disagreement: one of the two is wrong.
    pub refusal_widens: bool,
    /// Seconds between the scans each sensor keeps for localisation in the
    /// other's map.
    pub scan_interval_s: f64,
    /// A point is used only where the field's normal and the direction to
    /// the sensor that saw it are within this angle's cosine (0: the free
    /// side faces the sensor, at any incidence).
    pub facing_cos: f64,
    /// A scan whose registration leaves σ(x) or σ(y) above this (m), or
    /// σ(yaw) above this over 20 m (rad), is degenerate (one wall, a
    /// corridor) and not used.
    pub max_scan_sigma_m: f64,
    /// Length of the batches whose means give the combined X's covariance (s).
    pub batch_s: f64,
    /// Huber threshold of the combination, in robust σ of the per-scan X.
    pub huber: f64,
    /// The refinement's x and y are never taken as more certain than this
    /// (m) in its consistency test and the reported σ (not in the fusion's
    /// weights): an error all its scans share, which batch means cannot see.
    pub sigma_floor_m: f64,
    /// Where the motion leaves x, y or yaw undetermined, the refinement
    /// still runs when the hand-eye's σ is within its basin: this (m) in x
    /// and y (a third of the ICP's widest gate)...
    pub basin_sigma_m: f64,
    /// ...and this in yaw (deg).
    pub basin_sigma_deg: f64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            gate_m: 0.1,
            max_iterations: 50,
            radius_m: 60.0,
            min_points: 100,
            chi2_accept: 16.27,
            refusal_widens: true,
            scan_interval_s: 0.5,
            facing_cos: 0.0,
            max_scan_sigma_m: 0.02,
            batch_s: 5.0,
            huber: 2.0,
            sigma_floor_m: 0.005,
            basin_sigma_m: 0.08,
            basin_sigma_deg: 0.5,
        }
    }
}

/// One scan kept for localisation in the other sensor's map.
#[derive(Debug, Clone)]
pub struct ScanSample {
    /// Scan stamp (ns).
    pub stamp_ns: u64,
    /// The sensor's odometry pose at the stamp.
    pub pose: Se2,
    /// The pose the points are expressed at (mid-sweep for de-skewed scans).
    pub scan_pose: Se2,
    /// BEV points (levelled sensor frame, at `scan_pose`).
    pub points: Arc<Vec<Vector2<f64>>>,
}

/// A map snapshot: stamp, odometry pose, zero-level surface points (odometry frame).
pub type SurfaceSnapshot = (u64, Se2, Arc<Vec<SurfacePoint>>);

/// One sensor as the refinement takes it.
#[derive(Debug, Clone, Copy)]
pub struct RefineSide<'a> {
    /// Odometry trajectory.
    pub traj: &'a [TrajSample],
    /// Scans kept.
    pub scans: &'a [ScanSample],
    /// Map snapshots.
    pub snapshots: &'a [SurfaceSnapshot],
}

/// The combined refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Refinement {
    /// X.
    pub x: Se2,
    /// Covariance of (x, y, yaw) of the combined X (batch means).
    pub cov: Matrix3<f64>,
    /// Scans localised (both directions).
    pub scans: usize,
    /// Batches they fell into.
    pub batches: usize,
}

/// A snapshot's surface as a field and as ICP target, built once.
struct Field {
    map: GpisMap,
    icp: Target,
}

impl Field {
    fn new(surface: &[SurfacePoint], map_cfg: &MapConfig) -> Self {
        Field {
            map: GpisMap::from_surface(*map_cfg, surface),
            icp: Target::new(surface.iter().map(|s| s.p).collect(), surface.iter().map(|s| s.n).collect()),
        }
    }

    /// The points (sensor frame) that land on the field's side facing the
    /// sensor at `at`.
    fn facing(&self, points: &[Vector2<f64>], at: &Se2, cos_min: f64) -> Vec<Vector2<f64>> {
        points
            .iter()
            .filter(|p| {
                let q = at.apply(p);
                let v = at.t() - q;
                self.map
                    .mean_grad(&q)
                    .is_some_and(|(_, g)| g.dot(&v) > cos_min * g.norm() * v.norm())
            })
            .copied()
            .collect()
    }
}

/// Localises one scan in `field` from `at`: ICP on the surface points,
/// then the field. `pts` are the scan's points (sensor frame) that face
/// the field (`Field::facing`). None when too few or the registration is
/// degenerate.
fn localise(field: &Field, pts: &[Vector2<f64>], at: &Se2, cfg: &RefineConfig, map_cfg: &MapConfig) -> Option<Se2> {
    if pts.len() < cfg.min_points {
        return None;
    }
    let half = (cfg.max_iterations / 2).max(1);
    let icp = field
        .icp
        .align(pts, None, *at, &[2.5 * cfg.gate_m, cfg.gate_m], half, 0.5 * cfg.gate_m)?;
    if icp.pairs < cfg.min_points {
        return None;
    }
    let ocfg = OdometryConfig {
        max_points: usize::MAX,
        // A field built from surface points is as certain as it gets where
        // it has data: the map's own gate is the right one.
        max_var: map_cfg.query_var_max,
        ..OdometryConfig::default()
    };
    let bev: Vec<BevPoint> = pts.iter().map(|p| BevPoint { p: *p, count: 1 }).collect();
    let reg = register(&field.map, &bev, icp.pose, icp.pose, 0.0, None, &ocfg, &mut Vec::new())?;
    let s = cfg.max_scan_sigma_m;
    let degenerate = reg.cov[(0, 0)] > s * s || reg.cov[(1, 1)] > s * s || reg.cov[(2, 2)] > (s / 20.0).powi(2);
    (reg.inliers >= cfg.min_points && !degenerate).then_some(reg.pose)
}

/// Every kept scan of `from` localised in a map of `into`: (stamp, P, Q),
/// P `into`'s own odometry pose at the stamp, Q the scan's pose at its
/// stamp in `into`'s frame.
/// `c` maps `from`'s odometry frame into `into`'s at an instant, given both
/// poses there. The map is the snapshot (of the first three taken at or
/// after the scan) that the most points face: the other sensor sees a
/// place some seconds after or before this one, and a map taken before the
/// scan may not hold it yet.
fn localise_all(
    from: &RefineSide,
    into: &RefineSide,
    c: impl Fn(&Se2, &Se2) -> Se2,
    cfg: &RefineConfig,
    map_cfg: &MapConfig,
) -> Vec<(u64, Se2, Se2)> {
    let mut fields: Vec<Option<Field>> = (0..into.snapshots.len()).map(|_| None).collect();
    let mut out = Vec::new();
    for s in from.scans {
        let Some(p_into) = crate::handeye::pairs::pose_at(into.traj, s.stamp_ns) else {
            continue;
        };
        // The scan's pose (at its points' time) in `into`'s frame.
        let at = c(&p_into, &s.pose).compose(&s.scan_pose);
        let first = into.snapshots.partition_point(|(t, _, _)| *t < s.stamp_ns);
        let mut best: Option<(usize, Vec<Vector2<f64>>)> = None;
        // Scans come in time order: maps before this one's are done with.
        fields[..first].iter_mut().for_each(|f| *f = None);
        let end = (first + 3).min(into.snapshots.len());
        for (j, (slot, snap)) in fields[first..end].iter_mut().zip(&into.snapshots[first..end]).enumerate() {
            let f = slot.get_or_insert_with(|| Field::new(&snap.2, map_cfg));
            let pts = f.facing(&s.points, &at, cfg.facing_cos);
            if best.as_ref().is_none_or(|b| pts.len() > b.1.len()) {
                best = Some((first + j, pts));
            }
        }
        let Some((j, pts)) = best else { continue };
        let Some(field) = fields[j].as_ref() else { continue };
        if let Some(q) = localise(field, &pts, &at, cfg, map_cfg) {
            // Back to the stamp with the scan's own motion over the sweep.
            out.push((s.stamp_ns, p_into, q.compose(&s.scan_pose.inverse()).compose(&s.pose)));
        }
    }
    out
}

/// Refines X from `x0`: the target's scans in the reference's maps and the
/// reference's in the target's, combined robustly. None when fewer than
/// four batches of the drive had a localised scan.
pub fn refine(reference: &RefineSide, target: &RefineSide, x0: &Se2, map_cfg: &MapConfig, cfg: &RefineConfig) -> Option<Refinement> {
    // C = P_R · X · P_T⁻¹ maps the target's frame into the reference's.
    let fwd = localise_all(target, reference, |p_r, p_t| p_r.compose(x0).compose(&p_t.inverse()), cfg, map_cfg);
    let rev = localise_all(
        reference,
        target,
        |p_t, p_r| p_t.compose(&x0.inverse()).compose(&p_r.inverse()),
        cfg,
        map_cfg,
    );
    let samples: Vec<(u64, Se2)> = fwd
        .iter()
        .map(|(t, p_r, q)| (*t, p_r.inverse().compose(q)))
        .chain(rev.iter().map(|(t, p_t, q)| (*t, q.inverse().compose(p_t))))
        .collect();
    combine(&samples, cfg)
}

/// A robust (Huber M-estimate) mean of per-scan X, with the covariance of
/// that mean from batch means (consecutive scans' errors are correlated).
pub fn combine(samples: &[(u64, Se2)], cfg: &RefineConfig) -> Option<Refinement> {
    if samples.len() < 3 {
        return None;
    }
    let median = |f: &dyn Fn(&Vector3<f64>) -> f64, vs: &[Vector3<f64>]| {
        let mut v: Vec<f64> = vs.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    // Yaw unwrapped about the first sample's, so means are meaningful.
    let th0 = samples[0].1.theta;
    let vs: Vec<Vector3<f64>> = samples
        .iter()
        .map(|(_, x)| Vector3::new(x.x, x.y, th0 + crate::geometry::wrap_angle(x.theta - th0)))
        .collect();
    let mut m = Vector3::new(median(&|v| v.x, &vs), median(&|v| v.y, &vs), median(&|v| v.z, &vs));
    // Robust scale per DoF (MAD, consistent for a Gaussian), kept fixed:
    // the M-estimate of the mean, not of the scatter.
    let mad = |i: usize| 1.4826 * median(&|v| (v[i] - m[i]).abs(), &vs);
    let scale = Vector3::new(mad(0), mad(1), mad(2)).map(|s| s.max(1e-6));
    let mut w = vec![1.0; vs.len()];
    for _ in 0..50 {
        for (wk, v) in w.iter_mut().zip(&vs) {
            let d = (v - m).component_div(&scale).norm();
            *wk = if d <= cfg.huber { 1.0 } else { cfg.huber / d };
        }
        let sw: f64 = w.iter().sum();
        let next = vs.iter().zip(&w).map(|(v, wk)| v * *wk).sum::<Vector3<f64>>() / sw;
        let done = (next - m).component_div(&scale).norm() < 1e-6;
        m = next;
        if done {
            break;
        }
    }
    // Batch means: the weighted mean of each batch about the overall mean;
    // their spread over the batches is what the mean's error is.
    let t0 = samples.iter().map(|s| s.0).min()?;
    let batch_ns = (cfg.batch_s.max(0.1) * 1e9) as u64;
    let mut batches: std::collections::BTreeMap<u64, (Vector3<f64>, f64)> = Default::default();
    for ((t, _), (v, wk)) in samples.iter().zip(vs.iter().zip(&w)) {
        let e = batches.entry((t - t0) / batch_ns).or_insert((Vector3::zeros(), 0.0));
        e.0 += (v - m) * *wk;
        e.1 += *wk;
    }
    let nb = batches.len();
    if nb < 4 {
        return None;
    }
    let sw: f64 = batches.values().map(|b| b.1).sum();
    // Var(Σ_b W_b d̄_b / Σ W) with d̄_b the batch's mean deviation:
    // Σ_b (W_b d̄_b)(W_b d̄_b)ᵀ / (Σ W)², × nb/(nb−1) for the mean's own fit.
    let mut cov = Matrix3::zeros();
    for (d, _) in batches.values() {
        cov += d * d.transpose();
    }
    cov *= nb as f64 / ((nb - 1) as f64 * sw * sw);
    // Never tighter than the scans' own scatter over all of them as if independent.
    let white = Matrix3::from_diagonal(&scale.map(|s| s * s)) / sw;
    let cov = cov + white;
    Some(Refinement {
        x: Se2::new(m.x, m.y, m.z),
        cov,
        scans: samples.len(),
        batches: nb,
    })
}

/// Information-weighted mean of planar estimates (yaw wrapped about the first).
pub fn fuse(xs: &[Se2], infos: &[Matrix3<f64>]) -> Option<(Se2, Matrix3<f64>)> {
    let base = *xs.first()?;
    let mut h = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for (x, i) in xs.iter().zip(infos) {
        let v = Vector3::new(x.x, x.y, base.theta + crate::geometry::wrap_angle(x.theta - base.theta));
        h += i;
        b += i * v;
    }
    let m = h.try_inverse()? * b;
    Some((Se2::new(m.x, m.y, m.z), h))
}

/// Weighted mean of two planar estimates with independent errors: the
/// weights are the inverses of `weight_a` and `weight_b` (what each
/// estimate's own scatter says), the covariance is that mean's, propagated
/// from `cov_a` and `cov_b` (what is reported): with Wa = weight_a⁻¹,
/// Wb = weight_b⁻¹ and S = (Wa + Wb)⁻¹, M = S·Wa·a + S·Wb·b, so
/// Cov(M) = S·Wa·Ca·Wa·S + S·Wb·Cb·Wb·S (S, Wa, Wb symmetric). With the
/// weights equal to the covariances this is the usual information fusion.
pub fn fuse_weighted(
    a: &Se2,
    weight_a: &Matrix3<f64>,
    cov_a: &Matrix3<f64>,
    b: &Se2,
    weight_b: &Matrix3<f64>,
    cov_b: &Matrix3<f64>,
) -> Option<(Se2, Matrix3<f64>)> {
    let (wa, wb) = (weight_a.try_inverse()?, weight_b.try_inverse()?);
    let (m, info) = fuse(&[*a, *b], &[wa, wb])?;
    let s = info.try_inverse()?;
    let (ka, kb) = (s * wa, s * wb);
    Some((m, ka * cov_a * ka.transpose() + kb * cov_b * kb.transpose()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sp(p: Vector2<f64>, n: Vector2<f64>) -> SurfacePoint {
        SurfacePoint {
            p,
            n,
            var_pos: 1e-4,
            var_grad: 1e-3,
            hits: 3,
            last_seen: 0,
        }
    }

    /// Surface points every 0.1 m along a segment, normal `n`.
    fn wall(a: Vector2<f64>, b: Vector2<f64>, n: Vector2<f64>) -> Vec<SurfacePoint> {
        let k = ((b - a).norm() / 0.1) as usize;
        (0..=k).map(|i| sp(a + (b - a) * (i as f64 / k as f64), n)).collect()
    }

    /// The near half of a pole of radius `r` at `c`, as a sensor at the
    /// origin sees it.
    fn near_face(c: Vector2<f64>, r: f64) -> Vec<SurfacePoint> {
        let toward = (-c).normalize();
        (-8..=8)
            .map(|i| {
                let a = toward.y.atan2(toward.x) + i as f64 * 0.1;
                let n = Vector2::new(a.cos(), a.sin());
                sp(c + n * r, n)
            })
            .collect()
    }

    #[test]
    fn facing_gate_drops_the_far_face_of_a_pole() {
        let c = Vector2::new(10.0, 0.0);
        let field = Field::new(&near_face(c, 0.3), &MapConfig::default());
        // A sensor behind the pole sees its far face: points 0.3 m beyond
        // the centre, sensor frame at (20, 0) facing −x.
        let behind = Se2::new(20.0, 0.0, std::f64::consts::PI);
        let far: Vec<Vector2<f64>> = (-3..=3).map(|i| Vector2::new(9.7, i as f64 * 0.05)).collect();
        assert!(
            field.map.mean_grad(&Vector2::new(10.3, 0.0)).is_some(),
            "the far face is inside the field's support"
        );
        assert!(field.facing(&far, &behind, 0.0).is_empty());
        // The same face seen from the front is kept.
        let front = Se2::new(0.0, 0.0, 0.0);
        let near: Vec<Vector2<f64>> = (-3..=3).map(|i| Vector2::new(9.7, i as f64 * 0.05)).collect();
        assert_eq!(field.facing(&near, &front, 0.0).len(), near.len());
    }

    #[test]
    fn localise_recovers_a_scan_pose_in_a_field() {
        // A street corner: two walls and a row of poles, as the map of the
        // sensor that drove past.
        let mut surf = wall(Vector2::new(-20.0, 8.0), Vector2::new(20.0, 8.0), Vector2::new(0.0, -1.0));
        surf.extend(wall(Vector2::new(20.0, 8.0), Vector2::new(20.0, -12.0), Vector2::new(-1.0, 0.0)));
        surf.extend(wall(Vector2::new(-20.0, -6.0), Vector2::new(5.0, -6.0), Vector2::new(0.0, 1.0)));
        for x in [-12.0, -4.0, 6.0, 12.0] {
            surf.extend(near_face(Vector2::new(x, 4.0), 0.2));
        }
        let map_cfg = MapConfig::default();
        let field = Field::new(&surf, &map_cfg);
        // The scan: those surfaces in the frame of a sensor at `truth`.
        let truth = Se2::new(1.0, 0.5, 0.2);
        let pts: Vec<Vector2<f64>> = surf.iter().map(|s| truth.inverse().apply(&s.p)).collect();
        let cfg = RefineConfig::default();
        let start = truth.compose(&Se2::new(0.04, -0.03, 0.4f64.to_radians()));
        let facing = field.facing(&pts, &start, cfg.facing_cos);
        let got = localise(&field, &facing, &start, &cfg, &map_cfg).expect("a corner is not degenerate");
        let d = truth.inverse().compose(&got);
        assert!(d.x.hypot(d.y) < 2e-3 && d.theta.abs() < 0.01f64.to_radians(), "{d:?}");
        // One wall alone slides along itself: no answer.
        let one = wall(Vector2::new(-20.0, 8.0), Vector2::new(20.0, 8.0), Vector2::new(0.0, -1.0));
        let field = Field::new(&one, &map_cfg);
        let pts: Vec<Vector2<f64>> = one.iter().map(|s| truth.inverse().apply(&s.p)).collect();
        assert!(localise(&field, &field.facing(&pts, &start, cfg.facing_cos), &start, &cfg, &map_cfg).is_none());
    }

    /// Per-scan X about `truth`: white scatter `sigma`, plus a per-batch
    /// offset `batch_off[b]` shared by the scans of batch b (5 s, 10 scans).
    fn samples(truth: &Se2, sigma: f64, batch_off: &[f64], outliers: usize) -> Vec<(u64, Se2)> {
        let mut out = Vec::new();
        let mut k = 0u64;
        for (b, off) in batch_off.iter().enumerate() {
            for i in 0..10 {
                // Deterministic zero-mean scatter within each batch.
                let e = sigma * [-1.5, -1.0, -0.6, -0.3, -0.1, 0.1, 0.3, 0.6, 1.0, 1.5][(i * 3 + b) % 10];
                let t = (b as u64 * 10 + i as u64) * 500_000_000;
                out.push((t, Se2::new(truth.x + off + e, truth.y - off + e, truth.theta + 0.01 * e)));
                k += 1;
            }
        }
        // Gross outliers (a scan locked onto the wrong pole) among them.
        for j in 0..outliers {
            out[j * 7 % k as usize].1 = Se2::new(truth.x + 0.5, truth.y - 0.4, truth.theta + 0.05);
        }
        out
    }

    #[test]
    fn combination_is_robust_and_its_covariance_sees_correlated_errors() {
        let truth = Se2::new(-3.2, 0.1, 3.1);
        let cfg = RefineConfig::default();
        // Six batches, white scatter only.
        let white = combine(&samples(&truth, 0.01, &[0.0; 6], 0), &cfg).unwrap();
        assert_eq!((white.scans, white.batches), (60, 6));
        assert!(
            (white.x.x - truth.x).abs() < 1e-3 && (white.x.y - truth.y).abs() < 1e-3,
            "{:?}",
            white.x
        );
        // Six outliers of 60 move it by far less than they would a mean (5 cm).
        let out = combine(&samples(&truth, 0.01, &[0.0; 6], 6), &cfg).unwrap();
        assert!((out.x.x - truth.x).abs() < 5e-3 && (out.x.y - truth.y).abs() < 5e-3, "{:?}", out.x);
        // Errors shared within batches (drift): the covariance grows to
        // their spread, and is not the white √(σ²/n).
        let offs = [0.01, -0.01, 0.008, -0.012, 0.011, -0.007];
        let corr = combine(&samples(&truth, 0.01, &offs, 0), &cfg).unwrap();
        let sd_batches = (offs.iter().map(|o| o * o).sum::<f64>() / 5.0 / 6.0).sqrt();
        assert!(
            corr.cov[(0, 0)].sqrt() > 0.8 * sd_batches,
            "{} vs {sd_batches}",
            corr.cov[(0, 0)].sqrt()
        );
        assert!(corr.cov[(0, 0)] > 3.0 * white.cov[(0, 0)]);
        // Too few batches to know the mean's error: no answer.
        assert!(combine(&samples(&truth, 0.01, &[0.0; 3], 0), &cfg).is_none());
        assert!(combine(&samples(&truth, 0.01, &[0.0; 6], 0)[..2], &cfg).is_none());
    }

    #[test]
    fn weighted_fusion_propagates_the_reported_covariances() {
        let a = Se2::new(1.0, 0.0, 0.01);
        let b = Se2::new(1.1, 0.2, 0.03);
        let c = Matrix3::from_diagonal(&Vector3::new(4e-4, 1e-4, 1e-6));
        // Weights equal to the covariances: the information-weighted mean,
        // and the covariance halves.
        let (m, cm) = fuse_weighted(&a, &c, &c, &b, &c, &c).unwrap();
        assert!((m.x - 1.05).abs() < 1e-12 && (m.y - 0.1).abs() < 1e-12 && (m.theta - 0.02).abs() < 1e-12);
        assert!((cm - c * 0.5).norm() < 1e-15, "{cm}");
        // A far smaller weight-covariance for `a` (its fit is 100× tighter
        // than reported): the mean stays at `a`, and the reported
        // covariance is `a`'s reported one, not the optimistic weight.
        let (m, cm) = fuse_weighted(&a, &(c * 1e-4), &c, &b, &c, &c).unwrap();
        assert!(
            (m.x - a.x).abs() < 1e-4 * 0.1 + 1e-12 && (m.y - a.y).abs() < 1e-4 * 0.2 + 1e-12,
            "{m:?}"
        );
        assert!((cm - c).norm() < 1e-3 * c.norm(), "{cm}");
        // Singular weights: no answer rather than a wrong one.
        assert!(fuse_weighted(&a, &Matrix3::zeros(), &c, &b, &c, &c).is_none());
    }
}
