//! The vehicle's kinematic prior, learned per sensor from its own track.
//!
//! A road vehicle does not slide sideways: its rear axle moves along its
//! heading (up to tyre slip). A sensor mounted anywhere on it therefore
//! moves with a body velocity (v, ω) whose component along the vehicle's
//! sideways axis l (in the sensor frame) is l·v = c·ω, c the sensor's
//! distance ahead of the rear axle. Rather than take l and c from the nominal
//! mount (which may be off by degrees, and whose vehicle frame may not
//! have its origin on the rear axle), each track fits them to its own
//! well-registered steps (faded sums, so a knocked mount is relearned),
//! and the registration uses the fit as a soft prior on the sideways part
//! of each step. It matters where the scene leaves a direction nearly free
//! (one long wall with a few trees): there the constant-velocity
//! prediction let a front track slide along the wall at up to 3 m/s
//! sideways on a 3 m/s drive (19 % drift).
//!
//! The prior is no measurement: the registration's reported covariance
//! leaves it out, so hand-eye pairs over a stretch where only the prior
//! held the track weigh what the scans told.

use crate::geometry::Se2;
use nalgebra::{Vector2, Vector3};

/// Settings of the kinematic prior.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct KinematicConfig {
    /// Use the prior at all.
    pub enabled: bool,
    /// σ floor of the sideways velocity the fit predicts (m/s): tyre slip,
    /// and a bound on how hard the prior can hold against the scans.
    pub sigma_floor_mps: f64,
    /// Memory of the fit (s): older steps fade with this time constant.
    pub memory_s: f64,
    /// Straight steps (effective, after forgetting) before the fit is used.
    pub min_steps: f64,
    /// Steps slower than this teach nothing (m/s).
    pub min_speed_mps: f64,
    /// A step the fit predicts worse than this many σ is not learned
    /// from (a slide, a bad registration)...
    pub gate_sigma: f64,
    /// ...and after this many such steps in a row, the fit starts over (a
    /// mount that moved).
    pub max_rejected: u32,
}

impl Default for KinematicConfig {
    fn default() -> Self {
        KinematicConfig {
            enabled: true,
            sigma_floor_mps: 0.1,
            memory_s: 60.0,
            min_steps: 30.0,
            min_speed_mps: 0.5,
            gate_sigma: 4.0,
            max_rejected: 20,
        }
    }
}

/// The prior on one registration step: the sideways displacement over the
/// step from `from` that the fit does not explain, with σ `sigma_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepPrior {
    /// The previous pose (same time reference as the registered one).
    pub from: Se2,
    /// The vehicle's sideways axis in the sensor frame (unit).
    pub lateral: Vector2<f64>,
    /// Sideways velocity per yaw rate along it (m): the sensor's distance
    /// ahead of the rear axle.
    pub lever_m: f64,
    /// σ of the unexplained sideways displacement over the step (m).
    pub sigma_m: f64,
}

impl StepPrior {
    /// The sideways displacement of the step `from` → `to` that the fit
    /// does not explain (m): l·(dx, dy) − c·dθ of the step's twist.
    pub fn residual(&self, to: &Se2) -> f64 {
        let (dx, dy, dth) = self.from.inverse().compose(to).log();
        self.lateral.dot(&Vector2::new(dx, dy)) - self.lever_m * dth
    }
}

/// Running fit of how a sensor moves with the vehicle: the vehicle's axis
/// in the sensor frame from the straight steps, the lever from the turns,
/// all sums faded with `memory_s`.
#[derive(Debug, Clone)]
pub struct KinematicModel {
    cfg: KinematicConfig,
    /// Σ v²·(cos 2φ, sin 2φ) of straight steps (φ the velocity's
    /// direction): the axis without its sign, so reversing counts too.
    axis: Vector2<f64>,
    /// Σ 1 over straight steps.
    straight: f64,
    /// Σ ω·v and Σ ω² over turning steps.
    turn_wv: Vector2<f64>,
    turn_ww: f64,
    /// Faded mean of the squared sideways residual (m²/s²).
    res2: f64,
    res_w: f64,
    rejected: u32,
}

/// The fit's answer.
#[derive(Debug, Clone, Copy)]
struct Fit {
    lateral: Vector2<f64>,
    lever_m: f64,
    /// σ of the sideways velocity about the fit (m/s), floored.
    sigma_v: f64,
    /// σ of the axis angle (rad) and of the lever (m).
    sigma_axis: f64,
    sigma_lever: f64,
}

