//! The offset between two sensors' clocks, from their rotations. A rigid
//! rig turns as one body: over any interval both sensors turn by the same
//! angle, whatever X is (θ_A = θ_B). A target whose stamps run δ late turns
//! by what the reference turned δ earlier, so matching the two tracks'
//! yaw increments over a shifted window measures δ, from the changes of
//! the yaw rate (turn entries and exits); a straight or a steady arc
//! carries no timing.
//!
//! Why it matters: the motion pairs and the refinement take both sensors'
//! poses at the same stamp. With δ unaccounted, the refinement places the
//! target where the reference was δ later, v·δ along the travel (8 mm per
//! millisecond at 8 m/s), and the pairs' arcs disagree by as much.

use super::pairs::TrajSample;
use crate::geometry::wrap_angle;

/// Clock-offset estimation settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClockConfig {
    /// Estimate the offset and, when it is significant, correct the target's
    /// stamps by it before the pairs and the refinement.
    pub enabled: bool,
    /// Largest offset searched (s).
    pub max_offset_s: f64,
    /// Interval of the yaw increments compared (s).
    pub interval_s: f64,
    /// Applied only beyond this many σ (and `min_offset_s`).
    pub significance: f64,
    /// Applied only beyond this size (s): below it, the stamps stand.
    pub min_offset_s: f64,
}

impl Default for ClockConfig {
    fn default() -> Self {
        ClockConfig {
            enabled: true,
            max_offset_s: 0.25,
            interval_s: 0.5,
            significance: 4.0,
            min_offset_s: 0.5e-3,
        }
    }
}

/// What the rotations say about the target's clock.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ClockOffset {
    /// The target's stamps run this much late (s; negative: early).
    pub offset_s: f64,
    /// Its σ (s).
    pub std_s: f64,
    /// Yaw increments compared.
    pub samples: usize,
    /// Whether the target's stamps were corrected by it.
    pub applied: bool,
}

/// Grid step of the search (s); refined by a parabola through the best
/// three.
const STEP_S: f64 = 1e-3;

/// Residuals beyond this (rad) count at this: a failed registration's step
/// must not pick the offset.
const TRUNCATE_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;

/// Yaw along a track at increasing times: a cursor, not a search per
/// lookup (the grid asks for every key at every offset). The target is
/// taken as it is, failed registrations too: the truncation bounds what a
/// bad step can do.
struct YawCursor<'a> {
    tr: &'a [TrajSample],
    i: usize,
}

impl<'a> YawCursor<'a> {
    /// A cursor for times after `t` (ns): one search places it, calls walk it.
    fn after(tr: &'a [TrajSample], t: i128) -> Self {
        YawCursor {
            tr,
            i: tr.partition_point(|s| (s.stamp_ns as i128) <= t),
        }
    }

    /// Yaw at `t` (ns), not before the previous call's `t`; `None` outside the track.
    fn at(&mut self, t: i128) -> Option<f64> {
        while self.i < self.tr.len() && (self.tr[self.i].stamp_ns as i128) <= t {
            self.i += 1;
        }
        if self.i == 0 || self.i >= self.tr.len() {
            return None;
        }
        Some(hermite_yaw(self.tr, self.i, t))
    }
}

