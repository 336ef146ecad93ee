//! GPIS odometry: scan-to-map Gauss–Newton on SE(2) over the map's signed
//! distance field (gpis-digest §5).
//!
//! For a BEV point p and pose (R, t): q = R p + t, residual r = f(q)/‖∇f(q)‖
//! (an approximately metric distance: the TPS field's slope is ≈ 1 only
//! near the surface), Jacobian J = n̂ᵀ [I₂ | J₂ R p] with n̂ = ∇f/‖∇f‖ and
//! J₂ = [[0, −1], [1, 0]]. Weights combine a Geman–McClure kernel on r,
//! w = 1/(1 + (r/c)²)², whose scale c shrinks over the iterations, with the
//! GP's confidence at q; the step solves (Σ w JᵀJ/σ² + P) δ = −(Σ w Jᵀ r/σ² + P Δ), with
//! the constant-velocity prediction as a prior of information P.
//! A redescending kernel matters: with Cauchy weights the few points on
//! vegetation and moving cars pulled a static scan 2 mm off.

use crate::geometry::Se2;
use crate::gpis::map::GpisMap;
use crate::kinematics::StepPrior;
use crate::preprocess::bev::BevPoint;
use nalgebra::{Matrix3, Vector3};

/// Odometry settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct OdometryConfig {
    /// Gauss–Newton iterations at most.
    pub max_iterations: u32,
    /// Converged when the step is below this (m, with yaw scaled by 10 m).
    pub converge_m: f64,
    /// Final Geman–McClure kernel scale (m).
    pub robust_m: f64,
    /// Initial kernel scale (m); halved every iteration down to `robust_m`
    /// (graduated non-convexity: a wide basin first, outliers silenced last).
    pub robust_start_m: f64,
    /// Residuals beyond this are not used at all (m): outside the basin.
    pub max_residual_m: f64,
    /// Normalised GP variance at which a point's weight halves.
    pub var_half_weight: f64,
    /// Scan points where the map's normalised GP variance exceeds this are
    /// left out (the map's own query gate is looser). A turn brings new
    /// structure into view at close range, in cells the map has seen from
    /// one or two scans: down-weighted but kept, their field, still bent
    /// toward the few points it has, pulled the pose sideways in
    /// proportion to the turn (3.9 cm per radian at 0.1 m range noise).
    pub max_var: f64,
    /// The points' confidence is re-evaluated once the pose has moved some
    /// scan point by more than this since the last evaluation (m); the
    /// variance varies on the scale of the map's point spacing (0.125 m).
    pub regate_m: f64,
    /// Fewer usable points than this: the registration fails.
    pub min_points: usize,
    /// At most this many scan points enter the registration (an even
    /// subsample): past ~1500 the estimate stops improving, the cost not.
    pub max_points: usize,
    /// σ of the constant-velocity prediction's translation, per scan (m).
    pub prior_sigma_m: f64,
    /// σ of the prediction's yaw, per scan (deg).
    pub prior_sigma_deg: f64,
}

impl Default for OdometryConfig {
    fn default() -> Self {
        OdometryConfig {
            max_iterations: 20,
            converge_m: 1e-5,
            robust_m: 0.03,
            robust_start_m: 0.4,
            max_residual_m: 0.6,
            var_half_weight: 0.002,
            max_var: 0.005,
            regate_m: 0.02,
            min_points: 30,
            max_points: 1500,
            prior_sigma_m: 0.2,
            prior_sigma_deg: 1.0,
        }
    }
}

/// Outcome of one registration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Registration {
    /// The estimated pose.
    pub pose: Se2,
    /// Covariance of (x, y, yaw) (m², rad²).
    pub cov: Matrix3<f64>,
    /// Iterations run.
    pub iterations: u32,
    /// Points that contributed in the last iteration.
    pub points: usize,
    /// Weighted RMS residual (m).
    pub rmse: f64,
    /// Points whose residual is within 3 final (adapted) kernel scales.
    pub inliers: usize,
    /// True when the step fell below the threshold.
    pub converged: bool,
}

