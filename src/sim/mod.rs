//! The simulator behind `selfcal simulate`: a procedural scene, a smooth
//! drive and two (or more) ray-cast LiDARs, written as a v1 recording with
//! its ground truth. Deterministic for a seed.

pub mod body;
pub mod ground;
/// The random numbers the simulator draws (core, shared with RANSAC).
pub use crate::rng;
pub mod scene;
pub mod trajectory;
mod write;

pub use write::{simulate, simulate_reporting};

use crate::error::Result;
use crate::geometry::PoseDeg;
use crate::recording::format::{encode_points, ExtrinsicChange, Field, GroundTruth, RecordingMeta, RecordingWriter, SensorMeta};
use crate::recording::tum;
use crate::scan::{Point, FLAG_HAS_T};
use body::{Body, BodyParams};
use nalgebra::{Isometry3, Vector3};
use rng::Rng;
use scene::{Scene, SceneParams};
use std::path::Path as FsPath;
use trajectory::{Path, PathKind};

/// A simulated LiDAR.
#[derive(Debug, Clone)]
pub struct SimSensor {
    /// Name (folder name in the recording).
    pub name: String,
    /// True pose in the vehicle frame.
    pub truth: PoseDeg,
    /// Deployed pose written as `nominal`.
    pub nominal: PoseDeg,
    /// Stamp offset from the common scan clock (s): sensors need not share stamps.
    pub stamp_offset_s: f64,
    /// Error of this sensor's clock (s): a scan taken at t is stamped
    /// t + error (an unsynchronised clock, a driver's latency).
    pub clock_error_s: f64,
    /// This sensor's own beams, field of view and rate; None: the drive's
    /// (`SimOptions`). Real rigs mix models (a 360° roof unit and 90°
    /// solid-state corners, 10 and 20 Hz), and nothing downstream may
    /// assume the sensors scan alike.
    pub model: Option<SensorModel>,
}

/// How a simulated LiDAR scans.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorModel {
    /// Beams (rings).
    pub beams: usize,
    /// Highest beam elevation (deg).
    pub elev_max_deg: f64,
    /// Lowest beam elevation (deg).
    pub elev_min_deg: f64,
    /// Horizontal field of view (deg).
    pub fov_deg: f64,
    /// Scan rate (Hz).
    pub rate_hz: f64,
    /// Azimuth step (deg).
    pub az_step_deg: f64,
}

impl SensorModel {
    /// The bounds `is_valid` checks, as a user reads them.
    pub const BOUNDS: &'static str = "beams > 0, −90 < lowest ≤ highest elevation < 90, 0 < fov ≤ 360, 0 < rate ≤ 100, 0.01 ≤ az step ≤ 10";

    /// Whether the model is one a scan can be rendered from.
    pub fn is_valid(&self) -> bool {
        self.beams > 0
            && self.fov_deg > 0.0
            && self.fov_deg <= 360.0
            && self.elev_max_deg >= self.elev_min_deg
            && self.elev_max_deg < 90.0
            && self.elev_min_deg > -90.0
            && self.az_step_deg >= 0.01
            && self.az_step_deg <= 10.0
            && self.rate_hz > 0.0
            && self.rate_hz <= 100.0
    }
}

