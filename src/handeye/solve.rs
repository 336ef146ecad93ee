//! Solving A X = X B in the plane (gpis-digest §7).
//!
//! Residual per pair: r = (R_A − I) t_X + t_A − R(θ_X) t_B, with Jacobian
//! ∂r/∂t_X = R_A − I and ∂r/∂θ_X = −R(θ_X) J₂ t_B. Its covariance is
//! Σ = Σ_tA + (R_A J₂ t_X) σ²_θA (·)ᵀ + R_X Σ_tB R_Xᵀ. A closed-form SVD
//! start (the stacked system [R_A − I, −K(t_B)] (t, c, s) = −t_A), then
//! Gauss–Newton with Huber weights on the Mahalanobis norm (the threshold
//! scaled to the residuals' robust scale) and a weak prior
//! at the nominal extrinsic, which only decides the DoF the motion did not.

use super::pairs::MotionPair;
use crate::geometry::{rot2, wrap_angle, Se2};
use nalgebra::{DMatrix, DVector, Matrix2, Matrix2x3, Matrix3, Vector2, Vector3};

/// Hand-eye settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct HandEyeConfig {
    /// Huber threshold on the Mahalanobis norm of a pair's residual, in
    /// units of the residuals' own robust scale (their median norm over a
    /// 2-D standard normal's, re-estimated as the fit settles) when that is
    /// below 1 and there are at least 30 pairs.
    pub huber: f64,
    /// Gauss–Newton iterations at most.
    pub max_iterations: u32,
    /// σ of the prior at the nominal translation (m).
    pub prior_sigma_m: f64,
    /// σ of the prior at the nominal yaw (deg).
    pub prior_sigma_deg: f64,
    /// A translation DoF is determined when the data alone give a σ below this (m).
    pub observable_sigma_m: f64,
    /// Yaw is determined when the data alone give a σ below this (deg).
    pub observable_sigma_deg: f64,
    /// Lever (m) that scales yaw in the excitation eigenvalues.
    pub lever_m: f64,
    /// Fewer pairs than this: no estimate.
    pub min_pairs: usize,
    /// Variance inflation for overlapping pairs: with 1 s pairs every
    /// 0.25 s each scan interval enters 4 pairs, which the solver would
    /// otherwise count as 4 independent observations.
    pub variance_inflation: f64,
    /// Blocks of the jackknife that the reported σ must cover (fewer than
    /// 3: off).
    pub jackknife_blocks: usize,
}

impl Default for HandEyeConfig {
    fn default() -> Self {
        HandEyeConfig {
            huber: 3.0,
            max_iterations: 50,
            prior_sigma_m: 0.5,
            prior_sigma_deg: 5.0,
            observable_sigma_m: 0.05,
            observable_sigma_deg: 0.1,
            lever_m: 1.0,
            min_pairs: 5,
            variance_inflation: 4.0,
            jackknife_blocks: 10,
        }
    }
}

/// How well the motion excited each DoF.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Excitation {
    /// Standard deviation of the reference's rotations over the pairs (deg).
    pub yaw_spread_deg: f64,
    /// Pairs turning left by more than 2°.
    pub left_turns: usize,
    /// Pairs turning right by more than 2°.
    pub right_turns: usize,
    /// Smallest eigenvalue of the lever-scaled data information.
    pub lambda_min: f64,
    /// Its condition number.
    pub condition: f64,
    /// σ (x m, y m, yaw deg) from the data alone.
    pub sigma: [f64; 3],
    /// Which of x, y, yaw the data determined.
    pub observable: [bool; 3],
    /// The lever-arm error the odometries' disagreement in rotation over the
    /// turns implies (m), added to the σ of x and y (see `rotation_bias`).
    pub rotation_bias_m: f64,
}

