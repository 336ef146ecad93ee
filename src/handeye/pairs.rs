//! Motion pairs: both trajectories interpolated at common key times (the
//! sensors need not share stamps), relative motions over a fixed interval,
//! rotation- and length-consistency gates.

use crate::geometry::{rot2, wrap_angle, Se2};
use nalgebra::Matrix3;

/// One trajectory sample: a scan's pose in its sensor's odometry frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajSample {
    /// Stamp (ns).
    pub stamp_ns: u64,
    /// Planar pose of the levelled sensor frame.
    pub pose: Se2,
    /// Its covariance.
    pub cov: Matrix3<f64>,
    /// False when the registration failed (a predicted pose).
    pub ok: bool,
}

/// Interpolated planar pose at `t`, from a trajectory.
pub fn pose_at(traj: &[TrajSample], t: u64) -> Option<Se2> {
    let i = traj.partition_point(|s| s.stamp_ns <= t);
    if i == 0 || i >= traj.len() {
        return None;
    }
    let (a, b) = (&traj[i - 1], &traj[i]);
    Some(
        a.pose
            .interpolate(&b.pose, (t - a.stamp_ns) as f64 / (b.stamp_ns - a.stamp_ns) as f64),
    )
}

/// Distance travelled along a trajectory (m).
pub fn travelled(traj: &[TrajSample]) -> f64 {
    traj.windows(2).map(|w| (w[1].pose.t() - w[0].pose.t()).norm()).sum()
}

/// A pair of simultaneous relative motions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionPair {
    /// Start of the interval (ns).
    pub t0_ns: u64,
    /// Reference motion A.
    pub a: Se2,
    /// Target motion B.
    pub b: Se2,
    /// Covariance of A's translation (m²).
    pub cov_ta: nalgebra::Matrix2<f64>,
    /// Covariance of B's translation (m²).
    pub cov_tb: nalgebra::Matrix2<f64>,
    /// Variance of A's rotation (rad²).
    pub var_ra: f64,
}

/// Pairing settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct PairConfig {
    /// Interval of a relative motion (s).
    pub interval_s: f64,
    /// A second, longer interval (0 = none): yaw is observed through the
    /// direction of translations, and a longer baseline sees it better.
    pub long_interval_s: f64,
    /// Spacing of key times (s).
    pub step_s: f64,
    /// Pairs whose rotations differ by more than this are rejected (deg):
    /// θ_A = θ_B holds for any X in the plane, so a mismatch is an odometry fault.
    pub rotation_gate_deg: f64,
    /// Pairs that move less than this are skipped (m): no information.
    pub min_translation_m: f64,
    /// Floor of a relative translation's σ (m): odometry covariances are optimistic.
    pub min_sigma_m: f64,
    /// Odometry drift per metre travelled, added to a pair's σ: scan-to-map
    /// covariances do not grow with the interval, real errors do.
    pub drift_per_m: f64,
    /// Pairs across a reference step whose speed × yaw rate exceeds this
    /// are rejected (m/s²): beyond a road vehicle's grip (about 1 g) the
    /// motion is not a car's, or the odometry broke. Measured on a loop
    /// driven at 15 m/s through corners at 1.9 g: 1 s pairs through them
    /// off by 0.2–0.5 m, which bent x, y by 7 cm at a σ of 2 cm.
    pub max_lateral_accel: f64,
    /// Pairs whose translation lengths differ by more than a rigid rig
    /// allows are rejected: ‖t_A‖ − ‖t_B‖ is at most ‖(R_A − I)·t_X‖ =
    /// 2·|sin(θ_A/2)|·‖t_X‖ for any X, plus this many σ of the two
    /// translations (0 = no gate). On a straight the lengths must agree
    /// whatever X is: a track that slides along a featureless road fails it.
    pub length_gate_sigma: f64,
    /// How much longer than the nominal the lever arm ‖t_X‖ may be, in the
    /// length gate's bound (m).
    pub lever_margin_m: f64,
}