/// Steps turning slower than this are straight (rad/s, about 1°/s)...
const STRAIGHT_RAD_S: f64 = 0.02;
/// ...and faster than this teach the lever (rad/s, about 9°/s; a city
/// turn is 10–30°/s): the yaw rate has to dominate its own noise, or the
/// regression learns the registration's yaw–sideways error correlation
/// instead. A registration's yaw error pivots it about the scan's
/// structure, tens of metres out: from every step of a sparse drive, the
/// lever came out −24 m; from steps above 3°/s, −19 m on another sparse
/// front whose yaw rate scatters by ±3°/s on straights.
const TURN_RAD_S: f64 = 0.15;
/// The lever's σ before any turn (m): a sensor within a few metres of
/// the rear axle.
const LEVER_PRIOR_M: f64 = 5.0;

impl KinematicModel {
    /// An empty fit.
    pub fn new(cfg: KinematicConfig) -> Self {
        KinematicModel {
            cfg,
            axis: Vector2::zeros(),
            straight: 0.0,
            turn_wv: Vector2::zeros(),
            turn_ww: 0.0,
            res2: 0.0,
            res_w: 0.0,
            rejected: 0,
        }
    }

    /// Forgets everything (the mount moved).
    pub fn clear(&mut self) {
        *self = KinematicModel::new(self.cfg);
    }

    fn fit(&self) -> Option<Fit> {
        if !self.cfg.enabled || self.straight < self.cfg.min_steps || self.axis.norm() <= 0.0 {
            return None;
        }
        let phi = 0.5 * self.axis.y.atan2(self.axis.x);
        let lateral = Vector2::new(-phi.sin(), phi.cos());
        let floor2 = self.cfg.sigma_floor_mps.powi(2);
        let sv2 = if self.res_w > 0.0 { self.res2 / self.res_w } else { 0.0 } + floor2;
        // Lever: least squares over the turns, against a weak prior of 0.
        let info = self.turn_ww / sv2 + LEVER_PRIOR_M.powi(-2);
        let lever_m = (lateral.dot(&self.turn_wv) / sv2) / info;
        Some(Fit {
            lateral,
            lever_m,
            sigma_v: sv2.sqrt(),
            // The axis sum weighs each straight step by v², its angle's
            // information at sideways noise σ_v.
            sigma_axis: (sv2 / self.axis.norm()).sqrt(),
            sigma_lever: info.powf(-0.5),
        })
    }

    /// σ of the sideways velocity the fit predicts at velocity `v` (m/s).
    fn sigma_at(f: &Fit, v: &Vector3<f64>) -> f64 {
        let speed = v.x.hypot(v.y);
        (f.sigma_v.powi(2) + (f.sigma_axis * speed).powi(2) + (f.sigma_lever * v.z).powi(2)).sqrt()
    }

    /// Learns from a well-registered step of body velocity `v` (vx, vy, ω
    /// per second) lasting `dt` seconds. Returns false when the step was
    /// not learned from.
    pub fn learn(&mut self, v: &Vector3<f64>, dt: f64) -> bool {
        let speed = v.x.hypot(v.y);
        if !self.cfg.enabled || speed < self.cfg.min_speed_mps || dt.is_nan() || dt <= 0.0 || !v.iter().all(|c| c.is_finite()) {
            return false;
        }
        let uv = Vector2::new(v.x, v.y);
        let fit = self.fit();
        // The sideways velocity the fit does not explain.
        let residual = fit.map(|f| (f, f.lateral.dot(&uv) - f.lever_m * v.z));
        if let Some((f, r)) = residual {
            if r.abs() > self.cfg.gate_sigma * Self::sigma_at(&f, v) {
                self.rejected += 1;
                if self.rejected >= self.cfg.max_rejected {
                    self.clear();
                }
                return false;
            }
        }
        self.rejected = 0;
        let fade = (-dt / self.cfg.memory_s.max(1e-3)).exp();
        self.axis *= fade;
        self.straight *= fade;
        self.turn_wv *= fade;
        self.turn_ww *= fade;
        self.res2 *= fade;
        self.res_w *= fade;
        if v.z.abs() < STRAIGHT_RAD_S {
            let (c, s) = ((v.x * v.x - v.y * v.y), 2.0 * v.x * v.y);
            self.axis += Vector2::new(c, s);
            self.straight += 1.0;
        } else if v.z.abs() > TURN_RAD_S {
            self.turn_wv += uv * v.z;
            self.turn_ww += v.z * v.z;
        }
        if let Some((_, r)) = residual {
            self.res2 += r * r;
            self.res_w += 1.0;
        }
        true
    }

    /// The prior for a step of `step` seconds from `from`, at the
    /// predicted velocity `v`; None until the fit has enough steps.
    pub fn prior(&self, from: Se2, step: f64, v: &Vector3<f64>) -> Option<StepPrior> {
        let f = self.fit()?;
        (step > 0.0).then(|| StepPrior {
            from,
            lateral: f.lateral,
            lever_m: f.lever_m,
            sigma_m: (Self::sigma_at(&f, v) * step).max(1e-4),
        })
    }