/// A hand-eye estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandEyeSolution {
    /// X = T_ref_target (planar, levelled frames).
    pub x: Se2,
    /// Covariance of (x, y, yaw), including the prior: what is reported.
    pub cov: Matrix3<f64>,
    /// The same scaled by the fit's own residuals (χ²/dof, never floored
    /// at 1, not inflated): the a-posteriori variance of the estimate, the
    /// right weight against another estimate, never a reported σ.
    pub cov_fit: Matrix3<f64>,
    /// The estimate's covariance from the scatter of its pairs' scores
    /// summed over stretches of the drive (a cluster-robust sandwich):
    /// what `cov_fit` misses when pairs a few seconds apart share odometry
    /// drift. `None` with fewer than four stretches. A weight, never a
    /// reported σ (12 stretches estimate a 3×3 matrix to ±40 %).
    pub cov_cluster: Option<Matrix3<f64>>,
    /// Excitation.
    pub excitation: Excitation,
    /// χ² / dof of the weighted residuals (≈ 1 when the covariances are right).
    pub chi2_dof: f64,
    /// Pairs used.
    pub pairs: usize,
    /// Pairs within the Huber threshold.
    pub inliers: usize,
}

const J2: Matrix2<f64> = Matrix2::new(0.0, -1.0, 1.0, 0.0);

/// Residual, Jacobian and covariance of one pair at X.
fn pair_terms(p: &MotionPair, x: &Se2) -> (Vector2<f64>, Matrix2x3<f64>, Matrix2<f64>) {
    let ra = rot2(p.a.theta);
    let rx = x.r();
    let r = (ra - Matrix2::identity()) * x.t() + p.a.t() - rx * p.b.t();
    let mut j = Matrix2x3::zeros();
    j.fixed_view_mut::<2, 2>(0, 0).copy_from(&(ra - Matrix2::identity()));
    j.set_column(2, &(-(rx * J2 * p.b.t())));
    let g = ra * J2 * x.t();
    let cov = p.cov_ta + g * g.transpose() * p.var_ra + rx * p.cov_tb * rx.transpose();
    (r, j, cov)
}

/// Weight matrix and squared Mahalanobis norm of a pair's residual `r` of
/// covariance `cov`; `None` for a singular covariance.
fn whitened(r: &Vector2<f64>, cov: &Matrix2<f64>) -> Option<(Matrix2<f64>, f64)> {
    let w = cov.try_inverse()?;
    Some((w, (r.transpose() * w * r)[0]))
}

/// Closed-form start: least squares on (t_x, t_y, c, s) by SVD; `None`
/// when the system is degenerate in yaw.
pub fn closed_form(pairs: &[MotionPair], nominal: &Se2) -> Option<Se2> {
    let n = pairs.len();
    if n < 2 {
        return None;
    }
    let mut a = DMatrix::<f64>::zeros(2 * n, 4);
    let mut b = DVector::<f64>::zeros(2 * n);
    for (k, p) in pairs.iter().enumerate() {
        let w = 1.0 / (p.cov_ta.trace() + p.cov_tb.trace()).sqrt().max(1e-4);
        let ra = rot2(p.a.theta) - Matrix2::identity();
        let tb = p.b.t();
        let kt = Matrix2::new(tb.x, -tb.y, tb.y, tb.x);
        for r in 0..2 {
            a[(2 * k + r, 0)] = w * ra[(r, 0)];
            a[(2 * k + r, 1)] = w * ra[(r, 1)];
            a[(2 * k + r, 2)] = -w * kt[(r, 0)];
            a[(2 * k + r, 3)] = -w * kt[(r, 1)];
            b[2 * k + r] = -w * p.a.t()[r];
        }
    }
    let svd = a.svd(true, true);
    let u = svd.solve(&b, 1e-9).ok()?;
    let (c, s) = (u[2], u[3]);
    if (c * c + s * s).sqrt() < 0.5 {
        return None; // ‖(c, s)‖ ≈ 1 is the sanity check (COC reads it as scale)
    }
    let theta = s.atan2(c);
    // Without turns the translation columns are zero and the minimum-norm
    // solution says t = 0; keep the nominal there, Gauss–Newton decides.
    let excited = pairs.iter().filter(|p| p.a.theta.abs() > 2f64.to_radians()).count() >= 3;
    let (tx, ty) = if excited { (u[0], u[1]) } else { (nominal.x, nominal.y) };
    Some(Se2::new(tx, ty, theta))
}

