//! The offline calibration pipeline, `selfcal calibrate`: the same
//! `SensorTrack`s the daemon runs, then, per target sensor, motion pairs →
//! hand-eye with excitation → vertical from the ground → (when excited)
//! map-level refinement → an honest status.

use crate::error::{Error, Result};
use crate::geometry::{iso_from_xyzrpy, se2_of_iso, tilt_rotation, PoseDeg, Se2};
use crate::gpis::cell::SurfacePoint;
use crate::handeye::clock::{clock_offset, shifted, ClockConfig, ClockOffset};
use crate::handeye::pairs::{pose_at, travelled};
use crate::handeye::{motion_pairs, solve, Excitation, HandEyeConfig, HandEyeSolution, PairConfig, PairStats, TrajSample};
use crate::preprocess::ground::GroundEstimate;
use crate::recording::Recording;
use crate::refine::{refine, RefineConfig, RefineSide, ScanSample, SurfaceSnapshot};
use crate::track::{PoseSource, SensorTrack, TrackConfig};
use crate::vertical::{summarize, GroundSummary};
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

/// Which estimator produces the planar part.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Hand-eye, then map-level ICP + GPIS-field refinement.
    Full,
    /// Hand-eye on the motion only.
    Handeye,
    /// Baseline: accumulate each sensor's raw BEV points with its odometry, ICP the two clouds.
    BevIcp,
}

/// The calibration status of `recording-format.md`.
/// The aliases read the daemon states saved with the names' Rust spelling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Every DoF determined, residuals consistent.
    #[serde(alias = "Converged")]
    Converged,
    /// The motion did not determine some DoF (see `observable`).
    #[serde(alias = "InsufficientExcitation")]
    InsufficientExcitation,
    /// Odometry or ground could not be established (too little structure).
    #[serde(alias = "DegenerateScene")]
    DegenerateScene,
    /// The estimate is inconsistent with the data.
    #[serde(alias = "Diverged")]
    Diverged,
}

/// All calibration settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationConfig {
    /// Per-sensor pipeline.
    pub track: TrackConfig,
    /// Motion pairs.
    pub pairs: PairConfig,
    /// Hand-eye.
    pub handeye: HandEyeConfig,
    /// Refinement.
    pub refine: RefineConfig,
    /// The target's clock against the reference's.
    pub clock: ClockConfig,
    /// Seconds between surface snapshots for the refinement.
    pub snapshot_interval_s: f64,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        CalibrationConfig {
            track: TrackConfig::default(),
            pairs: PairConfig::default(),
            handeye: HandEyeConfig::default(),
            refine: RefineConfig::default(),
            clock: ClockConfig::default(),
            snapshot_interval_s: 5.0,
        }
    }
}

/// Per-DoF flags.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Observability {
    /// x determined.
    pub x: bool,
    /// y determined.
    pub y: bool,
    /// z determined (the ground was seen by both sensors).
    pub z: bool,
    /// roll determined.
    pub roll: bool,
    /// pitch determined.
    pub pitch: bool,
    /// yaw determined.
    pub yaw: bool,
}

/// Diagnostics that come with a result.
#[derive(Debug, Clone, Serialize)]
pub struct Details {
    /// Estimator used.
    pub method: Method,
    /// Per-DoF observability.
    pub observable: Observability,
    /// Hand-eye excitation metrics.
    pub excitation: Option<Excitation>,
    /// Motion-pair counters.
    pub pairs: PairStats,
    /// Hand-eye χ²/dof.
    pub handeye_chi2_dof: Option<f64>,
    /// How late the target's stamps run against the reference's, from the
    /// two tracks' rotations; where `applied`, the target's stamps were
    /// corrected by it before the pairs, the vertical and the refinement.
    pub clock_offset: Option<ClockOffset>,
    /// The hand-eye's own X (levelled frames) and its conservative σ.
    pub handeye_estimate: Option<PlanarEstimate>,
    /// The map-level refinement's own X and σ (batch means), accepted or
    /// not: what `full` fused with the hand-eye, or refused.
    pub refinement_estimate: Option<PlanarEstimate>,
    /// Whether the map-level refinement was run and accepted.
    pub refinement: RefineOutcome,
    /// Scans the refinement localised (both directions).
    pub refine_scans: usize,
    /// Reference sensor's ground over the drive.
    pub ground_reference: Option<GroundSummary>,
    /// Target sensor's ground over the drive.
    pub ground_target: Option<GroundSummary>,
    /// Scans whose registration failed, per sensor (reference, target).
    pub predicted_scans: (u64, u64),
    /// Whether each sensor (reference, target) saw its ground on the
    /// vehicle's path; z, roll and pitch need both.
    pub ground_on_path: (bool, bool),
    /// Ground fits (accepted, rejected) per sensor (reference, target);
    /// z, roll and pitch need a majority accepted on both.
    pub ground_fits: ((usize, usize), (usize, usize)),
    /// The deployed (nominal) T_ref_target the data were tested against.
    pub deployed: PoseDeg,
    /// What the data gave for every DoF, the undetermined ones included:
    /// for diagnosis, not for use (`extrinsic` carries the deployed value
    /// on those).
    pub unconstrained_estimate: PoseDeg,
    /// Full covariance of (x m, y m, yaw deg): x, y and yaw are correlated
    /// through the lever arm, which the per-DoF `std` cannot say.
    pub planar_covariance: [[f64; 3]; 3],
}

/// What became of the map-level refinement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum RefineOutcome {
    /// Not run: the motion neither determined x, y and yaw nor put them
    /// within its basin (or another method was asked for).
    #[serde(rename = "not run")]
    NotRun,
    /// Run, and refused (no answer, or inconsistent with the motion).
    #[serde(rename = "rejected")]
    Rejected,
    /// Run, consistent with the motion, and fused with it.
    #[serde(rename = "accepted")]
    Accepted,
}

impl std::fmt::Display for RefineOutcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            RefineOutcome::NotRun => "not run",
            RefineOutcome::Rejected => "rejected",
            RefineOutcome::Accepted => "accepted",
        })
    }
}

/// A planar X between the two sensors' levelled frames (not the 3-D
/// extrinsic's x, y: those differ by the levelling) with its 1-σ.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlanarEstimate {
    /// x (m).
    pub x: f64,
    /// y (m).
    pub y: f64,
    /// yaw (deg).
    pub yaw_deg: f64,
    /// σ of x (m).
    pub std_x: f64,
    /// σ of y (m).
    pub std_y: f64,
    /// σ of yaw (deg).
    pub std_yaw_deg: f64,
}

impl PlanarEstimate {
    fn new(x: &Se2, cov: &Matrix3<f64>) -> Self {
        let sd = |i: usize| cov[(i, i)].max(0.0).sqrt();
        PlanarEstimate {
            x: x.x,
            y: x.y,
            yaw_deg: x.theta.to_degrees(),
            std_x: sd(0),
            std_y: sd(1),
            std_yaw_deg: sd(2).to_degrees(),
        }
    }
}