/// Registers `scan` (levelled sensor frame) against `map` starting from `init`.
/// `None` when too few points see the field.
/// The prior sits at `prior_at` (the motion prediction; a recovery starts
/// from its ICP pose but stays held to the prediction where the scan says
/// nothing). `prior_weight` scales its information: 1 for a
/// constant-velocity prediction, 0 when there is no velocity yet.
/// `kinematic` adds the vehicle's no-sideways-slip prior on the step (see
/// `kinematics`); the returned covariance leaves it out.
#[allow(clippy::too_many_arguments)]
pub fn register(
    map: &GpisMap,
    scan: &[BevPoint],
    init: Se2,
    prior_at: Se2,
    prior_weight: f64,
    kinematic: Option<&StepPrior>,
    cfg: &OdometryConfig,
    scratch: &mut Vec<f64>,
) -> Option<Registration> {
    let stride = scan.len().div_ceil(cfg.max_points.max(1)).max(1);
    let sub: Vec<BevPoint>;
    let scan = if stride > 1 {
        sub = scan.iter().step_by(stride).copied().collect();
        &sub[..]
    } else {
        scan
    };
    // The variance is the costly part of a query and changes slowly, so it
    // is re-evaluated only once the pose has moved some point by more than
    // `regate_m`: evaluated once at the prediction, a turn's onset (the
    // constant-velocity prediction lags the yaw rate) gated the points by
    // where they were not, and with range noise the registration settled
    // short of the turn and lost the track.
    let confidence = |at: &Se2, scratch: &mut Vec<f64>| confidence(map, scan, at, cfg, scratch);
    let mut conf = confidence(&init, scratch);
    let mut conf_at = init;
    let reach = scan.iter().map(|b| b.p.norm()).fold(0.0, f64::max);
    let mut pose = init;
    let mut last = None;
    let prior = Matrix3::from_diagonal(&Vector3::new(
        cfg.prior_sigma_m.powi(-2),
        cfg.prior_sigma_m.powi(-2),
        cfg.prior_sigma_deg.to_radians().powi(-2),
    )) * prior_weight
        + Matrix3::identity() * 1e-6;
    let mut scale = cfg.robust_start_m.max(cfg.robust_m);
    // The final scale adapts to the residual noise (1.4826·MAD of the
    // inlier residuals, as KISS-ICP adapts its threshold): a 3 cm kernel
    // on 5 cm range noise makes the cost too bumpy to converge.
    let mut floor = cfg.robust_start_m.max(cfg.robust_m);
    let mut absres: Vec<f64> = Vec::with_capacity(scan.len());
    for it in 1..=cfg.max_iterations {
        absres.clear();
        let moved = conf_at.inverse().compose(&pose);
        if moved.x.hypot(moved.y) + reach * moved.theta.abs() > cfg.regate_m {
            conf = confidence(&pose, scratch);
            conf_at = pose;
        }
        let Normal { h, g, cost, wsum, n, inl } = normal_equations(map, scan, &conf, &pose, scale, floor, cfg, &mut absres);
        if n < cfg.min_points {
            return None;
        }
        let (delta, cov) = map_step(&Normal { h, g, cost, wsum, n, inl }, &pose, &prior_at, &prior, kinematic)?;
        pose = Se2::new(pose.x + delta.x, pose.y + delta.y, pose.theta + delta.z);
        let step = Vector3::new(delta.x, delta.y, 10.0 * delta.z).norm();
        let reg = Registration {
            pose,
            cov,
            iterations: it,
            points: n,
            rmse: (cost / wsum).sqrt(),
            inliers: inl,
            converged: step < cfg.converge_m && scale <= floor,
        };
        last = Some(reg);
        // The floor follows the residual noise down but never back up: a
        // misaligned start must not freeze a wide kernel, and weights that
        // can only tighten let Gauss–Newton settle.
        floor = tightened_floor(floor, &mut absres, cfg);
        let annealed = scale <= floor;
        scale = (scale * 0.5).max(floor);
        if reg.converged && annealed {
            break;
        }
    }
    last
}

/// The kernel's floor after an iteration: down to twice the inlier
/// residuals' robust σ (1.4826·MAD), within the configured scales.
fn tightened_floor(floor: f64, absres: &mut [f64], cfg: &OdometryConfig) -> f64 {
    if absres.len() < cfg.min_points {
        return floor;
    }
    let mid = absres.len() / 2;
    let (_, med, _) = absres.select_nth_unstable_by(mid, f64::total_cmp);
    floor.min((2.0 * 1.4826 * *med).clamp(cfg.robust_m, cfg.robust_start_m))
}

