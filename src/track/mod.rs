//! `SensorTrack`: everything one LiDAR needs, owned by one thread in the
//! daemon and driven scan by scan offline. Reads as the method:
//! preprocess → predict → register on the GPIS field → update the motion
//! model and the ground → (every `map_update_interval_s`) update the map.

use crate::attitude::{AttitudeTrack, VerticalPose};
use crate::geometry::{iso_from_xyzrpy, PoseDeg, Se2};
use crate::gpis::map::{GpisMap, MapConfig, MapStats};
use crate::icp::Target;
use crate::kinematics::{KinematicConfig, KinematicModel};
use crate::odometry::{register, OdometryConfig};
use crate::preprocess::ground::GroundEstimate;
use crate::preprocess::{PreprocessConfig, Preprocessed, Preprocessor, ScanRejected};
use crate::scan::{DropCounts, Point};
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};

mod ground_lock;
use ground_lock::GROUND_WINDOW;
pub use ground_lock::{agrees_with_level, LEVEL_GATE};

/// Per-sensor settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackConfig {
    /// Preprocessing.
    pub preprocess: PreprocessConfig,
    /// GPIS map.
    pub map: MapConfig,
    /// Odometry.
    pub odometry: OdometryConfig,
    /// Time between map updates (s); the paper updates at 1 Hz.
    pub map_update_interval_s: f64,
    /// A registration with fewer inliers than this updates the map early...
    pub min_map_inliers: usize,
    /// ...but not more often than this (s).
    pub map_update_min_interval_s: f64,
    /// The vehicle's no-sideways-slip prior, learned from the track.
    pub kinematic: KinematicConfig,
}

impl Default for TrackConfig {
    fn default() -> Self {
        TrackConfig {
            preprocess: PreprocessConfig::default(),
            map: MapConfig::default(),
            odometry: OdometryConfig::default(),
            map_update_interval_s: 1.0,
            min_map_inliers: 300,
            map_update_min_interval_s: 0.2,
            kinematic: KinematicConfig::default(),
        }
    }
}

/// Why a scan produced no update.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ScanDropped {
    /// The stamp is not after the previous scan's.
    #[error("stamp {stamp_ns} is not after the previous scan's {last_ns}")]
    OutOfOrder {
        /// This scan's stamp.
        stamp_ns: u64,
        /// The previous accepted stamp.
        last_ns: u64,
    },
    /// Preprocessing rejected the whole scan.
    #[error(transparent)]
    Rejected(#[from] ScanRejected),
}

/// How the pose of a scan was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseSource {
    /// The first scan: the origin of the odometry frame.
    Origin,
    /// Registered on the GPIS field.
    Registered,
    /// Registration failed; the constant-velocity prediction was used.
    Predicted,
}

/// One scan's result, the message a `SensorTrack` hands to the monitor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackUpdate {
    /// Scan stamp (ns).
    pub stamp_ns: u64,
    /// Planar pose of the levelled sensor frame in the odometry frame, at
    /// the scan's stamp.
    pub pose: Se2,
    /// The pose at the time the scan's de-skewed BEV points are expressed
    /// at (the middle of the sweep; `pose` for scans without point times).
    pub scan_pose: Se2,
    /// Its covariance (x, y, yaw).
    pub cov: Matrix3<f64>,
    /// This scan's ground estimate, when the ground was seen.
    pub ground: Option<GroundEstimate>,
    /// A plane was fitted but disagreed with the established attitude (and
    /// `ground` is None): its height, roll and pitch (m, rad). Where the
    /// fits as a whole lie says whether the attitude is to be trusted
    /// (`calibrate`).
    pub ground_rejected: Option<[f64; 3]>,
    /// The smoothed attitude used to level the scan.
    pub level: GroundEstimate,
    /// Height, roll and pitch in the odometry frame (`crate::attitude`).
    pub vertical: VerticalPose,
    /// How the pose was obtained.
    pub source: PoseSource,
    /// BEV points of the scan.
    pub bev_points: u32,
    /// Points within the field's inlier band after registration.
    pub inliers: u32,
    /// Gauss–Newton iterations.
    pub iterations: u32,
}

