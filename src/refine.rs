//! Map-level refinement of X (gpis-digest §8): the target's zero-level
//! surface points brought into the reference's odometry frame with the
//! current X, point-to-plane ICP on the reference's surface points, then
//! Gauss–Newton of X on the reference's GPIS field, and the same in
//! reverse (reference points in the target's field): symmetrised.
//!
//! Frames: with P_R, P_T the two sensors' odometry poses at one instant,
//! C = P_R · X · P_Tᵀ maps the target's odometry frame into the
//! reference's, and any alignment C gives X = P_R⁻¹ · C · P_T.

use crate::geometry::Se2;
use crate::gpis::cell::SurfacePoint;
use crate::gpis::map::{GpisMap, MapConfig};
use crate::icp::Target;
use crate::odometry::{register, OdometryConfig};
use crate::preprocess::bev::BevPoint;
use nalgebra::{Matrix3, Vector3};

/// Refinement settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineConfig {
    /// ICP correspondence gate (m).
    pub gate_m: f64,
    /// ICP iterations at most.
    pub max_iterations: u32,
    /// Surface points farther than this from the vehicle are not used (m).
    pub radius_m: f64,
    /// Fewer matched points than this: the snapshot says nothing.
    pub min_points: usize,
    /// χ²(3) bound for accepting a refinement against the hand-eye
    /// estimate (16.27 = 99.9 %).
    pub chi2_accept: f64,
    /// σ added to the refinement's translation for the odometry drift
    /// between the moments the two sensors mapped the same surfaces (m).
    pub drift_sigma_m: f64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            gate_m: 0.1,
            max_iterations: 50,
            radius_m: 60.0,
            min_points: 100,
            chi2_accept: 16.27,
            drift_sigma_m: 0.02,
        }
    }
}

/// Both sensors' surfaces and poses at one instant.
#[derive(Debug, Clone)]
pub struct Snapshot {
    /// When (ns).
    pub stamp_ns: u64,
    /// Reference odometry pose at that instant.
    pub p_ref: Se2,
    /// Target odometry pose at that instant.
    pub p_target: Se2,
    /// Reference surface points (its odometry frame).
    pub ref_surface: std::sync::Arc<Vec<SurfacePoint>>,
    /// Target surface points (its odometry frame).
    pub target_surface: std::sync::Arc<Vec<SurfacePoint>>,
}

/// One snapshot's estimate of X.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SnapshotEstimate {
    /// X from this snapshot.
    pub x: Se2,
    /// Its information in (x, y, yaw) coordinates.
    pub info: Matrix3<f64>,
    /// Points matched.
    pub points: usize,
    /// RMS field residual (m).
    pub rmse: f64,
}

/// Adjoint of a planar pose acting on a left increment (ρ, φ).
fn adjoint(t: &Se2) -> Matrix3<f64> {
    let r = t.r();
    Matrix3::new(r[(0, 0)], r[(0, 1)], t.y, r[(1, 0)], r[(1, 1)], -t.x, 0.0, 0.0, 1.0)
}

/// From a left increment of X to (x, y, yaw) coordinates.
fn left_to_coords(x: &Se2) -> Matrix3<f64> {
    Matrix3::new(1.0, 0.0, -x.y, 0.0, 1.0, x.x, 0.0, 0.0, 1.0)
}

fn near(pts: &[SurfacePoint], centre: &nalgebra::Vector2<f64>, r: f64) -> Vec<SurfacePoint> {
    pts.iter().filter(|p| (p.p - centre).norm_squared() < r * r).copied().collect()
}

