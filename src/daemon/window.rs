//! What a pair keeps of each sensor besides its trajectory: ground fits,
//! surface snapshots and scans for the refinement, over the monitor's
//! history, handed to the pair stage as the offline path hands its data.

use super::TrackMsg;
use crate::calibrate::SensorData;
use crate::handeye::TrajSample;
use crate::monitor::{Recent, Stamped};
use crate::preprocess::ground::GroundEstimate;
use crate::refine::{ScanSample, SurfaceSnapshot};

impl Stamped for ScanSample {
    fn stamp_ns(&self) -> u64 {
        self.stamp_ns
    }
}

/// The bounded window one pair thread holds of each sensor, over the
/// monitor's history (s).
pub(super) struct Window {
    pub(super) grounds: Recent<(u64, GroundEstimate)>,
    /// Ground fits the track rejected: stamp, height, roll, pitch.
    ground_rejected: Recent<(u64, [f64; 3])>,
    snapshots: Vec<SurfaceSnapshot>,
    /// Scans for the refinement.
    scans: Recent<ScanSample>,
    pub(super) newest_ns: u64,
}

impl Window {
    pub(super) fn new(history_s: f64) -> Self {
        Window {
            grounds: Recent::new(history_s),
            ground_rejected: Recent::new(history_s),
            snapshots: Vec::new(),
            scans: Recent::new(history_s),
            newest_ns: 0,
        }
    }

    pub(super) fn push(&mut self, m: &TrackMsg, snapshots_kept: usize) {
        if let Some(g) = m.update.ground {
            self.grounds.push((m.update.stamp_ns, g));
        }
        if let Some(g) = m.update.ground_rejected {
            self.ground_rejected.push((m.update.stamp_ns, g));
        }
        if let Some(s) = &m.snapshot {
            if self.snapshots.len() >= snapshots_kept.max(1) {
                self.snapshots.remove(0);
            }
            self.snapshots.push(s.clone());
        }
        if let Some(s) = &m.scan {
            self.scans.push(s.clone());
        }
        self.newest_ns = self.newest_ns.max(m.update.stamp_ns);
    }

    /// The ground fits held, oldest first.
    pub(super) fn ground_fits(&mut self) -> &[(u64, GroundEstimate)] {
        self.grounds.as_slice()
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
        // Ground fits before the trajectory's first pose describe a stretch
        // (perhaps a mount) the window has no poses for.
        let from_ns = from_ns.max(traj.first().map_or(0, |s| s.stamp_ns));
        SensorData {
            predicted: traj.iter().filter(|s| !s.ok).count() as u64,
            traj,
            grounds: self.grounds.iter().filter(|(t, _)| *t >= from_ns).copied().collect(),
            // Over the span the kept ground fits cover, so the two sets compare.
            ground_rejected: {
                let since = from_ns.max(self.grounds.oldest().map_or(0, |(t, _)| *t));
                self.ground_rejected.iter().filter(|(t, _)| *t >= since).map(|(_, g)| *g).collect()
            },
            snapshots: self.snapshots.iter().filter(|(t, ..)| *t >= from_ns).cloned().collect(),
            scans: self.scans.iter().filter(|s| s.stamp_ns >= from_ns).cloned().collect(),
            cloud: Vec::new(),
        }
    }
}
