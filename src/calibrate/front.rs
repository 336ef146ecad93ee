//! Each sensor's front end, the same for `calibrate`, the daemon and
//! `selfcal monitor`: its track, the cadences of the snapshots and scans
//! the pairs keep, a clock stepped back told apart from stale scans; and
//! what the offline path gathers of it over a recording.

use super::*;
use crate::error::{Error, Result};
use crate::geometry::Se2;
use crate::gpis::cell::SurfacePoint;
use crate::handeye::TrajSample;
use crate::recording::Recording;
use crate::refine::{RefineConfig, ScanSample, SurfaceSnapshot};
use crate::scan::Point;
use crate::track::{PoseSource, ScanDropped, SensorTrack, TrackUpdate};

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
    // A recording is in stamp order: no run of stale scans ever steps its clock.
    let mut front = SensorFrontEnd::new(cfg, usize::MAX, &s.name, s.nominal);
    let mut pts = Vec::new();
    let mut run = SensorData::default();
    let mut voxels = std::collections::HashSet::new();
    for (k, sc) in rec.scans[si].iter().enumerate() {
        rec.read_scan_into(si, sc, &mut pts)?;
        front.counters.scans += 1;
        let Some(m) = front.scan(sc.stamp_ns, &pts) else { continue };
        let u = &m.update;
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
        run.snapshots.extend(m.snapshot);
        run.scans.extend(m.scan);
        if want_cloud && ok {
            // The bev-icp baseline's raw accumulated cloud, thinned by a 0.2 m voxel set.
            for b in front.track().last_bev() {
                let q = u.scan_pose.apply(&b.p);
                if voxels.insert(((q.x * 5.0).floor() as i64, (q.y * 5.0).floor() as i64)) {
                    run.cloud.push(q);
                }
            }
        }
        progress(k);
    }
    run.predicted = front.counters.predicted;
    if run.traj.len() < 2 {
        return Err(Error::Input(format!("sensor {:?}: fewer than two usable scans", s.name)));
    }
    Ok(run)
}

/// What a front end counted of its sensor's scans.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrontCounters {
    /// Scans received.
    pub scans: u64,
    /// Scans dropped (sequence gaps, rejected scans, updates with no room).
    pub dropped_scans: u64,
    /// Invalid points dropped (NaN, origin, out of range).
    pub invalid_points: u64,
    /// Scans whose registration failed (pose predicted).
    pub predicted: u64,
}

/// A track update on its way to the pairs, with what they keep of it.
#[derive(Debug, Clone)]
pub struct TrackMsg {
    pub update: TrackUpdate,
    pub snapshot: Option<SurfaceSnapshot>,
    /// A scan kept for the refinement (every `refine.scan_interval_s`).
    pub scan: Option<ScanSample>,
    /// The first update of a track restarted after its clock stepped back,
    /// with the step (ns, new time base − old; negative): what the pairs
    /// hold of the sensor is on stamps that no longer apply, and its later
    /// stamps are that much off the other sensors' until theirs step too.
    pub restarted: Option<i64>,
}

/// Tells a clock stepped back from stale scans. A scan stamped before the
/// last one accepted is dropped; a run of them, in order among themselves,
/// is a new time base (a PTP or NTP step at boot, a driver restarted with
/// its own clock). Without this, the sensor stayed dropped until its
/// stamps passed the old ones again: an hour, for a step of an hour.
#[derive(Debug, Default)]
pub(crate) struct StepBack {
    run: usize,
    first: u64,
    last: Option<u64>,
}

impl StepBack {
    /// A scan dropped as out of order, `accepted_ns` the last scan accepted;
    /// when it completes a run of `n`, the step (ns, new time base − old).
    ///
    /// The run's first scan is taken to be the one after the last accepted
    /// (the step fell between them), a scan period later, the period being
    /// the run's own mean interval: a scan lost right at the step puts the
    /// step a period off, which the pairs' clock timing measures (±0.25 s).
    pub(crate) fn out_of_order(&mut self, stamp_ns: u64, accepted_ns: u64, n: usize) -> Option<i64> {
        if self.last.is_some_and(|l| stamp_ns > l) {
            self.run += 1;
        } else {
            (self.run, self.first) = (1, stamp_ns);
        }
        self.last = Some(stamp_ns);
        if self.run < n.max(2) {
            return None;
        }
        let period = (stamp_ns - self.first) as f64 / (self.run - 1) as f64;
        let step = self.first as f64 - (accepted_ns as f64 + period);
        *self = StepBack::default();
        Some(step.round() as i64)
    }

    /// A scan accepted: a stale scan or two are not a step.
    pub(crate) fn accepted(&mut self) {
        *self = StepBack::default();
    }
}

