//! `selfcal simulate`: a drive with LiDARs on a vehicle, written as a recording.

use super::prelude::*;
use anyhow::bail;
use selfcal::geometry::PoseDeg;
use selfcal::sim;
use selfcal::sim::trajectory::PathKind;
use selfcal::sim::SimOptions;

/// "NAME=x,y,z,roll,pitch,yaw" (m, deg).
fn parse_mount(s: &str) -> std::result::Result<(String, PoseDeg), String> {
    let (name, pose) = s
        .split_once('=')
        .ok_or_else(|| format!("expected \"NAME=x,y,z,roll,pitch,yaw\", got {s:?}"))?;
    Ok((name.trim().to_string(), parse_pose(pose)?))
}

/// "NAME=SECONDS".
fn parse_clock_error(s: &str) -> std::result::Result<(String, f64), String> {
    let (name, v) = s.split_once('=').ok_or_else(|| format!("expected \"NAME=SECONDS\", got {s:?}"))?;
    let e: f64 = v.trim().parse().map_err(|e| format!("{e}"))?;
    if !e.is_finite() {
        return Err(format!("not a finite number of seconds: {v:?}"));
    }
    Ok((name.trim().to_string(), e))
}

/// "NAME=beams,highest,lowest,fov,rate[,az_step]" (deg, Hz).
fn parse_model(s: &str) -> std::result::Result<(String, sim::SensorModel), String> {
    let usage = || format!("expected \"NAME=beams,highest,lowest,fov,rate[,az_step]\", got {s:?}");
    let (name, spec) = s.split_once('=').ok_or_else(usage)?;
    let v: Vec<f64> = spec
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| format!("{e} in {s:?}"))?;
    if !(5..=6).contains(&v.len()) || v.iter().any(|x| !x.is_finite()) || v[0].fract() != 0.0 || v[0] < 1.0 || v[0] > 1024.0 {
        return Err(usage());
    }
    let m = sim::SensorModel {
        beams: v[0] as usize,
        elev_max_deg: v[1],
        elev_min_deg: v[2],
        fov_deg: v[3],
        rate_hz: v[4],
        az_step_deg: v.get(5).copied().unwrap_or(SimOptions::default().az_step_deg),
    };
    if !m.is_valid() {
        return Err(format!("{s:?}: {}", sim::SensorModel::BOUNDS));
    }
    Ok((name.trim().to_string(), m))
}

/// "highest,lowest" beam elevations in degrees.
fn parse_elevation(s: &str) -> std::result::Result<(f64, f64), String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| e.to_string())?;
    match v[..] {
        [hi, lo] if hi.is_finite() && lo.is_finite() => Ok((hi, lo)),
        _ => Err(format!("expected \"highest,lowest\" in degrees, got {s:?}")),
    }
}