/// Confidence weights from the GP variance at where each point lands.
fn confidence(map: &GpisMap, scan: &[BevPoint], at: &Se2, cfg: &OdometryConfig, scratch: &mut Vec<f64>) -> Vec<f32> {
    scan.iter()
        .map(|b| match map.query(&at.apply(&b.p), scratch) {
            Some(s) if s.var <= cfg.max_var => (1.0 / (1.0 + s.var / cfg.var_half_weight)) as f32,
            _ => 0.0,
        })
        .collect()
}

/// One Gauss–Newton step from `pose` and the scan's covariance there.
fn map_step(
    ne: &Normal,
    pose: &Se2,
    prior_at: &Se2,
    prior: &Matrix3<f64>,
    kinematic: Option<&StepPrior>,
) -> Option<(Vector3<f64>, Matrix3<f64>)> {
    let (h, g, cost, wsum) = (ne.h, ne.g, ne.cost, ne.wsum);
    // MAP step with the constant-velocity prediction as a weak prior: the
    // scan decides wherever it has information, the motion model keeps a
    // degenerate direction (a corridor, a sparse scene) from wandering.
    let s2 = (cost / wsum).max(1e-5);
    let dp = Vector3::new(
        pose.x - prior_at.x,
        pose.y - prior_at.y,
        crate::geometry::wrap_angle(pose.theta - prior_at.theta),
    );
    let measured = h / s2 + prior;
    let (mut a, mut b) = (measured, g / s2 + prior * dp);
    if let Some(k) = kinematic {
        let (j, r0, iv) = kinematic_row(k, pose);
        a += j * j.transpose() * iv;
        b += j * (r0 * iv);
    }
    // Without a kinematic prior the step's matrix is the measured one:
    // one inversion serves both the step and the covariance.
    let cov = measured.try_inverse()?;
    let delta = -(if kinematic.is_some() { a.try_inverse()? } else { cov } * b);
    Some((delta, cov))
}

/// The Gauss–Newton system of one iteration: each point's field residual
/// (distance along the gradient), Geman–McClure weighted at `scale`.
struct Normal {
    h: Matrix3<f64>,
    g: Vector3<f64>,
    cost: f64,
    wsum: f64,
    /// Points used, and those within 3 `floor` (the inliers).
    n: usize,
    inl: usize,
}

#[allow(clippy::too_many_arguments)]
fn normal_equations(
    map: &GpisMap,
    scan: &[BevPoint],
    conf: &[f32],
    pose: &Se2,
    scale: f64,
    floor: f64,
    cfg: &OdometryConfig,
    absres: &mut Vec<f64>,
) -> Normal {
    let (r, t) = (pose.r(), pose.t());
    let mut h = Matrix3::zeros();
    let mut g = Vector3::zeros();
    let (mut cost, mut wsum, mut n, mut inl) = (0.0, 0.0, 0usize, 0usize);
    for (b, &c) in scan.iter().zip(conf) {
        if c <= 0.0 {
            continue;
        }
        let rp = r * b.p;
        let q = rp + t;
        let Some((f, grad)) = map.mean_grad(&q) else { continue };
        let gn = grad.norm();
        if gn < 0.2 {
            continue;
        }
        let res = f / gn;
        if res.abs() > cfg.max_residual_m {
            continue;
        }
        let nh = grad / gn;
        let j = Vector3::new(nh.x, nh.y, nh.x * -rp.y + nh.y * rp.x);
        let u = res / scale;
        let w = c as f64 / (1.0 + u * u).powi(2);
        h += j * j.transpose() * w;
        g += j * (w * res);
        cost += w * res * res;
        wsum += w;
        n += 1;
        if res.abs() < 3.0 * floor {
            inl += 1;
        }
        if res.abs() < 3.0 * scale {
            absres.push(res.abs());
        }
    }
    Normal { h, g, cost, wsum, n, inl }
}

