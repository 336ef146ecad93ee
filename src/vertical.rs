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
}
