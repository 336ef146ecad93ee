//! `selfcal monitor`: the daemon's front ends and pair policies run over a
//! recording at full speed, in one thread, deterministic. Scans are taken
//! in stamp order across the sensors; after each, every pair steps, and
//! its actions are reported (an apply goes into an in-memory store).

use super::policy::{Action, PairPolicy};
use super::{Config, PairState, SensorFrontEnd};
use crate::error::{Error, Result};
use crate::geometry::PoseDeg;
use crate::recording::Recording;
use crate::store::CalibrationVersion;
use std::collections::BTreeMap;

/// What a run over a recording saw.
#[derive(Debug, Clone)]
pub struct MonitorReport {
    /// Sensor time from the first scan to the last (s).
    pub span_s: f64,
    /// Scans read, and those the front ends dropped.
    pub scans: u64,
    pub dropped: u64,
    /// Each pair's state at the end.
    pub pairs: BTreeMap<String, PairState>,
    /// Versions the applies wrote (active mode).
    pub versions: Vec<CalibrationVersion>,
}

/// Runs `cfg`'s sensors (each found in `rec` by name) through the daemon's
/// policy; `on(pair, stamp of the newest scan, action)` hears every action.
pub fn monitor_recording(cfg: &Config, rec: &Recording, on: &mut dyn FnMut(&str, u64, &Action)) -> Result<MonitorReport> {
    if cfg.sensors.len() < 2 {
        return Err(Error::Config {
            key: "sensors".into(),
            msg: "monitor needs at least two sensors".into(),
        });
    }
    let index = recording_indices(cfg, rec)?;
    let mut sensors: BTreeMap<String, PoseDeg> = cfg.sensors.iter().map(|s| (s.name.clone(), s.extrinsic)).collect();
    let mut fronts: Vec<SensorFrontEnd> = cfg
        .sensors
        .iter()
        .map(|s| SensorFrontEnd::new(&cfg.calibration, cfg.daemon.clock_step_scans, &s.name, s.extrinsic))
        .collect();
    let mut policies: Vec<PairPolicy> = (1..cfg.sensors.len())
        .map(|ti| {
            let name = crate::ipc::pair_name(&cfg.sensors[0].name, &cfg.sensors[ti].name);
            PairPolicy::new(cfg, ti, name, sensors.clone(), 0, PairState::default())
        })
        .collect();
    // Every scan of the config's sensors, in stamp order (ties: sensor order).
    let mut order: Vec<(u64, usize, usize)> = index
        .iter()
        .enumerate()
        .flat_map(|(ci, &ri)| rec.scans[ri].iter().enumerate().map(move |(k, s)| (s.stamp_ns, ci, k)))
        .collect();
    order.sort_unstable();
    let mut versions = Vec::new();
    let mut points = Vec::new();
    let (mut scans, mut dropped) = (0, 0);
    for &(stamp, ci, k) in &order {
        scans += 1;
        fronts[ci].counters.scans += 1;
        if let Err(e) = rec.read_scan_into(index[ci], &rec.scans[index[ci]][k], &mut points) {
            tracing::warn!(sensor = %cfg.sensors[ci].name, "unreadable scan dropped: {e}");
            fronts[ci].counters.dropped_scans += 1;
            dropped += 1;
            continue;
        }
        let Some(m) = fronts[ci].scan(stamp, &points) else {
            dropped += 1;
            continue;
        };
        for (p, policy) in policies.iter_mut().enumerate() {
            if ci == 0 || ci == p + 1 {
                policy.take(ci == 0, m.clone());
            }
        }
        for policy in &mut policies {
            for action in policy.step() {
                on(policy.name(), stamp, &action);
                if let Some(v) = committed(&action, &mut sensors, versions.len() as u32 + 1) {
                    policy.committed(&v);
                    versions.push(v);
                }
            }
        }
    }
    let span_s = match (order.first(), order.last()) {
        (Some(a), Some(b)) => (b.0 - a.0) as f64 * 1e-9,
        _ => 0.0,
    };
    Ok(MonitorReport {
        span_s,
        scans,
        dropped,
        pairs: policies.iter().map(|p| (p.name().to_string(), p.state().clone())).collect(),
        versions,
    })
}

/// Each config sensor's index in the recording.
fn recording_indices(cfg: &Config, rec: &Recording) -> Result<Vec<usize>> {
    cfg.sensors
        .iter()
        .map(|s| {
            rec.meta
                .sensor_index(&s.name)
                .ok_or_else(|| Error::Input(format!("sensor {:?} of the config is not in the recording", s.name)))
        })
        .collect()
}

/// The version an apply writes (the store, in memory): `sensors` with the
/// target moved, numbered `version`.
fn committed(action: &Action, sensors: &mut BTreeMap<String, PoseDeg>, version: u32) -> Option<CalibrationVersion> {
    let Action::Apply {
        reference,
        target,
        pose,
        reason,
    } = action
    else {
        return None;
    };
    sensors.insert(target.clone(), *pose);
    Some(CalibrationVersion {
        version,
        created_unix_s: 0,
        reason: reason.clone(),
        reference: reference.clone(),
        sensors: sensors.clone(),
    })
}
