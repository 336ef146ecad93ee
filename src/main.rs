//! The `selfcal` command line. One entry function per command; every error
//! comes back here and is reported once, with a distinct exit code.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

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

mod cmd;
use cmd::{bench, calibrate, config, demo, eval, export, import, monitor, odometry, replay, report, run, simulate, status, store, watch};

/// Exit codes: scripts and systemd tell failures apart by them.
pub mod exit {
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
    Demo(demo::DemoArgs),
    /// The daemon: calibrate and monitor live scans from iceoryx2.
    Run(run::RunArgs),
    /// Publish a recording over iceoryx2 as LiDAR drivers would.
    Replay(replay::ReplayArgs),
    /// Print a running daemon's estimates and alerts as they come.
    Watch(watch::WatchArgs),
    /// Deployed version, saved monitor state and live counters.
    Status(status::StatusArgs),
    /// List or roll back calibration store versions.
    Store(store::StoreArgs),
    /// Simulate a drive with two LiDARs and write it as a recording.
    Simulate(simulate::SimulateArgs),
    /// Convert KITTI, nuScenes or PCD scans, or a ROS bag, into a recording.
    Import(import::ImportArgs),
    /// Run one sensor's GPIS odometry over a recording and write TUM.
    Odometry(odometry::OdometryArgs),
    /// Measure per-scan time and memory over a long simulated drive.
    Bench(bench::BenchArgs),
    /// Calibrate every sensor of a recording against the reference.
    Calibrate(calibrate::CalibrateArgs),
    /// Run the daemon's drift decisions over a recording, offline and deterministic.
    Monitor(monitor::MonitorArgs),
    /// Compare a calibration result with the recording's ground truth.
    Eval(eval::EvalArgs),
    /// Write a calibration result in a perception stack's file (Autoware, Apollo, URDF, JSON).
    Export(export::ExportArgs),
    /// Write a calibration as one HTML page: scans placed with the deployed and the estimated extrinsic, trajectories, residuals.
    Report(report::ReportArgs),
    /// Print the effective configuration (defaults, or a file after validation).
    Config(config::ConfigArgs),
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
        Cmd::Demo(a) => demo::cmd_demo(a),
        Cmd::Run(a) => run::cmd_run(a),
        Cmd::Replay(a) => replay::cmd_replay(a),
        Cmd::Watch(a) => watch::cmd_watch(a),
        Cmd::Status(a) => status::cmd_status(a),
        Cmd::Store(a) => store::cmd_store(a),
        Cmd::Simulate(a) => simulate::cmd_simulate(a),
        Cmd::Import(a) => import::cmd_import(a),
        Cmd::Odometry(a) => odometry::cmd_odometry(a),
        Cmd::Bench(a) => bench::cmd_bench(a),
        Cmd::Calibrate(a) => calibrate::cmd_calibrate(a),
        Cmd::Monitor(a) => monitor::cmd_monitor(a),
        Cmd::Eval(a) => eval::cmd_eval(a),
        Cmd::Export(a) => export::cmd_export(a),
        Cmd::Report(a) => report::cmd_report(a),
        Cmd::Config(a) => config::cmd_config(a),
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

/// One line to stdout, a closed stdout ending the job (`out!`).
pub fn out_line(s: &str) {
    out!("{s}");
}