/// Yaw at `t` between samples `i − 1` and `i`, on the cubic Hermite
/// through them with three-point slopes (exact on a quadratic). Linear
/// interpolation is off by u(1 − u)/2 · h² · θ̈ between samples h apart,
/// and two sensors sampled at different phases are off differently: at
/// 5 Hz, turn entries at 0.66 rad/s² put that at up to 3 mrad, what
/// 5 ms of clock makes at the turn's yaw rate, and an on-time rear 50 ms
/// out of phase read +7.5 ± 1.3 ms, corrected, x 5.2 cm off.
fn hermite_yaw(tr: &[TrajSample], i: usize, t: i128) -> f64 {
    let (a, b) = (&tr[i - 1], &tr[i]);
    let h = (b.stamp_ns - a.stamp_ns) as f64;
    let u = (t - a.stamp_ns as i128) as f64 / h;
    let dy = wrap_angle(b.pose.theta - a.pose.theta);
    // Slope at a sample from its neighbours' chords, weighted by the other
    // chord's length; a track's end takes the chord.
    let slope = |h0: f64, d0: f64, h1: f64, d1: f64| (d0 / h0 * h1 + d1 / h1 * h0) / (h0 + h1);
    let m0 = match i.checked_sub(2).map(|k| &tr[k]) {
        Some(p) => slope((a.stamp_ns - p.stamp_ns) as f64, wrap_angle(a.pose.theta - p.pose.theta), h, dy),
        None => dy / h,
    };
    let m1 = match tr.get(i + 1) {
        Some(n) => slope(h, dy, (n.stamp_ns - b.stamp_ns) as f64, wrap_angle(n.pose.theta - b.pose.theta)),
        None => dy / h,
    };
    let (u2, u3) = (u * u, u * u * u);
    a.pose.theta + (u3 - 2.0 * u2 + u) * h * m0 + (3.0 * u2 - 2.0 * u3) * dy + (u3 - u2) * h * m1
}

/// Estimates how late the target's stamps run against the reference's.
/// `None` when the tracks share too little time to compare.
pub fn clock_offset(reference: &[TrajSample], target: &[TrajSample], cfg: &ClockConfig) -> Option<ClockOffset> {
    let (t0, t1) = (target.first()?.stamp_ns as i128, target.last()?.stamp_ns as i128);
    let max = (cfg.max_offset_s * 1e9) as i128;
    let lag = (cfg.interval_s * 1e9) as i128;
    let keys = reference_increments(reference, (t0, t1), max, lag);
    if keys.len() < 20 {
        return None;
    }
    let step = (STEP_S * 1e9) as i128;
    let n = (max / step) as i64;
    let costs = offset_costs(&keys, target, max, lag, step, n);
    let (kbest, _) = costs.cost.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    // The parabola through the best grid point and its neighbours.
    let frac = if kbest > 0 && kbest + 1 < costs.cost.len() {
        let (cm, c0, cp) = (costs.cost[kbest - 1], costs.cost[kbest], costs.cost[kbest + 1]);
        let den = cm - 2.0 * c0 + cp;
        if den > 0.0 {
            (0.5 * (cm - cp) / den).clamp(-0.5, 0.5)
        } else {
            0.0
        }
    } else {
        0.0
    };
    let offset_s = ((kbest as i64 - n) as f64 + frac) * STEP_S;
    let m = costs.inside[kbest];
    if m < 20 {
        return None;
    }
    let half = indistinct_half_width(&costs, kbest, offset_s, n);
    let std_s = (0.5 * half).max(STEP_S / 2.0);
    let applied = cfg.enabled && offset_s.abs() > (cfg.significance * std_s).max(cfg.min_offset_s);
    Some(ClockOffset {
        offset_s,
        std_s,
        samples: m,
        applied,
    })
}

/// Reference yaw increments over [t, t + lag] between two registered
/// poses, wherever the target (`span`) covers them at every offset searched.
fn reference_increments(reference: &[TrajSample], (t0, t1): (i128, i128), max: i128, lag: i128) -> Vec<(i128, f64)> {
    let mut keys: Vec<(i128, f64)> = Vec::new();
    let mut ends = YawCursor { tr: reference, i: 0 };
    for (i, a) in reference.iter().enumerate() {
        let t = a.stamp_ns as i128;
        if !a.ok || t - max < t0 || t + lag + max > t1 {
            continue;
        }
        // The window must end on a registered pose not far past it.
        let j = reference[i..].partition_point(|s| (s.stamp_ns as i128) < t + lag) + i;
        if !reference.get(j).is_some_and(|b| b.ok && b.stamp_ns as i128 - t <= lag + lag / 4) {
            continue;
        }
        let Some(end) = ends.at(t + lag) else {
            continue;
        };
        keys.push((t, wrap_angle(end - a.pose.theta)));
    }
    keys
}

/// Per offset on the grid (2n + 1 steps): the truncated cost, the
/// residuals inside the truncation, and the cost per 1 s block.
struct OffsetCosts {
    cost: Vec<f64>,
    inside: Vec<usize>,
    blocks: Vec<f64>,
    nblocks: usize,
}