/// One sensor's front end, the same in `calibrate`, the daemon and `selfcal
/// monitor`: a scan in, its track update with what the pairs keep of it
/// out, a clock stepped back told apart from stale scans.
pub struct SensorFrontEnd {
    name: String,
    nominal: PoseDeg,
    calibration: CalibrationConfig,
    clock_step_scans: usize,
    track: SensorTrack,
    step_back: StepBack,
    /// Invalid points and predicted poses of the tracks before a restart.
    before_restart: (u64, u64),
    /// Told to the pairs with the restarted track's first update, which
    /// need not be the scan that told the step (it may be rejected).
    restarted: Option<i64>,
    snaps: SnapshotCadence,
    cadence: ScanCadence,
    /// Scans seen and dropped, points refused, poses predicted.
    pub counters: FrontCounters,
}

impl SensorFrontEnd {
    /// The front end of sensor `name` at its deployed `nominal`; a run of
    /// `clock_step_scans` stale scans in order is a clock stepped back.
    pub fn new(cfg: &CalibrationConfig, clock_step_scans: usize, name: &str, nominal: PoseDeg) -> Self {
        SensorFrontEnd {
            name: name.to_string(),
            nominal,
            calibration: *cfg,
            clock_step_scans,
            track: SensorTrack::new(name, &nominal, cfg.track),
            step_back: StepBack::default(),
            before_restart: (0, 0),
            restarted: None,
            snaps: SnapshotCadence::new(cfg),
            cadence: ScanCadence::new(&cfg.refine),
            counters: FrontCounters::default(),
        }
    }

    /// The track (its map, its last scan).
    pub fn track(&self) -> &SensorTrack {
        &self.track
    }

    /// One scan (already counted in `counters.scans`): the message for the
    /// pairs, or None when the scan was dropped (counted).
    pub fn scan(&mut self, stamp_ns: u64, pts: &[Point]) -> Option<TrackMsg> {
        let mut processed = self.track.process(stamp_ns, pts);
        let step = match processed {
            Err(ScanDropped::OutOfOrder { stamp_ns, last_ns }) => self.step_back.out_of_order(stamp_ns, last_ns, self.clock_step_scans),
            Ok(_) => {
                self.step_back.accepted();
                None
            }
            Err(_) => None,
        };
        if let Some(step_ns) = step {
            tracing::warn!(
                sensor = %self.name,
                step_s = step_ns as f64 * 1e-9,
                "the clock stepped back: the track restarts on the new stamps"
            );
            let (invalid, predicted) = invalid_and_predicted(&self.track);
            self.before_restart = (self.before_restart.0 + invalid, self.before_restart.1 + predicted);
            self.track = SensorTrack::new(&self.name, &self.nominal, self.calibration.track);
            self.snaps = SnapshotCadence::new(&self.calibration);
            self.cadence = ScanCadence::new(&self.calibration.refine);
            self.restarted = step;
            processed = self.track.process(stamp_ns, pts);
        }
        let (invalid, predicted) = invalid_and_predicted(&self.track);
        self.counters.invalid_points = self.before_restart.0 + invalid;
        self.counters.predicted = self.before_restart.1 + predicted;
        let u = match processed {
            Ok(u) => u,
            Err(e) => {
                self.counters.dropped_scans += 1;
                tracing::debug!(sensor = %self.name, "scan dropped: {e}");
                return None;
            }
        };
        // Every placed scan: the first one, the origin, too.
        let placed = u.source != PoseSource::Predicted;
        let snapshot = self.snaps.take(&self.track, &u, placed);
        let scan = self.cadence.take(&self.track, &u, placed);
        Some(TrackMsg {
            update: u,
            snapshot,
            scan,
            restarted: self.restarted.take(),
        })
    }
}

/// A track's invalid points (every reason) and predicted poses.
pub fn invalid_and_predicted(track: &SensorTrack) -> (u64, u64) {
    let c = track.counters();
    let i = c.invalid_points;
    (i.non_finite + i.origin + i.too_close + i.too_far, c.predicted)
}

#[cfg(test)]
mod tests {
    use super::StepBack;

    #[test]
    fn a_run_of_scans_in_order_before_the_last_accepted_is_a_clock_step() {
        let mut s = StepBack::default();
        let accepted = 2_000;
        // Stale scans (a repeated stamp, one from the past) between
        // accepted ones are drops, not a step.
        for k in 0..20 {
            assert_eq!(s.out_of_order(1_000 + k, accepted, 3), None);
            s.accepted();
        }
        // Out of order among themselves: no new time base either.
        for t in [500, 400, 300, 200] {
            assert_eq!(s.out_of_order(t, accepted, 3), None);
        }
        // In order, 10 apart: the third completes the run, which started
        // a period after the last accepted scan (200 = 2000 + 10 + step),
        // and the run starts over.
        assert_eq!(s.out_of_order(210, accepted, 3), None);
        assert_eq!(s.out_of_order(220, accepted, 3), Some(200 - 2_010));
        assert_eq!(s.out_of_order(230, accepted, 3), None);
    }
}
