//! `selfcal replay`: a recording published over iceoryx2 as drivers would.

use super::prelude::*;
use anyhow::bail;
use selfcal::recording::Recording;
use selfcal::replay::replay;
use selfcal::replay::ReplayOptions;
use std::time::Instant;

#[derive(Args)]
pub struct ReplayArgs {
    /// Recording directory.
    recording: PathBuf,
    /// Playback speed: a factor ("1.0", "4") or "max".
    #[arg(long, default_value = "1.0")]
    speed: String,
    /// Stamp scans with the wall clock at publication (a live driver).
    #[arg(long)]
    restamp: bool,
    /// Start this many seconds into the recording.
    #[arg(long, default_value_t = 0.0)]
    start: f64,
    /// Wait this long for the daemon's subscribers (s).
    #[arg(long, default_value_t = 30.0, env = "SELFCAL_REPLAY_WAIT_S")]
    wait: f64,
    /// Configuration file (its `[ipc]` section names the services).
    #[arg(long)]
    config: Option<PathBuf>,
    /// "NAME=AT,STEP": from AT seconds into the recording, sensor NAME's
    /// stamps are STEP seconds off (negative: back), as when one driver's
    /// clock steps (PTP, NTP).
    #[arg(long, allow_hyphen_values = true)]
    clock_step: Option<String>,
}

/// `selfcal replay`: a recording published as LiDAR drivers would.
pub fn cmd_replay(a: ReplayArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let rec = Recording::open(&a.recording)?;
    let speed = match a.speed.as_str() {
        "max" => None,
        s => match s.parse::<f64>() {
            Ok(v) if v > 0.0 && v.is_finite() => Some(v),
            _ => bail!(selfcal::error::Error::Input(format!(
                "--speed {s:?}: expected a positive factor or \"max\""
            ))),
        },
    };
    let clock_step = a.clock_step.as_deref().map(|s| clock_step(&rec, s)).transpose()?;
    let stop = stop_flag()?;
    let opts = ReplayOptions {
        speed,
        restamp: a.restamp,
        start_s: a.start,
        wait_for_subscriber_s: a.wait,
        clock_step,
    };
    let t0 = Instant::now();
    let stats = replay(&rec, &cfg.ipc, &opts, &stop, &mut |_| {})?;
    eprintln!(
        "selfcal: replayed {} scans ({} skipped) in {:.1} s",
        stats.published,
        stats.skipped,
        t0.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

/// `--clock-step NAME=AT,STEP` against the recording's sensors.
fn clock_step(rec: &Recording, s: &str) -> Result<selfcal::replay::ClockStep> {
    let bad = || selfcal::error::Error::Input(format!("--clock-step {s:?}: expected \"NAME=AT,STEP\" (s)"));
    let (name, v) = s.split_once('=').ok_or_else(bad)?;
    let (at, step) = v.split_once(',').ok_or_else(bad)?;
    let (at_s, step_s): (f64, f64) = (at.trim().parse().map_err(|_| bad())?, step.trim().parse().map_err(|_| bad())?);
    if !(at_s.is_finite() && step_s.is_finite() && at_s >= 0.0) {
        bail!(bad());
    }
    let Some(sensor) = rec.meta.sensors.iter().position(|x| x.name == name.trim()) else {
        bail!(selfcal::error::Error::Input(format!(
            "--clock-step: no sensor {name:?} in the recording"
        )));
    };
    Ok(selfcal::replay::ClockStep { sensor, at_s, step_s })
}