    /// The current fit: the vehicle's sideways axis in the sensor frame and the lever (m).
    pub fn coefficients(&self) -> Option<(Vector2<f64>, f64)> {
        self.fit().map(|f| (f.lateral, f.lever_m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Steps of a vehicle on a road (straights and turns of both signs) as
    /// seen by a sensor at `x` ahead of the rear axle and yaw `psi`, with noise.
    fn drive(model: &mut KinematicModel, x: f64, psi: f64, steps: usize) {
        let mut rng = crate::rng::Rng::new(5);
        for k in 0..steps {
            let speed = 8.0 + 2.0 * (k as f64 * 0.01).sin();
            // Straights, then turns: ω = 0.4·sin, clipped to 0 near its zeros.
            let w = 0.4 * (k as f64 * 0.03).sin();
            let w = if w.abs() < 0.1 { 0.0 } else { w };
            // The vehicle's twist (speed, 0, ω) moved to the sensor: v_s = R(ψ)ᵀ (speed, ω·x).
            let (s, c) = psi.sin_cos();
            let (vx0, vy0) = (speed, w * x);
            let v = Vector3::new(c * vx0 + s * vy0 + 0.01 * rng.normal(), -s * vx0 + c * vy0 + 0.01 * rng.normal(), w);
            model.learn(&v, 0.1);
        }
    }

    /// (l, c) up to their common sign, against the truth (sin ψ, cos ψ), x.
    fn check(m: &KinematicModel, x: f64, psi: f64) {
        let (l, c) = m.coefficients().unwrap();
        let truth = Vector2::new(psi.sin(), psi.cos());
        let sign = l.dot(&truth).signum();
        assert!((l * sign - truth).norm() < 0.01, "axis {l:?} for ψ {psi}");
        assert!((c * sign - x).abs() < 0.05, "lever {c} for x {x}");
    }

    #[test]
    fn the_fit_finds_the_mount_from_the_track_alone() {
        for (x, psi) in [
            (1.6, 0.0),
            (-1.45, std::f64::consts::PI - 0.02),
            (0.5, 0.3),
            (0.2, std::f64::consts::FRAC_PI_2),
        ] {
            let mut m = KinematicModel::new(KinematicConfig::default());
            assert!(m.coefficients().is_none());
            drive(&mut m, x, psi, 800);
            check(&m, x, psi);
        }
    }

    #[test]
    fn a_slide_is_not_learned_and_a_moved_mount_is_relearned() {
        let mut m = KinematicModel::new(KinematicConfig::default());
        drive(&mut m, 1.6, 0.0, 800);
        // Sliding sideways at 1 m/s on a straight: predicted 0 ± 0.1.
        assert!(!m.learn(&Vector3::new(8.0, 1.0, 0.0), 0.1));
        check(&m, 1.6, 0.0);
        // The mount turned by 10°: every step disagrees, the fit starts over.
        drive(&mut m, 1.6, 10f64.to_radians(), 800);
        check(&m, 1.6, 10f64.to_radians());
    }

    #[test]
    fn the_prior_penalises_only_the_unexplained_sideways_motion() {
        let mut m = KinematicModel::new(KinematicConfig::default());
        drive(&mut m, 1.6, 0.0, 800);
        let from = Se2::new(3.0, 1.0, 0.4);
        let p = m.prior(from, 0.1, &Vector3::new(8.0, 0.0, 0.3)).unwrap();
        // A turning step as the fit says: vy = 1.6·ω.
        let ok = from.compose(&Se2::exp(0.8, 1.6 * 0.03, 0.03));
        assert!(p.residual(&ok).abs() < 5e-3, "{}", p.residual(&ok));
        let slid = from.compose(&Se2::exp(0.8, 1.6 * 0.03 + 0.05, 0.03));
        assert!((p.residual(&slid).abs() - 0.05).abs() < 5e-3);
        assert!(p.sigma_m > 0.005 && p.sigma_m < 0.03, "σ {}", p.sigma_m);
    }

    #[test]
    fn small_yaw_noise_on_a_straight_does_not_make_a_lever() {
        // Registration noise correlates yaw with sideways motion (a yaw
        // error pivots about the scan's structure, 24 m out): regressed
        // over straight steps, that correlation was learned as the lever.
        let mut m = KinematicModel::new(KinematicConfig::default());
        let mut rng = crate::rng::Rng::new(9);
        for _ in 0..600 {
            let e = 0.01 * rng.normal();
            m.learn(&Vector3::new(8.0, -24.0 * e, e), 0.1);
        }
        let (_, c) = m.coefficients().unwrap();
        assert!(c.abs() < 0.5, "lever {c}");
    }
}
