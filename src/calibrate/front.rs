//! What the offline path keeps of each sensor: its track run over the
//! recording, with the daemon's cadences for snapshots and scans.

use super::*;
use crate::error::{Error, Result};
use crate::geometry::Se2;
use crate::gpis::cell::SurfacePoint;
use crate::handeye::TrajSample;
use crate::recording::Recording;
use crate::refine::{RefineConfig, ScanSample, SurfaceSnapshot};
use crate::track::{PoseSource, SensorTrack};

/// Surface points for a snapshot: the map's zero level, thinned to 0.1 m,
/// within the refinement's radius of the sensor (the rest is never used,
/// and a snapshot's size stays bounded by the area, not by the map).
pub(super) fn snapshot_surface(track: &SensorTrack, pose: &Se2, radius_m: f64) -> std::sync::Arc<Vec<SurfacePoint>> {
    let c = pose.t();
    let r2 = radius_m * radius_m;
    std::sync::Arc::new(
        track
            .map()
            .surface_points(0.1, 2)
            .into_iter()
            .filter(|s| (s.p - c).norm_squared() <= r2)
            .collect(),
    )
}

/// Which scans a sensor keeps for the refinement: one every
/// `refine.scan_interval_s`, the same for `calibrate` and the daemon.
#[derive(Debug, Clone, Copy)]
pub struct ScanCadence {
    period_ns: u64,
    next_ns: u64,
}

impl ScanCadence {
    /// A cadence starting with the first usable scan.
    pub fn new(cfg: &RefineConfig) -> Self {
        ScanCadence {
            period_ns: (cfg.scan_interval_s.max(0.05) * 1e9) as u64,
            next_ns: 0,
        }
    }

    /// The scan the track just processed, when it is `usable` and due.
    pub fn take(&mut self, track: &SensorTrack, u: &crate::track::TrackUpdate, usable: bool) -> Option<ScanSample> {
        if !usable || u.stamp_ns < self.next_ns {
            return None;
        }
        self.next_ns = u.stamp_ns + self.period_ns;
        Some(ScanSample {
            stamp_ns: u.stamp_ns,
            pose: u.pose,
            scan_pose: u.scan_pose,
            points: std::sync::Arc::new(track.last_bev().iter().map(|b| b.p).collect()),
        })
    }
}

/// Which map snapshots a sensor keeps for the refinement: one every
/// `snapshot_interval_s`, on a grid from the first scan, the same for
/// `calibrate` and the daemon.
#[derive(Debug, Clone, Copy)]
pub struct SnapshotCadence {
    period_ns: u64,
    next_ns: Option<u64>,
    radius_m: f64,
}

impl SnapshotCadence {
    /// A cadence whose first snapshot is due one interval after the first scan.
    pub fn new(cfg: &CalibrationConfig) -> Self {
        SnapshotCadence {
            period_ns: (cfg.snapshot_interval_s.max(0.5) * 1e9) as u64,
            next_ns: None,
            radius_m: cfg.refine.radius_m,
        }
    }

    /// A snapshot of the track's map, when the scan just processed is
    /// `usable` and one is due.
    pub fn take(&mut self, track: &SensorTrack, u: &crate::track::TrackUpdate, usable: bool) -> Option<SurfaceSnapshot> {
        let due = *self.next_ns.get_or_insert(u.stamp_ns + self.period_ns);
        if !usable || u.stamp_ns < due {
            return None;
        }
        // The next grid point after this scan: after an outage, one
        // snapshot, not one per scan until the grid has caught up.
        self.next_ns = Some(due + self.period_ns * ((u.stamp_ns - due) / self.period_ns + 1));
        Some((u.stamp_ns, u.pose, snapshot_surface(track, &u.pose, self.radius_m)))
    }
}

pub(super) fn run_sensor(
    rec: &Recording,
    si: usize,
    cfg: &CalibrationConfig,
    want_cloud: bool,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<SensorData> {
    let s = &rec.meta.sensors[si];
    let mut track = SensorTrack::new(&s.name, &s.nominal, cfg.track);
    let mut pts = Vec::new();
    let mut run = SensorData::default();
    let mut snaps = SnapshotCadence::new(cfg);
    let mut cadence = ScanCadence::new(&cfg.refine);
    let mut voxels = std::collections::HashSet::new();
    for (k, sc) in rec.scans[si].iter().enumerate() {
        rec.read_scan_into(si, sc, &mut pts)?;
        let Ok(u) = track.process(sc.stamp_ns, &pts) else { continue };
        let ok = u.source != PoseSource::Predicted;
        run.traj.push(TrajSample {
            stamp_ns: u.stamp_ns,
            pose: u.pose,
            cov: u.cov,
            ok,
        });
        if let Some(g) = u.ground {
            run.grounds.push((u.stamp_ns, g));
        }
        run.ground_rejected.extend(u.ground_rejected);
        run.snapshots.extend(snaps.take(&track, &u, ok));
        run.scans.extend(cadence.take(&track, &u, ok));
        if want_cloud && ok {
            // The bev-icp baseline's raw accumulated cloud, thinned by a 0.2 m voxel set.
            for b in track.last_bev() {
                let q = u.scan_pose.apply(&b.p);
                if voxels.insert(((q.x * 5.0).floor() as i64, (q.y * 5.0).floor() as i64)) {
                    run.cloud.push(q);
                }
            }
        }
        progress(k);
    }
    run.predicted = track.counters().predicted;
    if run.traj.len() < 2 {
        return Err(Error::Input(format!("sensor {:?}: fewer than two usable scans", s.name)));
    }
    Ok(run)
}