/// Aligns `src` (moved by `c0`) to `dst`: ICP on surface points, then the
/// field. Returns the alignment C and the information of its left increment.
fn align(
    dst: &[SurfacePoint],
    src: &[SurfacePoint],
    c0: &Se2,
    map_cfg: &MapConfig,
    cfg: &RefineConfig,
) -> Option<(Se2, Matrix3<f64>, usize, f64)> {
    let target = Target::new(dst.iter().map(|s| s.p).collect(), dst.iter().map(|s| s.n).collect());
    let moved: Vec<nalgebra::Vector2<f64>> = src.iter().map(|s| c0.apply(&s.p)).collect();
    let normals: Vec<nalgebra::Vector2<f64>> = src.iter().map(|s| c0.r() * s.n).collect();
    let half = (cfg.max_iterations / 2).max(1);
    let icp = target.align(
        &moved,
        Some(&normals),
        Se2::IDENTITY,
        &[2.5 * cfg.gate_m, cfg.gate_m],
        half,
        0.5 * cfg.gate_m,
    )?;
    if icp.pairs < cfg.min_points {
        return None;
    }
    let c_icp = icp.pose.compose(c0);
    let field = GpisMap::from_surface(*map_cfg, dst);
    let pts: Vec<BevPoint> = src.iter().map(|s| BevPoint { p: s.p, count: 1 }).collect();
    let ocfg = OdometryConfig {
        robust_start_m: 2.0 * cfg.gate_m,
        max_points: usize::MAX,
        // A field built from a snapshot's surface points is as certain as
        // it gets where it has data: the map's own gate is the right one.
        max_var: map_cfg.query_var_max,
        ..OdometryConfig::default()
    };
    let mut scratch = Vec::new();
    let reg = register(&field, &pts, c_icp, c_icp, 0.0, None, &ocfg, &mut scratch)?;
    if reg.inliers < cfg.min_points {
        return None;
    }
    // `register` works in (x, y, yaw) coordinates of C; convert its
    // information to left increments, the currency of the frame changes.
    let j = left_to_coords(&reg.pose);
    let info = j.transpose() * reg.cov.try_inverse()? * j;
    Some((reg.pose, info, reg.inliers, reg.rmse))
}

/// Estimates X from one snapshot, starting at `x`.
pub fn refine_snapshot(s: &Snapshot, x: &Se2, map_cfg: &MapConfig, cfg: &RefineConfig) -> Option<SnapshotEstimate> {
    let c0 = s.p_ref.compose(x).compose(&s.p_target.inverse());
    let rs = near(&s.ref_surface, &s.p_ref.t(), cfg.radius_m);
    let ts = near(&s.target_surface, &s.p_target.t(), cfg.radius_m);
    // Forward: target points in the reference field.
    let (c_f, h_f, n_f, rm_f) = align(&rs, &ts, &c0, map_cfg, cfg)?;
    // Reverse: reference points in the target field, from the forward answer.
    let rev = align(&ts, &rs, &c_f.inverse(), map_cfg, cfg);
    let to_x = |c: &Se2| s.p_ref.inverse().compose(c).compose(&s.p_target);
    let ad = adjoint(&s.p_ref.inverse());
    // δX_left = Ad(P_R⁻¹) δC_left; information transforms with the inverse.
    let info_x = |h: &Matrix3<f64>, xx: &Se2| {
        let j = left_to_coords(xx) * ad; // coords ← δC
        let ji = j.try_inverse()?;
        Some(ji.transpose() * h * ji)
    };
    let x_f = to_x(&c_f);
    let i_f = info_x(&h_f, &x_f)?;
    let (mut xs, mut is) = (vec![x_f], vec![i_f]);
    if let Some((z, h_z, _, _)) = rev {
        // C = Z⁻¹: δC_left = −Ad(C) δZ_left.
        let c_r = z.inverse();
        let a = adjoint(&c_r);
        let ai = a.try_inverse()?;
        let h_c = ai.transpose() * h_z * ai;
        let x_r = to_x(&c_r);
        xs.push(x_r);
        is.push(info_x(&h_c, &x_r)?);
    }
    let (x, info) = fuse(&xs, &is)?;
    Some(SnapshotEstimate {
        x,
        info,
        points: n_f,
        rmse: rm_f,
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

/// The refined X over many snapshots and its covariance, inflated by the
/// scatter of the snapshots about their mean (drift between snapshots is
/// real error that no single snapshot's information shows).
pub fn refine(snapshots: &[Snapshot], x: &Se2, map_cfg: &MapConfig, cfg: &RefineConfig) -> Option<(Se2, Matrix3<f64>, usize)> {
    let est: Vec<SnapshotEstimate> = snapshots.iter().filter_map(|s| refine_snapshot(s, x, map_cfg, cfg)).collect();
    if est.is_empty() {
        return None;
    }
    let xs: Vec<Se2> = est.iter().map(|e| e.x).collect();
    let is: Vec<Matrix3<f64>> = est.iter().map(|e| e.info).collect();
    let (m, h) = fuse(&xs, &is)?;
    let mut chi2 = 0.0;
    for e in &est {
        let d = Vector3::new(e.x.x - m.x, e.x.y - m.y, crate::geometry::wrap_angle(e.x.theta - m.theta));
        chi2 += (d.transpose() * e.info * d)[0];
    }
    let dof = (3 * est.len()).saturating_sub(3).max(1) as f64;
    let scale = (chi2 / dof).max(1.0);
    // With one snapshot there is no scatter to see and `scale` is 1: the
    // caller adds the drift floor that no snapshot's information shows.
    let cov = h.try_inverse()? * scale;
    Some((m, cov, est.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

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