/// The result file of `recording-format.md`, plus `details`.
#[derive(Debug, Clone, Serialize)]
pub struct CalibrationResult {
    /// Reference sensor.
    pub reference: String,
    /// Target sensor.
    pub target: String,
    /// T_ref_target.
    pub extrinsic: PoseDeg,
    /// 1-σ per DoF.
    pub std: PoseDeg,
    /// Status.
    pub status: Status,
    /// Diagnostics.
    pub details: Details,
}

/// What one sensor's pass over a drive leaves for the pair stage: the
/// offline command fills it from a recording, the daemon from its bounded
/// window of track updates.
#[derive(Debug, Clone, Default)]
pub struct SensorData {
    /// Planar odometry trajectory (levelled frame).
    pub traj: Vec<TrajSample>,
    /// Per-scan ground estimates, with their scans' stamps (ns).
    pub grounds: Vec<(u64, GroundEstimate)>,
    /// Surface snapshots: (stamp, odometry pose, zero-level points).
    /// Shared, not copied: the daemon keeps them in its window.
    pub snapshots: Vec<SurfaceSnapshot>,
    /// Scans kept for localisation in the other sensor's maps.
    pub scans: Vec<ScanSample>,
    /// The bev-icp baseline's accumulated raw cloud (empty for other methods).
    pub cloud: Vec<nalgebra::Vector2<f64>>,
    /// Scans whose registration failed.
    pub predicted: u64,
    /// Ground fits the track's established attitude rejected: height,
    /// roll, pitch (m, rad).
    pub ground_rejected: Vec<[f64; 3]>,
}

/// A sensor as the pair stage sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorInfo {
    /// Name.
    pub name: String,
    /// Deployed (nominal) extrinsic in the vehicle frame.
    pub nominal: PoseDeg,
}

/// Surface points for a snapshot: the map's zero level, thinned to 0.1 m,
/// within the refinement's radius of the sensor (the rest is never used,
/// and a snapshot's size stays bounded by the area, not by the map).
fn snapshot_surface(track: &SensorTrack, pose: &Se2, radius_m: f64) -> std::sync::Arc<Vec<SurfacePoint>> {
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

fn run_sensor(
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

/// Whether a track's ground lock is trusted: the lock (the median of the
/// fits it accepted) must be where the fits as a whole are, within the
/// levelling gate of the median of every fit, accepted or not. A lock on a
/// wrong plane has most fits on one side of it, away from it. On a rolling
/// road most far-seen fits can miss the gate, on both sides of a right lock
/// (a 0.4 m / 120 m undulation: two in three), and "most fits disagree"
/// was no test: it flagged a vertical the road model gets to a millimetre.
fn lock_trusted(d: &SensorData) -> bool {
    if d.ground_rejected.is_empty() {
        return true;
    }
    let median = |mut v: Vec<f64>| {
        v.sort_unstable_by(f64::total_cmp);
        v.get(v.len() / 2).copied()
    };
    let accepted = |i: usize| d.grounds.iter().map(move |(_, g)| [g.height, g.roll, g.pitch][i]);
    let mut lock = [0.0; 3];
    let mut all = [0.0; 3];
    for i in 0..3 {
        let Some(l) = median(accepted(i).collect()) else { return false };
        lock[i] = l;
        all[i] = median(accepted(i).chain(d.ground_rejected.iter().map(|g| g[i])).collect()).unwrap_or(l);
    }
    crate::track::agrees_with_level(&all, &GroundEstimate::prior(lock[0], lock[1], lock[2]))
}

/// The σ of a ground the track's lock is not trusted on: at least its
/// distance from the nominal mount. Most fits disagreed with the lock, so
/// the data cannot say whether the lock or the nominal is the ground; the
/// vertical is flagged, and its σ says by how much it may be off (seed 8
/// at 0.1 m range noise: a front lock 1.88 m and 3.5° off, σ 8 cm and
/// 0.23° before).
fn undecided_spread(d: &SensorData, g: GroundSummary, nominal: &PoseDeg) -> GroundSummary {
    if lock_trusted(d) {
        return g;
    }
    let [dh, dr, dp] = off_nominal(&g, nominal);
    GroundSummary {
        std_height: g.std_height.max(dh),
        std_roll: g.std_roll.max(dr),
        std_pitch: g.std_pitch.max(dp),
        ..g
    }
}

/// How far a ground summary is from the nominal mount's: |height (m)|,
/// |roll (rad)|, |pitch (rad)|.
fn off_nominal(g: &GroundSummary, nominal: &PoseDeg) -> [f64; 3] {
    let n = nominal_ground(nominal);
    [(g.height - n.height).abs(), (g.roll - n.roll).abs(), (g.pitch - n.pitch).abs()]
}

/// The road model's answer, and how far it is from the same model laid
/// along the other sensor's track.
struct RoadVertical {
    /// Solved along the reference's trajectory.
    solution: crate::road::RoadSolution,
    /// σ of T_ref_target's z (m), roll, pitch (°): the solution's own
    /// (`road_sigma`, else the fits' spread), at least what the two tracks'
    /// solutions differ by where they differ beyond their σ: the least an
    /// answer that rests on one track's odometry can claim.
    sigma: [f64; 3],
}

/// Both sensors' attitude over the road under the vehicle (`road::solve`),
/// when both saw ground: the vehicle's body point is the vehicle frame's
/// origin, placed by the reference's nominal mount (a metre off changes
/// nothing: the road bends over tens).
///
/// The model places the road each sensor saw with one track's odometry, so
/// a track that went wrong while still registering (a sensor in open land,
/// on a few dozen points) lays the road down wrong, and the jackknife
/// cannot tell: every block is laid down by the same track. The target's
/// track is independent odometry of the same drive. So the model is solved
/// along both; solved from the same samples, the two agree to a millimetre
/// and hundredths of a degree at most on every drive whose tracks hold (15
/// seeded drives), and a disagreement beyond their σ means one of them
/// does not (a slow figure-eight whose front lost its way: pitch 0.46–0.72°
/// off along the front's track at a σ of 0.14–0.26°, 0.01° off along the
/// rear's). Which one is not known, so the answer stays the reference's
/// and its σ covers the difference.
fn road_vertical(
    rs: &SensorInfo,
    r: &SensorData,
    t: &SensorData,
    x: &Se2,
    gr: &Option<GroundSummary>,
    gt: &Option<GroundSummary>,
    fits_sigma: &[f64; 3],
) -> Option<RoadVertical> {
    use crate::road::{solve, RoadSensor};
    // An untrusted lock levelled the samples by a wrong plane; the
    // summaries stand (and the vertical is flagged).
    if !(lock_trusted(r) && lock_trusted(t)) {
        return None;
    }
    let (gr, gt) = (gr.as_ref()?, gt.as_ref()?);
    let origin = level_iso(gr) * rs.nominal.to_iso().inverse() * nalgebra::Point3::origin();
    let body = nalgebra::Vector2::new(origin.x, origin.y);
    let sensors = |mount_r: Se2, mount_t: Se2| {
        [
            RoadSensor {
                grounds: &r.grounds,
                level: gr,
                mount: mount_r,
            },
            RoadSensor {
                grounds: &t.grounds,
                level: gt,
                mount: mount_t,
            },
        ]
    };
    let xi = x.inverse();
    // Side by side: the daemon's refit waits for both, and a second core
    // is usually idle (the sensor threads need a fraction of one).
    let (solution, other) = std::thread::scope(|sc| {
        let other = sc.spawn(|| solve(&t.traj, sensors(xi, Se2::IDENTITY), xi.apply(&body)));
        (solve(&r.traj, sensors(Se2::IDENTITY, *x), body), other.join().ok().flatten())
    });
    let solution = solution?;
    let v = |s: &crate::road::RoadSolution| {
        let p = PoseDeg::from_iso(&compose(x, &s.mounts[0], &s.mounts[1]));
        ([p.z, p.roll_deg, p.pitch_deg], road_sigma(x, s).unwrap_or(*fits_sigma))
    };
    let (va, sa) = v(&solution);
    let mut sigma = sa;
    if let Some((vb, sb)) = other.as_ref().map(v) {
        for i in 0..3 {
            let d = (va[i] - vb[i]).abs();
            if d > 3.0 * sa[i].hypot(sb[i]) {
                sigma[i] = sigma[i].max(d);
            }
        }
    }
    Some(RoadVertical { solution, sigma })
}

/// Floor of the road model's σ (m, °). The jackknife sees how the answer
/// moves with the data, not what the model leaves out (a bias common to
/// the ground samples of one range, the body's roll and pitch on its
/// springs): over 15 simulated drives at up to 0.1 m range noise, its
/// z-scores reached 3.7 (pitch 0.0035° at σ 0.0009°). The floor is what
/// the model is trusted to, well inside the 5 cm / 0.2° that count a
/// vertical DoF as determined.
const ROAD_SIGMA_FLOOR: [f64; 3] = [0.005, 0.02, 0.02];

/// σ of T_ref_target's z (m), roll and pitch (°) from the road model's
/// jackknife replicates: (B − 1)/B · Σ (θ_k − θ̄)², on the composed
/// extrinsic, so that what the two sensors' errors share cancels as it
/// does in the answer; at least `ROAD_SIGMA_FLOOR`. None with too few
/// replicates to say.
fn road_sigma(x: &Se2, s: &crate::road::RoadSolution) -> Option<[f64; 3]> {
    let reps: Vec<[f64; 3]> = s
        .replicates
        .iter()
        .map(|[a, b]| {
            let p = PoseDeg::from_iso(&compose(x, a, b));
            [p.z, p.roll_deg, p.pitch_deg]
        })
        .collect();
    let b = reps.len();
    if b + 1 < crate::road::JACKKNIFE_BLOCKS {
        return None;
    }
    Some([0, 1, 2].map(|i| {
        let mean = reps.iter().map(|r| r[i]).sum::<f64>() / b as f64;
        let ss: f64 = reps.iter().map(|r| (r[i] - mean).powi(2)).sum();
        ((b as f64 - 1.0) / b as f64 * ss).sqrt().max(ROAD_SIGMA_FLOOR[i])
    }))
}

/// The levelling rotation of a ground summary as an isometry (levelled ← sensor).
fn level_iso(g: &GroundSummary) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_rotation_matrix(&tilt_rotation(g.roll, g.pitch)),
    )
}