#[derive(Args)]
pub struct SimulateArgs {
    /// Output recording directory.
    #[arg(long)]
    out: PathBuf,
    /// Seed (scene, noise, dropouts).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Drive duration (s).
    #[arg(long, default_value_t = 60.0)]
    duration: f64,
    /// Path shape.
    #[arg(long, value_enum, default_value_t = PathKind::Loop)]
    path: PathKind,
    /// Vehicle speed (m/s).
    #[arg(long, default_value_t = 8.0)]
    speed: f64,
    /// Stop-and-go: stops evenly spaced over the drive (braking at 2 m/s², 6 s standing).
    #[arg(long, default_value_t = 0)]
    stops: u32,
    /// Lateral acceleration the driver takes corners at (m/s²), braking
    /// before and pulling away after them at 1.5 m/s²; 0 keeps the speed.
    #[arg(long, default_value_t = 2.5)]
    max_lateral_accel: f64,
    /// Gaussian range noise σ (m).
    #[arg(long, default_value_t = 0.0)]
    noise: f64,
    /// Probability that a return is lost.
    #[arg(long, default_value_t = 0.0)]
    dropout: f64,
    /// Scene density (1 = dense urban, 0.3 = sparse).
    #[arg(long, default_value_t = 1.0)]
    density: f64,
    /// Moving cars.
    #[arg(long, default_value_t = 4)]
    movers: usize,
    /// Ground slope (dz/dx).
    #[arg(long, default_value_t = 0.01)]
    slope: f64,
    /// Ground undulation amplitude (m): the sum of the rolling road's four
    /// waves (40–150 m), or the classic road's one (120 m).
    #[arg(long, default_value_t = 0.4)]
    undulation: f64,
    /// The road: rolling (several undulations, a crowned carriageway) or
    /// classic (one sinusoid, no crossfall).
    #[arg(long, value_enum, default_value_t = sim::ground::RoadKind::Rolling)]
    road: sim::ground::RoadKind,
    /// Crossfall of the rolling road's crown (dz per m across).
    #[arg(long, default_value_t = 0.02)]
    crossfall: f64,
    /// A rigid vehicle without suspension, its attitude the road's gradient
    /// at one point (the first simulator's vehicle).
    #[arg(long)]
    rigid_body: bool,
    /// Body roll per lateral acceleration (deg per m/s²).
    #[arg(long, default_value_t = 0.4)]
    roll_gain: f64,
    /// Body pitch per longitudinal acceleration (deg per m/s²).
    #[arg(long, default_value_t = 0.3)]
    pitch_gain: f64,
    /// Body vibration amplitude in roll and pitch at 10 m/s (deg).
    #[arg(long, default_value_t = 0.03)]
    vibration: f64,
    /// Wheelbase (m): the body averages the road over it.
    #[arg(long, default_value_t = 2.8)]
    wheelbase: f64,
    /// Track (m).
    #[arg(long, default_value_t = 1.6)]
    track: f64,
    /// Beams per sensor.
    #[arg(long, default_value_t = 32)]
    beams: usize,
    /// Horizontal FoV per sensor (deg).
    #[arg(long, default_value_t = 120.0)]
    fov: f64,
    /// Beam elevations "highest,lowest" (deg), evenly spaced: the default is
    /// a CH32-like +6…−4°; "15,-15" is a VLP-16-like, "22.5,-22.5" an OS1-like.
    #[arg(long, value_parser = parse_elevation, default_value = "6,-4", allow_hyphen_values = true)]
    elevation: (f64, f64),
    /// Azimuth step (deg).
    #[arg(long, default_value_t = 0.2)]
    az_step: f64,
    /// Scan rate (Hz).
    #[arg(long, default_value_t = 10.0)]
    rate: f64,
    /// Per-point time with motion during the sweep.
    #[arg(long)]
    per_point_time: bool,
    /// Intrinsic error common to every beam's elevation (deg): returns are
    /// reported this much higher than cast (KITTI's HDL-64: about 0.2°).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    elevation_bias: f64,
    /// Where the LiDARs sit (the first named is the reference).
    #[arg(long, value_enum, default_value_t = sim::Rig::FrontRear)]
    rig: sim::Rig,
    /// A sensor of the rig mounted elsewhere, "NAME=x,y,z,roll,pitch,yaw"
    /// (m, deg, in the vehicle frame); repeatable. E.g. "rear=-4.5,0,2.4,0,8,180"
    /// for a pitched-down LiDAR at the back of a van.
    #[arg(long = "mount", value_parser = parse_mount)]
    mounts: Vec<(String, PoseDeg)>,
    /// A sensor of the rig of another model than the drive's flags,
    /// "NAME=beams,highest,lowest,fov,rate[,az_step]" (deg, Hz);
    /// repeatable. E.g. "rear=64,22.5,-22.5,360,20" for an OS1-like rear
    /// unit at 20 Hz behind a 10 Hz front.
    #[arg(long = "model", value_parser = parse_model, allow_hyphen_values = true)]
    models: Vec<(String, sim::SensorModel)>,
    /// A sensor's clock error, "NAME=SECONDS": its scans are stamped that
    /// much late (negative: early); repeatable.
    #[arg(long = "clock-error", value_parser = parse_clock_error, allow_hyphen_values = true)]
    clock_errors: Vec<(String, f64)>,
    /// Deployed-extrinsic error of every target sensor, applied as truth·error.
    #[arg(long, value_parser = parse_pose)]
    nominal_error: Option<PoseDeg>,
    /// Replace an existing recording at --out.
    #[arg(long)]
    force: bool,
    /// Change of the rear's true extrinsic at this time (s)...
    #[arg(long, requires = "change")]
    change_at: Option<f64>,
    /// ...by this delta, "x,y,z,roll,pitch,yaw" (m, deg), applied as truth·delta.
    #[arg(long, value_parser = parse_pose)]
    change: Option<PoseDeg>,
}