fn offset_costs(keys: &[(i128, f64)], target: &[TrajSample], max: i128, lag: i128, step: i128, n: i64) -> OffsetCosts {
    let period = (keys[keys.len() - 1].0 - keys[0].0) as f64 / (keys.len() - 1) as f64;
    // 1 s blocks of increments: they overlap and share drift.
    let block = ((1e9 / period).round() as usize).max(1);
    let nblocks = keys.len().div_ceil(block);
    let grid = (2 * n + 1) as usize;
    // Each key walks the grid once with two cursors into the target.
    let mut cost = vec![0.0; grid];
    let mut inside = vec![0usize; grid];
    let mut blocks = vec![0.0; grid * nblocks];
    for (k, &(t, a)) in keys.iter().enumerate() {
        // Both cursors start where the grid's first offset needs them: on a
        // long track, walking from its start would dominate.
        let (mut p, mut q) = (YawCursor::after(target, t - max), YawCursor::after(target, t + lag - max));
        for g in 0..grid {
            let d = (g as i64 - n) as i128 * step;
            let r = match (p.at(t + d), q.at(t + lag + d)) {
                (Some(y0), Some(y1)) => wrap_angle(y1 - y0 - a).abs(),
                _ => TRUNCATE_RAD,
            };
            let c = r.min(TRUNCATE_RAD).powi(2);
            cost[g] += c;
            inside[g] += usize::from(r < TRUNCATE_RAD);
            blocks[g * nblocks + k / block] += c;
        }
    }
    OffsetCosts {
        cost,
        inside,
        blocks,
        nblocks,
    }
}

/// The half-width (s) of the offsets the data cannot tell from the best.
fn indistinct_half_width(c: &OffsetCosts, kbest: usize, offset_s: f64, n: i64) -> f64 {
    let (blocks, nblocks, grid) = (&c.blocks, c.nblocks, c.cost.len());
    // σ from the offsets the data cannot tell from the best one. Moving δ
    // slides the target's registration noise under the interpolation, so
    // the cost wanders even where the motion carries no timing: a
    // straight drive's best δ is noise (one "found" 70 ms at a profile σ of
    // 7 ms). An offset stays in the set while its cost exceeds the best
    // one's by less than two standard errors of that excess, over the 1 s
    // blocks; the set's half-width is 2σ. A straight or a steady arc keeps
    // every offset in.
    let best = &blocks[kbest * nblocks..(kbest + 1) * nblocks];
    let mut half = 0.0f64;
    for g in 0..grid {
        let dk = (g as i64 - n) as f64 * STEP_S - offset_s;
        if dk.abs() <= half {
            continue;
        }
        let sums: Vec<f64> = blocks[g * nblocks..(g + 1) * nblocks]
            .iter()
            .zip(best)
            .map(|(a, b)| a - b)
            .collect();
        let excess: f64 = sums.iter().sum();
        let mean = excess / nblocks as f64;
        let se = (sums.iter().map(|s| (s - mean).powi(2)).sum::<f64>() * nblocks as f64 / (nblocks - 1).max(1) as f64).sqrt();
        if excess < 2.0 * se {
            half = dk.abs();
        }
    }
    half
}

/// A target stamp moved back by `offset_s` onto the reference's clock.
pub fn shifted(stamp_ns: u64, offset_s: f64) -> u64 {
    shifted_ns(stamp_ns, (offset_s * 1e9).round() as i64)
}