/// Without a ground estimate, the nominal extrinsic's vertical part stands
/// in for the sensor's attitude over the ground (loosely).
pub fn nominal_ground(p: &PoseDeg) -> GroundSummary {
    GroundSummary {
        height: p.z,
        roll: p.roll_deg.to_radians(),
        pitch: p.pitch_deg.to_radians(),
        std_height: 0.5,
        std_roll: 0.05,
        std_pitch: 0.05,
        n: 0,
        centroid: [0.0; 2],
    }
}

/// The sensor's axis of travel in its own levelled frame (unit, sign-free):
/// the principal direction of its per-scan translations. None when it
/// hardly moved.
pub fn motion_axis(traj: &[TrajSample]) -> Option<nalgebra::Vector2<f64>> {
    // Σ of the doubled-angle vectors: forward and reverse agree, as an axis should.
    let (mut a, mut b, mut d) = (0.0, 0.0, 0.0);
    for w in traj.windows(2).filter(|w| w[0].ok && w[1].ok) {
        let t = w[0].pose.inverse().compose(&w[1].pose).t();
        a += t.x * t.x - t.y * t.y;
        b += 2.0 * t.x * t.y;
        d += t.norm();
    }
    if d < 1.0 {
        return None;
    }
    let phi = 0.5 * b.atan2(a);
    Some(nalgebra::Vector2::new(phi.cos(), phi.sin()))
}

/// Planar X between levelled frames + vertical → T_ref_target.
pub fn compose(x: &Se2, gr: &GroundSummary, gt: &GroundSummary) -> Isometry3<f64> {
    let planar = iso_from_xyzrpy(x.x, x.y, gt.height - gr.height, 0.0, 0.0, x.theta);
    level_iso(gr).inverse() * planar * level_iso(gt)
}

/// The planar X between levelled frames implied by a 6-DoF T_ref_target.
pub fn planar_of(t: &Isometry3<f64>, gr: &GroundSummary, gt: &GroundSummary) -> Se2 {
    se2_of_iso(&(level_iso(gr) * t * level_iso(gt).inverse()))
}

/// Calibrates every sensor against the reference.
pub fn calibrate(
    rec: &Recording,
    cfg: &CalibrationConfig,
    method: Method,
    progress: &(dyn Fn(f64) + Sync),
) -> Result<Vec<CalibrationResult>> {
    let ri = rec
        .meta
        .sensor_index(&rec.meta.reference)
        .ok_or_else(|| Error::Input("reference sensor missing".into()))?;
    if rec.meta.sensors.len() < 2 {
        return Err(Error::Input("a calibration needs at least two sensors".into()));
    }
    for (i, s) in rec.scans.iter().enumerate() {
        if s.len() < 2 {
            return Err(Error::Input(format!(
                "sensor {:?} has {} scans: nothing to calibrate",
                rec.meta.sensors[i].name,
                s.len()
            )));
        }
    }
    let total: usize = rec.scans.iter().map(|s| s.len()).sum();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let tick = |_k: usize| {
        let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        if d.is_multiple_of(50) {
            progress(d as f64 / total as f64);
        }
    };
    let want_cloud = method == Method::BevIcp;
    // Sensors are independent until the pair stage: one thread each (bounded by 2 at a time).
    let runs: Vec<Result<SensorData>> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..rec.meta.sensors.len())
            .map(|si| sc.spawn(move || run_sensor(rec, si, cfg, want_cloud, &tick)))
            .collect();
        hs.into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(Error::Internal("a sensor thread panicked".into()))))
            .collect()
    });
    let runs: Vec<SensorData> = runs.into_iter().collect::<Result<_>>()?;
    let r = &runs[ri];
    let mut out = Vec::new();
    for (ti, t) in runs.iter().enumerate() {
        if ti == ri {
            continue;
        }
        let info = |i: usize| SensorInfo {
            name: rec.meta.sensors[i].name.clone(),
            nominal: rec.meta.sensors[i].nominal,
        };
        out.push(calibrate_pair(&info(ri), &info(ti), r, t, cfg, method)?);
    }
    Ok(out)
}