/// Everything that defines a simulated drive.
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// Seed for scene, noise and dropouts.
    pub seed: u64,
    /// Drive length (s).
    pub duration_s: f64,
    /// Path shape.
    pub path: PathKind,
    /// Vehicle speed (m/s).
    pub speed: f64,
    /// Stops along the drive (stop-and-go: braking to a standstill,
    /// standing `STOP_S`, accelerating again), evenly spaced in time.
    pub stops: u32,
    /// The lateral acceleration a driver takes corners at (m/s²), slowing
    /// for them at `CORNER_ACCEL`; 0: the cruising speed throughout.
    pub max_lateral_accel: f64,
    /// Scan rate (Hz).
    pub rate_hz: f64,
    /// Scene parameters.
    pub scene: SceneParams,
    /// The vehicle body on its suspension.
    pub body: BodyParams,
    /// Beams (rings).
    pub beams: usize,
    /// Highest beam elevation (deg).
    pub elev_max_deg: f64,
    /// Lowest beam elevation (deg).
    pub elev_min_deg: f64,
    /// Azimuth step (deg).
    pub az_step_deg: f64,
    /// Horizontal field of view of each sensor (deg).
    pub fov_deg: f64,
    /// Minimum range (m).
    pub min_range: f64,
    /// Maximum range (m).
    pub max_range: f64,
    /// Gaussian range noise σ (m).
    pub range_noise: f64,
    /// Probability that a return is lost (written as a NaN, an origin point or omitted).
    pub dropout: f64,
    /// Per-point time with motion during the sweep.
    pub per_point_time: bool,
    /// Intrinsic error common to every beam's elevation angle (deg): each
    /// sensor reports its returns this much higher than it cast them, as a
    /// spinning LiDAR with an off elevation table does.
    pub elevation_bias_deg: f64,
    /// The sensors; the first is the reference.
    pub sensors: Vec<SimSensor>,
    /// Optional change of the last sensor's true extrinsic: (at second, delta applied as truth·delta).
    pub change: Option<(f64, PoseDeg)>,
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            seed: 1,
            duration_s: 60.0,
            path: PathKind::Loop,
            speed: 8.0,
            stops: 0,
            max_lateral_accel: 2.5,
            rate_hz: 10.0,
            scene: SceneParams::default(),
            body: BodyParams::default(),
            beams: 32,
            elev_max_deg: 6.0,
            elev_min_deg: -4.0,
            az_step_deg: 0.2,
            fov_deg: 120.0,
            min_range: 0.5,
            max_range: 120.0,
            range_noise: 0.0,
            dropout: 0.0,
            per_point_time: false,
            elevation_bias_deg: 0.0,
            sensors: Vec::new(),
            change: None,
        }
        .with_rig(Rig::FrontRear, &DEFAULT_NOMINAL_ERROR)
    }
}

/// The deployed targets' default error: 0.32 m and 2° (the issue's
/// ≥ 0.3 m / 2° case).
pub const DEFAULT_NOMINAL_ERROR: PoseDeg = PoseDeg {
    x: 0.25,
    y: -0.2,
    z: 0.03,
    roll_deg: 0.2,
    pitch_deg: -0.2,
    yaw_deg: 2.0,
};

/// Where the simulated LiDARs sit. The default is the paper's case; the
/// others exercise mounts a front/rear-only pipeline could get wrong
/// (sideways lever arms, ±90° yaw, more than one target).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Rig {
    /// Front (reference) and rear, yaw 179.2°.
    #[default]
    FrontRear,
    /// Left (reference, yaw 90°) and right (yaw −89.4°) on the roof edges.
    LeftRight,
    /// Front (reference), rear and a left sensor (yaw 90.7°).
    Three,
}

impl Rig {
    /// The rig's sensors, truth = nominal (`SimOptions::with_rig` perturbs
    /// the targets' nominal).
    pub fn sensors(self) -> Vec<SimSensor> {
        let s = |name: &str, truth: PoseDeg, stamp_offset_s: f64| SimSensor {
            name: name.into(),
            truth,
            nominal: truth,
            stamp_offset_s,
            clock_error_s: 0.0,
            model: None,
        };
        let p = |x, y, z, roll_deg, pitch_deg, yaw_deg| PoseDeg {
            x,
            y,
            z,
            roll_deg,
            pitch_deg,
            yaw_deg,
        };
        let front = s("front", p(1.6, 0.0, 1.9, 0.0, 0.0, 0.0), 0.0);
        let rear = s("rear", p(-1.2, 0.05, 1.88, 0.3, -0.2, 179.2), 0.05);
        match self {
            Rig::FrontRear => vec![front, rear],
            Rig::LeftRight => vec![
                s("left", p(0.3, 0.85, 2.0, 0.0, 0.4, 90.0), 0.0),
                s("right", p(0.25, -0.9, 1.95, -0.3, 0.2, -89.4), 0.03),
            ],
            Rig::Three => vec![front, rear, s("left", p(0.2, 0.9, 1.7, 0.2, 0.3, 90.7), 0.07)],
        }
    }
}

impl SimOptions {
    /// How sensor `si` scans: its own model, else the drive's.
    pub fn model(&self, si: usize) -> SensorModel {
        self.sensors[si].model.unwrap_or(self.drive_model())
    }