/// Counters of one track.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TrackCounters {
    /// Scans accepted.
    pub scans: u64,
    /// Scans dropped (out of order, empty, oversized).
    pub dropped_scans: u64,
    /// Invalid points dropped, by reason.
    pub invalid_points: DropCounts,
    /// Scans whose registration failed (pose predicted).
    pub predicted: u64,
    /// Map updates.
    pub map_updates: u64,
    /// Registrations that needed the wide-basin ICP.
    pub recoveries: u64,
    /// Ground estimates rejected as inconsistent with the smoothed attitude.
    pub ground_outliers: u64,
    /// Times the map was restarted after the track was lost.
    pub map_resets: u64,
}

/// Odometry, ground and map of one sensor.
#[derive(Debug)]
pub struct SensorTrack {
    /// Sensor name.
    pub name: String,
    cfg: TrackConfig,
    pre: Preprocessor,
    map: GpisMap,
    scratch: Preprocessed,
    qbuf: Vec<f64>,
    /// The pose at the last scan's reference time (see `TrackUpdate::scan_pose`).
    scan_pose: Se2,
    /// That reference time, in seconds after the last stamp.
    last_t_ref: f64,
    /// Body-frame velocity (vx, vy, ω) per second, between the last two
    /// scans' reference times: the motion prediction and the next de-skew.
    vel: Vector3<f64>,
    last_stamp: Option<u64>,
    last_map_stamp: Option<u64>,
    /// Where the ground is searched for: the nominal mounting, never the
    /// lock (see step 4 of `process`).
    prior: GroundEstimate,
    /// The levelling attitude: the median of the recent accepted fits.
    level: GroundEstimate,
    level0: Option<GroundEstimate>,
    counters: TrackCounters,
    /// The map's surface points as an ICP target, rebuilt at map updates.
    surface: Target,
    /// Running inlier fraction of good registrations.
    quality: f64,
    /// Consecutive scans without a registration.
    lost: u32,
    /// The last scan's pose was registered (not predicted, not a restart).
    last_registered: bool,
    /// The map holds de-skewed scans only (or the sensor has no point times).
    map_deskewed: bool,
    /// Scans without a ground estimate before the first one.
    no_ground: u32,
    /// Consecutive ground estimates rejected by the established median.
    ground_rejections: u32,
    /// Recent accepted ground estimates.
    ground_window: heapless::HistoryBuf<GroundEstimate, GROUND_WINDOW>,
    /// How this sensor moves with the vehicle (its sideways axis, its lever).
    kinematic: KinematicModel,
    /// Height and attitude in the odometry frame.
    attitude: AttitudeTrack,
    /// Start (pose, seconds since) of the run of well-registered steps the
    /// kinematic fit learns its next velocity over (`LEARN_SPAN_S`).
    learn_from: Option<(Se2, f64)>,
}

/// Least time a velocity the kinematic fit learns from spans (s). A
/// step's velocity is its pose change over its length, so its noise
/// grows with the scan rate: at 20 Hz a registration's yaw error of 0.5°
/// reads as a 10°/s "turn", and the yaw error's sideways partner (the
/// pose pivots about structure tens of metres out) taught a 70° rear
/// track, still blind at the start of the drive, a lever of −18 m; in the
/// first real turn the prior then held it 12 m/s sideways (46 % drift; 1.3 %
/// at 10 Hz). Over a span of at least this the noise is a 10 Hz step's at
/// any rate; at 10 Hz and slower every step spans it.
const LEARN_SPAN_S: f64 = 0.075;

/// Consecutive unregistered scans after which the map restarts.
const LOST_RESET_SCANS: u32 = 5;

/// How far a recovered pose may sit from the motion prediction beyond
/// what `MAX_ACCEL` explains (m): the prediction's own error at a turn's
/// onset (a 2.8 m lever × a yaw-rate step of 40°/s over 0.1 s is 0.2 m).
const RECOVERY_SLACK_M: f64 = 0.3;

/// A road vehicle's acceleration bound (m/s², about 1 g).
const MAX_ACCEL: f64 = 10.0;

