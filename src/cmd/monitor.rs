//! `selfcal monitor REC`: the daemon's decisions over a recording, offline.

use super::prelude::*;
use selfcal::daemon::offline::monitor_recording;
use selfcal::daemon::policy::{pose_delta, Action};
use selfcal::daemon::{Mode, SensorConfig};
use selfcal::geometry::PoseDeg;
use selfcal::recording::Recording;

const DOF_NAMES: [&str; 6] = ["x", "y", "z", "roll", "pitch", "yaw"];

#[derive(Args)]
pub struct MonitorArgs {
    /// Recording directory.
    recording: PathBuf,
    /// Configuration file (default: built-in defaults). Its sensors are
    /// the deployed extrinsics when the recording has them all; otherwise
    /// the recording's nominal extrinsics are.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override the config's mode.
    #[arg(long, value_enum)]
    mode: Option<Mode>,
}

/// Prints each alert and apply with its sensor time (s from the first
/// scan), then a summary; with ground truth, each change's first alert.
pub fn cmd_monitor(a: MonitorArgs) -> Result<ExitCode> {
    let mut cfg = load_config(&a.config)?;
    if let Some(m) = a.mode {
        cfg.daemon.mode = m;
    }
    let rec = Recording::open(&a.recording)?;
    deploy_recording_sensors_unless_named(&mut cfg, &rec, a.config.is_some());
    let t0 = rec.scans.iter().filter_map(|s| s.first()).map(|s| s.stamp_ns).min().unwrap_or(0);
    let secs = |ns: u64| ns.saturating_sub(t0) as f64 * 1e-9;
    let mut alerts: Vec<Alerted> = Vec::new();
    let report = monitor_recording(&cfg, &rec, &mut |pair, stamp, action| match action {
        Action::Alert(al) => {
            let t = secs(al.stamp_ns);
            alerts.push(Alerted {
                pair: pair.to_string(),
                t,
                delta: al.delta,
                std: al.std,
                observable: al.observable,
            });
            let bits = al.observable;
            let dof = |i: usize, unit: &str, scale: f64| {
                if bits & (1 << i) != 0 {
                    format!(" {}={:+.3}±{:.3}{unit}", DOF_NAMES[i], al.delta[i] * scale, al.std[i] * scale)
                } else {
                    String::new()
                }
            };
            let dofs: String = (0..6).map(|i| if i < 3 { dof(i, "cm", 100.0) } else { dof(i, "°", 1.0) }).collect();
            out!("{t:8.2} s  {pair}  ALERT  d²={:.1}/{:.1}{dofs}", al.statistic, al.threshold);
        }
        Action::Apply { target, pose, .. } => {
            out!(
                "{:8.2} s  {pair}  APPLY  {target} x={:.4} y={:.4} z={:.4} roll={:.3} pitch={:.3} yaw={:.3}",
                secs(stamp),
                pose.x,
                pose.y,
                pose.z,
                pose.roll_deg,
                pose.pitch_deg,
                pose.yaw_deg
            );
        }
    })?;
    out!(
        "monitor: {:.1} s of sensor time, {} scans ({} dropped), {} versions written",
        report.span_s,
        report.scans,
        report.dropped,
        report.versions.len()
    );
    for (pair, st) in &report.pairs {
        out!(
            "  {pair}: {} decisions, {} agreements, {} refits, {} alerts, suspect at the end: {}",
            st.decisions,
            st.agreements,
            st.refinements,
            st.alerts,
            st.suspect
        );
    }
    if let Some(gt) = rec.ground_truth()? {
        print_latencies(&gt, &cfg.sensors[0].name, &alerts, &secs);
    }
    Ok(ExitCode::SUCCESS)
}

/// An alert as printed, kept for the ground-truth summary.
struct Alerted {
    pair: String,
    t: f64,
    delta: [f64; 6],
    std: [f64; 6],
    observable: u32,
}

/// The recording's nominal extrinsics deployed, reference first, unless a
/// config was given that names all of its sensors.
fn deploy_recording_sensors_unless_named(cfg: &mut selfcal::config::Config, rec: &Recording, named: bool) {
    let config_names_them = named && cfg.sensors.iter().all(|s| rec.meta.sensor_index(&s.name).is_some());
    if !config_names_them {
        let mut sensors: Vec<SensorConfig> = rec
            .meta
            .sensors
            .iter()
            .map(|s| SensorConfig {
                name: s.name.clone(),
                extrinsic: s.nominal,
            })
            .collect();
        // The reference first.
        if let Some(i) = sensors.iter().position(|s| s.name == rec.meta.reference) {
            sensors.swap(0, i);
        }
        cfg.sensors = sensors;
    }
}

/// Each true change's first alert: its latency, and the alert's change
/// against the true one in its σ on the DoF it determined.
fn print_latencies(gt: &selfcal::recording::GroundTruth, reference: &str, alerts: &[Alerted], secs: &dyn Fn(u64) -> f64) {
    for (sensor, changes) in &gt.change {
        let pair = selfcal::ipc::pair_name(reference, sensor);
        for c in changes {
            let at = secs(c.at_ns);
            let truth = |ns: u64| -> Option<PoseDeg> {
                let r = gt.extrinsic_at(reference, ns)?.to_iso();
                Some(PoseDeg::from_iso(&(r.inverse() * gt.extrinsic_at(sensor, ns)?.to_iso())))
            };
            let (Some(before), Some(after)) = (truth(c.at_ns.saturating_sub(1)), truth(c.at_ns)) else {
                continue;
            };
            let change = pose_delta(&after, &before);
            let early = alerts.iter().filter(|a| a.pair == pair && a.t < at).count();
            match alerts.iter().find(|a| a.pair == pair && a.t >= at) {
                Some(a) => {
                    // How far the alert's change is from the true one, in its σ.
                    let (worst, dof) = (0..6)
                        .filter(|&i| a.observable & (1 << i) != 0)
                        .map(|i| ((a.delta[i] - change[i]).abs() / a.std[i].max(1e-12), DOF_NAMES[i]))
                        .fold((0.0, "-"), |w, v| if v.0 > w.0 { v } else { w });
                    out!(
                        "  change of {sensor} at {at:.2} s: alerted at {:.2} s, latency {:.2} s, worst {worst:.1}σ off the true change ({dof}){}; {early} alerts before it",
                        a.t,
                        a.t - at,
                        if worst > 3.0 { ", WRONG" } else { "" }
                    )
                }
                None => out!("  change of {sensor} at {at:.2} s: not alerted; {early} alerts before it"),
            }
        }
    }
}