    /// How a sensor without a model of its own scans.
    pub fn drive_model(&self) -> SensorModel {
        SensorModel {
            beams: self.beams,
            elev_max_deg: self.elev_max_deg,
            elev_min_deg: self.elev_min_deg,
            fov_deg: self.fov_deg,
            rate_hz: self.rate_hz,
            az_step_deg: self.az_step_deg,
        }
    }

    /// Scans sensor `si` takes over the drive.
    pub fn scan_count(&self, si: usize) -> usize {
        (self.duration_s * self.model(si).rate_hz).floor() as usize
    }

    /// These options with `rig`'s sensors, every target's deployed value
    /// off by `err` (truth · err).
    pub fn with_rig(self, rig: Rig, err: &PoseDeg) -> SimOptions {
        self.with_sensors(rig.sensors(), err)
    }

    /// These options with the given sensors (the first is the reference),
    /// every target's deployed value off by `err` (truth · err).
    pub fn with_sensors(mut self, sensors: Vec<SimSensor>, err: &PoseDeg) -> SimOptions {
        self.sensors = sensors;
        for t in self.sensors.iter_mut().skip(1) {
            t.nominal = compose_deg(&t.truth, err);
        }
        self
    }
}

/// `a · b` in degree form.
pub fn compose_deg(a: &PoseDeg, b: &PoseDeg) -> PoseDeg {
    PoseDeg::from_iso(&(a.to_iso() * b.to_iso()))
}

/// What `simulate` produced.
#[derive(Debug, Clone, Default)]
pub struct SimReport {
    /// Scans of each sensor, in the rig's order.
    pub scans: Vec<usize>,
    /// Points written over all sensors.
    pub points: u64,
    /// Path length (m).
    pub path_length: f64,
}

/// The vehicle, its scene and its true poses over time.
pub struct World {
    /// The road.
    pub path: Path,
    /// The scene.
    pub scene: Scene,
    speed: SpeedProfile,
    /// The body on its springs.
    body: Body,
    /// Arc length at t = 0.
    s0: f64,
}

/// Road before and after a straight drive (m).
const STRAIGHT_MARGIN_M: f64 = 80.0;

/// How long a stop stands still (s): a traffic light's red phase, short.
pub const STOP_S: f64 = 6.0;
/// Braking and acceleration at a stop (m/s²): an ordinary, unhurried one.
const STOP_ACCEL: f64 = 2.0;

/// Distance along the path over time: the cruising speed, slowed for the
/// corners, and stop-and-go.
struct SpeedProfile {
    speed: f64,
    /// Centre times of the stops (s).
    stops: Vec<f64>,
    /// The corners' speed limit along the path, when the drive slows for them.
    curve: Option<CurveSpeed>,
    /// Distance driven and speed at each `TABLE_DT` (m, m/s), when the
    /// speed is not constant.
    table: Vec<(f64, f64)>,
}

/// Step of the distance table (s).
const TABLE_DT: f64 = 1e-3;
/// Comfortable longitudinal acceleration into and out of a corner (m/s²):
/// drivers brake before a corner and pull away after it.
const CORNER_ACCEL: f64 = 1.5;
/// Step of the corner speed table (m of arc).
const CURVE_DS: f64 = 0.5;

/// The speed a driver takes along the path: at most `a_lat / |κ|` in a
/// corner, reached and left at `CORNER_ACCEL` (a forward and a backward
/// pass over the curvature limit).
struct CurveSpeed {
    closed_len: Option<f64>,
    v: Vec<f64>,
}

