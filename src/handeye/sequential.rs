//! Sequential change test of the deployed planar extrinsic: every motion
//! pair, as it completes, adds its evidence; a generalized likelihood
//! ratio over the possible change times says when the deployed value
//! stopped explaining the motion (Willsky & Jones 1976; Basseville &
//! Nikiforov 1993, §4.2: a change in the mean of a linear Gaussian model).
//!
//! A pair's residual under the deployed X₀ is linear in a change δ of X
//! (x, y, yaw): r ≈ −H δ with H = [R_A − I, −R(θ₀) J₂ t_B] (solve.rs). Its
//! information Hᵀ S⁻¹ H is the pair's own: a straight pair has none on x
//! and y, a turn shows the lever arm. For a change at c, the segment after
//! c estimates δ; the segment before it estimates what the deployed value
//! was already off by (its prior: the deployed σ), so a small bias the
//! whole drive shares is no change. The statistic is the difference's d²
//! on the DoF the post-change segment determined, maximised over c.

use super::drift::chi2_quantile;
use super::pairs::{motion_pair_at, MotionPair, PairConfig, PairStats, TrajSample};
use crate::geometry::{rot2, Se2};
use nalgebra::{Matrix2, Matrix2x3, Matrix3, Vector2, Vector3};
use std::collections::VecDeque;

/// Settings of the sequential test.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct SequentialConfig {
    /// Off: drifts are found by the window refits alone.
    pub enabled: bool,
    /// Average run length to a false alarm on driving without drift (h).
    pub arl_h: f64,
    /// Interval of the short chained pairs (s): what sees yaw at once.
    pub short_interval_s: f64,
    /// Interval of the long chained pairs (s, 0 = none): a turn's worth,
    /// what sees the lever arm.
    pub long_interval_s: f64,
    /// Change times tested: back to this long before the newest pair (s)...
    pub max_post_s: f64,
    /// ...and at least this long before it (s): a change is a step that
    /// stays, and an odometry episode of a second or two that the data
    /// after it do not carry on is none.
    pub min_post_s: f64,
    /// The segment before a change time that says where the deployed
    /// value already stood (s).
    pub pre_s: f64,
    /// A pair's d² counts at most this share of the one-DoF threshold:
    /// one pair alone (a registration broken past the pairing gates) is
    /// never a drift.
    pub max_pair_share: f64,
    /// The residuals' own scale is taken over this much history (s)...
    pub scale_history_s: f64,
    /// ...leaving out the newest (s), where a change would sit.
    pub scale_guard_s: f64,
    /// A pair's residual σ is at least this (m): no odometry is better,
    /// and residuals on a clean simulator would otherwise whiten to nothing.
    pub floor_sigma_m: f64,
    /// Pairs in the scale history before any test.
    pub warmup_pairs: usize,
    /// A translation DoF is determined after a change when its σ is below this (m).
    pub determined_sigma_m: f64,
    /// Yaw is determined after a change when its σ is below this (deg).
    pub determined_sigma_deg: f64,
}

impl Default for SequentialConfig {
    fn default() -> Self {
        SequentialConfig {
            enabled: true,
            arl_h: 1000.0,
            short_interval_s: 0.5,
            long_interval_s: 2.0,
            max_post_s: 60.0,
            min_post_s: 3.0,
            pre_s: 30.0,
            max_pair_share: 0.9,
            scale_history_s: 300.0,
            scale_guard_s: 5.0,
            floor_sigma_m: 0.002,
            warmup_pairs: 15,
            determined_sigma_m: 0.02,
            determined_sigma_deg: 0.05,
        }
    }
}

/// A change the test found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChangeAlarm {
    /// When the evidence crossed the threshold (ns: the newest pair's end).
    pub stamp_ns: u64,
    /// Where the change most likely began (ns).
    pub change_ns: u64,
    /// The change δ = X − X₀ (x m, y m, yaw rad); zero where not determined.
    pub delta: Vector3<f64>,
    /// Its σ (x m, y m, yaw rad).
    pub sigma: Vector3<f64>,
    /// The DoF the data after the change determined.
    pub determined: [bool; 3],
    /// d² on those DoF, and the threshold.
    pub statistic: f64,
    pub threshold: f64,
}

/// The strongest change time of the latest test, alarm or not.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SequentialState {
    pub statistic: f64,
    pub threshold: f64,
    pub dof: usize,
}

/// One pair's evidence on δ.
#[derive(Debug, Clone, Copy)]
struct Evidence {
    t0_ns: u64,
    t1_ns: u64,
    info: Matrix3<f64>,
    /// Hᵀ S⁻¹ r, the residual clipped: what the test weighs.
    score: Vector3<f64>,
    /// The same unclipped: what the change is estimated from (clipping
    /// would shrink a real change's estimate toward zero).
    score_raw: Vector3<f64>,
}