/// The pair stage: motion pairs → hand-eye with excitation → vertical from
/// the ground → (when every planar DoF is excited) map-level refinement,
/// accepted only when χ²-consistent with the motion → status.
pub fn calibrate_pair(
    rs: &SensorInfo,
    ts: &SensorInfo,
    r: &SensorData,
    t: &SensorData,
    cfg: &CalibrationConfig,
    method: Method,
) -> Result<CalibrationResult> {
    if r.traj.len() < 2 || t.traj.len() < 2 {
        return Err(Error::Input(format!("sensors {:?} and {:?}: too few poses", rs.name, ts.name)));
    }
    let overlap =
        r.traj.last().unwrap().stamp_ns.min(t.traj.last().unwrap().stamp_ns) as i128 - r.traj[0].stamp_ns.max(t.traj[0].stamp_ns) as i128;
    if overlap <= (cfg.pairs.interval_s * 1e9) as i128 {
        return Err(Error::Input(format!(
            "sensors {:?} and {:?} do not overlap in time",
            rs.name, ts.name
        )));
    }
    // The target's clock first: every later stage pairs the two sensors'
    // poses by stamp. (The daemon corrects the target's stamps as they
    // arrive, by the offset its longer tracks resolved: what is left here
    // is the residual.)
    let clock = if cfg.clock.enabled {
        clock_offset(&r.traj, &t.traj, &cfg.clock)
    } else {
        None
    };
    let t_on_reference_clock;
    let t = match clock {
        Some(c) if c.applied => {
            t_on_reference_clock = on_reference_clock(t, c.offset_s);
            &t_on_reference_clock
        }
        _ => t,
    };
    let nominal = rs.nominal.to_iso().inverse() * ts.nominal.to_iso();
    let (gr, gt) = (summarize(&r.grounds, travelled(&r.traj)), summarize(&t.grounds, travelled(&t.traj)));
    let gr_ = gr.unwrap_or_else(|| nominal_ground(&rs.nominal));
    let gt_ = gt.unwrap_or_else(|| nominal_ground(&ts.nominal));
    let x_nominal = planar_of(&nominal, &gr_, &gt_);

    let (pairs, pstats) = motion_pairs(&r.traj, &t.traj, x_nominal.t().norm(), &cfg.pairs);
    let he = solve(&pairs, &x_nominal, &cfg.handeye);
    let (mut refinement, mut refine_scans, mut refined) = (RefineOutcome::NotRun, 0, None);
    let (x, cov) = match (method, &he) {
        (Method::BevIcp, _) => bev_icp(r, t, &x_nominal).unwrap_or((x_nominal, Matrix3::identity())),
        (_, None) => (x_nominal, Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 0.1))),
        (Method::Handeye, Some(h)) => (h.x, h.cov),
        (Method::Full, Some(h)) => {
            let (xf, cf, how, n, rf) = refine_on_maps(h, r, t, cfg);
            (refinement, refine_scans, refined) = (how, n, rf);
            (xf, cf)
        }
    };
    let cov = cov + clock_covariance(clock.as_ref(), &r.traj);
    // σ of z, roll, pitch (m, °, °) from the spread of the per-scan fits
    // over the road patches seen: what stands when the road model does not
    // run (the road model's mounts keep the summaries' σ, and it runs only
    // on trusted locks, so the spread is the same for either).
    let fits_sigma = {
        let (gr, gt) = (undecided_spread(r, gr_, &rs.nominal), undecided_spread(t, gt_, &ts.nominal));
        [
            gr.std_height.hypot(gt.std_height),
            gr.std_roll.hypot(gt.std_roll).to_degrees(),
            gr.std_pitch.hypot(gt.std_pitch).to_degrees(),
        ]
    };
    let road = road_vertical(rs, r, t, &x, &gr, &gt, &fits_sigma);
    let (gr_, gt_) = road.as_ref().map_or((gr_, gt_), |s| (s.solution.mounts[0], s.solution.mounts[1]));
    let t_rt = compose(&x, &gr_, &gt_);
    let vsig = road.as_ref().map_or(fits_sigma, |s| s.sigma);
    let ex = he.map(|h| h.excitation);
    // The excitation's flags, re-judged on the σ that is reported (a
    // refused refinement widens it).
    let planar_sigma = [
        cov[(0, 0)].max(0.0).sqrt(),
        cov[(1, 1)].max(0.0).sqrt(),
        cov[(2, 2)].max(0.0).sqrt().to_degrees(),
    ];
    let judged = crate::handeye::solve::determined(&planar_sigma, &cfg.handeye);
    // A DoF is determined by the motion's excitation, or by an accepted
    // refinement on the maps; either way within the σ that is reported.
    let refined_ok = refinement == RefineOutcome::Accepted;
    let obs = ex.map_or([false; 3], |e| {
        [0, 1, 2].map(|i| (e.observable[i] || refined_ok) && (method != Method::Full || judged[i]))
    });
    let cov = undetermined_widened(&cov, &x, &x_nominal, &obs);
    let (observable, ground_on_path) = observability((rs, r, &gr), (ts, t, &gt), &obs, &vsig);
    // The baseline has no uncertainty of its own worth the name: hold it
    // against the motion, and call a disagreement what it is.
    let baseline_off = method == Method::BevIcp
        && he.is_some_and(|h| {
            let d = Vector3::new(x.x - h.x.x, x.y - h.x.y, crate::geometry::wrap_angle(x.theta - h.x.theta));
            (h.cov + cov)
                .try_inverse()
                .is_none_or(|si| (d.transpose() * si * d)[0] > cfg.refine.chi2_accept)
        });
    // Either sensor lost its track on a fifth of the scans, or the two
    // odometries disagree in rotation on most pairs (a sparse scene's
    // occasional bad step is gated and survived, a quarter of the pairs
    // rejected still calibrates to centimetres; most is not): the scene
    // does not constrain the motion (one wall, open land), whatever the
    // solver makes of what is left.
    let lost = (r.predicted + t.predicted) as usize * 5 > r.traj.len() + t.traj.len();
    let disagree = pstats.rotation_rejected > pstats.pairs;
    let status = if pairs.len() < cfg.handeye.min_pairs || lost || disagree {
        Status::DegenerateScene
    } else if baseline_off || he.is_some_and(|h| h.chi2_dof > 25.0) {
        Status::Diverged
    } else if !(observable.x && observable.y && observable.yaw && observable.z && observable.roll && observable.pitch) {
        Status::InsufficientExcitation
    } else {
        Status::Converged
    };
    let rad = |v: f64| v.max(0.0).sqrt().to_degrees();
    let std = PoseDeg {
        x: cov[(0, 0)].max(0.0).sqrt(),
        y: cov[(1, 1)].max(0.0).sqrt(),
        z: vsig[0],
        roll_deg: vsig[1],
        pitch_deg: vsig[2],
        yaw_deg: rad(cov[(2, 2)]),
    };
    let unconstrained = PoseDeg::from_iso(&t_rt);
    let (extrinsic, std) = deployed_where_undetermined(&unconstrained, &std, &PoseDeg::from_iso(&nominal), &observable);
    Ok(CalibrationResult {
        reference: rs.name.clone(),
        target: ts.name.clone(),
        extrinsic,
        std,
        status,
        details: Details {
            method,
            observable,
            excitation: ex,
            pairs: pstats,
            handeye_chi2_dof: he.map(|h| h.chi2_dof),
            clock_offset: clock,
            handeye_estimate: he.map(|h| PlanarEstimate::new(&h.x, &h.cov)),
            refinement_estimate: refined,
            refinement,
            refine_scans,
            ground_reference: gr,
            ground_target: gt,
            predicted_scans: (r.predicted, t.predicted),
            ground_on_path,
            ground_fits: (
                (r.grounds.len(), r.ground_rejected.len()),
                (t.grounds.len(), t.ground_rejected.len()),
            ),
            deployed: PoseDeg::from_iso(&nominal),
            unconstrained_estimate: unconstrained,
            planar_covariance: {
                let d = Vector3::new(1.0, 1.0, 1f64.to_degrees());
                let c = Matrix3::from_fn(|i, j| cov[(i, j)] * d[i] * d[j]);
                [0, 1, 2].map(|i| [0, 1, 2].map(|j| c[(i, j)]))
            },
        },
    })
}