impl Default for PairConfig {
    fn default() -> Self {
        PairConfig {
            interval_s: 1.0,
            long_interval_s: 5.0,
            step_s: 0.25,
            rotation_gate_deg: 0.5,
            min_translation_m: 0.3,
            min_sigma_m: 0.01,
            drift_per_m: 0.002,
            max_lateral_accel: 12.0,
            length_gate_sigma: 5.0,
            lever_margin_m: 1.0,
        }
    }
}

/// Pairing counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct PairStats {
    /// Pairs made.
    pub pairs: usize,
    /// Rejected by the rotation gate.
    pub rotation_rejected: usize,
    /// Skipped: an interval with a failed registration.
    pub unregistered: usize,
    /// Skipped: too little motion.
    pub still: usize,
    /// Rejected: a step beyond `max_lateral_accel` inside the interval.
    pub implausible: usize,
    /// Rejected by the length gate (translations no rigid rig explains).
    pub length_rejected: usize,
}

/// Interpolates a trajectory at `t` (ns); `None` outside it or across a
/// failed registration.
fn interp(tr: &[TrajSample], t: u64) -> Option<(Se2, Matrix3<f64>)> {
    let i = tr.partition_point(|s| s.stamp_ns <= t);
    if i == 0 || i > tr.len() {
        return None;
    }
    if i == tr.len() {
        return (tr[i - 1].stamp_ns == t && tr[i - 1].ok).then_some((tr[i - 1].pose, tr[i - 1].cov));
    }
    let (a, b) = (&tr[i - 1], &tr[i]);
    if !(a.ok && b.ok) || b.stamp_ns - a.stamp_ns > 500_000_000 {
        return None;
    }
    let u = (t - a.stamp_ns) as f64 / (b.stamp_ns - a.stamp_ns) as f64;
    Some((a.pose.interpolate(&b.pose, u), a.cov * (1.0 - u) + b.cov * u))
}

/// Relative motion a⁻¹·b with its translation covariance in a's frame.
fn relative(a: &(Se2, Matrix3<f64>), b: &(Se2, Matrix3<f64>), floor: f64) -> (Se2, nalgebra::Matrix2<f64>, f64) {
    let m = a.0.inverse().compose(&b.0);
    let r = rot2(a.0.theta).transpose();
    let c = a.1.fixed_view::<2, 2>(0, 0) + b.1.fixed_view::<2, 2>(0, 0);
    let cov = r * c * r.transpose() + nalgebra::Matrix2::identity() * (floor * floor);
    (m, cov, a.1[(2, 2)] + b.1[(2, 2)])
}

/// Builds motion pairs from the reference and target trajectories;
/// `lever_m` is the nominal ‖t_X‖ (the length gate's bound grows with it).
pub fn motion_pairs(reference: &[TrajSample], target: &[TrajSample], lever_m: f64, cfg: &PairConfig) -> (Vec<MotionPair>, PairStats) {
    let mut out = Vec::new();
    let mut st = PairStats::default();
    let (Some(r0), Some(t0)) = (reference.first(), target.first()) else {
        return (out, st);
    };
    let (Some(r1), Some(t1)) = (reference.last(), target.last()) else {
        return (out, st);
    };
    let start = r0.stamp_ns.max(t0.stamp_ns);
    let end = r1.stamp_ns.min(t1.stamp_ns);
    let hard = hard_steps(reference, cfg.max_lateral_accel);
    for interval in [cfg.interval_s, cfg.long_interval_s] {
        if interval > 0.0 {
            pairs_at(reference, target, &hard, lever_m, cfg, interval, start, end, &mut out, &mut st);
        }
    }
    st.pairs = out.len();
    (out, st)
}

/// Prefix counts of the reference's steps beyond `max_accel` (speed × yaw
/// rate): `c[j] - c[i]` steps between samples i and j.
fn hard_steps(tr: &[TrajSample], max_accel: f64) -> Vec<u32> {
    let mut c = Vec::with_capacity(tr.len());
    let mut n = 0;
    c.push(0);
    for w in tr.windows(2) {
        let dt = w[1].stamp_ns.saturating_sub(w[0].stamp_ns) as f64 * 1e-9;
        let d = w[0].pose.inverse().compose(&w[1].pose);
        if dt > 0.0 && d.t().norm() * d.theta.abs() / (dt * dt) > max_accel {
            n += 1;
        }
        c.push(n);
    }
    c
}