/// One chain of back-to-back pairs of a fixed interval, and its noise scale.
#[derive(Debug, Clone)]
struct Chain {
    interval_ns: u64,
    next_t0: Option<u64>,
    /// The pairs the noise scale is taken from (their residuals are taken
    /// under the extrinsic deployed now: an apply does not make them noise).
    scale: VecDeque<MotionPair>,
}

/// The sequential test of one pair of sensors.
#[derive(Debug, Clone)]
pub struct SequentialTest {
    cfg: SequentialConfig,
    deployed_sigma: Vector3<f64>,
    chains: Vec<Chain>,
    evidence: VecDeque<Evidence>,
    latched: bool,
    /// What the last test found.
    pub state: SequentialState,
    /// The change time the evidence leans to (its d² past a quarter of the
    /// threshold): the noise scale is measured only before it, so a change
    /// under test does not read as noise.
    leaning_from: Option<u64>,
    /// Pairs' skip reasons.
    pub stats: PairStats,
}

impl SequentialTest {
    /// A test with the deployed value's σ (x, y m; yaw rad).
    pub fn new(cfg: SequentialConfig, deployed_sigma: Vector3<f64>) -> Self {
        let chains = [cfg.short_interval_s, cfg.long_interval_s]
            .into_iter()
            .filter(|s| *s > 0.0)
            .map(|s| Chain {
                interval_ns: (s * 1e9) as u64,
                next_t0: None,
                scale: VecDeque::new(),
            })
            .collect();
        SequentialTest {
            cfg,
            deployed_sigma,
            chains,
            evidence: VecDeque::new(),
            latched: false,
            state: SequentialState::default(),
            leaning_from: None,
            stats: PairStats::default(),
        }
    }

    /// True after an alarm, until `rearm`: the suspicion is the policy's now.
    pub fn latched(&self) -> bool {
        self.latched
    }

    /// Starts over on the evidence (a new deployed value, a suspicion
    /// dismissed, stamps moved): the noise scale, a property of the sensors
    /// and the road, is kept.
    pub fn rearm(&mut self) {
        self.latched = false;
        self.evidence.clear();
        self.state = SequentialState::default();
        self.leaning_from = None;
    }

    /// Forgets the evidence and where the chains stand (stamps moved), not the scale.
    pub fn forget_pairs(&mut self) {
        self.rearm();
        for c in &mut self.chains {
            c.next_t0 = None;
        }
    }

    /// The oldest stamp the next update needs (the chains' next pair starts).
    pub fn needs_from(&self) -> u64 {
        self.chains.iter().map(|c| c.next_t0.unwrap_or(0)).min().unwrap_or(0)
    }

    /// Forgets everything held on stamps that no longer apply.
    pub fn forget(&mut self) {
        self.rearm();
        for c in &mut self.chains {
            c.next_t0 = None;
            c.scale.clear();
        }
    }

    /// Takes every pair that has completed in the trajectories (oldest
    /// first, with the deployed X₀) and tests; an alarm latches the test.
    pub fn update(&mut self, reference: &[TrajSample], target: &[TrajSample], x0: &Se2, pairs: &PairConfig) -> Option<ChangeAlarm> {
        let (Some(r0), Some(t0)) = (reference.first(), target.first()) else {
            return None;
        };
        let start = r0.stamp_ns.max(t0.stamp_ns);
        let end = reference.last()?.stamp_ns.min(target.last()?.stamp_ns);
        // Both chains' evidence, each at half weight: their pairs share the
        // same scans, and halving is conservative however they correlate.
        let weight = 1.0 / self.chains.len().max(1) as f64;
        let mut fresh = false;
        for ci in 0..self.chains.len() {
            let dt = self.chains[ci].interval_ns;
            let mut t = self.chains[ci].next_t0.unwrap_or(start).max(start);
            while t + dt <= end {
                if let Some(p) = motion_pair_at(reference, target, t, dt, x0.t().norm(), pairs, &mut self.stats) {
                    fresh |= self.take_pair(ci, &p, x0, weight);
                }
                t += dt;
            }
            self.chains[ci].next_t0 = Some(t);
        }
        let keep = ((self.cfg.pre_s + self.cfg.max_post_s) * 1e9) as u64;
        while self.evidence.front().is_some_and(|e| e.t1_ns + keep < end) {
            self.evidence.pop_front();
        }
        if !fresh || self.latched {
            return None;
        }
        let alarm = self.test(end);
        self.latched = alarm.is_some();
        alarm
    }

