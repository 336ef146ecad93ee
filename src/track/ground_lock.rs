//! The ground lock: each scan's ground fit accepted or refused against the
//! median of the recent accepted ones, which levels the BEV band.

use super::*;

/// How far a ground fit may be from the levelling attitude and still feed
/// it: height (m), roll and pitch (rad).
pub const LEVEL_GATE: [f64; 3] = [0.3, 2.0 * std::f64::consts::PI / 180.0, 2.0 * std::f64::consts::PI / 180.0];

/// Whether a ground attitude (height m, roll, pitch rad) is within
/// `LEVEL_GATE` of `level`.
pub fn agrees_with_level(g: &[f64; 3], level: &GroundEstimate) -> bool {
    let l = [level.height, level.roll, level.pitch];
    (0..3).all(|i| (g[i] - l[i]).abs() < LEVEL_GATE[i])
}

/// Ground estimates in the levelling median.
pub(super) const GROUND_WINDOW: usize = 15;

impl SensorTrack {
    /// The scan's ground fit through the lock: (accepted, refused as
    /// height, roll, pitch).
    pub(super) fn lock_ground(&mut self, fit: Option<GroundEstimate>) -> (Option<GroundEstimate>, Option<[f64; 3]>) {
        // A rigid mount moves slowly, so the levelling attitude is the
        // median of the recent estimates; once it is established, an
        // estimate far from it (a roof, a ramp, a single ring) is rejected.
        // The search itself (candidate and RANSAC gates) stays centred on
        // the nominal mounting: centred on the lock, it let the lock walk
        // down a far-seen ground's scatter onto the bottom ring's cone.
        // Fits from a fixed search are independent of the lock.
        if fit.is_none() && self.ground_window.is_empty() {
            // Still no ground after a while: the nominal height may not be
            // the height over the ground. Widen the search, slowly.
            self.no_ground += 1;
            if self.no_ground > 20 {
                self.prior.std_height = (self.prior.std_height * 1.1).min(0.5);
            }
        }
        let Some(g) = fit else { return (None, None) };
        // Acquire on a full window (its median outvotes 7 bad fits);
        // a long run of rejections means the median locked onto the
        // wrong plane: start over rather than refuse the ground forever.
        if self.ground_rejections > 3 * GROUND_WINDOW as u32 {
            self.ground_window.clear();
            self.ground_rejections = 0;
        }
        let established = self.ground_window.len() >= GROUND_WINDOW;
        let consistent = agrees_with_level(&[g.height, g.roll, g.pitch], &self.level);
        if established && !consistent {
            self.counters.ground_outliers += 1;
            self.ground_rejections += 1;
            return (None, Some([g.height, g.roll, g.pitch]));
        }
        self.ground_window.write(g);
        let med = |f: fn(&GroundEstimate) -> f64| {
            let mut v: heapless::Vec<f64, GROUND_WINDOW> = self.ground_window.iter().map(f).collect();
            v.sort_unstable_by(f64::total_cmp);
            v[v.len() / 2]
        };
        self.level = GroundEstimate {
            height: med(|g| g.height),
            roll: med(|g| g.roll),
            pitch: med(|g| g.pitch),
            ..g
        };
        if self.level0.is_none() && self.ground_window.len() >= GROUND_WINDOW {
            self.level0 = Some(self.level);
            // A search that had to widen to find any ground (the nominal z
            // is not the height over it) recentres, once, on what it found.
            if self.no_ground > 20 {
                self.prior.height = self.level.height;
                self.prior.std_height = GroundEstimate::prior(0.0, 0.0, 0.0).std_height;
            }
        }
        self.ground_rejections = 0;
        (Some(g), None)
    }
}