/// Solves for X from `pairs`, starting from the closed form (or `nominal`),
/// with the reported σ at least what a block jackknife over the drive
/// shows (see `widen_by_jackknife`).
pub fn solve(pairs: &[MotionPair], nominal: &Se2, cfg: &HandEyeConfig) -> Option<HandEyeSolution> {
    let mut sol = fit(pairs, nominal, cfg)?;
    if let Some(jk) = block_jackknife(pairs, &sol, cfg) {
        widen_by_jackknife(&mut sol, &jk, cfg);
    }
    Some(sol)
}

/// Delete-one-block jackknife covariance of the fit (Künsch 1989; Efron &
/// Tibshirani, *An Introduction to the Bootstrap*, §11.5): the pairs,
/// in time order, fall into `cfg.jackknife_blocks` contiguous blocks; the
/// fit is repeated without each, and the spread of those fits, times
/// (n − 1)/n, estimates the full fit's covariance. Blocks of seconds keep
/// what the information matrix assumes away: errors correlated along the
/// drive (a track slipping for a while) and tails the Huber kernel keeps.
/// `None` with fewer than 3 blocks or when a block's fit fails.
fn block_jackknife(pairs: &[MotionPair], sol: &HandEyeSolution, cfg: &HandEyeConfig) -> Option<Matrix3<f64>> {
    let nb = cfg.jackknife_blocks;
    if nb < 3 || pairs.len() < nb * cfg.min_pairs {
        return None;
    }
    let (t0, t1) = (pairs.first()?.t0_ns, pairs.last()?.t0_ns + 1);
    let block = |p: &MotionPair| ((p.t0_ns.saturating_sub(t0)) as u128 * nb as u128 / (t1 - t0) as u128) as usize;
    let mut xs = Vec::with_capacity(nb);
    let mut keep = Vec::with_capacity(pairs.len());
    for b in 0..nb {
        keep.clear();
        keep.extend(pairs.iter().filter(|p| block(p) != b).copied());
        let f = fit(&keep, &sol.x, cfg)?;
        // About the full fit's yaw, so a wrap cannot split the spread.
        xs.push(Vector3::new(f.x.x, f.x.y, sol.x.theta + wrap_angle(f.x.theta - sol.x.theta)));
    }
    let n = xs.len() as f64;
    let m = xs.iter().sum::<Vector3<f64>>() / n;
    Some(xs.iter().map(|x| (x - m) * (x - m).transpose()).sum::<Matrix3<f64>>() * ((n - 1.0) / n))
}

/// Widens the reported σ of each DoF to at least the jackknife's, keeping
/// the correlations (C ← D·C·D with D diagonal, so C stays positive
/// definite), and re-judges what the data determined with the widened σ.
/// Never narrows: on a well-modelled drive the information (inflated for
/// the pairs' overlap) is the larger, and the jackknife of ten blocks is
/// itself uncertain by about a quarter. It widens where a track slips for
/// seconds, an error the pairs' own σ cannot show.
fn widen_by_jackknife(sol: &mut HandEyeSolution, jk: &Matrix3<f64>, cfg: &HandEyeConfig) {
    let f = Vector3::from_fn(|i, _| {
        let (c, j) = (sol.cov[(i, i)], jk[(i, i)]);
        if c > 0.0 && j > c {
            (j / c).sqrt()
        } else {
            1.0
        }
    });
    let d = Matrix3::from_diagonal(&f);
    sol.cov = d * sol.cov * d;
    let e = &mut sol.excitation;
    for i in 0..3 {
        e.sigma[i] *= f[i];
    }
    e.observable = determined(&e.sigma, cfg);
}

/// Which of x, y, yaw a σ (m, m, deg) counts as determined.
pub fn determined(sigma: &[f64; 3], cfg: &HandEyeConfig) -> [bool; 3] {
    [
        sigma[0] < cfg.observable_sigma_m,
        sigma[1] < cfg.observable_sigma_m,
        sigma[2] < cfg.observable_sigma_deg,
    ]
}

/// Fewer pairs than this: the median of their norms is no scale (a 2 s
/// drive has 5), and the pair covariances are taken at their word.
const MIN_PAIRS_FOR_SCALE: usize = 30;