/// The estimate as it may be used: each DoF the data did not determine
/// keeps the deployed value, its σ at least how far the data's guess is
/// from it (a consumer that reads `extrinsic` and ignores `observable`
/// must not get 30 cm of a guessed z).
fn deployed_where_undetermined(estimate: &PoseDeg, std: &PoseDeg, deployed: &PoseDeg, observable: &Observability) -> (PoseDeg, PoseDeg) {
    let o = [
        observable.x,
        observable.y,
        observable.z,
        observable.roll,
        observable.pitch,
        observable.yaw,
    ];
    let (e, s, d) = (estimate.to_array(), std.to_array(), deployed.to_array());
    let mut value = e;
    let mut sigma = s;
    for i in 0..6 {
        if !o[i] {
            let off = if i >= 3 {
                crate::geometry::wrap_angle((e[i] - d[i]).to_radians()).to_degrees()
            } else {
                e[i] - d[i]
            };
            value[i] = d[i];
            sigma[i] = s[i].max(off.abs());
        }
    }
    (PoseDeg::from_array(value), PoseDeg::from_array(sigma))
}

/// The planar covariance a clock adds: a timing error places the target
/// along the reference's travel by the distance driven in it. A corrected
/// clock is known to its σ; one left alone may still be off by the offset
/// the data point to but could not resolve (a few turns: +19.9 ± 135 ms on
/// a 51 s daemon window of a rear 20 ms late, whose x then converged
/// 8.6 cm off at σ 2.5 cm), and a clock resolved near zero adds its
/// fraction of a millisecond.
fn clock_covariance(clock: Option<&ClockOffset>, reference: &[TrajSample]) -> Matrix3<f64> {
    let (Some(c), Some(u), Some(first), Some(last)) = (clock, motion_axis(reference), reference.first(), reference.last()) else {
        return Matrix3::zeros();
    };
    let span_s = (last.stamp_ns - first.stamp_ns) as f64 * 1e-9;
    let along = travelled(reference) / span_s.max(1e-3) * if c.applied { c.std_s } else { c.offset_s.abs() };
    let a = along * along;
    Matrix3::new(a * u.x * u.x, a * u.x * u.y, 0.0, a * u.x * u.y, a * u.y * u.y, 0.0, 0.0, 0.0, 0.0)
}

/// A sensor's data with every stamp moved back by `offset_s` (its clock
/// runs that much late).
fn on_reference_clock(d: &SensorData, offset_s: f64) -> SensorData {
    let mut d = d.clone();
    for s in &mut d.traj {
        s.stamp_ns = shifted(s.stamp_ns, offset_s);
    }
    for (t, _) in &mut d.grounds {
        *t = shifted(*t, offset_s);
    }
    for (t, _, _) in &mut d.snapshots {
        *t = shifted(*t, offset_s);
    }
    for s in &mut d.scans {
        s.stamp_ns = shifted(s.stamp_ns, offset_s);
    }
    d
}

