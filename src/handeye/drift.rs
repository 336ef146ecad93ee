//! The drift test of a deployed extrinsic over a window of motion pairs
//! (gpis-digest §7, "drift test"): re-fit X on the window, then
//! d² = Δᵀ (Σ_W + Σ₀)⁻¹ Δ with Δ = X̂_W − X₀ on the DoF the window
//! determined, against the χ²(k) quantile of a configured false-alarm rate,
//! with hysteresis so a single noisy window neither raises nor clears.

use super::solve::{solve, HandEyeConfig, HandEyeSolution};
use super::MotionPair;
use crate::geometry::{wrap_angle, Se2};
use nalgebra::{Matrix3, Vector3};

/// Φ⁻¹(p): the standard normal quantile (Acklam's rational approximation,
/// relative error < 1.2e-9).
#[allow(clippy::excessive_precision)] // the published coefficients, as published
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383577518672690e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [7.784695709041462e-3, 3.224671290700398e-1, 2.445134137142996, 3.754408661907416];
    let p = p.clamp(1e-300, 1.0 - 1e-16);
    let pl = 0.02425;
    if p < pl {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5]) / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p <= 1.0 - pl {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        -normal_quantile(1.0 - p)
    }
}

/// erfc(x) (Chebyshev fit of Numerical Recipes' `erfcc`, |rel. error| < 1.2e-7).
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.26551223
        + t * (1.00002368
            + t * (0.37409196
                + t * (0.09678418
                    + t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 + t * (-0.82215223 + t * 0.17087277))))))));
    let r = t * poly.exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

/// P(χ²_k > x), exact for every k (the recurrence
/// Q(k+2, x) = Q(k, x) + (x/2)^{k/2} e^{−x/2} / Γ(k/2 + 1)).
pub fn chi2_survival(k: usize, x: f64) -> f64 {
    if x <= 0.0 {
        return 1.0;
    }
    let (mut q, mut term, mut j) = if k.is_multiple_of(2) {
        // Q(2) = e^{−x/2}; term for the step 2 → 4 is (x/2) e^{−x/2}.
        ((-x / 2.0).exp(), (-x / 2.0).exp(), 2)
    } else {
        let t = (2.0 * x / std::f64::consts::PI).sqrt() * (-x / 2.0).exp();
        (erfc((x / 2.0).sqrt()), t, 1)
    };
    if k.is_multiple_of(2) {
        while j < k.max(2) {
            term *= x / j as f64;
            q += term;
            j += 2;
        }
    } else {
        while j < k {
            q += term;
            term *= x / (j + 2) as f64;
            j += 2;
        }
    }
    q.clamp(0.0, 1.0)
}

/// χ²_{k, 1−α}: exact for the 1–3 DoF the drift test uses (closed-form
/// survival functions, solved by bisection), Wilson–Hilferty beyond, where
/// it is accurate.
pub fn chi2_quantile(k: usize, alpha: f64) -> f64 {
    let survival = |x: f64| chi2_survival(k, x);
    if k <= 3 {
        let (mut lo, mut hi) = (0.0, 1000.0);
        for _ in 0..100 {
            let mid = 0.5 * (lo + hi);
            if survival(mid) > alpha {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        return 0.5 * (lo + hi);
    }
    let k = k as f64;
    let z = normal_quantile(1.0 - alpha);
    let h = 2.0 / (9.0 * k);
    k * (1.0 - h + z * h.sqrt()).powi(3)
}

/// Drift-test settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct DriftConfig {
    /// False-alarm rate of one test.
    pub false_alarm_rate: f64,
    /// Consecutive positive tests that make a suspicion (and negatives that clear it).
    pub hysteresis: u32,
    /// σ of the deployed extrinsic itself: translation (m)...
    pub deployed_sigma_m: f64,
    /// ...and yaw (deg).
    pub deployed_sigma_deg: f64,
}

impl Default for DriftConfig {
    fn default() -> Self {
        DriftConfig {
            false_alarm_rate: 1e-4,
            hysteresis: 3,
            deployed_sigma_m: 0.005,
            deployed_sigma_deg: 0.01,
        }
    }
}

/// One test's outcome.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftTest {
    /// The window's own estimate.
    pub window: HandEyeSolution,
    /// Δ = X̂_W − X₀ (x m, y m, yaw rad).
    pub delta: Vector3<f64>,
    /// d² on the determined DoF.
    pub statistic: f64,
    /// χ² threshold for those DoF.
    pub threshold: f64,
    /// DoF tested (0 when the window determined none).
    pub dof: usize,
    /// This test alone exceeds the threshold.
    pub positive: bool,
    /// The window could have seen what the state is about: it determined
    /// some DoF, and, while a drift is suspected, the suspected change
    /// would have exceeded the threshold on it. Only a conclusive negative
    /// clears a suspicion: a car standing at a light, or driving straight,
    /// sees nothing of a lever arm, and its windows are not evidence that
    /// a knock went away.
    pub conclusive: bool,
}