/// Robust scale of the pairs' Mahalanobis residual norms at `x`: the median
/// norm over its value for a 2-D standard normal (√(2 ln 2)), so 1 when the
/// pair covariances are right.
fn residual_scale(pairs: &[MotionPair], x: &Se2) -> f64 {
    if pairs.len() < MIN_PAIRS_FOR_SCALE {
        return 1.0;
    }
    let mut d: Vec<f64> = pairs
        .iter()
        .filter_map(|p| {
            let (r, _, cov) = pair_terms(p, x);
            whitened(&r, &cov).map(|(_, d2)| d2.sqrt())
        })
        .collect();
    if d.is_empty() {
        return 1.0;
    }
    let mid = d.len() / 2;
    let (_, med, _) = d.select_nth_unstable_by(mid, f64::total_cmp);
    (*med / (2.0 * std::f64::consts::LN_2).sqrt()).max(1e-3)
}

/// The robust weighted fit behind `solve`, with the information-matrix
/// covariance only.
fn fit(pairs: &[MotionPair], nominal: &Se2, cfg: &HandEyeConfig) -> Option<HandEyeSolution> {
    if pairs.len() < cfg.min_pairs {
        return None;
    }
    let start = closed_form(pairs, nominal).unwrap_or(*nominal);
    let prior = Matrix3::from_diagonal(&Vector3::new(
        cfg.prior_sigma_m.powi(-2),
        cfg.prior_sigma_m.powi(-2),
        cfg.prior_sigma_deg.to_radians().powi(-2),
    ));
    let (x, c) = robust_fit(pairs, start, nominal, &prior, cfg)?;
    let (h, _, _, chi2, inl) = huber_terms(pairs, &x, c);
    let cov_cluster = cluster_covariance(pairs, &x, c, &(h + prior));
    let dof = (2 * pairs.len()) as f64 - 3.0;
    let chi2_dof = chi2 / dof.max(1.0);
    // Inflate by the residual scale when the odometry covariances were
    // optimistic (never deflate: a good fit does not make the data better).
    let scale = chi2_dof.max(1.0) * cfg.variance_inflation.max(1.0);
    let unscaled = (h + prior).try_inverse()?;
    let bias = rotation_bias(pairs, cfg.variance_inflation);
    let mut cov = unscaled * scale;
    cov[(0, 0)] += bias * bias;
    cov[(1, 1)] += bias * bias;
    // A floor keeps a near-perfect fit of a few pairs from claiming all weight.
    let cov_fit = unscaled * chi2_dof.max(1e-3);
    let hd = h + Matrix3::identity() * 1e-12;
    let sig_data = hd
        .try_inverse()
        .map(|c| c.diagonal().map(|v| (v.max(0.0) * scale).sqrt()))
        .unwrap_or(Vector3::repeat(f64::INFINITY));
    let sigma = [sig_data.x.hypot(bias), sig_data.y.hypot(bias), sig_data.z.to_degrees()];
    let excitation = excitation(pairs, &h, sigma, bias, cfg);
    Some(HandEyeSolution {
        x,
        cov,
        cov_fit,
        cov_cluster,
        excitation,
        chi2_dof,
        pairs: pairs.len(),
        inliers: inl,
    })
}

/// The Huber-weighted normal equations at X (threshold `c` in whitened
/// units): (H, g, robust cost, weighted χ², inliers).
fn huber_terms(pairs: &[MotionPair], x: &Se2, c: f64) -> (Matrix3<f64>, Vector3<f64>, f64, f64, usize) {
    let (mut h, mut g, mut cost, mut chi2, mut inl) = (Matrix3::zeros(), Vector3::zeros(), 0.0, 0.0, 0usize);
    for p in pairs {
        let (r, j, cov) = pair_terms(p, x);
        let Some((w, d2)) = whitened(&r, &cov) else { continue };
        let d = d2.sqrt();
        let hw = if d <= c {
            inl += 1;
            1.0
        } else {
            c / d
        };
        h += j.transpose() * w * j * hw;
        g += j.transpose() * w * r * hw;
        cost += if d <= c { d2 } else { 2.0 * c * d - c * c };
        chi2 += hw * d2;
    }
    (h, g, cost, chi2, inl)
}