/// Map-level refinement (gpis-digest §8) of an excited hand-eye estimate:
/// each sensor's scans localised in the other's maps, accepted only when
/// consistent with the motion, then fused with it. Returns the estimate,
/// its covariance, what became of the refinement, the scans used, and the
/// refinement's own estimate and covariance.
fn refine_on_maps(
    h: &HandEyeSolution,
    r: &SensorData,
    t: &SensorData,
    cfg: &CalibrationConfig,
) -> (Se2, Matrix3<f64>, RefineOutcome, usize, Option<PlanarEstimate>) {
    // Map geometry is what rescues a short or gentle drive: where the
    // motion did not determine the lever arm, but put it within the
    // alignment's basin, the maps decide (and the χ² test below still
    // holds them to the motion).
    let sd = |i: usize| h.cov[(i, i)].max(0.0).sqrt();
    let in_basin =
        sd(0) <= cfg.refine.basin_sigma_m && sd(1) <= cfg.refine.basin_sigma_m && sd(2).to_degrees() <= cfg.refine.basin_sigma_deg;
    if !(h.excitation.observable.iter().all(|o| *o) || in_basin) {
        return (h.x, h.cov, RefineOutcome::NotRun, 0, None);
    }
    fn side(d: &SensorData) -> RefineSide<'_> {
        RefineSide {
            traj: &d.traj,
            scans: &d.scans,
            snapshots: &d.snapshots,
        }
    }
    let Some(rf) = refine(&side(r), &side(t), &h.x, &cfg.track.map, &cfg.refine) else {
        return (h.x, h.cov, RefineOutcome::Rejected, 0, None);
    };
    let (xr, cr) = (rf.x, rf.cov);
    // Its error, as its consistency test and the reported σ take it: never
    // below the floor in x and y (an error all its scans share does not
    // average out, and batch means cannot see it). Its weight in the fusion
    // below stays its batch means: the estimate does not move.
    let floor = cfg.refine.sigma_floor_m;
    let cr_err = widened_to(&cr, &Vector3::new(floor, floor, 0.0));
    let own = Some(PlanarEstimate::new(&xr, &cr_err));
    let d = Vector3::new(xr.x - h.x.x, xr.y - h.x.y, crate::geometry::wrap_angle(xr.theta - h.x.theta));
    let d2 = (h.cov + cr_err)
        .try_inverse()
        .map_or(f64::INFINITY, |si| (d.transpose() * si * d)[0]);
    // Accept only what stays consistent with the motion: an alignment
    // that jumps to another minimum is refused. Refused, it still says
    // something: two estimates from the same tracks that disagree beyond
    // their σ mean one σ is wrong, and nothing here says which. The
    // hand-eye stands, its σ per DoF at least the disagreement
    // (correlations kept), as the vertical's two tracks are held. A
    // left/right rig pitched 10° outward: the hand-eye's x 22 cm off at σ
    // 4.5 cm, the refinement 1.5 cm off, refused at d² 21; x was reported
    // as determined before.
    if d2 > cfg.refine.chi2_accept {
        let cov = if cfg.refine.refusal_widens { widened_to(&h.cov, &d) } else { h.cov };
        return (h.x, cov, RefineOutcome::Rejected, rf.scans, own);
    }
    // Fuse, do not replace. The weights are each estimate's observed
    // scatter: the hand-eye scaled by its own residuals (its pair
    // covariances carry floors that make a clean drive look 7× noisier than
    // it fits) and raised per DoF to what 5 s stretches of pairs scatter
    // (pairs seconds apart share drift: on a figure-eight the fit's y σ was
    // 3 mm, the stretches' 10–13 mm, the error 6–22 mm), the refinement by
    // its batch means. The reported covariance is that weighted mean's,
    // propagated from the conservative hand-eye covariance and the
    // refinement's.
    let weight = crate::handeye::inflated_to(&h.cov_fit, h.cov_cluster.as_ref());
    match crate::refine::fuse_weighted(&h.x, &weight, &h.cov, &xr, &cr, &cr_err) {
        Some((xf, cf)) => (xf, cf, RefineOutcome::Accepted, rf.scans, own),
        None => (h.x, h.cov, RefineOutcome::Rejected, rf.scans, own),
    }
}

/// `cov` of the estimate `x` with the σ of x and y, where the data did not
/// determine them, raised to at least how far `x` moved them from the start
/// `x0`. They enter A·X = X·B only through (R_A − I)·t_X: with the little
/// rotation that leaves them undetermined, a bias in the pairs (a broken
/// track) moves them without bound, and their σ says nothing of it (a
/// sparse suburb whose front track broke in turns: x 5.0 m off at σ 0.38 m,
/// y 3.9 m at 0.77 m, both flagged). Yaw is pinned by the translations'
/// directions, and its σ holds when it is flagged (the KITTI split: 0.07°
/// off at σ 0.31°, 2° from the start).
fn undetermined_widened(cov: &Matrix3<f64>, x: &Se2, x0: &Se2, determined: &[bool; 3]) -> Matrix3<f64> {
    let moved = |i: usize| if determined[i] { 0.0 } else { [x.x - x0.x, x.y - x0.y][i] };
    widened_to(cov, &Vector3::new(moved(0), moved(1), 0.0))
}

/// `cov` with each DoF's σ raised to at least |d_i|, keeping the correlations.
fn widened_to(cov: &Matrix3<f64>, d: &Vector3<f64>) -> Matrix3<f64> {
    let s = Matrix3::from_fn(|i, j| {
        if i != j {
            0.0
        } else if cov[(i, i)] > 0.0 {
            (d[i].abs() / cov[(i, i)].sqrt()).max(1.0)
        } else {
            1.0
        }
    });
    let mut c = s * cov * s;
    for i in 0..3 {
        c[(i, i)] = c[(i, i)].max(d[i] * d[i]);
    }
    c
}

/// One sensor as the observability check sees it: its nominal, its run
/// and its ground summary.
type Side<'a> = (&'a SensorInfo, &'a SensorData, &'a Option<GroundSummary>);

/// Which DoF the data determined: x, y, yaw from the hand-eye excitation
/// (`planar`), unless a levelling lock is implausible; z, roll, pitch from
/// both sensors' grounds, when they were seen on the path, by a trusted
/// lock, and pinned by the drive. Also returns where each ground was seen.
fn observability(
    (rs, r, gr): Side<'_>,
    (ts, t, gt): Side<'_>,
    planar: &[bool; 3],
    vertical_sigma: &[f64; 3],
) -> (Observability, (bool, bool)) {
    // A plane seen beside the path is not the road the mount sits over.
    let on_path = |g: &Option<GroundSummary>, d: &SensorData| g.is_some_and(|g| motion_axis(&d.traj).is_none_or(|ax| g.seen_on_path(&ax)));
    let ground_on_path = (on_path(gr, r), on_path(gt, t));
    // The per-scan fits of a sensor that sees the ground only far away are
    // noisy (±0.3 m, ±1.5° for a +6…−4° sensor, extrapolated from 27 m);
    // the track's median locks onto the plane most of them agree on. When
    // the fits as a whole lie away from the lock, it is not to be trusted
    // (`lock_trusted`), and the spread of the ones it accepted says nothing.
    let ground_ok = ground_on_path.0 && ground_on_path.1 && lock_trusted(r) && lock_trusted(t);
    // The vertical DoF count as determined when both sensors saw ground and
    // their σ is within 5 cm / 0.2°.
    let [vz, vr, vp] = *vertical_sigma;
    // The planar X lives between the two tracks' levelled frames: with a
    // lock that is off by degrees, the sensors' height difference leaks
    // into x and y (1.5 m × sin 3° = 8 cm), which no motion residual shows.
    // An untrusted lock within a mount's tolerance of the nominal (0.3 m,
    // 1°: a roadside plane) levels well enough; one beyond it does not.
    let sane = |d: &SensorData, g: &Option<GroundSummary>, nominal: &PoseDeg| {
        lock_trusted(d)
            || g.is_none_or(|g| {
                let [dh, dr, dp] = off_nominal(&g, nominal);
                dh <= 0.3 && dr.to_degrees() <= 1.0 && dp.to_degrees() <= 1.0
            })
    };
    let levelled = sane(r, gr, &rs.nominal) && sane(t, gt, &ts.nominal);
    let observable = Observability {
        x: planar[0] && levelled,
        y: planar[1] && levelled,
        z: ground_ok && vz <= 0.05,
        roll: ground_ok && vr <= 0.2,
        pitch: ground_ok && vp <= 0.2,
        yaw: planar[2],
    };
    (observable, ground_on_path)
}

