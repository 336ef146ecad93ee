//! `selfcal watch`: a running daemon's estimates and alerts as they come.

use super::prelude::*;
use iceoryx2::prelude::*;
use selfcal::config::Config;
use selfcal::ipc;
use selfcal::ipc::messages as msg;
use std::sync::atomic::Ordering;
use std::time::Duration;
use std::time::Instant;

/// Subscribers to every pair's estimates and alerts.
pub struct Watcher {
    pairs: Vec<(String, ipc::EstimateService, ipc::AlertService, ipc::EventService)>,
    // Declared last: fields drop in order, and the node must outlive its services.
    _node: Node<ipc::Ipc>,
}

pub type EstSub = iceoryx2::port::subscriber::Subscriber<ipc::Ipc, msg::ExtrinsicEstimate, ()>;

pub type AlertSub = iceoryx2::port::subscriber::Subscriber<ipc::Ipc, msg::DriftAlert, ()>;

impl Watcher {
    pub fn new(cfg: &Config) -> Result<Watcher> {
        let node = ipc::node(&cfg.ipc, &format!("selfcal-watch-{}", std::process::id()))?;
        let mut pairs = Vec::new();
        for t in &cfg.sensors[1..] {
            let p = ipc::pair_name(&cfg.sensors[0].name, &t.name);
            let e = ipc::estimate_service(&node, &cfg.ipc, &p)?;
            let a = ipc::alert_service(&node, &cfg.ipc, &p)?;
            let ev = ipc::event_service(&node, &ipc::alert_service_name(&cfg.ipc, &p))?;
            pairs.push((p, e, a, ev));
        }
        Ok(Watcher { pairs, _node: node })
    }

    #[allow(clippy::type_complexity)]
    pub fn subscribers(&self) -> Result<Vec<(EstSub, AlertSub, ipc::EventListener<ipc::Ipc>)>> {
        self.pairs
            .iter()
            .map(|(_, e, a, ev)| {
                Ok((
                    e.subscriber_builder()
                        .create()
                        .map_err(|e| anyhow::anyhow!("estimate subscriber: {e:?}"))?,
                    a.subscriber_builder()
                        .create()
                        .map_err(|e| anyhow::anyhow!("alert subscriber: {e:?}"))?,
                    ev.listener_builder()
                        .create()
                        .map_err(|e| anyhow::anyhow!("alert listener: {e:?}"))?,
                ))
            })
            .collect()
    }
}

/// One estimate as a line of text.
pub fn estimate_line(e: &msg::ExtrinsicEstimate) -> String {
    let status = match e.status {
        msg::STATUS_CONVERGED => "converged",
        msg::STATUS_INSUFFICIENT_EXCITATION => "insufficient_excitation",
        msg::STATUS_DEGENERATE_SCENE => "degenerate_scene",
        msg::STATUS_DIVERGED => "diverged",
        _ => "deployed",
    };
    let p = &e.pose;
    let sd = |i: usize| e.covariance[i * 7].max(0.0).sqrt();
    format!(
        "estimate {} {status}: x {:.4} y {:.4} z {:.4} m  roll {:.3} pitch {:.3} yaw {:.4} deg  (σ {:.4} m, {:.4}°)  \
         drift d² {:.1}/{:.1}  deployed v{}  scans {}/{} dropped {}/{} alerts {}",
        msg::decode_name(&e.pair),
        p[0],
        p[1],
        p[2],
        p[3],
        p[4],
        p[5],
        sd(0).hypot(sd(1)),
        sd(5),
        e.statistic,
        e.threshold,
        e.deployed_version,
        e.reference.scans,
        e.target.scans,
        e.reference.dropped_scans,
        e.target.dropped_scans,
        e.alerts
    )
}

/// One alert as a line of text.
pub fn alert_line(a: &msg::DriftAlert) -> String {
    // DoF the data did not determine carry no delta worth printing.
    let names = ["x", "y", "z", "roll", "pitch", "yaw"];
    let dofs: Vec<String> = (0..6)
        .map(|i| {
            if a.observable & (1 << i) != 0 {
                format!("{} {:+.4}{}", names[i], a.delta[i], if i < 3 { " m" } else { "°" })
            } else {
                format!("{} n/o", names[i])
            }
        })
        .collect();
    format!(
        "ALERT {} {}: Δ {}  d² {:.1} > {:.1} (confidence {:.6}){}",
        msg::decode_name(&a.pair),
        if a.severity == msg::SEVERITY_MAJOR { "major" } else { "drift" },
        dofs.join(", "),
        a.statistic,
        a.threshold,
        a.confidence,
        if a.applied == 1 {
            format!("  applied as v{}", a.new_version)
        } else {
            if a.mode == msg::MODE_ACTIVE {
                "  (applied once post-change data suffice)".into()
            } else {
                "  (shadow: not applied)".into()
            }
        }
    )
}

#[derive(Args)]
pub struct WatchArgs {
    /// Configuration file (its `[ipc]` and `[[sensors]]` name the services).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Stop after this many seconds (default: until SIGINT).
    #[arg(long)]
    seconds: Option<f64>,
}

/// `selfcal watch`: estimates and alerts, live, one line each.
pub fn cmd_watch(a: WatchArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let stop = stop_flag()?;
    let w = Watcher::new(&cfg)?;
    let subs = w.subscribers()?;
    let t0 = Instant::now();
    while !stop.load(Ordering::Relaxed) && a.seconds.is_none_or(|s| t0.elapsed().as_secs_f64() < s) {
        // Alerts wake us at once; estimates are looked at on the way.
        if let Some((_, _, l)) = subs.first() {
            ipc::wait_drain(l, Duration::from_millis(200))?;
        }
        for (es, al, l) in &subs {
            let _ = l.try_wait(|_| {});
            while let Ok(Some(s)) = al.receive() {
                out_line(&alert_line(&s));
            }
            while let Ok(Some(s)) = es.receive() {
                out_line(&estimate_line(&s));
            }
        }
    }
    drop(subs);
    drop(w);
    Ok(ExitCode::SUCCESS)
}