/// Iteratively reweighted Gauss–Newton from `start` under the prior about
/// `nominal`: the estimate and the Huber threshold it settled on.
fn robust_fit(pairs: &[MotionPair], start: Se2, nominal: &Se2, prior: &Matrix3<f64>, cfg: &HandEyeConfig) -> Option<(Se2, f64)> {
    let mut x = start;
    let eval = |x: &Se2, c: f64| huber_terms(pairs, x, c);
    let dp = |x: &Se2| Vector3::new(x.x - nominal.x, x.y - nominal.y, wrap_angle(x.theta - nominal.theta));
    let total = |x: &Se2, c: f64| {
        let e = dp(x);
        eval(x, c).2 + (e.transpose() * prior * e)[0]
    };
    // The Huber threshold is set in units of the residuals' own robust
    // scale, re-estimated from each fit until it settles: the closed-form
    // start sits in the outliers' pull, and so does its scale. The pair
    // covariances carry floors that make a clean drive's residuals a tenth
    // of their σ; a threshold of 3σ there let a track that slid sideways
    // for seconds (pairs 5–15σ off, one sign) pull the yaw with half weight.
    let mut c = f64::INFINITY;
    for _ in 0..10 {
        // Only ever tightened: residuals larger than their covariances say
        // (a broken track) keep the threshold at `huber` σ, as the χ²
        // bound on divergence assumes.
        let next = cfg.huber * residual_scale(pairs, &x).min(1.0);
        if (next - c).abs() < 0.05 * c {
            break;
        }
        c = next;
        let mut cost = total(&x, c);
        for _ in 0..cfg.max_iterations {
            let (h, g, ..) = eval(&x, c);
            let e = dp(&x);
            let step = -((h + prior).try_inverse()? * (g + prior * e));
            // Halve the step until the robust cost decreases (Gauss–Newton
            // with a line search; the residual is linear in t, so this is rare).
            let mut s = 1.0;
            let mut improved = false;
            for _ in 0..8 {
                let cand = Se2::new(x.x + s * step.x, x.y + s * step.y, x.theta + s * step.z);
                let k = total(&cand, c);
                if k <= cost {
                    x = cand;
                    cost = k;
                    improved = true;
                    break;
                }
                s *= 0.5;
            }
            if !improved || Vector3::new(step.x, step.y, step.z).norm() < 1e-9 {
                break;
            }
        }
    }
    Some((x, c))
}

