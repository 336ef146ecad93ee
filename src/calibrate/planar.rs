//! x, y and yaw past the hand-eye: map-level refinement, observability
//! per DoF, and the BEV ICP start.

use super::*;
use crate::geometry::{PoseDeg, Se2};
use crate::handeye::pairs::pose_at;
use crate::handeye::HandEyeSolution;
use crate::refine::{refine, RefineSide};
use crate::vertical::GroundSummary;
use nalgebra::{Matrix3, Vector3};

/// Map-level refinement (gpis-digest §8) of an excited hand-eye estimate:
/// each sensor's scans localised in the other's maps, accepted only when
/// consistent with the motion, then fused with it. Returns the estimate,
/// its covariance, what became of the refinement, the scans used, and the
/// refinement's own estimate and covariance.
pub(super) fn refine_on_maps(
    h: &HandEyeSolution,
    r: &SensorData,
    t: &SensorData,
    cfg: &CalibrationConfig,
) -> (Se2, Matrix3<f64>, RefineOutcome, usize, Option<PlanarEstimate>) {
    // Map geometry is what rescues a short or gentle drive: where the
    // motion did not determine the lever arm, but put it within the
    // alignment's basin, the maps decide (and the χ² test below still
    // holds them to the motion).
    let sd = |i: usize| h.cov[(i, i)].max(0.0).sqrt();
    let in_basin =
        sd(0) <= cfg.refine.basin_sigma_m && sd(1) <= cfg.refine.basin_sigma_m && sd(2).to_degrees() <= cfg.refine.basin_sigma_deg;
    if !(h.excitation.observable.iter().all(|o| *o) || in_basin) {
        return (h.x, h.cov, RefineOutcome::NotRun, 0, None);
    }
    fn side(d: &SensorData) -> RefineSide<'_> {
        RefineSide {
            traj: &d.traj,
            scans: &d.scans,
            snapshots: &d.snapshots,
        }
    }
    let Some(rf) = refine(&side(r), &side(t), &h.x, &cfg.track.map, &cfg.refine) else {
        return (h.x, h.cov, RefineOutcome::Rejected, 0, None);
    };
    let (xr, cr) = (rf.x, rf.cov);
    // Its error, as its consistency test and the reported σ take it: never
    // below the floor in x and y (an error all its scans share does not
    // average out, and batch means cannot see it). Its weight in the fusion
    // below stays its batch means: the estimate does not move.
    let floor = cfg.refine.sigma_floor_m;
    let cr_err = widened_to(&cr, &Vector3::new(floor, floor, 0.0));
    let own = Some(PlanarEstimate::new(&xr, &cr_err));
    let d = Vector3::new(xr.x - h.x.x, xr.y - h.x.y, crate::geometry::wrap_angle(xr.theta - h.x.theta));
    let d2 = (h.cov + cr_err)
        .try_inverse()
        .map_or(f64::INFINITY, |si| (d.transpose() * si * d)[0]);
    // Accept only what stays consistent with the motion: an alignment
    // that jumps to another minimum is refused. Refused, it still says
    // something: two estimates from the same tracks that disagree beyond
    // their σ mean one σ is wrong, and nothing here says which. The
    // hand-eye stands, its σ per DoF at least the disagreement
    // (correlations kept), as the vertical's two tracks are held. A
    // left/right rig pitched 10° outward: the hand-eye's x 22 cm off at σ
    // 4.5 cm, the refinement 1.5 cm off, refused at d² 21; x was reported
    // as determined before.
    if d2 > cfg.refine.chi2_accept {
        let cov = if cfg.refine.refusal_widens { widened_to(&h.cov, &d) } else { h.cov };
        return (h.x, cov, RefineOutcome::Rejected, rf.scans, own);
    }
    // Fuse, do not replace. The weights are each estimate's observed
    // scatter: the hand-eye scaled by its own residuals (its pair
    // covariances carry floors that make a clean drive look 7× noisier than
    // it fits) and raised per DoF to what 5 s stretches of pairs scatter
    // (pairs seconds apart share drift: on a figure-eight the fit's y σ was
    // 3 mm, the stretches' 10–13 mm, the error 6–22 mm), the refinement by
    // its batch means. The reported covariance is that weighted mean's,
    // propagated from the conservative hand-eye covariance and the
    // refinement's.
    let weight = crate::handeye::inflated_to(&h.cov_fit, h.cov_cluster.as_ref());
    match crate::refine::fuse_weighted(&h.x, &weight, &h.cov, &xr, &cr, &cr_err) {
        Some((xf, cf)) => (xf, cf, RefineOutcome::Accepted, rf.scans, own),
        None => (h.x, h.cov, RefineOutcome::Rejected, rf.scans, own),
    }
}