/// `selfcal simulate`: a procedural drive written as a v1 recording.
pub fn cmd_simulate(a: SimulateArgs) -> Result<ExitCode> {
    let o = options(&a)?;
    if a.force {
        selfcal::recording::format::remove_recording(&a.out)?;
    }
    let t0 = std::time::Instant::now();
    let bar = progress_bar(0, "simulating");
    let progress = |done: u64, total: u64| {
        bar.set_length(total);
        bar.set_position(done);
    };
    let rep = sim::simulate_reporting(&o, &a.out, &progress)?;
    bar.finish_and_clear();
    let scans: Vec<String> = if rep.scans.windows(2).all(|w| w[0] == w[1]) {
        rep.scans.iter().take(1).map(|n| n.to_string()).collect()
    } else {
        rep.scans.iter().map(|n| n.to_string()).collect()
    };
    out!(
        "wrote {} ({} scans per sensor, {} points, {:.0} m path) in {:.1} s",
        a.out.display(),
        scans.join("/"),
        rep.points,
        rep.path_length,
        t0.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

/// The drive the arguments describe, checked.
fn options(a: &SimulateArgs) -> Result<SimOptions> {
    let mut o = SimOptions {
        seed: a.seed,
        duration_s: a.duration,
        path: a.path,
        speed: a.speed,
        stops: a.stops,
        max_lateral_accel: a.max_lateral_accel,
        range_noise: a.noise,
        dropout: a.dropout,
        beams: a.beams,
        elev_max_deg: a.elevation.0,
        elev_min_deg: a.elevation.1,
        az_step_deg: a.az_step,
        rate_hz: a.rate,
        fov_deg: a.fov,
        per_point_time: a.per_point_time,
        elevation_bias_deg: a.elevation_bias,
        ..SimOptions::default()
    };
    o.scene.density = a.density;
    o.scene.movers = a.movers;
    o.scene.slope = a.slope;
    o.scene.undulation = a.undulation;
    o.scene.road = a.road;
    o.scene.crossfall = a.crossfall;
    o.body = sim::body::BodyParams {
        rigid: a.rigid_body,
        roll_gain_deg: a.roll_gain,
        pitch_gain_deg: a.pitch_gain,
        vibration_deg: a.vibration,
        wheelbase_m: a.wheelbase,
        track_m: a.track,
        ..o.body
    };
    let sensors = rig(a)?;
    o = o.with_sensors(sensors, &a.nominal_error.unwrap_or(sim::DEFAULT_NOMINAL_ERROR));
    if let (Some(at), Some(d)) = (a.change_at, a.change) {
        o.change = Some((at, d));
    }
    // The ceilings keep a mistyped exponent from sizing the path, and the
    // scene along it, past memory (--speed 1e6 aborted in an allocation).
    if !(a.duration > 0.0
        && a.duration <= 3600.0
        && a.speed >= 0.0
        && a.speed <= 70.0
        && a.noise >= 0.0
        && (0.0..1.0).contains(&a.dropout)
        && o.drive_model().is_valid()
        && o.body.is_valid()
        && a.crossfall.abs() <= 0.1
        && a.elevation_bias.abs() <= 2.0
        && (0.0..=5.0).contains(&a.undulation)
        && (0.0..=10.0).contains(&a.max_lateral_accel))
    {
        bail!(selfcal::error::Error::Input(format!(
            "simulate: 0 < duration ≤ 3600, 0 ≤ speed ≤ 70, noise ≥ 0, 0 ≤ dropout < 1, |crossfall| ≤ 0.1, |elevation bias| ≤ 2, 0 ≤ undulation ≤ 5, 0 ≤ max lateral accel ≤ 10, {}, {}",
            sim::SensorModel::BOUNDS,
            sim::body::BodyParams::BOUNDS
        )));
    }
    Ok(o)
}

/// The rig's sensors with the mounts, models and clock errors given.
fn rig(a: &SimulateArgs) -> Result<Vec<sim::SimSensor>> {
    let mut sensors = a.rig.sensors();
    for (name, pose) in &a.mounts {
        let Some(s) = sensors.iter_mut().find(|s| &s.name == name) else {
            let names: Vec<&str> = sensors.iter().map(|s| s.name.as_str()).collect();
            bail!(selfcal::error::Error::Input(format!(
                "simulate: --mount {name}: the rig has {}",
                names.join(", ")
            )));
        };
        s.truth = *pose;
        s.nominal = *pose;
    }
    for (name, m) in &a.models {
        let Some(s) = sensors.iter_mut().find(|s| &s.name == name) else {
            bail!(selfcal::error::Error::Input(format!(
                "simulate: --model {name}: no such sensor in the rig"
            )));
        };
        s.model = Some(*m);
    }
    for (name, e) in &a.clock_errors {
        let Some(s) = sensors.iter_mut().find(|s| &s.name == name) else {
            bail!(selfcal::error::Error::Input(format!(
                "simulate: --clock-error {name}: no such sensor in the rig"
            )));
        };
        if e.abs() > 1.0 {
            bail!(selfcal::error::Error::Input(format!(
                "simulate: --clock-error {name}: |{e}| s > 1 s"
            )));
        }
        s.clock_error_s = *e;
    }
    Ok(sensors)
}