#[allow(clippy::too_many_arguments)]
fn pairs_at(
    reference: &[TrajSample],
    target: &[TrajSample],
    hard: &[u32],
    lever_m: f64,
    cfg: &PairConfig,
    interval: f64,
    start: u64,
    end: u64,
    out: &mut Vec<MotionPair>,
    st: &mut PairStats,
) {
    let dt = (interval * 1e9) as u64;
    let step = ((cfg.step_s * 1e9) as u64).max(1);
    let mut t = start;
    while t + dt <= end {
        out.extend(pair_at(reference, target, hard, lever_m, cfg, t, dt, st));
        t += step;
    }
}

/// The motion pair over [t0, t0 + dt] alone, gated as `motion_pairs`
/// gates (the sequential test takes its pairs one at a time, as they
/// complete). The reason a pair is skipped is counted in `st`.
pub fn motion_pair_at(
    reference: &[TrajSample],
    target: &[TrajSample],
    t0: u64,
    dt: u64,
    lever_m: f64,
    cfg: &PairConfig,
    st: &mut PairStats,
) -> Option<MotionPair> {
    // The reference's samples around the interval are all the gates look at.
    let i = reference.partition_point(|s| s.stamp_ns < t0).saturating_sub(1);
    let j = (reference.partition_point(|s| s.stamp_ns <= t0 + dt) + 1).min(reference.len());
    let near = &reference[i..j];
    let hard = hard_steps(near, cfg.max_lateral_accel);
    pair_at(near, target, &hard, lever_m, cfg, t0, dt, st)
}