impl CurveSpeed {
    fn new(path: &Path, closed: bool, s0: f64, cruise: f64, a_lat: f64, extent: f64) -> CurveSpeed {
        // A closed path is solved over three laps and the middle one kept,
        // so that the lap's end brakes for the first corner too.
        let (start, len) = if closed {
            (-path.length(), 3.0 * path.length())
        } else {
            (0.0, extent)
        };
        let n = (len / CURVE_DS).ceil() as usize + 1;
        let mut v: Vec<f64> = (0..n)
            .map(|i| {
                let (_, k) = path.at(s0 + start + i as f64 * CURVE_DS);
                cruise.min((a_lat / k.abs().max(1e-9)).sqrt())
            })
            .collect();
        for i in 1..n {
            v[i] = v[i].min((v[i - 1] * v[i - 1] + 2.0 * CORNER_ACCEL * CURVE_DS).sqrt());
        }
        for i in (0..n - 1).rev() {
            v[i] = v[i].min((v[i + 1] * v[i + 1] + 2.0 * CORNER_ACCEL * CURVE_DS).sqrt());
        }
        if closed {
            let lap = (path.length() / CURVE_DS).round() as usize;
            v = v[lap..(2 * lap + 1).min(n)].to_vec();
        }
        CurveSpeed {
            closed_len: closed.then(|| path.length()),
            v,
        }
    }

    /// The limit at `d` metres driven.
    fn at(&self, d: f64) -> f64 {
        let d = match self.closed_len {
            Some(l) => d.rem_euclid(l),
            None => d,
        };
        let f = (d / CURVE_DS).clamp(0.0, (self.v.len() - 1) as f64);
        let i = (f.floor() as usize).min(self.v.len().saturating_sub(2));
        let u = f - i as f64;
        self.v[i] + u * (self.v[(i + 1).min(self.v.len() - 1)] - self.v[i])
    }
}

impl SpeedProfile {
    fn new(speed: f64, stops: u32, duration: f64, curve: Option<CurveSpeed>) -> Self {
        let stops: Vec<f64> = (0..stops).map(|k| duration * (k as f64 + 0.5) / stops as f64).collect();
        let mut p = SpeedProfile {
            speed,
            stops,
            curve,
            table: Vec::new(),
        };
        if !p.stops.is_empty() || p.curve.is_some() {
            let n = (duration / TABLE_DT).ceil() as usize + 1;
            let mut s = 0.0;
            let mut v = p.limit(0.0, 0.0);
            p.table.push((0.0, v));
            for i in 1..n {
                // Trapezoid: the speed is piecewise linear over a step.
                let t = i as f64 * TABLE_DT;
                let v1 = p.limit(t, s + v * TABLE_DT);
                s += 0.5 * TABLE_DT * (v + v1);
                v = v1;
                p.table.push((s, v));
            }
        }
        p.curve = None;
        p
    }

    /// The speed allowed at `t` having driven `d`: full speed, the
    /// corner's, or braking into, standing at and pulling away from the
    /// nearest stop.
    fn limit(&self, t: f64, d: f64) -> f64 {
        let cruise = self.curve.as_ref().map_or(self.speed, |c| c.at(d));
        self.stops
            .iter()
            .map(|c| (STOP_ACCEL * ((t - c).abs() - 0.5 * STOP_S)).max(0.0))
            .fold(cruise, f64::min)
    }

    /// Speed at `t` (s).
    fn speed_at(&self, t: f64) -> f64 {
        if self.table.is_empty() {
            return self.speed;
        }
        let f = (t / TABLE_DT).clamp(0.0, (self.table.len() - 1) as f64);
        let i = (f.floor() as usize).min(self.table.len().saturating_sub(2));
        let u = f - i as f64;
        let (a, b) = (self.table[i].1, self.table[(i + 1).min(self.table.len() - 1)].1);
        a + u * (b - a)
    }

    /// Distance driven by `t` (s); before 0 and after the table, at the speed there.
    fn distance(&self, t: f64) -> f64 {
        if self.table.is_empty() {
            return self.speed * t;
        }
        let last = self.table.len() - 1;
        let f = t / TABLE_DT;
        if f <= 0.0 {
            return self.speed_at(0.0) * t;
        }
        if f >= last as f64 {
            return self.table[last].0 + self.speed_at(t) * (t - last as f64 * TABLE_DT);
        }
        let i = f.floor() as usize;
        self.table[i].0 + (self.table[i + 1].0 - self.table[i].0) * (f - i as f64)
    }
}

