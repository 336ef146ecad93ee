//! The `selfcal` command line. One entry function per command; every error
//! comes back here and is reported once, with a distinct exit code.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use selfcal::geometry::PoseDeg;
use selfcal::recording::import::{self, SourceKind, SplitOptions};
use selfcal::recording::{tum, Recording};
use selfcal::sim::{self, trajectory::PathKind, SimOptions};
use selfcal::track::{SensorTrack, TrackConfig};
use std::path::PathBuf;
use std::process::ExitCode;

mod live;

/// `println!` that treats a closed stdout (`selfcal … | head`) as the end
/// of the job, as Unix tools do, instead of panicking.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        if let Err(e) = writeln!(std::io::stdout(), $($arg)*) {
            if e.kind() == std::io::ErrorKind::BrokenPipe {
                std::process::exit(0);
            }
        }
    }};
}

mod cmd_monitor;

/// Exit codes: scripts and systemd tell failures apart by them.
mod exit {
    /// A runtime failure (I/O, a thread died).
    pub const FAILURE: u8 = 1;
    /// Bad input: a malformed recording, config or argument value, or a
    /// file named on the command line that is not there.
    pub const BAD_INPUT: u8 = 3;
    /// `calibrate` wrote a result, but its status is not `converged`.
    pub const NOT_CONVERGED: u8 = 4;
}

