//! One file per command: its arguments and its entry function. Errors go
//! back to `main`, which reports them once.

pub mod bench;
pub mod calibrate;
pub mod config;
pub mod demo;
pub mod eval;
pub mod export;
pub mod import;
pub mod monitor;
pub mod odometry;
pub mod replay;
pub mod report;
pub mod run;
pub mod simulate;
pub mod status;
pub mod store;
pub mod watch;

/// What every command starts from.
mod prelude {
    pub use super::{load_config, parse_pose, progress_bar, stop_flag};
    pub use crate::{exit, out_line};
    pub use anyhow::{Context, Result};
    pub use clap::Args;
    pub use std::path::PathBuf;
    pub use std::process::ExitCode;
}

use anyhow::{Context, Result};
use selfcal::config::Config;
use selfcal::geometry::PoseDeg;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

/// Parses "x,y,z,roll_deg,pitch_deg,yaw_deg".
pub fn parse_pose(s: &str) -> std::result::Result<PoseDeg, String> {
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

/// The configuration of `--config`, or the defaults.
pub fn load_config(p: &Option<PathBuf>) -> Result<Config> {
    Ok(match p {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    })
}

/// SIGTERM and SIGINT set the returned flag; threads look at it.
pub fn stop_flag() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, stop.clone()).context("installing a signal handler")?;
    }
    Ok(stop)
}

/// A progress bar on stderr for long offline work. indicatif draws it only
/// on a terminal: under systemd, in CI or into a pipe it stays quiet.
pub fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    if let Ok(style) = indicatif::ProgressStyle::with_template("{msg:>12} [{bar:32}] {pos}/{len} {elapsed_precise} (eta {eta})") {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(what.to_string());
    bar
}
