//! `selfcal run`: the daemon.

use super::prelude::*;
use selfcal::daemon;
use selfcal::daemon::Mode;
use std::time::Instant;

#[derive(Args)]
pub struct RunArgs {
    /// Configuration file (default: built-in defaults, as config/selfcal.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override `daemon.mode`.
    #[arg(long, value_enum)]
    mode: Option<Mode>,
    /// Override `daemon.store_dir`.
    #[arg(long)]
    store: Option<PathBuf>,
}

/// `selfcal run`: the daemon. READY goes to systemd once every subscriber
/// is connected; WATCHDOG while all threads run, so a wedged thread gets
/// the service restarted.
pub fn cmd_run(a: RunArgs) -> Result<ExitCode> {
    let mut cfg = load_config(&a.config)?;
    if let Some(m) = a.mode {
        cfg.daemon.mode = m;
    }
    if let Some(s) = a.store {
        cfg.daemon.store_dir = s;
    }
    let stop = stop_flag()?;
    let watchdog = sd_notify::watchdog_enabled();
    let mut last_ping = Instant::now();
    let mut ready = || {
        let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
        // Tests and the demo wait for this line on stdout.
        println!("selfcal: ready");
    };
    let mut alive = || {
        if let Some(w) = watchdog {
            if last_ping.elapsed() >= w / 2 {
                let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
                last_ping = Instant::now();
            }
        }
    };
    let report = daemon::run(&cfg, stop, &mut ready, &mut alive);
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    let report = report?;
    for (pair, st) in &report.state.pairs {
        tracing::info!(pair = %pair, decisions = st.decisions, agreements = st.agreements, alerts = st.alerts, "stopped");
    }
    Ok(ExitCode::SUCCESS)
}
