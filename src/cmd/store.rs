//! `selfcal store`: the calibration store's versions, and rollback.

use super::prelude::*;
use clap::Subcommand;
use selfcal::store::Store;

#[derive(Args)]
pub struct StoreArgs {
    #[command(subcommand)]
    cmd: StoreCmd,
    /// Configuration file (its `daemon.store_dir`).
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// Store directory (overrides the config).
    #[arg(long, global = true)]
    dir: Option<PathBuf>,
}

#[derive(Subcommand)]
enum StoreCmd {
    /// Every version, oldest first; `*` marks the deployed one.
    List,
    /// Deploy an earlier version again (recorded as a new version).
    Rollback {
        /// The version to bring back.
        version: u32,
    },
    /// Commit versions in a loop (crash-safety test helper).
    #[command(hide = true)]
    Stress {
        /// Versions to write.
        count: u32,
    },
}

/// `selfcal store`: the calibration history.
pub fn cmd_store(a: StoreArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let store = Store::open(a.dir.as_deref().unwrap_or(&cfg.daemon.store_dir))?;
    match a.cmd {
        StoreCmd::List => {
            let cur = store.current()?.map(|v| v.version);
            for v in store.list()? {
                let mark = if Some(v.version) == cur { "*" } else { " " };
                out_line(&format!("{mark} v{:<4} {:>10}  {}", v.version, v.created_unix_s, v.reason));
                for (name, p) in &v.sensors {
                    out_line(&format!(
                        "        {name}: x {:.4} y {:.4} z {:.4} roll {:.3} pitch {:.3} yaw {:.4}",
                        p.x, p.y, p.z, p.roll_deg, p.pitch_deg, p.yaw_deg
                    ));
                }
            }
        }
        StoreCmd::Rollback { version } => {
            let v = store.rollback(version)?;
            out_line(&format!("deployed v{} ({})", v.version, v.reason));
        }
        StoreCmd::Stress { count } => {
            let base: std::collections::BTreeMap<_, _> = cfg.sensors.iter().map(|s| (s.name.clone(), s.extrinsic)).collect();
            for k in 0..count {
                let mut m = base.clone();
                for p in m.values_mut() {
                    p.x += k as f64 * 1e-3;
                }
                store.commit(&cfg.sensors[0].name, m, &format!("stress {k}"))?;
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