/// `cov` of the estimate `x` with the σ of x and y, where the data did not
/// determine them, raised to at least how far `x` moved them from the start
/// `x0`. They enter A·X = X·B only through (R_A − I)·t_X: with the little
/// rotation that leaves them undetermined, a bias in the pairs (a broken
/// track) moves them without bound, and their σ says nothing of it (a
/// sparse suburb whose front track broke in turns: x 5.0 m off at σ 0.38 m,
/// y 3.9 m at 0.77 m, both flagged). Yaw is pinned by the translations'
/// directions, and its σ holds when it is flagged (the KITTI split: 0.07°
/// off at σ 0.31°, 2° from the start).
pub(super) fn undetermined_widened(cov: &Matrix3<f64>, x: &Se2, x0: &Se2, determined: &[bool; 3]) -> Matrix3<f64> {
    let moved = |i: usize| if determined[i] { 0.0 } else { [x.x - x0.x, x.y - x0.y][i] };
    widened_to(cov, &Vector3::new(moved(0), moved(1), 0.0))
}

/// `cov` with each DoF's σ raised to at least |d_i|, keeping the correlations.
pub(super) fn widened_to(cov: &Matrix3<f64>, d: &Vector3<f64>) -> Matrix3<f64> {
    let s = Matrix3::from_fn(|i, j| {
        if i != j {
            0.0
        } else if cov[(i, i)] > 0.0 {
            (d[i].abs() / cov[(i, i)].sqrt()).max(1.0)
        } else {
            1.0
        }
    });
    let mut c = s * cov * s;
    for i in 0..3 {
        c[(i, i)] = c[(i, i)].max(d[i] * d[i]);
    }
    c
}

/// One sensor as the observability check sees it: its nominal, its run
/// and its ground summary.
type Side<'a> = (&'a SensorInfo, &'a SensorData, &'a Option<GroundSummary>);

/// Which DoF the data determined: x, y, yaw from the hand-eye excitation
/// (`planar`), unless a levelling lock is implausible; z, roll, pitch from
/// both sensors' grounds, when they were seen on the path, by a trusted
/// lock, and pinned by the drive. Also returns where each ground was seen.
pub(super) fn observability(
    (rs, r, gr): Side<'_>,
    (ts, t, gt): Side<'_>,
    planar: &[bool; 3],
    vertical_sigma: &[f64; 3],
) -> (Observability, (bool, bool)) {
    // A plane seen beside the path is not the road the mount sits over.
    let on_path = |g: &Option<GroundSummary>, d: &SensorData| g.is_some_and(|g| motion_axis(&d.traj).is_none_or(|ax| g.seen_on_path(&ax)));
    let ground_on_path = (on_path(gr, r), on_path(gt, t));
    // The per-scan fits of a sensor that sees the ground only far away are
    // noisy (±0.3 m, ±1.5° for a +6…−4° sensor, extrapolated from 27 m);
    // the track's median locks onto the plane most of them agree on. When
    // the fits as a whole lie away from the lock, it is not to be trusted
    // (`lock_trusted`), and the spread of the ones it accepted says nothing.
    let ground_ok = ground_on_path.0 && ground_on_path.1 && lock_trusted(r) && lock_trusted(t);
    // The vertical DoF count as determined when both sensors saw ground and
    // the data's σ (without the sensors' intrinsic share) is within 5 cm / 0.2°.
    let [vz, vr, vp] = *vertical_sigma;
    // The planar X lives between the two tracks' levelled frames: with a
    // lock that is off by degrees, the sensors' height difference leaks
    // into x and y (1.5 m × sin 3° = 8 cm), which no motion residual shows.
    // An untrusted lock within a mount's tolerance of the nominal (0.3 m,
    // 1°: a roadside plane) levels well enough; one beyond it does not.
    let sane = |d: &SensorData, g: &Option<GroundSummary>, nominal: &PoseDeg| {
        lock_trusted(d)
            || g.is_none_or(|g| {
                let [dh, dr, dp] = off_nominal(&g, nominal);
                dh <= 0.3 && dr.to_degrees() <= 1.0 && dp.to_degrees() <= 1.0
            })
    };
    let levelled = sane(r, gr, &rs.nominal) && sane(t, gt, &ts.nominal);
    let observable = Observability {
        x: planar[0] && levelled,
        y: planar[1] && levelled,
        z: ground_ok && vz <= 0.05,
        roll: ground_ok && vr <= 0.2,
        pitch: ground_ok && vp <= 0.2,
        yaw: planar[2],
    };
    (observable, ground_on_path)
}