/// Where one scan was placed, and how.
#[derive(Debug, Clone, Copy)]
struct Fix {
    pose: Se2,
    cov: Matrix3<f64>,
    source: PoseSource,
    /// The registration's inliers and iterations (0 when not registered).
    inliers: u32,
    iterations: u32,
    /// The kinematic prior the registration used.
    kin: Option<crate::kinematics::StepPrior>,
}

impl Fix {
    /// The first scan: the origin of the odometry frame.
    fn origin() -> Fix {
        Fix {
            pose: Se2::IDENTITY,
            cov: Matrix3::zeros(),
            source: PoseSource::Origin,
            inliers: 0,
            iterations: 0,
            kin: None,
        }
    }
}

impl SensorTrack {
    /// A track for a sensor mounted at `nominal` (its pose in the vehicle
    /// frame), which says where to search for the ground: the vehicle
    /// frame's origin is taken to be on the ground (the search widens when
    /// it finds none there).
    pub fn new(name: &str, nominal: &PoseDeg, cfg: TrackConfig) -> Self {
        let prior = GroundEstimate::prior(nominal.z, nominal.roll_deg.to_radians(), nominal.pitch_deg.to_radians());
        SensorTrack {
            name: name.to_string(),
            pre: Preprocessor::new(cfg.preprocess),
            map: GpisMap::new(cfg.map),
            scratch: Preprocessed::default(),
            qbuf: Vec::new(),
            scan_pose: Se2::IDENTITY,
            last_t_ref: 0.0,
            vel: Vector3::zeros(),
            last_stamp: None,
            last_map_stamp: None,
            prior,
            level: prior,
            level0: None,
            counters: TrackCounters::default(),
            surface: Target::new(Vec::new(), Vec::new()),
            quality: 0.0,
            ground_window: heapless::HistoryBuf::new(),
            lost: 0,
            last_registered: false,
            map_deskewed: false,
            no_ground: 0,
            ground_rejections: 0,
            kinematic: KinematicModel::new(cfg.kinematic),
            attitude: AttitudeTrack::new(),
            learn_from: None,
            cfg,
        }
    }

    /// Processes one scan (the slice may be shared memory: it is only read).
    pub fn process(&mut self, stamp_ns: u64, scan: &[Point]) -> Result<TrackUpdate, ScanDropped> {
        let dt = self.interval_to(stamp_ns)?;
        let deskew = self.deskew_velocity(dt);
        let mut pre = self.preprocess(scan, deskew)?;
        self.counters.scans += 1;

        // 1. Predict with constant velocity; 2. register on the field.
        // Poses are estimated at each scan's reference time (mid-sweep when
        // de-skewed), so the step runs between those times.
        let step = dt + pre.t_ref - self.last_t_ref;
        let pred = self.scan_pose.compose(&along(&self.vel, step));
        let recoveries = self.counters.recoveries;
        let restart = self.restart_on_first_deskewed(&pre);
        let mut fix = if restart {
            self.restarted_at(pred)
        } else if self.map.is_empty() {
            Fix::origin()
        } else {
            self.register(&pre, pred, dt, step)
        };
        self.register_again_deskewed(&mut pre, &mut fix, deskew, pred, dt, step, restart);
        // 3. Motion model, between the scans' reference times.
        self.learn_motion(&pre, &fix, dt, step, restart, recoveries);
        let scan_pose = fix.pose;
        // The pose at the stamp, back along the velocity just measured (not
        // the de-skew's: that would feed its error back into the track).
        let pose = scan_pose.compose(&along(&self.vel, -pre.t_ref));
        self.scan_pose = scan_pose;
        self.last_t_ref = pre.t_ref;
        // 4. Ground: the fit accepted or refused by the lock.
        let (ground, ground_rejected) = self.lock_ground(pre.ground);
        // 4b. Height and attitude: the accepted fit's samples registered on
        // the ground seen before (a fit the lock refused is a roof, a wall's
        // foot or a ring's cone as often as the road). A predicted pose
        // places nothing.
        let vertical = self
            .attitude
            .update(&pose, ground.as_ref().filter(|_| fix.source != PoseSource::Predicted), &self.level);
        self.restart_lost_map();
        // 5. Map update, amortised.
        self.update_map(&pre, &scan_pose, stamp_ns, &fix);
        self.last_stamp = Some(stamp_ns);
        let upd = TrackUpdate {
            stamp_ns,
            pose,
            scan_pose,
            cov: fix.cov,
            ground,
            ground_rejected,
            level: self.level,
            vertical,
            source: fix.source,
            bev_points: pre.bev.len() as u32,
            inliers: fix.inliers,
            iterations: fix.iterations,
        };
        self.scratch = pre;
        Ok(upd)
    }