/// A stamp moved back by `offset_ns` (forward when negative), never below 0.
pub fn shifted_ns(stamp_ns: u64, offset_ns: i64) -> u64 {
    (stamp_ns as i128 - offset_ns as i128).max(0) as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Se2;
    use nalgebra::Matrix3;

    /// A drive at 8 m/s with turns whose yaw rate ramps in and out over 1 s,
    /// sampled at 10 Hz from `t0`, with registration noise in yaw.
    fn track(t0_s: f64, late_s: f64, noise_rad: f64, seed: u64) -> Vec<TrajSample> {
        track_at(0.1, t0_s, late_s, noise_rad, seed)
    }

    /// The same drive sampled every `period_s`.
    fn track_at(period_s: f64, t0_s: f64, late_s: f64, noise_rad: f64, seed: u64) -> Vec<TrajSample> {
        let mut rng = crate::rng::Rng::fork(seed, 0);
        let rate = |t: f64| -> f64 {
            // Turns of 90° every 15 s: 1 s ramp up, 1.4 s at the peak, 1 s down.
            let u = t.rem_euclid(15.0) - 5.0;
            let peak = 0.66;
            if !(0.0..3.4).contains(&u) {
                0.0
            } else if u < 1.0 {
                peak * u
            } else if u < 2.4 {
                peak
            } else {
                peak * (3.4 - u)
            }
        };
        let (mut x, mut y, mut th, mut t) = (0.0, 0.0, 0.0, 0.0);
        let dt = 1e-3;
        let mut out = Vec::new();
        let mut next = t0_s;
        while t < 60.0 {
            if t >= next {
                let z = noise_rad * rng.normal();
                out.push(TrajSample {
                    stamp_ns: crate::sim::stamp_ns(t + late_s),
                    pose: Se2::new(x, y, th + z),
                    cov: Matrix3::identity() * 1e-6,
                    ok: true,
                });
                next += period_s;
            }
            x += 8.0 * th.cos() * dt;
            y += 8.0 * th.sin() * dt;
            th += rate(t) * dt;
            t += dt;
        }
        out
    }

    #[test]
    fn finds_a_late_clock_and_leaves_a_true_one_alone() {
        // 0.01° of registration noise per pose.
        let r = track(0.0, 0.0, 1.7e-4, 1);
        for (i, late) in [0.0, 0.004, -0.012, 0.05].into_iter().enumerate() {
            // Sampled at another phase of the scan clock, as real sensors are.
            let t = track(0.037, late, 1.7e-4, 2 + i as u64);
            let c = clock_offset(&r, &t, &ClockConfig::default()).unwrap();
            assert!((c.offset_s - late).abs() < 0.5e-3, "{late}: {c:?}");
            assert!(c.std_s < 1e-3, "{c:?}");
            assert_eq!(c.applied, late != 0.0, "{late}: {c:?}");
        }
    }

    #[test]
    fn a_slow_sensor_out_of_phase_is_not_read_as_late() {
        // 5 Hz, the target sampled 50 ms after the reference: linear
        // interpolation read the on-time clock as +7.5 ms late, applied.
        let r = track_at(0.2, 0.0, 0.0, 1.7e-4, 1);
        for (i, late) in [0.0, 0.02].into_iter().enumerate() {
            let t = track_at(0.2, 0.05, late, 1.7e-4, 2 + i as u64);
            let c = clock_offset(&r, &t, &ClockConfig::default()).unwrap();
            assert!((c.offset_s - late).abs() < 1e-3, "{late}: {c:?}");
            assert_eq!(c.applied, late != 0.0, "{late}: {c:?}");
        }
    }

    #[test]
    fn a_drive_without_turns_says_nothing() {
        // Registration noise in yaw, 0.01°: alternating (periodic), or
        // pseudo-random.
        let straight = |late: f64, seed: u64| -> Vec<TrajSample> {
            let mut rng = crate::rng::Rng::fork(seed, 0);
            (0..600)
                .map(|k| TrajSample {
                    stamp_ns: crate::sim::stamp_ns(k as f64 * 0.1 + late),
                    pose: Se2::new(
                        0.8 * k as f64,
                        0.0,
                        if seed == 0 {
                            if k % 2 == 0 {
                                1.7e-4
                            } else {
                                -1.7e-4
                            }
                        } else {
                            1.7e-4 * rng.normal()
                        },
                    ),
                    cov: Matrix3::identity() * 1e-6,
                    ok: true,
                })
                .collect()
        };
        for seed in [0, 1, 2, 3] {
            let c = clock_offset(&straight(0.0, seed), &straight(0.02, seed + 10), &ClockConfig::default());
            assert!(c.is_none_or(|c| !c.applied && c.std_s > 0.01), "seed {seed}: {c:?}");
        }
    }
}
