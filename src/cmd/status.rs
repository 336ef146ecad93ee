//! `selfcal status`: the deployed version, saved monitor state and live counters.

use super::prelude::*;
use super::watch::{estimate_line, Watcher};
use selfcal::daemon;
use selfcal::store::Store;
use std::time::Duration;
use std::time::Instant;

#[derive(Args)]
pub struct StatusArgs {
    /// Configuration file.
    #[arg(long)]
    config: Option<PathBuf>,
    /// How long to wait for a live estimate (s).
    #[arg(long, default_value_t = 2.5)]
    wait: f64,
}

/// `selfcal status`: the deployed version, the saved monitor state and the
/// live counters of a running daemon (its newest estimate).
pub fn cmd_status(a: StatusArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let store = Store::open(&cfg.daemon.store_dir)?;
    match store.current()? {
        Some(v) => out_line(&format!("deployed: v{} ({}), reference {}", v.version, v.reason, v.reference)),
        None => out_line("deployed: from the config (the store has no version)"),
    }
    if let Some(st) = daemon::read_state(&cfg.daemon.store_dir)? {
        for (p, s) in &st.pairs {
            out_line(&format!(
                "state {p}: decisions {} (agreeing {}), refinements {}, alerts {}, would apply {}, suspect {}",
                s.decisions, s.agreements, s.refinements, s.alerts, s.would_apply, s.suspect
            ));
        }
    }
    let w = Watcher::new(&cfg)?;
    let subs = w.subscribers()?;
    let t0 = Instant::now();
    let mut seen = vec![false; subs.len()];
    while t0.elapsed().as_secs_f64() < a.wait && seen.iter().any(|s| !s) {
        for (i, (es, ..)) in subs.iter().enumerate() {
            while let Ok(Some(s)) = es.receive() {
                if !seen[i] {
                    out_line(&format!("live {}", estimate_line(&s)));
                    out_line(&format!(
                        "  counters: invalid points {}/{}, predicted {}/{}, decisions {}, refinements {}",
                        s.reference.invalid_points,
                        s.target.invalid_points,
                        s.reference.predicted,
                        s.target.predicted,
                        s.decisions,
                        s.refinements
                    ));
                }
                seen[i] = true;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    if seen.iter().any(|s| !s) {
        out_line("live: no estimate received (is `selfcal run` up with this config?)");
    }
    Ok(ExitCode::SUCCESS)
}