#[derive(Parser)]
#[command(name = "selfcal", version, about = "Always-on extrinsic calibration of non-overlapping LiDARs")]
struct Cli {
    /// Log filter (tracing env-filter syntax), e.g. "info" or "selfcal=debug".
    #[arg(long, global = true, default_value = "warn", env = "SELFCAL_LOG")]
    log: String,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run a simulated drive through the real daemon path (daemon + replay over iceoryx2).
    Demo(live::DemoArgs),
    /// The daemon: calibrate and monitor live scans from iceoryx2.
    Run(live::RunArgs),
    /// Publish a recording over iceoryx2 as LiDAR drivers would.
    Replay(live::ReplayArgs),
    /// Print a running daemon's estimates and alerts as they come.
    Watch(live::WatchArgs),
    /// Deployed version, saved monitor state and live counters.
    Status(live::StatusArgs),
    /// List or roll back calibration store versions.
    Store(live::StoreArgs),
    /// Simulate a drive with two LiDARs and write it as a recording.
    Simulate(SimulateArgs),
    /// Convert KITTI, nuScenes or PCD scans into a recording.
    Import(ImportArgs),
    /// Run one sensor's GPIS odometry over a recording and write TUM.
    Odometry(OdometryArgs),
    /// Measure per-scan time and memory over a long simulated drive.
    Bench(BenchArgs),
    /// Calibrate every sensor of a recording against the reference.
    Calibrate(CalibrateArgs),
    /// Run the daemon's drift decisions over a recording, offline and deterministic.
    Monitor(cmd_monitor::MonitorArgs),
    /// Compare a calibration result with the recording's ground truth.
    Eval(EvalArgs),
    /// Write a calibration result in a perception stack's file (Autoware, Apollo, URDF, JSON).
    Export(ExportArgs),
    /// Print the effective configuration (defaults, or a file after validation).
    Config(ConfigArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Colour only on a terminal: under systemd, stderr goes to journald,
    // which stamps lines itself and shows escape codes verbatim.
    use std::io::IsTerminal;
    let tty = std::io::stderr().is_terminal();
    let builder = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_new(&cli.log).unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .with_ansi(tty);
    let _ = if tty || std::env::var_os("JOURNAL_STREAM").is_none() {
        builder.try_init()
    } else {
        builder.without_time().try_init()
    };
    let res = match cli.cmd {
        Cmd::Demo(a) => live::cmd_demo(a),
        Cmd::Run(a) => live::cmd_run(a),
        Cmd::Replay(a) => live::cmd_replay(a),
        Cmd::Watch(a) => live::cmd_watch(a),
        Cmd::Status(a) => live::cmd_status(a),
        Cmd::Store(a) => live::cmd_store(a),
        Cmd::Simulate(a) => cmd_simulate(a),
        Cmd::Import(a) => cmd_import(a),
        Cmd::Odometry(a) => cmd_odometry(a),
        Cmd::Bench(a) => cmd_bench(a),
        Cmd::Calibrate(a) => cmd_calibrate(a),
        Cmd::Monitor(a) => cmd_monitor::cmd_monitor(a),
        Cmd::Eval(a) => cmd_eval(a),
        Cmd::Export(a) => cmd_export(a),
        Cmd::Config(a) => cmd_config(a),
    };
    match res {
        Ok(code) => code,
        Err(e) => {
            eprintln!("selfcal: error: {e:#}");
            // Bad input is the user's to fix; anything else is ours. A file
            // that is not there is a path the user gave (a recording, a
            // result, a config, an output's folder): theirs too.
            use selfcal::error::Error as E;
            let not_found = |k: std::io::ErrorKind| k == std::io::ErrorKind::NotFound;
            let bad_input = e.chain().any(|c| match c.downcast_ref::<E>() {
                Some(E::Format { .. } | E::Config { .. } | E::Input(_)) => true,
                Some(E::Io { err, .. }) => not_found(err.kind()),
                _ => c.downcast_ref::<std::io::Error>().is_some_and(|io| not_found(io.kind())),
            });
            ExitCode::from(if bad_input { exit::BAD_INPUT } else { exit::FAILURE })
        }
    }
}

/// One line to stdout (`out!` for the other module).
fn out_line(s: &str) {
    out!("{s}");
}

/// Parses "x,y,z,roll_deg,pitch_deg,yaw_deg".
fn parse_pose(s: &str) -> std::result::Result<PoseDeg, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| format!("{e}"))?;
    if v.len() != 6 || v.iter().any(|x| !x.is_finite()) {
        return Err("expected six finite numbers: x,y,z,roll_deg,pitch_deg,yaw_deg".into());
    }
    Ok(PoseDeg {
        x: v[0],
        y: v[1],
        z: v[2],
        roll_deg: v[3],
        pitch_deg: v[4],
        yaw_deg: v[5],
    })
}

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
struct SimulateArgs {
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
fn cmd_simulate(a: SimulateArgs) -> Result<ExitCode> {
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
        && (0.0..=5.0).contains(&a.undulation)
        && (0.0..=10.0).contains(&a.max_lateral_accel))
    {
        bail!(selfcal::error::Error::Input(format!(
            "simulate: 0 < duration ≤ 3600, 0 ≤ speed ≤ 70, noise ≥ 0, 0 ≤ dropout < 1, |crossfall| ≤ 0.1, 0 ≤ undulation ≤ 5, 0 ≤ max lateral accel ≤ 10, {}, {}",
            sim::SensorModel::BOUNDS,
            sim::body::BodyParams::BOUNDS
        )));
    }
    if a.force {
        selfcal::recording::format::remove_recording(&a.out)?;
    }
    let t0 = std::time::Instant::now();
    let rep = sim::simulate(&o, &a.out)?;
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

#[derive(Args)]
struct ImportArgs {
    /// Source layout.
    #[arg(value_enum)]
    kind: ImportKind,
    /// Folder of source scans.
    src: PathBuf,
    /// Output recording directory.
    #[arg(long)]
    out: PathBuf,
    /// Split each scan into a front and a rear half (a dual recording).
    #[arg(long)]
    split: bool,
    /// FoV of each half (deg).
    #[arg(long, default_value_t = 120.0)]
    fov: f64,
    /// Pose of the source sensor in the vehicle frame.
    #[arg(long, value_parser = parse_pose, default_value = "0,0,1.73,0,0,0")]
    sensor_pose: PoseDeg,
    /// True pose of the virtual rear sensor in the front sensor's frame.
    #[arg(long, value_parser = parse_pose, default_value = "-0.5,0.05,-0.02,0.3,-0.2,179.2")]
    rear_transform: PoseDeg,
    /// Error of the rear's deployed extrinsic, applied as truth·error.
    #[arg(long, value_parser = parse_pose, default_value = "0.25,-0.2,0.03,0.2,-0.2,2")]
    nominal_error: PoseDeg,
    /// Scan period (ms) when files carry no stamps.
    #[arg(long, default_value_t = 100)]
    period_ms: u64,
    /// Spinning sensor without per-point times: derive them from azimuth
    /// (cw: Velodyne HDL-64 as in KITTI raw, cut behind the sensor), so the
    /// tracks de-skew the sweep. Wrong for already compensated scans.
    #[arg(long, value_enum, default_value_t = SpinArg::None)]
    spin: SpinArg,
    /// Replace an existing recording at --out.
    #[arg(long)]
    force: bool,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum SpinArg {
    None,
    Cw,
    Ccw,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ImportKind {
    Kitti,
    Nuscenes,
    Pcd,
}

/// `selfcal import`: public dataset layouts into recording format v1.
fn cmd_import(a: ImportArgs) -> Result<ExitCode> {
    let kind = match a.kind {
        ImportKind::Kitti => SourceKind::Kitti,
        ImportKind::Nuscenes => SourceKind::Nuscenes,
        ImportKind::Pcd => SourceKind::Pcd,
    };
    if a.force {
        selfcal::recording::format::remove_recording(&a.out)?;
    }
    let period_ns = a.period_ms * 1_000_000;
    let split = a.split.then_some(SplitOptions {
        fov_deg: a.fov,
        sensor_pose: a.sensor_pose,
        front_rear: a.rear_transform,
        nominal_perturbation: a.nominal_error,
        period_ns,
        start_ns: sim::START_NS,
    });
    let spin = match a.spin {
        SpinArg::None => import::Spin::None,
        SpinArg::Cw => import::Spin::Cw,
        SpinArg::Ccw => import::Spin::Ccw,
    };
    let rep = import::import(kind, &a.src, &a.out, split, a.sensor_pose, period_ns, spin)?;
    out!("wrote {}: {} scans per sensor, {} points", a.out.display(), rep.scans, rep.points);
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
struct OdometryArgs {
    /// Recording directory.
    recording: PathBuf,
    /// Sensor name (default: the reference).
    #[arg(long)]
    sensor: Option<String>,
    /// Output TUM trajectory.
    #[arg(long)]
    out: PathBuf,
    /// Also print relative errors against `<recording>/<sensor>.tum`.
    #[arg(long)]
    eval: bool,
    /// Configuration file (default: built-in defaults, as config/selfcal.toml).
    #[arg(long)]
    config: Option<PathBuf>,
}

/// `selfcal odometry`: one sensor's GPIS odometry, as the daemon runs it.
fn cmd_odometry(a: OdometryArgs) -> Result<ExitCode> {
    let rec = Recording::open(&a.recording)?;
    let name = a.sensor.unwrap_or_else(|| rec.meta.reference.clone());
    let si = rec
        .meta
        .sensor_index(&name)
        .ok_or_else(|| selfcal::error::Error::Input(format!("no sensor {name:?} in {}", a.recording.display())))?;
    let cfg = load_config(&a.config)?;
    let mut track = SensorTrack::new(&name, &rec.meta.sensors[si].nominal, cfg.calibration.track);
    let mut poses = Vec::new();
    let mut pts = Vec::new();
    let t0 = std::time::Instant::now();
    for s in &rec.scans[si] {
        rec.read_scan_into(si, s, &mut pts)?;
        match track.process(s.stamp_ns, &pts) {
            Ok(u) => {
                // Per scan, for tracing where a track lost itself (`--log selfcal=debug`).
                tracing::debug!(
                    t = s.stamp_ns as f64 * 1e-9,
                    source = ?u.source,
                    bev = u.bev_points,
                    inliers = u.inliers,
                    iterations = u.iterations,
                    x = u.pose.x,
                    y = u.pose.y,
                    yaw_deg = u.pose.theta.to_degrees(),
                    "scan"
                );
                poses.push((s.stamp_ns as f64 * 1e-9, track.pose3d(&u)))
            }
            Err(e) => tracing::warn!(scan = %s.path.display(), "dropped: {e}"),
        }
    }
    let el = t0.elapsed().as_secs_f64();
    tum::write(&a.out, &poses)?;
    let c = track.counters();
    out!(
        "{}: {} scans ({} dropped, {} predicted, {} recovered), {} invalid points, {:.2} ms/scan, map {} cells",
        name,
        c.scans,
        c.dropped_scans,
        c.predicted,
        c.recoveries,
        c.invalid_points.total(),
        1e3 * el / c.scans.max(1) as f64,
        track.map_stats().cells
    );
    if a.eval {
        let gt_path = a.recording.join(format!("{name}.tum"));
        let gt = tum::read(&gt_path).with_context(|| "--eval needs the true trajectory")?;
        let e = selfcal::eval::odometry_errors(&poses, &gt);
        out!(
            "relative error (10-100 m, {} segments): 3-D {:.3} % translation, {:.3} deg/100 m rotation; planar {:.3} %, {:.3} deg/100 m; over 1 s: yaw {:.4} deg RMS, translation {:.4} m RMS",
            e.segments, e.trans3d_pct, e.rot3d_deg_per_100m, e.trans_pct, e.rot_deg_per_100m, e.yaw_rms_1s_deg, e.trans_rms_1s_m
        );
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
struct BenchArgs {
    /// Simulated drive length (minutes).
    #[arg(long, default_value_t = 10.0)]
    minutes: f64,
    /// Seed.
    #[arg(long, default_value_t = 7)]
    seed: u64,
}

/// Resident set size of this process (kB), from /proc.
fn rss_kb() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines().find(|l| l.starts_with("VmRSS:"))?.split_whitespace().nth(1)?.parse().ok()
}

/// `selfcal bench`: a long drive rendered on the fly (no disk) through one
/// `SensorTrack`, reporting per-scan time percentiles and the RSS at each
/// minute: memory must not grow with the length of the drive.
fn cmd_bench(a: BenchArgs) -> Result<ExitCode> {
    if !(a.minutes > 0.0 && a.minutes <= 120.0) {
        bail!(selfcal::error::Error::Input("--minutes must be in (0, 120]".into()));
    }
    let o = SimOptions {
        seed: a.seed,
        duration_s: a.minutes * 60.0,
        ..SimOptions::default()
    };
    let world = sim::World::new(&o);
    let mut track = SensorTrack::new("front", &o.sensors[0].nominal, TrackConfig::default());
    let n = (o.duration_s * o.rate_hz) as usize;
    let mut pts = Vec::new();
    let mut times = Vec::with_capacity(n);
    let mut rss = Vec::new();
    out!(
        "simulated drive: {:.1} min, {:.1} km, one 32-beam sensor",
        a.minutes,
        world.path.length() / 1000.0
    );
    for i in 0..n {
        let t = i as f64 / o.rate_hz;
        sim::render_scan(&o, &world, 0, t, &mut sim::rng::Rng::fork(o.seed, i as u64), &mut pts);
        let t0 = std::time::Instant::now();
        let _ = track.process(sim::stamp_ns(t), &pts);
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        if (i + 1) % (60.0 * o.rate_hz) as usize == 0 {
            let r = rss_kb().unwrap_or(0);
            let st = track.map_stats();
            rss.push(r);
            out!(
                "minute {:>3}: RSS {:>7} kB, map {} cells ({} slots, ~{} kB) / {} GPs / {} points, {} evicted",
                rss.len(),
                r,
                st.cells,
                st.slots,
                st.heap_bytes / 1024,
                st.gps,
                st.points,
                st.evicted
            );
        }
    }
    times.sort_by(f64::total_cmp);
    let pct = |q: f64| times[((times.len() - 1) as f64 * q) as usize];
    out!(
        "per scan (preprocess + odometry + amortised map): p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        pct(0.5),
        pct(0.9),
        pct(0.99),
        pct(1.0)
    );
    if rss.len() >= 2 {
        let (first, last) = (rss[0] as f64, *rss.last().unwrap() as f64);
        out!(
            "RSS minute 1 → minute {}: {:.0} → {:.0} kB ({:+.1} %)",
            rss.len(),
            first,
            last,
            100.0 * (last / first - 1.0)
        );
    }
    let c = track.counters();
    out!(
        "scans {} (dropped {}, predicted {}, recovered {}, map resets {})",
        c.scans,
        c.dropped_scans,
        c.predicted,
        c.recoveries,
        c.map_resets
    );
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
struct CalibrateArgs {
    /// Recording directory.
    recording: PathBuf,
    /// Result JSON (one object per target; a single object for two sensors).
    #[arg(long)]
    out: PathBuf,
    /// Estimator for the planar part.
    #[arg(long, value_enum, default_value_t = selfcal::calibrate::Method::Full)]
    method: selfcal::calibrate::Method,
    /// Configuration file (default: built-in defaults, as config/selfcal.toml).
    #[arg(long)]
    config: Option<PathBuf>,
}

/// `selfcal calibrate`: the offline pipeline over a recording. Exits 0 when
/// every result converged and 4 when a result was written with another
/// status, so scripts cannot mistake an honest "don't know" for an answer.
fn cmd_calibrate(a: CalibrateArgs) -> Result<ExitCode> {
    use std::io::IsTerminal;
    let rec = Recording::open(&a.recording)?;
    let tty = std::io::stderr().is_terminal();
    let progress = |f: f64| {
        if tty {
            eprint!("\rtracking {:>3.0} %", 100.0 * f);
        }
    };
    let t0 = std::time::Instant::now();
    let cfg = load_config(&a.config)?;
    let results = selfcal::calibrate::calibrate(&rec, &cfg.calibration, a.method, &progress)?;
    if tty {
        eprintln!();
    }
    let json = if results.len() == 1 {
        serde_json::to_string_pretty(&results[0])?
    } else {
        serde_json::to_string_pretty(&results)?
    };
    std::fs::write(&a.out, json + "\n").with_context(|| format!("writing {}", a.out.display()))?;
    for r in &results {
        let (e, s) = (&r.extrinsic, &r.std);
        out!("{} → {}  [{:?}]  status: {:?}", r.reference, r.target, r.details.method, r.status);
        out!(
            "  x {:>9.4} ± {:.4} m    y {:>9.4} ± {:.4} m    z {:>9.4} ± {:.4} m",
            e.x,
            s.x,
            e.y,
            s.y,
            e.z,
            s.z
        );
        out!(
            "  roll {:>7.3} ± {:.3}°   pitch {:>7.3} ± {:.3}°   yaw {:>8.3} ± {:.3}°",
            e.roll_deg,
            s.roll_deg,
            e.pitch_deg,
            s.pitch_deg,
            e.yaw_deg,
            s.yaw_deg
        );
        let o = &r.details.observable;
        out!(
            "  observable: x {} y {} yaw {} | z {} roll {} pitch {}   refinement: {} ({} scans)",
            o.x,
            o.y,
            o.yaw,
            o.z,
            o.roll,
            o.pitch,
            r.details.refinement,
            r.details.refine_scans
        );
        // The two estimates `full` combines, so a fused answer can be read
        // against what it was made of (planar, levelled frames).
        for (what, e) in [
            ("hand-eye", &r.details.handeye_estimate),
            ("refinement", &r.details.refinement_estimate),
        ] {
            if let Some(e) = e {
                out!(
                    "  {what:>10}: x {:.4} ± {:.4} m  y {:.4} ± {:.4} m  yaw {:.3} ± {:.3}°",
                    e.x,
                    e.std_x,
                    e.y,
                    e.std_y,
                    e.yaw_deg,
                    e.std_yaw_deg
                );
            }
        }
        if let Some(c) = &r.details.clock_offset {
            out!(
                "  clock: {}'s stamps {:+.1} ± {:.1} ms against {}'s ({} yaw increments){}",
                r.target,
                c.offset_s * 1e3,
                c.std_s * 1e3,
                r.reference,
                c.samples,
                if c.applied { ", corrected" } else { "" }
            );
        }
        if let Some(x) = &r.details.excitation {
            out!(
                "  excitation: yaw spread {:.1}°, {} left / {} right turns, λmin {:.3e}, κ {:.1}",
                x.yaw_spread_deg,
                x.left_turns,
                x.right_turns,
                x.lambda_min,
                x.condition
            );
        }
        out!(
            "  pairs {} ({} rejected by the rotation gate, {} by the length gate, {} beyond a car's grip, {} unregistered)",
            r.details.pairs.pairs,
            r.details.pairs.rotation_rejected,
            r.details.pairs.length_rejected,
            r.details.pairs.implausible,
            r.details.pairs.unregistered
        );
    }
    out!("wrote {} in {:.1} s", a.out.display(), t0.elapsed().as_secs_f64());
    let all = results.iter().all(|r| r.status == selfcal::calibrate::Status::Converged);
    Ok(if all {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(exit::NOT_CONVERGED)
    })
}

#[derive(Args)]
struct ExportArgs {
    /// Result JSON written by `calibrate`.
    result: PathBuf,
    /// The stack's file format.
    #[arg(long, value_enum)]
    format: selfcal::export::Format,
    /// Write here (default: standard output).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// `selfcal export`: the result in the file a perception stack reads; a
/// result that did not converge is written too (its undetermined DoF carry
/// the deployed value), with a warning.
fn cmd_export(a: ExportArgs) -> Result<ExitCode> {
    let pairs = selfcal::export::read_result(&a.result)?;
    for p in pairs.iter().filter(|p| p.status != "converged") {
        eprintln!(
            "selfcal: warning: {} → {} is {}: its undetermined DoF carry the deployed value",
            p.parent, p.child, p.status
        );
    }
    let text = selfcal::export::render(&pairs, a.format);
    match &a.out {
        Some(path) => selfcal::store::write_atomic(path, text.as_bytes())?,
        None => {
            use std::io::Write as _;
            let mut o = std::io::stdout();
            if let Err(e) = o.write_all(text.as_bytes()) {
                if e.kind() != std::io::ErrorKind::BrokenPipe {
                    return Err(e.into());
                }
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
struct EvalArgs {
    /// Recording directory (with ground_truth.toml).
    recording: PathBuf,
    /// Result JSON written by `calibrate`.
    result: PathBuf,
    /// Control points for the projection error.
    #[arg(long, default_value_t = 40_000)]
    control_points: usize,
}

/// `selfcal eval`: per-DoF, planar and backward–forward projection errors.
fn cmd_eval(a: EvalArgs) -> Result<ExitCode> {
    let rec = Recording::open(&a.recording)?;
    let gt = rec
        .ground_truth()?
        .ok_or_else(|| selfcal::error::Error::Input(format!("{} has no ground_truth.toml", a.recording.display())))?;
    let text = std::fs::read_to_string(&a.result).with_context(|| format!("reading {}", a.result.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| selfcal::error::Error::format(&a.result, e.to_string()))?;
    let items: Vec<serde_json::Value> = match v {
        serde_json::Value::Array(a) => a,
        o => vec![o],
    };
    let ri = rec.meta.sensor_index(&rec.meta.reference).unwrap_or(0);
    let control = selfcal::eval::control_points(&rec, ri, a.control_points)?;
    for it in items {
        let get = |k: &str| {
            it.get(k)
                .cloned()
                .ok_or_else(|| selfcal::error::Error::format(&a.result, format!("missing {k:?}")))
        };
        let target: String = serde_json::from_value(get("target")?).map_err(|e| selfcal::error::Error::format(&a.result, e.to_string()))?;
        let reference: String =
            serde_json::from_value(get("reference")?).map_err(|e| selfcal::error::Error::format(&a.result, e.to_string()))?;
        let est: PoseDeg =
            serde_json::from_value(get("extrinsic")?).map_err(|e| selfcal::error::Error::format(&a.result, e.to_string()))?;
        let status = get("status")?;
        // Truth at the end of the drive: a mid-drive change is what the result should have found.
        let last = rec.scans[ri].last().map_or(0, |s| s.stamp_ns);
        let (Some(gr), Some(gtt)) = (gt.extrinsic_at(&reference, last), gt.extrinsic_at(&target, last)) else {
            bail!(selfcal::error::Error::Input(format!(
                "ground truth lacks {reference:?} or {target:?}"
            )));
        };
        let truth = gr.to_iso().inverse() * gtt.to_iso();
        let e = selfcal::eval::calibration_errors(&est.to_iso(), &truth, &control);
        out!("{reference} → {target} (status {status}):");
        out!(
            "  error x {:+.4} m  y {:+.4} m  z {:+.4} m  roll {:+.4}°  pitch {:+.4}°  yaw {:+.4}°",
            e.delta.x,
            e.delta.y,
            e.delta.z,
            e.delta.roll_deg,
            e.delta.pitch_deg,
            e.delta.yaw_deg
        );
        out!(
            "  planar {:.4} m; backward-forward projection {:.4} m over {} control points, {:.4} m at 100 m",
            e.planar_m,
            e.projection_m,
            e.control_points,
            e.projection_100m_m
        );
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
struct ConfigArgs {
    /// A config file to validate (default: print the built-in defaults).
    path: Option<PathBuf>,
}

/// `selfcal config`: what the daemon and the offline commands will use.
fn cmd_config(a: ConfigArgs) -> Result<ExitCode> {
    let c = match &a.path {
        Some(p) => selfcal::config::Config::load(p)?,
        None => selfcal::config::Config::default(),
    };
    out!("{}", toml::to_string(&c)?.trim_end());
    Ok(ExitCode::SUCCESS)
}

/// The configuration of `--config`, or the defaults.
fn load_config(p: &Option<PathBuf>) -> Result<selfcal::config::Config> {
    Ok(match p {
        Some(p) => selfcal::config::Config::load(p)?,
        None => selfcal::config::Config::default(),
    })
}
