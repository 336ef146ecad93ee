//! The offline calibration pipeline, `selfcal calibrate`: the same
//! `SensorTrack`s the daemon runs, then, per target sensor, motion pairs →
//! hand-eye with excitation → vertical from the ground → (when excited)
//! map-level refinement → an honest status.

use crate::error::{Error, Result};
use crate::geometry::{PoseDeg, Se2};
use crate::handeye::clock::{clock_offset, shifted, ClockConfig, ClockOffset};
use crate::handeye::pairs::travelled;
use crate::handeye::{motion_pairs, solve, Excitation, HandEyeConfig, PairConfig, PairStats, TrajSample};
use crate::preprocess::ground::GroundEstimate;
use crate::recording::Recording;
use crate::refine::{RefineConfig, ScanSample, SurfaceSnapshot};
use crate::track::TrackConfig;
use crate::vertical::{summarize, GroundSummary};
use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

mod front;
mod planar;
mod relative_vertical;
#[cfg(test)]
mod tests;

use front::*;
pub use front::{invalid_and_predicted, FrontCounters, ScanCadence, SensorFrontEnd, SnapshotCadence, TrackMsg};
use planar::*;
use relative_vertical::*;
pub use relative_vertical::{compose, motion_axis, nominal_ground, planar_of};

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
    /// σ of a bias common to each sensor's beam elevation angles (deg):
    /// the intrinsic calibration the ground-based z, roll and pitch rest on.
    pub elevation_sigma_deg: f64,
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
            elevation_sigma_deg: ELEVATION_SIGMA_DEG,
        }
    }
}

/// The default σ of a sensor's common beam-elevation bias (deg). Factory
/// elevation tables of spinning LiDARs are good to about a tenth of a
/// degree; KITTI's HDL-64 needs a 0.22° correction (Deschaud, IMLS-SLAM,
/// ICRA 2018). A sensor whose intrinsics were checked sets its own.
pub const ELEVATION_SIGMA_DEG: f64 = 0.1;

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
    /// σ of z (m), roll and pitch (°) from the data alone, without the
    /// sensors' elevation intrinsics that `std` adds: what a change between
    /// two estimates through the same sensors is judged on.
    pub vertical_data_sigma: [f64; 3],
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

impl SensorData {
    /// The sensor's ground over the drive (`summarize`), None where it saw
    /// too little.
    pub fn ground(&self) -> Option<GroundSummary> {
        summarize(&self.grounds, travelled(&self.traj))
    }
}

/// A sensor as the pair stage sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorInfo {
    /// Name.
    pub name: String,
    /// Deployed (nominal) extrinsic in the vehicle frame.
    pub nominal: PoseDeg,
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
    let runs = run_sensors(rec, cfg, method == Method::BevIcp, progress)?;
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

/// Every sensor's front end over the recording (tracks, ground fits,
/// snapshots, kept scans), in the recording's sensor order: what
/// `calibrate` pairs, and what `selfcal report` draws.
pub fn run_sensors(rec: &Recording, cfg: &CalibrationConfig, want_cloud: bool, progress: &(dyn Fn(f64) + Sync)) -> Result<Vec<SensorData>> {
    let total: usize = rec.scans.iter().map(|s| s.len()).sum();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let tick = |_k: usize| {
        let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        if d.is_multiple_of(50) {
            progress(d as f64 / total as f64);
        }
    };
    // Sensors are independent until the pair stage: one thread each (bounded by 2 at a time).
    let runs: Vec<Result<SensorData>> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..rec.meta.sensors.len())
            .map(|si| sc.spawn(move || run_sensor(rec, si, cfg, want_cloud, &tick)))
            .collect();
        hs.into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(Error::Internal("a sensor thread panicked".into()))))
            .collect()
    });
    runs.into_iter().collect()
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
    let (gr, gt) = (r.ground(), t.ground());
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
    // What the data say decides whether the vertical is determined; the
    // sensors' intrinsic share is no excitation more driving would bring,
    // so it widens the σ reported but does not flag.
    let data_vsig = road.as_ref().map_or(fits_sigma, |s| s.sigma);
    let vsig = with_elevation_sigma(data_vsig, &x, [(r, &gr_), (t, &gt_)], cfg.elevation_sigma_deg.to_radians());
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
    let (observable, ground_on_path) = observability((rs, r, &gr), (ts, t, &gt), &obs, &data_vsig);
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
            vertical_data_sigma: data_vsig,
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