impl World {
    /// Builds the world for `o`.
    pub fn new(o: &SimOptions) -> World {
        // The path is laid for the drive at its cruising speed; a drive
        // that slows for the corners covers less of it.
        let driven = SpeedProfile::new(o.speed, o.stops, o.duration_s, None).distance(o.duration_s);
        // A straight road extends a sensor range beyond both ends of the
        // drive: a rear sensor at the start must not look into a void.
        let (len, s0) = match o.path {
            PathKind::Straight => (driven + 2.0 * STRAIGHT_MARGIN_M, STRAIGHT_MARGIN_M),
            _ => (driven, 0.0),
        };
        let path = Path::new(o.path, len.max(20.0));
        let scene = Scene::generate(&path, &SceneParams { seed: o.seed, ..o.scene });
        let curve = (o.max_lateral_accel > 0.0).then(|| {
            let closed = o.path != PathKind::Straight;
            CurveSpeed::new(&path, closed, s0, o.speed, o.max_lateral_accel, path.length())
        });
        let speed = SpeedProfile::new(o.speed, o.stops, o.duration_s, curve);
        // Lateral acceleration v²κ, longitudinal dv/dt (central differences).
        let accel = |t: f64| {
            let v = speed.speed_at(t);
            let (_, kappa) = path.at(s0 + speed.distance(t));
            let h = 0.01;
            (v * v * kappa, (speed.speed_at(t + h) - speed.speed_at(t - h)) / (2.0 * h))
        };
        let body = Body::new(o.body, o.duration_s, accel, &mut Rng::fork(o.seed, 0xB0D1));
        World {
            path,
            scene,
            speed,
            body,
            s0,
        }
    }

    /// The vehicle's pose at time `t` (s): the body on the road, on its springs.
    pub fn vehicle(&self, t: f64) -> Isometry3<f64> {
        let (q, _) = self.path.at(self.s0 + self.speed.distance(t));
        self.body.pose(&self.scene.ground, q.x, q.y, q.theta, t, self.speed.speed_at(t))
    }
}

/// One sensor's true extrinsic at time `t`.
fn truth_at(o: &SimOptions, si: usize, t: f64) -> PoseDeg {
    let s = &o.sensors[si];
    match o.change {
        Some((at, delta)) if si == o.sensors.len() - 1 && t >= at => compose_deg(&s.truth, &delta),
        _ => s.truth,
    }
}

/// Epoch of the first scan (ns): a realistic absolute stamp.
pub const START_NS: u64 = 1_700_000_000_000_000_000;

/// Ray-casts one scan of sensor `si` at time `t` into `out`.
pub fn render_scan(o: &SimOptions, world: &World, si: usize, t: f64, rng: &mut Rng, out: &mut Vec<Point>) {
    out.clear();
    let m = o.model(si);
    let ncol = (m.fov_deg / m.az_step_deg).round() as usize + 1;
    let period = 1.0 / m.rate_hz;
    // (cast, reported): the beam's true direction and the one its
    // elevation table says, in the sensor's x-z plane.
    let dirs: Vec<(Vector3<f64>, Vector3<f64>)> = (0..m.beams)
        .map(|b| {
            let e = if m.beams == 1 {
                m.elev_max_deg
            } else {
                m.elev_max_deg + (m.elev_min_deg - m.elev_max_deg) * b as f64 / (m.beams - 1) as f64
            };
            let dir = |deg: f64| Vector3::new(deg.to_radians().cos(), 0.0, deg.to_radians().sin());
            (dir(e), dir(e + o.elevation_bias_deg))
        })
        .collect();
    let pose_at = |tt: f64| -> Isometry3<f64> { world.vehicle(tt) * truth_at(o, si, tt).to_iso() };
    let mut pose = pose_at(t);
    let mut origin = world.scene.origin(&pose.translation.vector);
    let mut movers = world.scene.movers_at(&world.path, t);
    for c in 0..ncol {
        let frac = c as f64 / ncol as f64;
        if o.per_point_time && c % 8 == 0 {
            pose = pose_at(t + frac * period);
            origin = world.scene.origin(&pose.translation.vector);
            movers = world.scene.movers_at(&world.path, t + frac * period);
        }
        // Clockwise sweep, from the left edge of the field of view.
        let az = (m.fov_deg / 2.0 - c as f64 * m.az_step_deg).to_radians();
        let (sa, ca) = az.sin_cos();
        for (b, (d0, d_rep)) in dirs.iter().enumerate() {
            let ds = Vector3::new(d0.x * ca, d0.x * sa, d0.z);
            let ds_rep = Vector3::new(d_rep.x * ca, d_rep.x * sa, d_rep.z);
            let dw = pose.rotation * ds;
            let Some(r) = world.scene.cast(&origin, &dw, o.max_range, &movers) else {
                continue;
            };
            if r < o.min_range {
                continue;
            }
            let rn = r + o.range_noise * rng.normal();
            let mut p = Point {
                x: (ds_rep.x * rn) as f32,
                y: (ds_rep.y * rn) as f32,
                z: (ds_rep.z * rn) as f32,
                intensity: 10.0 + 40.0 * ((b * 7 + c) % 5) as f32,
                t: if o.per_point_time { (frac * period) as f32 } else { 0.0 },
                ring: b as u16,
                flags: if o.per_point_time { FLAG_HAS_T } else { 0 },
            };
            if o.dropout > 0.0 && rng.uniform() < o.dropout {
                // Drivers report lost returns in different ways; emit all of them.
                match rng.next_u64() % 4 {
                    0 => (p.x, p.y, p.z) = (f32::NAN, f32::NAN, f32::NAN),
                    1 => (p.x, p.y, p.z) = (0.0, 0.0, 0.0),
                    _ => continue,
                }
            }
            out.push(p);
        }
    }
}