    /// One pair of chain `ci`: its residual into the chain's scale history
    /// (unless latched), its evidence once the scale is known (true).
    fn take_pair(&mut self, ci: usize, p: &MotionPair, x0: &Se2, weight: f64) -> bool {
        let (h, r, s) = linearised(p, x0);
        let t1 = p.t0_ns + self.chains[ci].interval_ns;
        let Some((u, _)) = whitened(&h, &r, &s) else {
            return false;
        };
        let chain = &mut self.chains[ci];
        let until = self.leaning_from.unwrap_or(u64::MAX);
        let kappa2 = chain.scale_sq(t1, until, x0, &self.cfg).map(|n| n.kappa2(p.a.theta));
        if !self.latched {
            chain.scale.push_back(*p);
            let (horizon, dt) = ((self.cfg.scale_history_s * 1e9) as u64, chain.interval_ns);
            while chain.scale.front().is_some_and(|s| s.t0_ns + dt + horizon < t1) {
                chain.scale.pop_front();
            }
        }
        tracing::trace!(t0 = p.t0_ns, t1, q = u.norm_squared(), kappa = kappa2.map(f64::sqrt), rx = r[0], ry = r[1], ta = ?p.a.t().as_slice(), tha = p.a.theta, tb = ?p.b.t().as_slice(), "sequential pair");
        let Some(kappa2) = kappa2 else { return false };
        // A pair counts at most `pair_clip` σ (Huber-like) in the test.
        let w = (u.norm_squared() / kappa2.max(1e-12)).sqrt();
        let clip = self.pair_clip(weight);
        let clipped = if w > clip { r * (clip / w) } else { r };
        let floor = Matrix2::identity() * self.cfg.floor_sigma_m.powi(2);
        let si = (s * kappa2 + floor).try_inverse().unwrap_or_else(Matrix2::zeros);
        self.evidence.push_back(Evidence {
            t0_ns: p.t0_ns,
            t1_ns: t1,
            info: h.transpose() * si * h * weight,
            score: -(h.transpose() * si * clipped) * weight,
            score_raw: -(h.transpose() * si * r) * weight,
        });
        true
    }

    /// The GLR over change times (the starts of the pairs of the last
    /// `max_post_s`): the change time is the one whose post-change data
    /// depart most from where the deployed value stood before it (the
    /// likelihood ratio on all three DoF); there, the change is tested on
    /// the DoF its data determined.
    fn test(&mut self, now: u64) -> Option<ChangeAlarm> {
        let max_post = (self.cfg.max_post_s * 1e9) as u64;
        let min_post = (self.cfg.min_post_s * 1e9) as u64;
        let mut candidates: Vec<u64> = self.evidence.iter().map(|e| e.t0_ns).filter(|&c| c + max_post >= now).collect();
        candidates.sort_unstable();
        candidates.dedup();
        let alpha = self.false_alarm_per_test(candidates.len());
        let determined_by = |sp: &Split| {
            let sigma = sp.post_cov.diagonal().map(f64::sqrt);
            [
                sigma[0] < self.cfg.determined_sigma_m,
                sigma[1] < self.cfg.determined_sigma_m,
                sigma[2] < self.cfg.determined_sigma_deg.to_radians(),
            ]
        };
        // Over every change time: one whose later data determine nothing yet
        // waits (an earlier one would blend both mounts into its Δ).
        let split = candidates
            .iter()
            .filter_map(|&c| self.split_at(c))
            .max_by(|a, b| a.likelihood_ratio().total_cmp(&b.likelihood_ratio()));
        self.state = SequentialState::default();
        self.leaning_from = None;
        let sp = split?;
        let determined = determined_by(&sp);
        let idx: Vec<usize> = (0..3).filter(|&i| determined[i]).collect();
        let cov = sp.post_cov + sp.pre_cov;
        let sub = nalgebra::DMatrix::from_fn(idx.len(), idx.len(), |a, b| cov[(idx[a], idx[b])]);
        let inv = sub.try_inverse()?;
        let change = sp.post_mean - sp.pre_mean;
        let d = nalgebra::DVector::from_fn(idx.len(), |a, _| change[idx[a]]);
        let d2 = (d.transpose() * inv * &d)[0];
        let threshold = chi2_quantile(idx.len(), alpha);
        self.state = SequentialState {
            statistic: d2,
            threshold,
            dof: idx.len(),
        };
        self.leaning_from = (d2 > threshold / 4.0).then_some(sp.at_ns);
        (d2 > threshold && sp.at_ns + min_post <= now).then(|| ChangeAlarm {
            stamp_ns: now,
            change_ns: sp.at_ns,
            delta: {
                let raw = sp.post_cov * sp.post_score_raw - sp.pre_cov * sp.pre_score_raw;
                Vector3::from_fn(|i, _| if determined[i] { raw[i] } else { 0.0 })
            },
            sigma: cov.diagonal().map(f64::sqrt),
            determined,
            statistic: d2,
            threshold,
        })
    }