    /// The time since the last scan (s); a scan not after it is dropped.
    fn interval_to(&mut self, stamp_ns: u64) -> Result<f64, ScanDropped> {
        if let Some(last) = self.last_stamp {
            if stamp_ns <= last {
                self.counters.dropped_scans += 1;
                return Err(ScanDropped::OutOfOrder { stamp_ns, last_ns: last });
            }
        }
        Ok(self.last_stamp.map_or(0.0, |l| (stamp_ns - l) as f64 * 1e-9))
    }

    /// The velocity a scan is de-skewed with, if any.
    fn deskew_velocity(&self, dt: f64) -> Option<Vector3<f64>> {
        // No velocity before the second scan is registered: "de-skewing" the
        // second scan with zero motion would let the map restart below from
        // a skewed scan, which every later, de-skewed scan then disagrees with.
        // The raw last velocity, not a low-passed one: with scans de-skewed
        // to mid-sweep (see `Preprocessor::run`) its error no longer feeds
        // back into the pose it is measured from; a low-pass lagged in turns.
        (dt > 0.0 && dt < 0.5 && self.counters.scans >= 2).then_some(self.vel)
    }

    /// The scan preprocessed into the reused scratch buffers.
    fn preprocess(&mut self, scan: &[Point], deskew: Option<Vector3<f64>>) -> Result<Preprocessed, ScanDropped> {
        let mut pre = std::mem::take(&mut self.scratch);
        let res = self.pre.run(scan, &self.prior, &self.level, deskew, &mut pre);
        self.counters.invalid_points.merge(&pre.drops);
        if let Err(e) = res {
            self.scratch = pre;
            self.counters.dropped_scans += 1;
            return Err(e.into());
        }
        Ok(pre)
    }

    /// Restarts the map at the first de-skewed scan (true).
    fn restart_on_first_deskewed(&mut self, pre: &Preprocessed) -> bool {
        // The first map of a sensor with per-point times was built before
        // any velocity was known, i.e. from skewed scans (0.8 m across the
        // cut at 8 m/s); a de-skewed scan registered on it lands off by up
        // to that, and the velocity, the next de-skew and the map with it.
        // So at the first de-skewed scan the map restarts from it, placed by
        // the prediction, whose velocity came from consistently skewed scans.
        let restart = pre.deskewed && !self.map_deskewed && !self.map.is_empty();
        if restart {
            self.map.clear();
            self.surface = Target::new(Vec::new(), Vec::new());
            self.last_map_stamp = None;
            self.attitude.reset();
        }
        if pre.deskewed {
            self.map_deskewed = true;
        }
        restart
    }

    /// The pose of a scan the map restarted from: the prediction.
    fn restarted_at(&self, pred: Se2) -> Fix {
        let o = &self.cfg.odometry;
        let (sm, sr) = (o.prior_sigma_m, o.prior_sigma_deg.to_radians());
        // Not a failed registration: a deliberate step of the motion
        // model, with its uncertainty (pairs across it weigh little).
        Fix {
            pose: pred,
            cov: Matrix3::from_diagonal(&Vector3::new(sm * sm, sm * sm, sr * sr)),
            source: PoseSource::Registered,
            ..Fix::origin()
        }
    }