/// The kinematic prior's one scalar residual at `pose`, its gradient by
/// central differences of the exact step twist (cheap against the scan's
/// hundreds), and its information.
fn kinematic_row(k: &StepPrior, pose: &Se2) -> (Vector3<f64>, f64, f64) {
    let r0 = k.residual(pose);
    let e = 1e-6;
    let d = |dx: f64, dy: f64, dt: f64| {
        (k.residual(&Se2::new(pose.x + dx, pose.y + dy, pose.theta + dt))
            - k.residual(&Se2::new(pose.x - dx, pose.y - dy, pose.theta - dt)))
            / (2.0 * e)
    };
    let j = Vector3::new(d(e, 0.0, 0.0), d(0.0, e, 0.0), d(0.0, 0.0, e));
    (j, r0, k.sigma_m.powi(-2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpis::map::MapConfig;
    use crate::preprocess::ground::GroundEstimate;
    use crate::preprocess::{PreprocessConfig, Preprocessed, Preprocessor};
    use crate::sim::{render_scan, rng::Rng, SimOptions, World};

    /// One simulated scan's BEV points and a map of that scan alone.
    fn scan_and_map() -> (Vec<BevPoint>, GpisMap) {
        let o = SimOptions::default();
        let world = World::new(&o);
        let mut pts = Vec::new();
        render_scan(&o, &world, 0, 3.0, &mut Rng::new(1), &mut pts);
        let mut pre = Preprocessor::new(PreprocessConfig::default());
        let g = GroundEstimate::prior(1.9, 0.0, 0.0);
        let mut out = Preprocessed::default();
        pre.run(&pts, &g, &g, None, &mut out).unwrap();
        assert!(out.bev.len() > 300, "bev points {}", out.bev.len());
        let mut map = GpisMap::new(MapConfig::default());
        map.integrate(&out.bev, &Se2::IDENTITY);
        (out.bev, map)
    }

    /// `bev` as seen after the sensor moved by `truth`.
    fn moved_by(bev: &[BevPoint], truth: &Se2) -> Vec<BevPoint> {
        bev.iter()
            .map(|b| BevPoint {
                p: truth.inverse().apply(&b.p),
                ..*b
            })
            .collect()
    }

    #[test]
    fn recovers_a_known_motion_of_a_simulated_scan() {
        let (bev, map) = scan_and_map();
        // The same scan moved by a known motion must register back to it.
        let truth = Se2::new(0.12, -0.08, 0.6f64.to_radians());
        let moved = moved_by(&bev, &truth);
        let mut s = Vec::new();
        // The math, with every point the map answers for; then the default
        // variance gate, which on a one-scan map leaves out the thinly seen
        // edges (1.1 mm off while the gate was judged at the start only).
        let all = OdometryConfig {
            max_var: MapConfig::default().query_var_max,
            ..OdometryConfig::default()
        };
        for cfg in [all, OdometryConfig::default()] {
            let reg = register(&map, &moved, Se2::IDENTITY, Se2::IDENTITY, 0.0, None, &cfg, &mut s).unwrap();
            let e = reg.pose.compose(&truth.inverse());
            eprintln!(
                "known-motion error (max_var {}): {:.4} mm, {:.5} deg, {reg:?}",
                cfg.max_var,
                1e3 * (e.x.powi(2) + e.y.powi(2)).sqrt(),
                e.theta.to_degrees()
            );
            assert!(reg.converged, "{reg:?}");
            assert!((e.x.powi(2) + e.y.powi(2)).sqrt() < 1e-3, "translation error {e:?}");
            assert!(e.theta.to_degrees().abs() < 0.01, "yaw error {}", e.theta.to_degrees());
        }
    }

    #[test]
    fn a_start_that_lags_a_turn_still_registers() {
        // A turn's onset: the constant-velocity prediction lags the true
        // yaw. Judged at the prediction once, the variance gate kept the
        // points that land on mapped structure there, not at the truth:
        // from 2.5° behind, the registration settled 33 cm / 2° off (3.6 mm
        // from 1.5°). Re-judged as the pose moves, it recovers the motion.
        let (bev, map) = scan_and_map();
        let mut s = Vec::new();
        for yaw_deg in [1.5, 2.5] {
            let truth = Se2::new(0.3, -0.1, f64::to_radians(yaw_deg));
            let reg = register(
                &map,
                &moved_by(&bev, &truth),
                Se2::IDENTITY,
                Se2::IDENTITY,
                0.0,
                None,
                &OdometryConfig::default(),
                &mut s,
            )
            .unwrap();
            let e = reg.pose.compose(&truth.inverse());
            assert!(
                e.x.hypot(e.y) < 1e-3 && e.theta.to_degrees().abs() < 0.01,
                "{yaw_deg}° behind: error {e:?}"
            );
        }
    }
}