/// Absolute stamp (ns) of simulation time `t` (s).
pub fn stamp_ns(t: f64) -> u64 {
    // Signed: a clock that runs behind stamps the first scans before t = 0.
    (START_NS as i64 + (t * 1e9).round() as i64) as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The daemon's shipped rig is this simulator's deployed one: the demo
    /// starts from the shipped config.
    #[test]
    fn the_shipped_rig_is_the_simulated_vehicle_as_deployed() {
        let sim = SimOptions::default().sensors;
        let shipped = crate::daemon::default_sensors();
        assert_eq!(sim.len(), shipped.len());
        for (a, b) in sim.iter().zip(&shipped) {
            assert_eq!(a.name, b.name);
            let (p, q) = (a.nominal, b.extrinsic);
            let d = [p.x - q.x, p.y - q.y, p.z - q.z, p.roll_deg - q.roll_deg, p.pitch_deg - q.pitch_deg];
            assert!(d.iter().all(|v| v.abs() < 1e-9), "{p:?} {q:?}");
            assert!(((p.yaw_deg - q.yaw_deg + 540.0) % 360.0 - 180.0).abs() < 1e-9, "{p:?} {q:?}");
        }
    }

    /// A stop-and-go drive stands still at each stop for `STOP_S`, between
    /// braking and pulling away at `STOP_ACCEL`, and drives at full speed
    /// between the stops; the distance never runs backwards or jumps.
    #[test]
    fn stop_and_go_stands_still_at_each_stop_and_drives_on() {
        let (v, duration) = (8.0, 90.0);
        let p = SpeedProfile::new(v, 3, duration, None);
        for c in [15.0, 45.0, 75.0] {
            let held = (p.distance(c + 0.45 * STOP_S) - p.distance(c - 0.45 * STOP_S)).abs();
            assert!(held < 1e-9, "moved {held} m while standing at {c} s");
            // Braking from full speed takes v/a; a second before the stand
            // the vehicle is at a·1 s.
            let before = c - 0.5 * STOP_S - 1.0;
            assert!((p.speed_at(before) - STOP_ACCEL).abs() < 1e-9);
        }
        assert_eq!(p.speed_at(30.0), v);
        // Each stop costs the distance of braking and accelerating at
        // half speed plus the stand at full speed: 3 × (v²/a + v·STOP_S).
        let lost = v * duration - p.distance(duration);
        let want = 3.0 * (v * v / STOP_ACCEL + v * STOP_S);
        assert!((lost - want).abs() < 0.05, "lost {lost} m, want {want}");
        let mut last = p.distance(-0.05);
        for i in 0..=9100 {
            let s = p.distance(-0.05 + i as f64 * 0.01);
            assert!(s >= last - 1e-12 && s - last <= v * 0.01 + 1e-9);
            last = s;
        }
        // No stops: exactly the constant speed (the default drives stay as they were).
        let c = SpeedProfile::new(v, 0, duration, None);
        assert_eq!(c.distance(12.3), v * 12.3);
    }
}