    /// Registers the scan on the field from the prediction, with the
    /// wide-basin recovery when the field's basin was lost; the prediction
    /// when nothing registered.
    fn register(&mut self, pre: &Preprocessed, pred: Se2, dt: f64, step: f64) -> Fix {
        // No velocity yet (the second scan, or after a gap): no prior.
        let pw = if self.counters.scans <= 2 || dt >= 1.0 { 0.0 } else { 1.0 };
        // The prior holds a step from a pose the scans placed: after a
        // predicted one, the pose to recover to is off by what the
        // prediction missed, sideways too, and the prior would hold
        // the recovery back (a sparse front blind for a second in a turn
        // lost its map).
        let kin = (pw > 0.0 && self.last_registered)
            .then(|| self.kinematic.prior(self.scan_pose, step, &self.vel))
            .flatten();
        let mut reg = register(
            &self.map,
            &pre.bev,
            pred,
            pred,
            pw,
            kin.as_ref(),
            &self.cfg.odometry,
            &mut self.qbuf,
        );
        let frac = |r: &Option<crate::odometry::Registration>| r.map_or(0.0, |r| r.inliers as f64 / pre.bev.len().max(1) as f64);
        // Before the first velocity estimate the prediction is a guess: use the wide basin too.
        // A registration that failed outright needs it most (after a map
        // restart the quality is 0, and "below 0.6 of it" never held).
        if reg.is_none() || frac(&reg) < 0.6 * self.quality || self.counters.scans <= 2 {
            reg = self.recover(pre, pred, pw, dt, reg);
        }
        let f = frac(&reg);
        self.quality = if self.quality == 0.0 { f } else { 0.9 * self.quality + 0.1 * f };
        match reg {
            Some(r) => {
                self.lost = 0;
                Fix {
                    pose: r.pose,
                    cov: r.cov,
                    source: PoseSource::Registered,
                    inliers: r.inliers as u32,
                    iterations: r.iterations,
                    kin,
                }
            }
            None => {
                self.counters.predicted += 1;
                // A scan with too few points to register says nothing
                // about the map (open land, a blocked view): only a
                // scan that could have registered and did not counts
                // toward restarting the map.
                if pre.bev.len() >= 2 * self.cfg.odometry.min_points {
                    self.lost += 1;
                }
                Fix {
                    pose: pred,
                    cov: Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 0.01)),
                    source: PoseSource::Predicted,
                    kin,
                    ..Fix::origin()
                }
            }
        }
    }

    /// The wide-basin recovery: an ICP on the map's surface points, then
    /// the field again from there; `reg` (the field's own answer) unless
    /// the recovery explains more of the scan.
    fn recover(
        &mut self,
        pre: &Preprocessed,
        pred: Se2,
        pw: f64,
        dt: f64,
        reg: Option<crate::odometry::Registration>,
    ) -> Option<crate::odometry::Registration> {
        let frac = |r: &Option<crate::odometry::Registration>| r.map_or(0.0, |r| r.inliers as f64 / pre.bev.len().max(1) as f64);
        // Lost the field's basin (a sharp change of yaw rate, a gap):
        // a wide-basin ICP on the map's surface points, then the field again.
        self.counters.recoveries += 1;
        let src: Vec<nalgebra::Vector2<f64>> = pre.bev.iter().step_by((pre.bev.len() / 600).max(1)).map(|b| b.p).collect();
        if let Some(c) = self.surface.align(&src, None, pred, &[3.0, 2.0, 1.2, 0.7, 0.4], 4, 0.2) {
            // Without the kinematic prior: a recovery is a jump the
            // steps before it did not make.
            let again = register(&self.map, &pre.bev, c.pose, pred, pw, None, &self.cfg.odometry, &mut self.qbuf);
            // A few more inliers are not enough far from the motion
            // prediction: where new structure enters a sparse view, a
            // pose a metre off can explain a little more of the scan
            // than the right one. Within what a hard manoeuvre explains
            // (1 g over the interval, plus the prediction's slack) more
            // is enough; beyond it the recovery must explain twice as
            // much (a track whose field registration failed outright
            // recovers on 0.4–1.0 against 0–0.2).
            let near = |r: &crate::odometry::Registration| {
                let d = pred.inverse().compose(&r.pose);
                pw == 0.0 || d.x.hypot(d.y) <= RECOVERY_SLACK_M + 0.5 * MAX_ACCEL * dt * dt
            };
            let (fa, fr) = (frac(&again), frac(&reg));
            if fa > fr && again.as_ref().is_some_and(|a| near(a) || fa >= 2.0 * fr) {
                return again;
            }
        }
        reg
    }

    /// Second pass for swept scans: de-skewed again with this scan's own
    /// velocity, and registered from the pose just found.
    #[allow(clippy::too_many_arguments)]
    fn register_again_deskewed(
        &mut self,
        pre: &mut Preprocessed,
        fix: &mut Fix,
        deskew: Option<Vector3<f64>>,
        pred: Se2,
        dt: f64,
        step: f64,
        restart: bool,
    ) {
        // The de-skew used the last velocity, which lags this sweep by a
        // scan and a half; in a turn's entry that bends the scan, and the
        // bend becomes odometry error (the hand-eye reads it as lever arm).
        // The pose just found gives this scan's own velocity (half a scan of
        // lag). A third pass did not help, and each costs a registration.
        let (Some(v0), PoseSource::Registered, false) = (deskew, fix.source, restart) else {
            return;
        };
        if !pre.deskewed || step <= 0.0 {
            return;
        }
        let v = velocity(&self.scan_pose, &fix.pose, step);
        // What the new velocity moves a point at the sweep's end (half a
        // period away, 50 m out): below a few millimetres, the
        // registration's own precision, a second pass cannot change the pose.
        let dv = v - v0;
        let shift = 0.5 * dt * (dv.x.hypot(dv.y) + 50.0 * dv.z.abs());
        if shift <= 0.003 {
            return;
        }
        self.pre.redeskew(v, pre);
        let again = register(
            &self.map,
            &pre.bev,
            fix.pose,
            pred,
            1.0,
            fix.kin.as_ref(),
            &self.cfg.odometry,
            &mut self.qbuf,
        );
        if let Some(r) = again.filter(|r| r.inliers as f64 >= 0.9 * fix.inliers as f64) {
            fix.inliers = r.inliers as u32;
            fix.iterations = r.iterations;
            (fix.pose, fix.cov) = (r.pose, r.cov);
        } else {
            // The map must get the points the pose was found with.
            self.pre.redeskew(v0, pre);
        }
    }

    /// The constant velocity for the next prediction, and what the
    /// kinematic model learns from a step the scan pinned down.
    fn learn_motion(&mut self, pre: &Preprocessed, fix: &Fix, dt: f64, step: f64, restart: bool, recoveries: u64) {
        if dt > 0.0 && dt < 1.0 && step > 0.0 {
            self.vel = velocity(&self.scan_pose, &fix.pose, step);
            // Only a step the scan pinned down teaches how the sensor moves
            // with the vehicle: not the wide-basin recovery's, not a
            // predicted or restarted one, not one that explains less than
            // half of its scan (a sparse front's step on a fifth of its
            // points turned at −25°/s, and taught the lever that).
            let explained = fix.inliers as usize >= (pre.bev.len() / 2).max(3 * self.cfg.odometry.min_points);
            if fix.source == PoseSource::Registered
                && !restart
                && self.counters.recoveries == recoveries
                && explained
                && self.last_registered
            {
                let (from, span) = self.learn_from.map_or((self.scan_pose, step), |(p, s)| (p, s + step));
                if span >= LEARN_SPAN_S {
                    self.kinematic.learn(&velocity(&from, &fix.pose, span), span);
                    self.learn_from = None;
                } else {
                    self.learn_from = Some((from, span));
                }
            } else {
                self.learn_from = None;
            }
        } else {
            self.vel = Vector3::zeros();
            self.learn_from = None;
        }
        self.last_registered = fix.source == PoseSource::Registered && !restart && fix.inliers > 0;
    }

    /// A map that no scan registers on any more (a long gap, a scene
    /// change) is restarted from here rather than followed blindly.
    fn restart_lost_map(&mut self) {
        if self.lost >= LOST_RESET_SCANS {
            self.map.clear();
            self.surface = Target::new(Vec::new(), Vec::new());
            self.last_map_stamp = None;
            self.quality = 0.0;
            self.lost = 0;
            self.counters.map_resets += 1;
            self.attitude.reset();
        }
    }

    /// The scan into the map at the configured rate; sooner when the field
    /// covers too little of the scan (a sparse scene, new structure
    /// entering at the sides): waiting a second there is how a track gets lost.
    fn update_map(&mut self, pre: &Preprocessed, scan_pose: &Se2, stamp_ns: u64, fix: &Fix) {
        let since = self.last_map_stamp.map_or(f64::INFINITY, |l| (stamp_ns - l) as f64 * 1e-9);
        let starved = (fix.inliers as usize) < self.cfg.min_map_inliers && since >= self.cfg.map_update_min_interval_s;
        let due = since >= self.cfg.map_update_interval_s - 1e-6 || starved;
        if due && (fix.source != PoseSource::Predicted || self.map.is_empty()) {
            self.map.integrate(&pre.bev, scan_pose);
            let sp = self.map.surface_points(0.1, 1);
            self.surface = Target::new(sp.iter().map(|s| s.p).collect(), sp.iter().map(|s| s.n).collect());
            self.last_map_stamp = Some(stamp_ns);
            self.counters.map_updates += 1;
        }
    }

    /// The 6-DoF sensor pose of an update in the odometry frame: planar
    /// odometry for x, y, yaw; the attitude track for z, roll and pitch.
    ///
    /// The frame is the first scan's levelled frame (z along the ground's
    /// normal, origin at the sensor), not its sensor frame: the first pose
    /// carries the sensor's tilt over the ground. In a tilted sensor's own
    /// frame the planar motion is tilted as well, so its x–y projection is
    /// not the motion (a sensor pitched 10° across its travel read 1.6 %
    /// short and 1.8° off in heading after a 90° turn).
    pub fn pose3d(&self, u: &TrackUpdate) -> Isometry3<f64> {
        let v = &u.vertical;
        iso_from_xyzrpy(u.pose.x, u.pose.y, v.z, 0.0, 0.0, u.pose.theta)
            * Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_rotation_matrix(&v.tilt()))
    }

    /// The BEV points of the last processed scan (levelled sensor frame).
    pub fn last_bev(&self) -> &[crate::preprocess::bev::BevPoint] {
        &self.scratch.bev
    }

    /// The map (for surface extraction and inspection).
    pub fn map(&self) -> &GpisMap {
        &self.map
    }

    /// Map counters.
    pub fn map_stats(&self) -> MapStats {
        self.map.stats()
    }

    /// Track counters.
    pub fn counters(&self) -> TrackCounters {
        self.counters
    }
}