/// The pair starting at `t`, or None (and why, in `st`).
#[allow(clippy::too_many_arguments)]
fn pair_at(
    reference: &[TrajSample],
    target: &[TrajSample],
    hard: &[u32],
    lever_m: f64,
    cfg: &PairConfig,
    t: u64,
    dt: u64,
    st: &mut PairStats,
) -> Option<MotionPair> {
    let ends = (
        interp(reference, t),
        interp(reference, t + dt),
        interp(target, t),
        interp(target, t + dt),
    );
    let (Some(ra), Some(rb), Some(ta), Some(tb)) = ends else {
        st.unregistered += 1;
        return None;
    };
    let dist = (rb.0.t() - ra.0.t()).norm();
    let floor = cfg.min_sigma_m + cfg.drift_per_m * dist;
    let (a, cov_ta, var_ra) = relative(&ra, &rb, floor);
    let (b, cov_tb, _) = relative(&ta, &tb, floor);
    if a.t().norm() < cfg.min_translation_m && a.theta.abs() < 1f64.to_radians() {
        st.still += 1;
        return None;
    }
    if wrap_angle(a.theta - b.theta).abs() > cfg.rotation_gate_deg.to_radians() {
        st.rotation_rejected += 1;
        return None;
    }
    if cfg.length_gate_sigma > 0.0 {
        let lever = lever_m.abs() + cfg.lever_margin_m;
        let sigma = (cov_ta.trace() + cov_tb.trace()).sqrt();
        let bound = 2.0 * (0.5 * a.theta).sin().abs() * lever + cfg.length_gate_sigma * sigma;
        if (a.t().norm() - b.t().norm()).abs() > bound {
            st.length_rejected += 1;
            return None;
        }
    }
    let (i, j) = (
        reference.partition_point(|s| s.stamp_ns <= t),
        reference.partition_point(|s| s.stamp_ns < t + dt),
    );
    if hard[j.min(hard.len() - 1)] > hard[i.saturating_sub(1).min(hard.len() - 1)] {
        st.implausible += 1;
        return None;
    }
    Some(MotionPair {
        t0_ns: t,
        a,
        b,
        cov_ta,
        cov_tb,
        var_ra: var_ra.max(1e-10),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_across_a_step_beyond_a_cars_grip_are_rejected() {
        // 10 m/s straight, except one 0.1 s step that turns 10° (17 m/s²).
        let mut pose = Se2::IDENTITY;
        let traj: Vec<TrajSample> = (0..100)
            .map(|i| {
                let s = TrajSample {
                    stamp_ns: 1_000_000_000 + i * 100_000_000,
                    pose,
                    cov: Matrix3::identity() * 1e-6,
                    ok: true,
                };
                let turn = if i == 50 { 10f64.to_radians() } else { 0.0 };
                pose = pose.compose(&Se2::new(1.0, 0.0, turn));
                s
            })
            .collect();
        let cfg = PairConfig {
            long_interval_s: 0.0,
            ..PairConfig::default()
        };
        let (pairs, st) = motion_pairs(&traj, &traj, 0.0, &cfg);
        // 1 s pairs every 0.25 s: those whose interval holds the step go.
        assert!((4..=5).contains(&st.implausible), "{st:?}");
        assert_eq!(pairs.len() + st.implausible, 36, "{st:?}");
        let lenient = PairConfig {
            max_lateral_accel: 20.0,
            ..cfg
        };
        assert_eq!(motion_pairs(&traj, &traj, 0.0, &lenient).1.implausible, 0);
    }

    #[test]
    fn pairs_whose_lengths_no_rigid_rig_explains_are_rejected() {
        // 8 m/s straight; the target's track slides 1 m ahead over 0.3 s
        // (a featureless road) and stays there: only the pairs across the
        // slide have lengths that differ, whatever X is.
        let mk = |slide: bool| -> Vec<TrajSample> {
            (0..100)
                .map(|i| {
                    let extra = if slide { ((i as f64 - 50.0) / 3.0).clamp(0.0, 1.0) } else { 0.0 };
                    TrajSample {
                        stamp_ns: 1_000_000_000 + i * 100_000_000,
                        pose: Se2::new(0.8 * i as f64 + extra, 0.0, 0.0),
                        cov: Matrix3::identity() * 1e-6,
                        ok: true,
                    }
                })
                .collect()
        };
        let cfg = PairConfig {
            long_interval_s: 0.0,
            ..PairConfig::default()
        };
        let (pairs, st) = motion_pairs(&mk(false), &mk(true), 2.8, &cfg);
        // 1 s pairs every 0.25 s; those that hold part of the slide go.
        assert!((4..=6).contains(&st.length_rejected), "{st:?}");
        assert_eq!(pairs.len() + st.length_rejected, 36, "{st:?}");
        let off = PairConfig {
            length_gate_sigma: 0.0,
            ..cfg
        };
        assert_eq!(motion_pairs(&mk(false), &mk(true), 2.8, &off).1.length_rejected, 0);
    }

    #[test]
    fn pairs_from_unsynchronised_trajectories_satisfy_ax_xb() {
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        // Reference drives a circle; target samples are offset by 37 ms.
        let ref_at = |t: f64| Se2::new(20.0 * (0.2 * t).sin(), 20.0 * (1.0 - (0.2 * t).cos()), 0.2 * t);
        let mk = |off: f64, f: &dyn Fn(f64) -> Se2| -> Vec<TrajSample> {
            (0..200)
                .map(|i| {
                    let t = off + i as f64 * 0.1;
                    TrajSample {
                        stamp_ns: (1e9 + t * 1e9) as u64,
                        pose: f(t),
                        cov: Matrix3::identity() * 1e-6,
                        ok: true,
                    }
                })
                .collect()
        };
        let r = mk(0.0, &ref_at);
        // The target's pose in its own odometry frame: X⁻¹ · R(0)⁻¹ · R(t) · X.
        let tgt = mk(0.037, &|t| {
            x.inverse().compose(&ref_at(0.037).inverse()).compose(&ref_at(t)).compose(&x)
        });
        let (pairs, st) = motion_pairs(&r, &tgt, x.t().norm(), &PairConfig::default());
        assert!(pairs.len() > 30, "{st:?}");
        // A rigid rig on a circle: every length agrees with some X.
        assert_eq!(st.length_rejected, 0, "{st:?}");
        for p in &pairs {
            let lhs = p.a.compose(&x);
            let rhs = x.compose(&p.b);
            // Arc interpolation of a circle is exact.
            assert!(
                (lhs.t() - rhs.t()).norm() < 1e-6 && wrap_angle(lhs.theta - rhs.theta).abs() < 1e-4,
                "{lhs:?} vs {rhs:?}"
            );
        }
    }
}