/// Test state with hysteresis.
#[derive(Debug, Clone, Default)]
pub struct DriftDetector {
    /// Settings.
    pub cfg: DriftConfig,
    run: u32,
    suspect: bool,
    /// The change the last positive test saw, on the DoF it determined
    /// (zero on the others): what a clearing window must be able to see.
    suspected: Option<Vector3<f64>>,
}

impl DriftDetector {
    /// A detector with `cfg`.
    pub fn new(cfg: DriftConfig) -> Self {
        DriftDetector {
            cfg,
            run: 0,
            suspect: false,
            suspected: None,
        }
    }

    /// Sets the suspicion state (resumed from a saved state).
    pub fn restore(&mut self, suspect: bool) {
        self.suspect = suspect;
        self.run = 0;
        self.suspected = None;
    }

    /// A drift found elsewhere (the sequential test), with its change on
    /// the DoF it determined: what a clearing window must be able to see.
    pub fn suspect_change(&mut self, change: Vector3<f64>) {
        self.suspect = true;
        self.run = 0;
        self.suspected = Some(change);
    }

    /// True while a drift is suspected.
    pub fn suspect(&self) -> bool {
        self.suspect
    }

    /// Tests the deployed `x0` against the window `pairs`; updates the
    /// hysteresis. `None` when the window is too small to solve.
    pub fn test(&mut self, pairs: &[MotionPair], x0: &Se2, he: &HandEyeConfig) -> Option<DriftTest> {
        let w = solve(pairs, x0, he)?;
        let delta = Vector3::new(w.x.x - x0.x, w.x.y - x0.y, wrap_angle(w.x.theta - x0.theta));
        let s0 = Matrix3::from_diagonal(&Vector3::new(
            self.cfg.deployed_sigma_m.powi(2),
            self.cfg.deployed_sigma_m.powi(2),
            self.cfg.deployed_sigma_deg.to_radians().powi(2),
        ));
        // Only the DoF the window determined carry a test: a translation
        // error enters A X = X B only through (R_A − I), so straight driving
        // has no power to see it and must not be asked.
        let idx: Vec<usize> = (0..3).filter(|&i| w.excitation.observable[i]).collect();
        let k = idx.len();
        let threshold = chi2_quantile(k, self.cfg.false_alarm_rate);
        let inverse = (k > 0)
            .then(|| {
                let s = w.cov + s0;
                nalgebra::DMatrix::from_fn(k, k, |a, b| s[(idx[a], idx[b])]).try_inverse()
            })
            .flatten();
        // d² of a change on the window's determined DoF.
        let d2 = |v: &Vector3<f64>| {
            inverse.as_ref().map_or(0.0, |si| {
                let d = nalgebra::DVector::from_fn(k, |a, _| v[idx[a]]);
                (d.transpose() * si * &d)[0]
            })
        };
        let statistic = d2(&delta);
        let positive = k > 0 && statistic > threshold;
        let conclusive = positive
            || (k > 0
                && match (self.suspect, &self.suspected) {
                    (true, Some(change)) => d2(change) > threshold,
                    _ => true,
                });
        if positive {
            self.suspected = Some(Vector3::from_fn(|i, _| if w.excitation.observable[i] { delta[i] } else { 0.0 }));
        }
        // Hysteresis: `hysteresis` agreeing conclusive tests in a row flip
        // the state; an inconclusive one neither counts nor breaks a run.
        if conclusive {
            if positive != self.suspect {
                self.run += 1;
                if self.run >= self.cfg.hysteresis.max(1) {
                    self.suspect = positive;
                    self.run = 0;
                    if !positive {
                        self.suspected = None;
                    }
                }
            } else {
                self.run = 0;
            }
        }
        Some(DriftTest {
            window: w,
            delta,
            statistic,
            threshold,
            dof: k,
            positive,
            conclusive,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use nalgebra::Matrix2;

    #[test]
    fn quantiles() {
        assert!((normal_quantile(0.975) - 1.959964).abs() < 1e-5);
        assert!((normal_quantile(0.5)).abs() < 1e-12);
        // Tables: χ²(1) 95 % = 3.841, χ²(2) 95 % = 5.991, χ²(3) 99.9 % = 16.266, χ²(10) 99 % = 23.209.
        assert!((chi2_quantile(1, 0.05) - 3.841).abs() < 1e-3);
        assert!((chi2_quantile(2, 0.05) - 5.991).abs() < 1e-3);
        assert!((chi2_quantile(3, 1e-3) - 16.266).abs() < 1e-2);
        assert!((chi2_quantile(10, 0.01) - 23.209).abs() < 0.1);
        // Survival against tables: χ²(4) 9.488 → 0.05, χ²(6) 16.812 → 0.01, χ²(5) 11.070 → 0.05.
        assert!((chi2_survival(4, 9.488) - 0.05).abs() < 1e-4);
        assert!((chi2_survival(6, 16.812) - 0.01).abs() < 1e-4);
        assert!((chi2_survival(5, 11.070) - 0.05).abs() < 1e-4);
        assert!((chi2_survival(1, 3.841) - 0.05).abs() < 1e-4);
    }

    fn window(x: &Se2, seed: u64, turns: bool) -> Vec<MotionPair> {
        let mut rng = Rng::new(seed);
        (0..60)
            .map(|k| {
                let th = if turns { (k as f64 * 0.41 + seed as f64).sin() * 0.3 } else { 0.0 };
                let a = Se2::new(8.0 * (th / 2.0).cos(), 8.0 * (th / 2.0).sin(), th);
                let b = x.inverse().compose(&a).compose(x);
                let n = 0.01;
                let b = Se2::new(b.x + n * rng.normal(), b.y + n * rng.normal(), b.theta);
                MotionPair {
                    t0_ns: k,
                    a,
                    b,
                    cov_ta: Matrix2::identity() * 1e-4 * 0.5,
                    cov_tb: Matrix2::identity() * 1e-4 * 0.5,
                    var_ra: 1e-9,
                }
            })
            .collect()
    }

    #[test]
    fn no_drift_rarely_alarms_and_a_jump_is_confirmed() {
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        let he = HandEyeConfig::default();
        let mut det = DriftDetector::new(DriftConfig::default());
        let mut positives = 0;
        for s in 0..40 {
            let t = det.test(&window(&x, s, true), &x, &he).unwrap();
            positives += t.positive as usize;
        }
        assert!(positives <= 1, "{positives} false positives in 40 windows");
        assert!(!det.suspect());
        // A 5 cm / 0.5° knock.
        let moved = Se2::new(x.x + 0.05, x.y, x.theta + 0.5f64.to_radians());
        for s in 0..3 {
            det.test(&window(&moved, 100 + s, true), &x, &he).unwrap();
        }
        assert!(det.suspect());
    }

    /// A suspicion about the lever arm stays through straight driving
    /// (the straight windows test yaw only, and cannot see a lever arm),
    /// and clears once turning windows agree with the deployed value again.
    #[test]
    fn only_windows_that_could_see_the_change_clear_it() {
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        let he = HandEyeConfig::default();
        let mut det = DriftDetector::new(DriftConfig::default());
        let knocked = Se2::new(x.x + 0.1, x.y, x.theta);
        for s in 0..3 {
            det.test(&window(&knocked, 200 + s, true), &x, &he).unwrap();
        }
        assert!(det.suspect());
        for s in 0..10 {
            let t = det.test(&window(&knocked, 300 + s, false), &x, &he).unwrap();
            assert!(!t.positive && !t.conclusive, "{t:?}");
        }
        assert!(det.suspect(), "cleared by straight windows");
        // The mount is put back: turning windows see the deployed value.
        for s in 0..3 {
            let t = det.test(&window(&x, 400 + s, true), &x, &he).unwrap();
            assert!(t.conclusive && !t.positive, "{t:?}");
        }
        assert!(!det.suspect());
    }

    #[test]
    fn straight_windows_test_yaw_only() {
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        let moved_xy = Se2::new(x.x + 0.3, x.y - 0.2, x.theta);
        let mut det = DriftDetector::new(DriftConfig::default());
        let t = det.test(&window(&moved_xy, 7, false), &x, &HandEyeConfig::default()).unwrap();
        assert_eq!(t.dof, 1, "{:?}", t.window.excitation);
        assert!(!t.positive, "an x/y change cannot be seen without turns: {t:?}");
    }
}