/// The classic baseline: ICP of the target's accumulated raw BEV cloud
/// (moved by the nominal X) against the reference's, normals by PCA.
fn bev_icp(r: &SensorData, t: &SensorData, x0: &Se2) -> Option<(Se2, Matrix3<f64>)> {
    let t0 = t.traj.first()?.stamp_ns;
    let p_r = pose_at(&r.traj, t0)?;
    let p_t = t.traj.first()?.pose;
    let c0 = p_r.compose(x0).compose(&p_t.inverse());
    let normals = pca_normals(&r.cloud);
    let (pts, nrm): (Vec<_>, Vec<_>) = r.cloud.iter().zip(&normals).filter_map(|(p, n)| n.map(|n| (*p, n))).unzip();
    let target = crate::icp::Target::new(pts, nrm);
    let src: Vec<_> = t.cloud.iter().map(|p| c0.apply(p)).collect();
    let res = target.align(&src, None, Se2::IDENTITY, &[2.0, 1.0, 0.5, 0.25, 0.1], 20, 0.1)?;
    let c = res.pose.compose(&c0);
    let x = p_r.inverse().compose(&c).compose(&p_t);
    let cov = res.info.try_inverse().unwrap_or(Matrix3::identity()) * (res.rmse * res.rmse).max(1e-6);
    Some((x, cov))
}

