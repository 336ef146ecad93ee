//! z, roll and pitch of T_ref_target from the two sensors' ground planes
//! (planar motion cannot observe them, gpis-digest §7): a robust average of
//! each sensor's height and tilt over the ground, over the drive.

use crate::preprocess::ground::GroundEstimate;

/// A sensor's ground attitude over a drive.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GroundSummary {
    /// Median height over the ground (m).
    pub height: f64,
    /// Median roll (rad).
    pub roll: f64,
    /// Median pitch (rad).
    pub pitch: f64,
    /// σ of the height (m).
    pub std_height: f64,
    /// σ of the roll (rad).
    pub std_roll: f64,
    /// σ of the pitch (rad).
    pub std_pitch: f64,
    /// Estimates used.
    pub n: usize,
    /// Median of where the ground was seen (levelled sensor frame, m).
    pub centroid: [f64; 2],
}

impl GroundSummary {
    /// Whether the ground was seen on the vehicle's path, ahead or behind
    /// (`axis`: the unit direction of travel in the same frame, either
    /// sign), not beside it. The mount is relative to the road under the
    /// wheels; a side-looking sensor's plane is the roadside (verge,
    /// pavement, the far side of a crossing), which can sit centimetres
    /// higher and tilt differently, and no amount of averaging removes
    /// that. On the path: within a lane (3 m) plus half the distance ahead.
    pub fn seen_on_path(&self, axis: &nalgebra::Vector2<f64>) -> bool {
        let c = nalgebra::Vector2::new(self.centroid[0], self.centroid[1]);
        let along = c.dot(axis);
        let lateral = (c - along * axis).norm();
        lateral <= 3.0 + 0.5 * along.abs()
    }
}

/// Estimates fewer than this: the sensor saw too little ground.
pub const MIN_GROUND_ESTIMATES: usize = 20;

/// Road length over which ground errors stay correlated (m): the bias of a
/// far-seen ground plane follows the road's vertical profile, not the scan.
pub const GROUND_CORRELATION_M: f64 = 50.0;

/// Median and MAD-based σ of each component. The σ divides the MAD by the
/// square root of an effective count: the independent road patches seen,
/// `distance_m / GROUND_CORRELATION_M` (never more than the estimates).
pub fn summarize(est: &[(u64, GroundEstimate)], distance_m: f64) -> Option<GroundSummary> {
    if est.len() < MIN_GROUND_ESTIMATES {
        return None;
    }
    let stat = |f: fn(&GroundEstimate) -> f64| {
        let mut v: Vec<f64> = est.iter().map(|(_, g)| f(g)).collect();
        v.sort_unstable_by(f64::total_cmp);
        let med = v[v.len() / 2];
        let mut dev: Vec<f64> = v.iter().map(|x| (x - med).abs()).collect();
        dev.sort_unstable_by(f64::total_cmp);
        let mad = 1.4826 * dev[dev.len() / 2];
        let n_eff = (distance_m / GROUND_CORRELATION_M).clamp(1.0, est.len() as f64);
        (med, mad / n_eff.sqrt())
    };
    let (height, std_height) = stat(|g| g.height);
    let (roll, std_roll) = stat(|g| g.roll);
    let (pitch, std_pitch) = stat(|g| g.pitch);
    let (cx, _) = stat(|g| g.centroid[0]);
    let (cy, _) = stat(|g| g.centroid[1]);
    Some(GroundSummary {
        centroid: [cx, cy],
        height,
        roll,
        pitch,
        std_height,
        std_roll,
        std_pitch,
        n: est.len(),
    })
}