/// The classic baseline: ICP of the target's accumulated raw BEV cloud
/// (moved by the nominal X) against the reference's, normals by PCA.
pub(super) fn bev_icp(r: &SensorData, t: &SensorData, x0: &Se2) -> Option<(Se2, Matrix3<f64>)> {
    let t0 = t.traj.first()?.stamp_ns;
    let p_r = pose_at(&r.traj, t0)?;
    let p_t = t.traj.first()?.pose;
    let c0 = p_r.compose(x0).compose(&p_t.inverse());
    let normals = pca_normals(&r.cloud);
    let (pts, nrm): (Vec<_>, Vec<_>) = r.cloud.iter().zip(&normals).filter_map(|(p, n)| n.map(|n| (*p, n))).unzip();
    let target = crate::icp::Target::new(pts, nrm);
    let src: Vec<_> = t.cloud.iter().map(|p| c0.apply(p)).collect();
    let res = target.align(&src, None, Se2::IDENTITY, &[2.0, 1.0, 0.5, 0.25, 0.1], 20, 0.1)?;
    let c = res.pose.compose(&c0);
    let x = p_r.inverse().compose(&c).compose(&p_t);
    let cov = res.info.try_inverse().unwrap_or(Matrix3::identity()) * (res.rmse * res.rmse).max(1e-6);
    Some((x, cov))
}

pub(super) fn pca_normals(cloud: &[nalgebra::Vector2<f64>]) -> Vec<Option<nalgebra::Vector2<f64>>> {
    use kiddo::{ImmutableKdTree, SquaredEuclidean};
    let arr: Vec<[f64; 2]> = cloud.iter().map(|p| [p.x, p.y]).collect();
    let Ok(tree) = ImmutableKdTree::<f64, 2>::new_from_slice(&arr) else {
        return vec![None; cloud.len()];
    };
    cloud
        .iter()
        .map(|p| {
            let nn = tree
                .query(&[p.x, p.y])
                .nearest_n::<SquaredEuclidean<f64>>(std::num::NonZero::new(8).unwrap())
                .execute();
            let qs: Vec<nalgebra::Vector2<f64>> = nn.iter().filter(|n| n.distance < 0.25).map(|n| cloud[n.item as usize]).collect();
            if qs.len() < 4 {
                return None;
            }
            let m = qs.iter().sum::<nalgebra::Vector2<f64>>() / qs.len() as f64;
            let c = qs.iter().map(|q| (q - m) * (q - m).transpose()).sum::<nalgebra::Matrix2<f64>>();
            let e = c.symmetric_eigen();
            let i = if e.eigenvalues[0] < e.eigenvalues[1] { 0 } else { 1 };
            Some(e.eigenvectors.column(i).into_owned())
        })
        .collect()
}