    /// The evidence split at change time `c`: before it, where the deployed
    /// value stood (its prior and `pre_s` of data); after it, the new value
    /// (a weak prior only regularises what the data leave open).
    fn split_at(&self, c: u64) -> Option<Split> {
        let pre = (self.cfg.pre_s * 1e9) as u64;
        let prior = Matrix3::from_diagonal(&self.deployed_sigma.map(|s| 1.0 / (s * s)));
        let weak = Matrix3::from_diagonal(&Vector3::new(1.0 / 0.25, 1.0 / 0.25, 1.0 / 0.1f64.powi(2)));
        let (mut ip, mut ib) = (Matrix3::zeros(), Matrix3::zeros());
        let (mut sp, mut sb, mut sp_raw, mut sb_raw) = (Vector3::zeros(), Vector3::zeros(), Vector3::zeros(), Vector3::zeros());
        for e in &self.evidence {
            if e.t0_ns >= c {
                ip += e.info;
                sp += e.score;
                sp_raw += e.score_raw;
            } else if e.t1_ns <= c && e.t1_ns + pre >= c {
                ib += e.info;
                sb += e.score;
                sb_raw += e.score_raw;
            }
        }
        let pre_cov = (prior + ib).try_inverse()?;
        let post_cov = (weak + ip).try_inverse()?;
        let pre_mean = pre_cov * sb;
        Some(Split {
            at_ns: c,
            pre_mean,
            pre_cov,
            post_mean: post_cov * sp,
            post_cov,
            // The post-change score about the pre-change value.
            post_score_about_pre: sp - ip * pre_mean,
            post_score_raw: sp_raw,
            pre_score_raw: sb_raw,
        })
    }

    /// The whitened residual norm beyond which a pair counts as that norm.
    fn pair_clip(&self, weight: f64) -> f64 {
        let candidates = (self.cfg.max_post_s / self.cfg.short_interval_s.max(0.05)).ceil() as usize;
        let one_dof = chi2_quantile(1, self.false_alarm_per_test(candidates));
        (self.cfg.max_pair_share * one_dof / weight).sqrt()
    }

    /// The false-alarm probability of one statistic: tests run once per
    /// short pair, over `candidates` change times each; counting them all
    /// as independent is conservative (they overlap almost wholly).
    fn false_alarm_per_test(&self, candidates: usize) -> f64 {
        let per_s = 1.0 / self.cfg.short_interval_s.max(0.05);
        let tests = self.cfg.arl_h.max(1e-3) * 3600.0 * per_s * candidates.max(1) as f64;
        (1.0 / tests).clamp(1e-15, 0.5)
    }
}