/// How a sensor's ground attitude answers a bias common to its beams'
/// elevation angles (an intrinsic error, not a mount error): per radian of
/// bias, the change of the ground's height (m), roll and pitch (rad), the
/// median over the fits. A bias δ lifts a return at horizontal range ρ by
/// ρ·δ and pulls it in by z·δ, so the ground becomes a shallow cone; a
/// plane fitted to a 120° or 180° view of it reads as a tilt towards the
/// view. Zero for a sensor that sees the ground all round. None without
/// fits that carry samples.
pub fn elevation_response(est: &[(u64, GroundEstimate)]) -> Option<[f64; 3]> {
    const BIAS: f64 = 1e-3;
    let plane = |pts: &mut dyn Iterator<Item = nalgebra::Vector3<f64>>| -> Option<[f64; 3]> {
        // z = a + b·x + c·y in the least-squares sense.
        let (mut ata, mut atz) = (nalgebra::Matrix3::<f64>::zeros(), nalgebra::Vector3::<f64>::zeros());
        for p in pts {
            let row = nalgebra::Vector3::new(1.0, p.x, p.y);
            ata += row * row.transpose();
            atz += row * p.z;
        }
        let m = ata.try_inverse()? * atz;
        let v = nalgebra::Vector3::new(-m[1], -m[2], 1.0);
        let (roll, pitch) = crate::geometry::tilt_from_up(&v);
        Some([-m[0] / v.norm(), roll, pitch])
    };
    let mut per_fit: Vec<[f64; 3]> = est
        .iter()
        .filter(|(_, g)| g.n_samples >= 6)
        .filter_map(|(_, g)| {
            let pts = || {
                g.samples()
                    .iter()
                    .map(|s| nalgebra::Vector3::new(s[0] as f64, s[1] as f64, s[2] as f64))
            };
            let lifted = |p: nalgebra::Vector3<f64>| {
                let rho = p.x.hypot(p.y).max(1e-9);
                let pull = 1.0 - p.z * BIAS / rho;
                nalgebra::Vector3::new(p.x * pull, p.y * pull, p.z + rho * BIAS)
            };
            let a = plane(&mut pts())?;
            let b = plane(&mut pts().map(lifted))?;
            Some([0, 1, 2].map(|i| (b[i] - a[i]) / BIAS))
        })
        .collect();
    if per_fit.is_empty() {
        return None;
    }
    Some([0, 1, 2].map(|i| {
        per_fit.sort_unstable_by(|a, b| a[i].total_cmp(&b[i]));
        per_fit[per_fit.len() / 2][i]
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_ignores_outliers() {
        let mut v: Vec<(u64, GroundEstimate)> = (0..100)
            .map(|i| (i, GroundEstimate::prior(1.9 + 0.001 * (i % 7) as f64, 0.01, -0.02)))
            .collect();
        for (_, g) in v.iter_mut().take(20) {
            g.height = 0.4;
            g.pitch = -0.07;
        }
        let s = summarize(&v, 500.0).unwrap();
        assert!((s.height - 1.903).abs() < 0.005 && (s.pitch + 0.02).abs() < 1e-9, "{s:?}");
        assert!(summarize(&v[..5], 500.0).is_none());
    }

    /// Ground samples every 15° of a view and at 10–40 m, 1.8 m below a level sensor.
    fn fits(half_view_deg: i32) -> Vec<(u64, GroundEstimate)> {
        let mut g = GroundEstimate::prior(1.8, 0.0, 0.0);
        let mut n = 0;
        for az in (-half_view_deg..=half_view_deg).step_by(15) {
            for r in [10.0, 20.0, 30.0, 40.0] {
                let a = (az as f64).to_radians();
                if n < g.samples.len() {
                    g.samples[n] = [(r * a.cos()) as f32, (r * a.sin()) as f32, -1.8];
                    n += 1;
                }
            }
        }
        g.n_samples = n as u8;
        vec![(0, g)]
    }

    #[test]
    fn an_elevation_bias_tilts_a_half_view_and_not_a_full_one() {
        // A 180° view: the cone rises away from the sensor, read as a pitch
        // of about half the bias and no roll; all round, it is no tilt.
        let front = elevation_response(&fits(90)).unwrap();
        assert!(front[2].abs() > 0.3 && front[2].abs() < 1.5 && front[1].abs() < 1e-6, "{front:?}");
        let all_round = elevation_response(&fits(180)).unwrap();
        assert!(all_round[1].abs() < 0.05 && all_round[2].abs() < 0.05, "{all_round:?}");
        assert!(elevation_response(&[]).is_none());
    }
}