/// The body velocity (vx, vy, ω) that carries `from` to `to` in `step`
/// seconds: the twist (the SE(2) log), not the chord over the step. The
/// chord of a turn has a lateral part, v·θ/2 (0.19 m/s at 8 m/s and
/// 26°/s over 0.1 s), that the de-skew would turn into a shear of the scan.
fn velocity(from: &Se2, to: &Se2, step: f64) -> Vector3<f64> {
    let (vx, vy, w) = from.inverse().compose(to).log();
    Vector3::new(vx, vy, w) / step
}

/// The motion a body velocity (vx, vy, ω) makes in `t` seconds (negative:
/// back in time): the SE(2) exponential, `velocity`'s inverse.
fn along(v: &Vector3<f64>, t: f64) -> Se2 {
    Se2::exp(v.x * t, v.y * t, v.z * t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_velocity_of_a_turn_is_its_twist() {
        // 8 m/s at 26°/s for 0.1 s: an arc. The chord over it has a
        // sideways part of v·θ/2 (0.19 m/s); the twist has none.
        let v = Vector3::new(8.0, 0.0, 26f64.to_radians());
        let from = Se2::new(3.0, -2.0, 0.7);
        let to = from.compose(&along(&v, 0.1));
        let got = velocity(&from, &to, 0.1);
        assert!((got - v).norm() < 1e-9, "{got:?}");
        // And the de-skew's exponential carries it back: a round trip.
        let back = from.compose(&along(&got, 0.1));
        assert!((back.x - to.x).abs() < 1e-12 && (back.y - to.y).abs() < 1e-12 && (back.theta - to.theta).abs() < 1e-12);
    }
}