impl Chain {
    /// κ²: what the model's σ must be scaled by for the residuals as they
    /// are, from the history before the guard, about the offset that
    /// history fits best (so an extrinsic already off, before an apply,
    /// does not read as noise). Their mean square (per
    /// component) times their long-run variance factor: odometry errors
    /// come in episodes of a few seconds, not pair by pair, and evidence
    /// summed over correlated pairs counts that many times over
    /// (1 + 2 Σ ρ_k, Bartlett-weighted over four lags). None until the
    /// history holds `warmup_pairs`.
    fn scale_sq(&self, now: u64, until: u64, x0: &Se2, cfg: &SequentialConfig) -> Option<NoiseScale> {
        let guard = (cfg.scale_guard_s * 1e9) as u64;
        let now = now.min(until.saturating_add(guard));
        let held: Vec<(Vector2<f64>, Matrix2x3<f64>, f64)> = self
            .scale
            .iter()
            .filter(|p| p.t0_ns + self.interval_ns + guard <= now)
            .filter_map(|p| {
                let (h, r, s) = linearised(p, x0);
                whitened(&h, &r, &s).map(|(u, h)| (u, h, p.a.theta * p.a.theta))
            })
            .collect();
        if held.len() < cfg.warmup_pairs.max(2) {
            return None;
        }
        // r ≈ −H δ: the history's own δ (a weak ridge for what it does not see).
        let (mut info, mut score) = (Matrix3::identity() * 1e-6, Vector3::zeros());
        for (u, h, _) in &held {
            info += h.transpose() * h;
            score -= h.transpose() * u;
        }
        let delta = info.try_inverse().map_or(Vector3::zeros(), |i| i * score);
        let u: Vec<Vector2<f64>> = held.iter().map(|(u, h, _)| u + h * delta).collect();
        let power: f64 = u.iter().map(|v| v.norm_squared()).sum();
        if power <= 0.0 {
            return Some(NoiseScale::default());
        }
        // Mean square per component = a + b θ_A²: odometry (and the stamps
        // it pairs on) errs more in turns, and a turn is where the lever
        // arm and yaw are told apart; least squares, a and b kept ≥ 0.
        let n = u.len() as f64;
        let z: Vec<f64> = u.iter().map(|v| v.norm_squared() / 2.0).collect();
        let x: Vec<f64> = held.iter().map(|(.., t2)| *t2).collect();
        let (mx, mz) = (x.iter().sum::<f64>() / n, z.iter().sum::<f64>() / n);
        let sxx: f64 = x.iter().map(|x| (x - mx).powi(2)).sum();
        let sxz: f64 = x.iter().zip(&z).map(|(x, z)| (x - mx) * (z - mz)).sum();
        let mut b = if sxx > 0.0 { (sxz / sxx).max(0.0) } else { 0.0 };
        let mut a = mz - b * mx;
        if a < 0.0 {
            a = 0.0;
            let sx2: f64 = x.iter().map(|x| x * x).sum();
            b = if sx2 > 0.0 {
                x.iter().zip(&z).map(|(x, z)| x * z).sum::<f64>() / sx2
            } else {
                0.0
            };
        }
        const LAGS: usize = 4;
        let mut factor = 1.0;
        for k in 1..=LAGS.min(u.len() - 1) {
            let rho = u.windows(k + 1).map(|w| w[0].dot(&w[k])).sum::<f64>() / power;
            factor += 2.0 * (1.0 - k as f64 / (LAGS + 1) as f64) * rho;
        }
        Some(NoiseScale {
            straight: a,
            turning: b,
            factor: factor.max(1.0),
        })
    }
}

/// The evidence on either side of a change time.
#[derive(Debug, Clone, Copy)]
struct Split {
    at_ns: u64,
    pre_mean: Vector3<f64>,
    pre_cov: Matrix3<f64>,
    post_mean: Vector3<f64>,
    post_cov: Matrix3<f64>,
    post_score_about_pre: Vector3<f64>,
    post_score_raw: Vector3<f64>,
    pre_score_raw: Vector3<f64>,
}

impl Split {
    /// 2 log Λ of a change at this time against none (all three DoF).
    fn likelihood_ratio(&self) -> f64 {
        self.post_score_about_pre.dot(&(self.post_cov * self.post_score_about_pre))
    }
}

/// κ² of a pair turning θ: (straight + turning θ²) × factor.
#[derive(Debug, Clone, Copy, Default)]
struct NoiseScale {
    straight: f64,
    turning: f64,
    /// The long-run variance factor of correlated errors.
    factor: f64,
}

impl NoiseScale {
    fn kappa2(&self, theta: f64) -> f64 {
        (self.straight + self.turning * theta * theta) * self.factor
    }
}

/// The residual and the Jacobian whitened by the model's σ: L⁻¹ r, L⁻¹ H
/// with S = L Lᵀ.
fn whitened(h: &Matrix2x3<f64>, r: &Vector2<f64>, s: &Matrix2<f64>) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
    let li = s.cholesky()?.l().try_inverse()?;
    Some((li * r, li * h))
}

/// A pair's Jacobian H, residual r under X₀ and its covariance S
/// (solve.rs's model): r = (R_A − I) t₀ + t_A − R(θ₀) t_B.
fn linearised(p: &MotionPair, x0: &Se2) -> (Matrix2x3<f64>, Vector2<f64>, Matrix2<f64>) {
    let ra = rot2(p.a.theta);
    let rx = rot2(x0.theta);
    let j2 = Matrix2::new(0.0, -1.0, 1.0, 0.0);
    let tx = x0.t();
    let r = (ra - Matrix2::identity()) * tx + p.a.t() - rx * p.b.t();
    let mut h = Matrix2x3::zeros();
    h.fixed_view_mut::<2, 2>(0, 0).copy_from(&(ra - Matrix2::identity()));
    h.set_column(2, &(-(rx * j2 * p.b.t())));
    let lever = ra * j2 * tx;
    let s = p.cov_ta + lever * lever.transpose() * p.var_ra + rx * p.cov_tb * rx.transpose();
    (h, r, s)
}

#[cfg(test)]
mod tests;