fn pca_normals(cloud: &[nalgebra::Vector2<f64>]) -> Vec<Option<nalgebra::Vector2<f64>>> {
    use kiddo::{ImmutableKdTree, SquaredEuclidean};
    let arr: Vec<[f64; 2]> = cloud.iter().map(|p| [p.x, p.y]).collect();
    let Ok(tree) = ImmutableKdTree::<f64, 2>::new_from_slice(&arr) else {
        return vec![None; cloud.len()];
    };
    cloud
        .iter()
        .map(|p| {
            let nn = tree
                .query(&[p.x, p.y])
                .nearest_n::<SquaredEuclidean<f64>>(std::num::NonZero::new(8).unwrap())
                .execute();
            let qs: Vec<nalgebra::Vector2<f64>> = nn.iter().filter(|n| n.distance < 0.25).map(|n| cloud[n.item as usize]).collect();
            if qs.len() < 4 {
                return None;
            }
            let m = qs.iter().sum::<nalgebra::Vector2<f64>>() / qs.len() as f64;
            let c = qs.iter().map(|q| (q - m) * (q - m).transpose()).sum::<nalgebra::Matrix2<f64>>();
            let e = c.symmetric_eigen();
            let i = if e.eigenvalues[0] < e.eigenvalues[1] { 0 } else { 1 };
            Some(e.eigenvectors.column(i).into_owned())
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_clock_widens_along_the_travel_by_its_sigma_or_by_what_it_left_alone() {
        // 8 m/s along the reference's x for 10 s.
        let traj: Vec<TrajSample> = (0..=100)
            .map(|k| TrajSample {
                stamp_ns: k * 100_000_000,
                pose: crate::geometry::Se2::new(0.8 * k as f64, 0.0, 0.0),
                cov: Matrix3::identity() * 1e-6,
                ok: true,
            })
            .collect();
        let c = |offset_s: f64, std_s: f64, applied: bool| ClockOffset {
            offset_s,
            std_s,
            samples: 100,
            applied,
        };
        let sx = |c: Option<ClockOffset>| {
            let m = clock_covariance(c.as_ref(), &traj);
            assert!(m[(1, 1)].abs() < 1e-12 && m[(2, 2)] == 0.0 && m[(0, 1)].abs() < 1e-12, "{m}");
            m[(0, 0)].sqrt()
        };
        assert!((sx(Some(c(0.02, 0.001, true))) - 0.008).abs() < 1e-6);
        assert!((sx(Some(c(0.0195, 0.135, false))) - 0.156).abs() < 1e-6);
        assert_eq!(sx(None), 0.0);
    }

    #[test]
    fn a_refinement_below_its_floor_keeps_its_weight_and_reports_the_floor() {
        // A refinement at σ 0.6 mm / 3 mm in x / y (batch means), a hand-eye
        // at 12 mm; a floor of 3 mm raises x only.
        let cr = Matrix3::from_diagonal(&Vector3::new(0.0006f64.powi(2), 0.003f64.powi(2), 1e-10));
        let floored = widened_to(&cr, &Vector3::new(0.003, 0.003, 0.0));
        assert!((floored[(0, 0)].sqrt() - 0.003).abs() < 1e-12 && floored[(1, 1)] == cr[(1, 1)] && floored[(2, 2)] == cr[(2, 2)]);
        let h = Matrix3::from_diagonal(&Vector3::new(0.012f64.powi(2), 0.012f64.powi(2), 1e-8));
        let (xh, xr) = (Se2::new(-1.742, 0.054, 3.13), Se2::new(-1.7475, 0.0505, 3.1301));
        let (m0, c0) = crate::refine::fuse_weighted(&xh, &h, &h, &xr, &cr, &cr).unwrap();
        let (m1, c1) = crate::refine::fuse_weighted(&xh, &h, &h, &xr, &cr, &floored).unwrap();
        // The same estimate, and a σ(x) of about the floor, not 0.6 mm.
        assert_eq!((m0.x, m0.y, m0.theta), (m1.x, m1.y, m1.theta));
        assert!(c0[(0, 0)].sqrt() < 0.001 && (c1[(0, 0)].sqrt() - 0.003).abs() < 2e-4, "{c0} {c1}");
        assert!((c1[(1, 1)] - c0[(1, 1)]).abs() < 1e-15);
    }

    #[test]
    fn a_disagreement_widens_only_the_dof_it_exceeds() {
        // σ 4 cm, 5 cm, 0.01 rad, x and y correlated at 0.5; the refinement
        // 20 cm off in x, 1 cm in y, nothing in yaw.
        let cov = Matrix3::new(16e-4, 10e-4, 0.0, 10e-4, 25e-4, 0.0, 0.0, 0.0, 1e-4);
        let w = widened_to(&cov, &Vector3::new(-0.2, 0.01, 0.0));
        assert!((w[(0, 0)].sqrt() - 0.2).abs() < 1e-12, "{w}");
        assert_eq!(w[(1, 1)], cov[(1, 1)]);
        assert_eq!(w[(2, 2)], cov[(2, 2)]);
        let rho = |c: &Matrix3<f64>| c[(0, 1)] / (c[(0, 0)] * c[(1, 1)]).sqrt();
        assert!((rho(&w) - rho(&cov)).abs() < 1e-12, "{w}");
        // A DoF with no variance at all still reaches the disagreement.
        let w = widened_to(&Matrix3::zeros(), &Vector3::new(0.0, 0.03, 0.0));
        assert!((w[(1, 1)] - 9e-4).abs() < 1e-15 && w[(0, 0)] == 0.0, "{w}");
    }

    #[test]
    fn an_undetermined_lever_arm_is_at_least_as_uncertain_as_its_move() {
        let cov = Matrix3::from_diagonal(&Vector3::new(0.38f64.powi(2), 0.01f64.powi(2), 0.005f64.powi(2)));
        // x flagged and moved 5 m; y determined and moved 2 cm; yaw flagged
        // and moved 0.035 rad (across ±π), seven times its σ.
        let x0 = Se2::new(-2.8, 0.05, 3.13);
        let x = Se2::new(2.2, 0.07, -3.118);
        let w = undetermined_widened(&cov, &x, &x0, &[false, true, false]);
        assert!((w[(0, 0)].sqrt() - 5.0).abs() < 1e-9, "{w}");
        assert_eq!(w[(1, 1)], cov[(1, 1)]);
        assert_eq!(w[(2, 2)], cov[(2, 2)]);
        // Flagged y moved the other way: its σ reaches that too.
        let w = undetermined_widened(&cov, &Se2::new(-2.8, -3.85, 3.13), &x0, &[true, false, true]);
        assert!((w[(1, 1)].sqrt() - 3.9).abs() < 1e-9 && w[(0, 0)] == cov[(0, 0)], "{w}");
        // Every DoF determined: nothing changes.
        assert_eq!(undetermined_widened(&cov, &x, &x0, &[true; 3]), cov);
    }

    /// An undetermined DoF publishes the deployed value, with a σ that
    /// covers the data's guess; a determined one is left as estimated.
    #[test]
    fn an_undetermined_dof_keeps_the_deployed_value() {
        let est = PoseDeg::from_array([-2.8, 0.05, 0.31, 0.3, 1.9, 179.9]);
        let std = PoseDeg::from_array([0.01, 0.01, 0.02, 0.02, 0.2, 0.01]);
        let deployed = PoseDeg::from_array([-2.7, 0.0, 0.0, 0.5, -0.2, -179.8]);
        let obs = Observability {
            x: true,
            y: true,
            z: false,
            roll: true,
            pitch: false,
            yaw: true,
        };
        let (v, s) = deployed_where_undetermined(&est, &std, &deployed, &obs);
        assert_eq!([v.x, v.y, v.roll_deg, v.yaw_deg], [est.x, est.y, est.roll_deg, est.yaw_deg]);
        assert_eq!((v.z, v.pitch_deg), (deployed.z, deployed.pitch_deg));
        assert!((s.z - 0.31).abs() < 1e-12 && (s.pitch_deg - 2.1).abs() < 1e-9 && s.x == std.x);
    }

    #[test]
    fn an_untrusted_lock_gets_a_sigma_that_covers_the_nominal() {
        // A lock 1.9 m and 3.5° below the nominal with a tight spread: most
        // fits disagreed with it, so its σ must reach the nominal.
        let nominal = PoseDeg {
            z: 1.9,
            ..PoseDeg::default()
        };
        let g = GroundSummary {
            height: 0.02,
            roll: 0.0,
            pitch: -3.5f64.to_radians(),
            std_height: 0.08,
            std_roll: 0.001,
            std_pitch: 0.004,
            n: 200,
            centroid: [30.0, 0.0],
        };
        let fits = |n: usize| (0..n as u64).map(|k| (k, GroundEstimate::prior(0.02, 0.0, -0.06))).collect();
        // The rejected fits are at the nominal: most fits are, so the lock is not trusted.
        let at_nominal = |n: usize| vec![[1.9, 0.0, 0.0]; n];
        let untrusted = SensorData {
            grounds: fits(200),
            ground_rejected: at_nominal(400),
            ..SensorData::default()
        };
        let s = undecided_spread(&untrusted, g, &nominal);
        assert!(s.std_height >= 1.88 && s.std_pitch >= 3.5f64.to_radians() - 1e-12, "{s:?}");
        assert_eq!((s.height, s.pitch), (g.height, g.pitch));
        // Trusted: the data's own spread stands.
        let trusted = SensorData {
            grounds: fits(400),
            ground_rejected: at_nominal(200),
            ..SensorData::default()
        };
        assert_eq!(undecided_spread(&trusted, g, &nominal), g);
        // A rolling road: two in three fits miss the gate, on both sides of
        // the lock (±2° of pitch). The lock is where the fits are: trusted.
        let rolling = SensorData {
            grounds: fits(200),
            ground_rejected: (0..400)
                .map(|k| [0.02, 0.0, -0.06 + if k % 2 == 0 { 0.035 } else { -0.035 }])
                .collect(),
            ..SensorData::default()
        };
        assert!(lock_trusted(&rolling));
        assert_eq!(undecided_spread(&rolling, g, &nominal), g);
    }

    #[test]
    fn snapshots_follow_their_grid_and_an_outage_gives_one_not_a_burst() {
        let cfg = CalibrationConfig::default();
        let track = SensorTrack::new("s", &PoseDeg::default(), cfg.track);
        let mut c = SnapshotCadence::new(&cfg);
        let period = (cfg.snapshot_interval_s * 1e9) as u64;
        let u = |t: u64| crate::track::TrackUpdate {
            stamp_ns: t,
            pose: Se2::IDENTITY,
            scan_pose: Se2::IDENTITY,
            cov: Matrix3::zeros(),
            ground: None,
            ground_rejected: None,
            level: GroundEstimate::prior(0.0, 0.0, 0.0),
            vertical: crate::attitude::VerticalPose {
                z: 0.0,
                roll: 0.0,
                pitch: 0.0,
                registered: false,
                matched: 0,
            },
            source: crate::track::PoseSource::Registered,
            bev_points: 0,
            inliers: 0,
            iterations: 0,
        };
        let scan = 100_000_000;
        let mut taken = Vec::new();
        // 12 s of scans, an outage to 40 s, 6 s more.
        let stamps = (0..120)
            .map(|k| 1_000 + k * scan)
            .chain((0..60).map(|k| 1_000 + 40 * 1_000_000_000 + k * scan));
        for t in stamps {
            // An unusable scan when one is due is skipped, and the next usable one taken.
            let usable = t != 1_000 + period;
            taken.extend(c.take(&track, &u(t), usable).map(|s| s.0));
        }
        let want: Vec<u64> = [period + scan, 2 * period, 40_000_000_000, 40_000_000_000 + period]
            .iter()
            .map(|t| 1_000 + t)
            .collect();
        assert_eq!(taken, want);
    }
}
