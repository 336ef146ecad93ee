//! What a pair keeps of each sensor besides its trajectory: ground fits,
//! surface snapshots and scans for the refinement, over the monitor's
//! history, handed to the pair stage as the offline path hands its data.

use super::TrackMsg;
use crate::calibrate::SensorData;
use crate::handeye::TrajSample;
use crate::monitor::HISTORY;
use crate::preprocess::ground::GroundEstimate;
use crate::refine::{ScanSample, SurfaceSnapshot};
use std::collections::VecDeque;

/// The bounded window one pair thread holds of each sensor.
#[derive(Default)]
pub(super) struct Window {
    pub(super) grounds: Vec<(u64, GroundEstimate)>,
    /// Ground fits the track rejected: stamp, height, roll, pitch.
    ground_rejected: Vec<(u64, [f64; 3])>,
    snapshots: Vec<SurfaceSnapshot>,
    /// Scans for the refinement, over the monitor's history.
    scans: VecDeque<ScanSample>,
    pub(super) newest_ns: u64,
}

impl Window {
    pub(super) fn push(&mut self, m: &TrackMsg, snapshots_kept: usize) {
        if let Some(g) = m.update.ground {
            if self.grounds.len() >= HISTORY {
                self.grounds.remove(0);
            }
            self.grounds.push((m.update.stamp_ns, g));
        }
        if let Some(g) = m.update.ground_rejected {
            if self.ground_rejected.len() >= HISTORY {
                self.ground_rejected.remove(0);
            }
            self.ground_rejected.push((m.update.stamp_ns, g));
        }
        if let Some(s) = &m.snapshot {
            if self.snapshots.len() >= snapshots_kept.max(1) {
                self.snapshots.remove(0);
            }
            self.snapshots.push(s.clone());
        }
        if let Some(s) = &m.scan {
            let horizon = (HISTORY as f64 / 10.0 * 1e9) as u64;
            while self.scans.front().is_some_and(|f| f.stamp_ns + horizon < s.stamp_ns) {
                self.scans.pop_front();
            }
            self.scans.push_back(s.clone());
        }
        self.newest_ns = self.newest_ns.max(m.update.stamp_ns);
    }

    /// Moves every stamp held through `f` (a clock offset resolved later).
    pub(super) fn restamp(&mut self, f: impl Fn(u64) -> u64) {
        self.grounds.iter_mut().for_each(|(t, _)| *t = f(*t));
        self.ground_rejected.iter_mut().for_each(|(t, _)| *t = f(*t));
        self.snapshots.iter_mut().for_each(|s| s.0 = f(s.0));
        self.scans.iter_mut().for_each(|s| s.stamp_ns = f(s.stamp_ns));
        self.newest_ns = f(self.newest_ns);
    }

    /// The window from `from_ns` on, as the pair stage takes it.
    pub(super) fn data(&self, traj: Vec<TrajSample>, from_ns: u64) -> SensorData {
        // The ground fits are kept by count, not time, and span longer than
        // the trajectory when some are rejected: the ones before its first
        // pose describe a stretch (perhaps a mount) the window has no poses for.
        let from_ns = from_ns.max(traj.first().map_or(0, |s| s.stamp_ns));
        SensorData {
            predicted: traj.iter().filter(|s| !s.ok).count() as u64,
            traj,
            grounds: self.grounds.iter().filter(|(t, _)| *t >= from_ns).copied().collect(),
            // Over the span the kept ground fits cover, so the two sets compare.
            ground_rejected: {
                let since = from_ns.max(self.grounds.first().map_or(0, |(t, _)| *t));
                self.ground_rejected.iter().filter(|(t, _)| *t >= since).map(|(_, g)| *g).collect()
            },
            snapshots: self.snapshots.iter().filter(|(t, ..)| *t >= from_ns).cloned().collect(),
            scans: self.scans.iter().filter(|s| s.stamp_ns >= from_ns).cloned().collect(),
            cloud: Vec::new(),
        }
    }
}