/// How much the pairs excite each DoF: their yaw spread and turns, the
/// information's conditioning (yaw scaled by the lever), and what the
/// σ determined.
fn excitation(pairs: &[MotionPair], h: &Matrix3<f64>, sigma: [f64; 3], bias: f64, cfg: &HandEyeConfig) -> Excitation {
    let l = cfg.lever_m;
    let d = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 1.0 / l));
    let eig = (d * h * d).symmetric_eigen();
    let (lmin, lmax) = eig.eigenvalues.iter().fold((f64::MAX, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
    let thetas: Vec<f64> = pairs.iter().map(|p| p.a.theta.to_degrees()).collect();
    let mean = thetas.iter().sum::<f64>() / thetas.len() as f64;
    let spread = (thetas.iter().map(|t| (t - mean).powi(2)).sum::<f64>() / thetas.len() as f64).sqrt();
    Excitation {
        yaw_spread_deg: spread,
        left_turns: thetas.iter().filter(|t| **t > 2.0).count(),
        right_turns: thetas.iter().filter(|t| **t < -2.0).count(),
        lambda_min: lmin.max(0.0),
        condition: if lmin > 0.0 { lmax / lmin } else { f64::INFINITY },
        sigma,
        observable: determined(&sigma, cfg),
        rotation_bias_m: bias,
    }
}

/// Length of the stretches whose pairs `cluster_covariance` takes as one
/// draw (s): a few times the pair interval, so that overlapping pairs and
/// the odometry drift they share fall into one.
const CLUSTER_S: f64 = 5.0;

/// Cluster-robust (sandwich) covariance of the robust fit at `x`:
/// H⁻¹ (Σ_b g_b g_bᵀ) H⁻¹ · n/(n−1), with g_b = Σ_{k∈b} w_k J_kᵀ W_k r_k
/// the score of stretch b (Liang & Zeger 1986; the time-series form of
/// White's estimator). `h` is the normal matrix the fit ended with.
fn cluster_covariance(pairs: &[MotionPair], x: &Se2, c: f64, h: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let t0 = pairs.iter().map(|p| p.t0_ns).min()?;
    let len = (CLUSTER_S * 1e9) as u64;
    let mut scores: std::collections::BTreeMap<u64, Vector3<f64>> = Default::default();
    for p in pairs {
        let (r, j, cov) = pair_terms(p, x);
        let Some((w, d2)) = whitened(&r, &cov) else { continue };
        let d = d2.sqrt();
        let hw = if d <= c { 1.0 } else { c / d };
        *scores.entry((p.t0_ns - t0) / len).or_insert_with(Vector3::zeros) += j.transpose() * w * r * hw;
    }
    let n = scores.len();
    if n < 4 {
        return None;
    }
    let meat = scores.values().fold(Matrix3::zeros(), |m, g| m + g * g.transpose()) * (n as f64 / (n - 1) as f64);
    let hi = h.try_inverse()?;
    Some(hi * meat * hi.transpose())
}

/// `cov` with each DoF's variance raised to `to`'s where that is larger,
/// its correlations kept: D·cov·D with D = diag(max(1, √(toᵢᵢ/covᵢᵢ))).
/// A few stretches estimate each variance well enough but their
/// cross-terms poorly; the normal matrix knows the correlations.
pub fn inflated_to(cov: &Matrix3<f64>, to: Option<&Matrix3<f64>>) -> Matrix3<f64> {
    let Some(to) = to else { return *cov };
    let d = Matrix3::from_fn(|i, j| {
        if i == j && cov[(i, i)] > 0.0 {
            (to[(i, i)] / cov[(i, i)]).sqrt().max(1.0)
        } else {
            0.0
        }
    });
    d * cov * d
}

/// Turn pairs: the ones x and y are read from.
const TURN_RAD: f64 = 10.0 * std::f64::consts::PI / 180.0;

/// The error in x, y that the odometries' mean disagreement in rotation
/// over the turns implies (m). θ_A = θ_B for any X, so a disagreement that
/// keeps the turns' sign is a bias of one track's rotation (swept scans
/// de-skewed with a lagging velocity: a rear track turned 0.4 % short),
/// and it comes with a bias in that track's arcs, which the solver reads
/// as lever arm and the residuals cannot show (the fit absorbs it). A
/// track whose turns of mean angle θ̄ over mean chords L̄ err by δθ̄ bends
/// its arcs by about L̄·δθ̄, which (R_A − I) t_X, of size ≈ θ̄, turns into
/// L̄·δθ̄/θ̄ of x, y.
/// Counted only when the mean is two of its standard errors from zero, and
/// then its square less its variance estimates the bias's square: a short
/// window's few turns disagree by chance, and that part is noise, already
/// in the residuals (overlapping pairs count `overlap` times); counted as
/// bias it would loosen every short window's x and y.
fn rotation_bias(pairs: &[MotionPair], overlap: f64) -> f64 {
    let (mut n, mut d, mut d2, mut l, mut th) = (0usize, 0.0, 0.0, 0.0, 0.0);
    for p in pairs.iter().filter(|p| p.a.theta.abs() > TURN_RAD) {
        let e = wrap_angle(p.b.theta - p.a.theta) * p.a.theta.signum();
        n += 1;
        d += e;
        d2 += e * e;
        l += p.a.t().norm();
        th += p.a.theta.abs();
    }
    if n < 2 {
        return 0.0;
    }
    let nf = n as f64;
    let mean = d / nf;
    let sd = ((d2 - nf * mean * mean) / (nf - 1.0)).max(0.0).sqrt();
    let se = sd / (nf / overlap.max(1.0)).sqrt();
    if mean.abs() < 2.0 * se {
        return 0.0;
    }
    (mean * mean - se * se).sqrt() * l / th
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn synth(x: &Se2, turns: bool, noise: f64, seed: u64) -> Vec<MotionPair> {
        let mut rng = Rng::new(seed);
        (0..120)
            .map(|k| {
                let th = if turns { (k as f64 * 0.37).sin() * 0.35 } else { 0.0 };
                let a = Se2::new(8.0 * (th / 2.0).cos(), 8.0 * (th / 2.0).sin(), th);
                let mut b = x.inverse().compose(&a).compose(x);
                b = Se2::new(b.x + noise * rng.normal(), b.y + noise * rng.normal(), b.theta);
                let c = Matrix2::identity() * (noise * noise).max(1e-8);
                MotionPair {
                    t0_ns: k,
                    a,
                    b,
                    cov_ta: c,
                    cov_tb: c,
                    var_ra: 1e-8,
                }
            })
            .collect()
    }

    #[test]
    fn recovers_x_with_turns_from_far_starts() {
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        let pairs = synth(&x, true, 0.005, 1);
        for start in [Se2::new(-2.5, -0.2, 177f64.to_radians()), Se2::new(-1.8, 1.0, 169f64.to_radians())] {
            let s = solve(&pairs, &start, &HandEyeConfig::default()).unwrap();
            assert!((s.x.t() - x.t()).norm() < 0.01, "{:?}", s.x);
            assert!(wrap_angle(s.x.theta - x.theta).abs().to_degrees() < 0.01);
            assert!(s.excitation.observable.iter().all(|o| *o), "{:?}", s.excitation);
        }
    }

    #[test]
    fn a_track_that_turns_short_widens_the_lever_arm_sigma() {
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        let exact = synth(&x, true, 0.005, 3);
        let s0 = solve(&exact, &x, &HandEyeConfig::default()).unwrap();
        assert!(s0.excitation.rotation_bias_m < 1e-9, "{:?}", s0.excitation);
        // The target's rotations 0.4 % short, as a swept-scan track in turns.
        let short: Vec<MotionPair> = exact
            .iter()
            .map(|p| MotionPair {
                b: Se2::new(p.b.x, p.b.y, p.b.theta * 0.996),
                ..*p
            })
            .collect();
        let s1 = solve(&short, &x, &HandEyeConfig::default()).unwrap();
        let b = s1.excitation.rotation_bias_m;
        // Mean chord 8 m: 0.4 % of the turn over it is 8 m × 0.004 = 3.2 cm.
        assert!((0.025..0.04).contains(&b), "{b}");
        assert!(s1.cov[(0, 0)] >= s0.cov[(0, 0)] + 0.9 * b * b, "{:?} vs {:?}", s1.cov, s0.cov);
    }

    #[test]
    fn a_track_that_slides_sideways_for_a_while_does_not_pull_the_yaw() {
        // Residuals a tenth of the pairs' σ (the odometry floors), and 18
        // consecutive pairs whose target slid 0.25 m sideways (a track on a
        // featureless stretch): 6σ each, all one sign. A Huber threshold of
        // 3σ gave them half weight and the yaw moved 0.16°; in units of the
        // residuals' own scale they are clipped to a twentieth.
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        let floor = Matrix2::identity() * 0.03f64.powi(2);
        let pairs: Vec<MotionPair> = synth(&x, true, 0.003, 5)
            .into_iter()
            .enumerate()
            .map(|(k, p)| MotionPair {
                b: if (40..58).contains(&k) {
                    p.b.compose(&Se2::new(0.0, 0.25, 0.0))
                } else {
                    p.b
                },
                cov_ta: floor,
                cov_tb: floor,
                ..p
            })
            .collect();
        let s = solve(&pairs, &x, &HandEyeConfig::default()).unwrap();
        let yaw = wrap_angle(s.x.theta - x.theta).to_degrees();
        assert!(yaw.abs() < 0.03, "yaw {yaw}°");
        assert!((s.x.t() - x.t()).norm() < 0.02, "{:?}", s.x);
    }

    #[test]
    fn a_track_that_slips_for_a_while_widens_the_sigma_to_the_jackknife() {
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        let cfg = HandEyeConfig::default();
        let mut pairs = synth(&x, true, 0.005, 4);
        // For a tenth of the drive the target track slips sideways by 5 cm
        // per pair, each pair within the Huber threshold of its σ (the
        // information matrix sees independent 5 mm noise, not this).
        for p in &mut pairs[60..72] {
            p.b = Se2::new(p.b.x, p.b.y + 0.05, p.b.theta);
        }
        let plain = fit(&pairs, &x, &cfg).unwrap();
        let s = solve(&pairs, &x, &cfg).unwrap();
        assert_eq!(s.x, plain.x, "the jackknife changes the σ, not the estimate");
        let jk = block_jackknife(&pairs, &plain, &cfg).unwrap();
        for i in 0..3 {
            assert!(s.cov[(i, i)] >= plain.cov[(i, i)] * (1.0 - 1e-12), "never narrower");
            assert!(s.cov[(i, i)] >= jk[(i, i)] * (1.0 - 1e-9), "{} vs {}", s.cov[(i, i)], jk[(i, i)]);
        }
        let e = Vector3::new(s.x.x - x.x, s.x.y - x.y, wrap_angle(s.x.theta - x.theta));
        let widened = (0..3).any(|i| s.cov[(i, i)] > 1.5 * plain.cov[(i, i)]);
        assert!(widened, "{} vs {}", s.cov, plain.cov);
        for i in 0..3 {
            assert!(
                e[i].abs() <= 3.0 * s.cov[(i, i)].sqrt(),
                "DoF {i}: {} vs σ {}",
                e[i],
                s.cov[(i, i)].sqrt()
            );
        }
        // And a clean drive keeps its σ: the jackknife is the smaller there.
        let clean = synth(&x, true, 0.005, 4);
        let (a, b) = (fit(&clean, &x, &cfg).unwrap(), solve(&clean, &x, &cfg).unwrap());
        assert_eq!(a.cov, b.cov);
    }

    #[test]
    fn cluster_covariance_sees_errors_shared_over_seconds() {
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        let cfg = HandEyeConfig::default();
        // 120 pairs half a second apart: 60 s, 12 stretches of 5 s.
        let spaced = |mut p: Vec<MotionPair>| {
            for (k, q) in p.iter_mut().enumerate() {
                q.t0_ns = k as u64 * 500_000_000;
            }
            p
        };
        let white = fit(&spaced(synth(&x, true, 0.005, 6)), &x, &cfg).unwrap();
        let cw = white.cov_cluster.unwrap();
        for i in 0..3 {
            let r = cw[(i, i)] / white.cov_fit[(i, i)];
            assert!((0.25..4.0).contains(&r), "white noise: DoF {i} ratio {r}");
        }
        // The same noise plus a 1 cm slip shared by each stretch's pairs
        // (a track drifting for seconds): the fit's own scatter barely
        // sees it, the stretches do.
        let mut rng = crate::rng::Rng::new(9);
        let slips: Vec<f64> = (0..12).map(|_| 0.01 * rng.normal()).collect();
        let mut shared = spaced(synth(&x, true, 0.005, 6));
        for (k, p) in shared.iter_mut().enumerate() {
            let s = slips[k / 10];
            p.b = Se2::new(p.b.x + s, p.b.y - s, p.b.theta);
        }
        let f = fit(&shared, &x, &cfg).unwrap();
        let cs = f.cov_cluster.unwrap();
        let ratio: Vec<f64> = (0..3).map(|i| cs[(i, i)] / f.cov_fit[(i, i)]).collect();
        assert!(ratio.iter().any(|r| *r > 4.0), "{ratio:?}");
        // Inflating to it keeps the fit's correlations and never narrows.
        let w = inflated_to(&f.cov_fit, Some(&cs));
        for i in 0..3 {
            assert!(w[(i, i)] >= f.cov_fit[(i, i)] && w[(i, i)] >= cs[(i, i)] * (1.0 - 1e-12));
        }
        let corr = |m: &Matrix3<f64>| m[(0, 2)] / (m[(0, 0)] * m[(2, 2)]).sqrt();
        assert!((corr(&w) - corr(&f.cov_fit)).abs() < 1e-12);
        // Everything in one stretch: no answer, the fit's covariance stands.
        let one = fit(&synth(&x, true, 0.005, 6), &x, &cfg).unwrap();
        assert!(one.cov_cluster.is_none());
        assert_eq!(inflated_to(&one.cov_fit, None), one.cov_fit);
    }

    #[test]
    fn straight_driving_determines_yaw_only() {
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        let nominal = Se2::new(-2.5, -0.15, 177f64.to_radians());
        let s = solve(&synth(&x, false, 0.005, 2), &nominal, &HandEyeConfig::default()).unwrap();
        assert_eq!(s.excitation.observable, [false, false, true], "{:?}", s.excitation);
        assert!(wrap_angle(s.x.theta - x.theta).abs().to_degrees() < 0.02);
    }
}
