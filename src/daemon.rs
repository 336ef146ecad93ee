//! `selfcal run`: the always-on service.
//!
//! ```text
//!  scan services ──► sensor thread (one per LiDAR: WaitSet, SensorTrack)
//!                        │ crossbeam bounded, drop-oldest
//!                        ▼
//!                    pair thread (one per target, `pair.rs`: PairMonitor,
//!                        │        calibrate_pair, decisions, store)
//!                        ▼
//!            estimate (1 Hz) / alert (+ event) services, calibration store
//! ```
//!
//! The sensor threads own their subscribers and read each scan in place in
//! shared memory. A pair thread runs the same `calibrate_pair` as the
//! offline command on its bounded window; it can take a while, so it sits
//! behind the channel and never delays intake. Shutdown is cooperative:
//! a stop flag, checked at least every `POLL` by every thread.

pub mod offline;
mod pair;
pub mod policy;
mod sensor;
mod state;
mod window;

pub use crate::calibrate::{SensorFrontEnd, TrackMsg};
use sensor::*;
use state::STATE_FILE;
pub use state::{read_state, DaemonState, PairState, SavedEstimate};

use crate::calibrate::CalibrationConfig;
use crate::error::{Error, Result};
use crate::geometry::PoseDeg;
use crate::handeye::clock::ClockOffset;
use crate::ipc::{self, messages as msg, IpcConfig};
use crate::monitor::MonitorConfig;
use crate::store::Store;
use crossbeam_channel::{Receiver, Sender, TrySendError};
use heapless::HistoryBuf;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// How often every thread looks at the stop flag.
const POLL: Duration = Duration::from_millis(100);

/// Samples per sensor of the track the clock offset is timed on: 5 min at
/// 10 Hz, a dozen turns or more in town where a window's 51 s hold two or
/// three. 112 bytes a sample: 0.7 MB a pair, allocated at start.
const CLOCK_TRACK: usize = 3000;

/// What the daemon does with a confirmed drift.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Validate and alert; never change the deployed calibration.
    Shadow,
    /// Write a confirmed estimate as a new store version and deploy it.
    Active,
}

/// The whole file.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Per-sensor pipeline and calibration settings (offline and daemon).
    pub calibration: CalibrationConfig,
    /// The daemon's sliding-window drift monitor.
    pub monitor: MonitorConfig,
    /// The daemon.
    pub daemon: DaemonConfig,
    /// Shared-memory services.
    pub ipc: IpcConfig,
    /// The vehicle's LiDARs; the first is the reference.
    pub sensors: Vec<SensorConfig>,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            calibration: CalibrationConfig::default(),
            monitor: MonitorConfig::default(),
            daemon: DaemonConfig::default(),
            ipc: IpcConfig::default(),
            sensors: default_sensors(),
        }
    }
}

/// One sensor of the vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Name: the scan service is `<root>/scan/<name>`.
    pub name: String,
    /// Deployed extrinsic in the vehicle frame (used until the store has one).
    pub extrinsic: PoseDeg,
}

/// Daemon settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DaemonConfig {
    /// `shadow` or `active`.
    pub mode: Mode,
    /// Calibration store and daemon state.
    pub store_dir: PathBuf,
    /// Track updates buffered per pair before the oldest is dropped.
    pub channel_capacity: usize,
    /// A sensor silent this long is reported (s).
    pub sensor_timeout_s: f64,
    /// Estimate publication period (s).
    pub estimate_period_s: f64,
    /// Re-estimation on the window (hand-eye + refinement) at most this often (s).
    pub refit_period_s: f64,
    /// State saved at least this often (s).
    pub state_period_s: f64,
    /// Surface snapshots kept per sensor for the refinement.
    pub snapshots_kept: usize,
    /// A confirmed drift is re-alerted at most this often while it persists (s).
    pub realert_period_s: f64,
    /// The change is taken to lie at most this long before the first
    /// positive test; an estimate to apply uses only data after it (s).
    pub change_margin_s: f64,
    /// Active mode applies an estimate made on at least this much data after the change (s).
    pub min_apply_s: f64,
    /// This many scans in a row stamped before the last one accepted, in
    /// order among themselves, are a clock stepped back: the sensor's
    /// track and its pairs' windows restart on the new stamps.
    pub clock_step_scans: usize,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        DaemonConfig {
            mode: Mode::Shadow,
            store_dir: PathBuf::from("/var/lib/selfcal"),
            channel_capacity: 64,
            sensor_timeout_s: 1.0,
            estimate_period_s: 1.0,
            refit_period_s: 10.0,
            state_period_s: 10.0,
            snapshots_kept: 10,
            realert_period_s: 60.0,
            change_margin_s: 3.0,
            min_apply_s: 15.0,
            clock_step_scans: 10,
        }
    }
}

/// The shipped example rig: a front and a rear sensor, the rear's
/// extrinsic as deployed on the simulator's vehicle (its truth moved by the
/// simulator's default nominal error), so the demo starts from it.
pub fn default_sensors() -> Vec<SensorConfig> {
    vec![
        SensorConfig {
            name: "front".into(),
            extrinsic: PoseDeg {
                x: 1.6,
                y: 0.0,
                z: 1.9,
                roll_deg: 0.0,
                pitch_deg: 0.0,
                yaw_deg: 0.0,
            },
        },
        SensorConfig {
            name: "rear".into(),
            extrinsic: PoseDeg {
                x: -1.447078464240407,
                y: 0.2536239398853413,
                z: 1.9098248824670405,
                roll_deg: 0.49284295166614317,
                pitch_deg: -0.41034535715139314,
                yaw_deg: -178.80103615819561,
            },
        },
    ]
}

/// What `run` hands back at shutdown.
#[derive(Debug, Clone, Default)]
pub struct RunReport {
    /// Per-pair state at exit.
    pub state: DaemonState,
}

/// Runs until `stop` is set. `ready` is called once every subscriber is
/// connected (systemd READY, test handshakes); `alive` at least every
/// `POLL` while all threads run (the systemd watchdog).
pub fn run(cfg: &Config, stop: Arc<AtomicBool>, ready: &mut dyn FnMut(), alive: &mut dyn FnMut()) -> Result<RunReport> {
    let sensors = &cfg.sensors;
    if sensors.len() < 2 {
        return Err(Error::Config {
            key: "sensors".into(),
            msg: "the daemon needs at least two sensors".into(),
        });
    }
    let store = Store::open(&cfg.daemon.store_dir)?;
    let deployed = deployed_sensors(cfg, &store)?;
    let mut state = load_state(&store);

    // One channel per pair; the reference's thread feeds all of them.
    let pairs: Vec<usize> = (1..sensors.len()).collect();
    let chans: Vec<(Sender<TrackMsg>, Receiver<TrackMsg>)> = pairs
        .iter()
        .flat_map(|_| [0, 1])
        .map(|_| crossbeam_channel::bounded(cfg.daemon.channel_capacity.max(1)))
        .collect();
    let (ready_tx, ready_rx) = crossbeam_channel::unbounded::<Result<()>>();
    let shared_store = Arc::new(std::sync::Mutex::new(store));
    let live: Vec<LiveCounters> = sensors.iter().map(|_| LiveCounters::default()).collect();
    let live = &live[..];

    std::thread::scope(|sc| -> Result<RunReport> {
        let mut handles = Vec::new();
        for (si, s) in sensors.iter().enumerate() {
            let outs = sensor_outputs(si, &pairs, &chans);
            let (stop, ready_tx) = (stop.clone(), ready_tx.clone());
            let nominal = deployed.get(&s.name).copied().unwrap_or(s.extrinsic);
            handles.push(
                std::thread::Builder::new()
                    .name(format!("sensor-{}", s.name))
                    .spawn_scoped(sc, move || sensor_thread(cfg, &s.name, nominal, outs, &live[si], &stop, &ready_tx))
                    .map_err(|e| Error::Input(format!("spawn: {e}")))?,
            );
        }
        let mut pair_handles = Vec::new();
        for (p, &ti) in pairs.iter().enumerate() {
            let (rx_ref, rx_tgt) = (chans[2 * p].1.clone(), chans[2 * p + 1].1.clone());
            let (stop, ready_tx) = (stop.clone(), ready_tx.clone());
            let name = ipc::pair_name(&sensors[0].name, &sensors[ti].name);
            let prior = state.pairs.get(&name).cloned().unwrap_or_default();
            let deployed = deployed.clone();
            let store = shared_store.clone();
            let h = std::thread::Builder::new()
                .name(format!("pair-{name}"))
                .spawn_scoped(sc, move || {
                    pair::pair_thread(cfg, ti, deployed, prior, rx_ref, rx_tgt, live, &store, &stop, &ready_tx)
                })
                .map_err(|e| Error::Input(format!("spawn: {e}")))?;
            pair_handles.push((h, name));
        }
        drop(ready_tx);
        // Ready once every thread has its ports; any failure stops them all.
        let failure = all_ready(&ready_rx, handles.len() + pair_handles.len());
        if failure.is_none() {
            tracing::info!(sensors = sensors.len(), mode = ?cfg.daemon.mode, "selfcal daemon ready");
            ready();
        }
        if failure.is_none() {
            let finished = || handles.iter().any(|h| h.is_finished()) || pair_handles.iter().any(|(h, _)| h.is_finished());
            supervise(&stop, &finished, alive);
        }
        stop.store(true, Ordering::Relaxed);
        let sensor_err = join_sensors(handles);
        let (report, pair_err) = join_pairs(pair_handles);
        let first_err = failure.or(sensor_err).or(pair_err);
        state.pairs.extend(report.state.pairs.clone());
        save_state(&shared_store, &state);
        match first_err {
            Some(e) => Err(e),
            None => Ok(report),
        }
    })
}

/// Until stopped or a thread ends: `alive` every `POLL` (the watchdog).
fn supervise(stop: &AtomicBool, finished: &dyn Fn() -> bool, alive: &mut dyn FnMut()) {
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(POLL);
        if finished() {
            break;
        }
        alive();
    }
}

/// The state saved at the last exit; none when unreadable (a restart
/// then starts the monitor over, which costs a warm-up, not a wrong answer).
fn load_state(store: &Store) -> DaemonState {
    store
        .read_json(STATE_FILE)
        .unwrap_or_else(|e| {
            tracing::warn!("ignoring unreadable daemon state: {e}");
            None
        })
        .unwrap_or_default()
}

fn save_state(store: &std::sync::Mutex<Store>, state: &DaemonState) {
    if let Ok(s) = store.lock() {
        if let Err(e) = s.write_json(STATE_FILE, state) {
            tracing::warn!("could not save the daemon state: {e}");
        }
    }
}

/// Sensor `si`'s channels: pair p's 0 (it is the reference) or 1 (the target).
fn sensor_outputs(si: usize, pairs: &[usize], chans: &[(Sender<TrackMsg>, Receiver<TrackMsg>)]) -> Vec<DropOldest> {
    pairs
        .iter()
        .enumerate()
        .filter_map(|(p, &ti)| {
            let k = if si == 0 {
                2 * p
            } else if si == ti {
                2 * p + 1
            } else {
                return None;
            };
            Some(DropOldest {
                tx: chans[k].0.clone(),
                rx: chans[k].1.clone(),
            })
        })
        .collect()
}

/// Waits for `want` threads to report their ports open; the first failure.
fn all_ready(ready_rx: &Receiver<Result<()>>, want: usize) -> Option<Error> {
    for _ in 0..want {
        match ready_rx.recv_timeout(Duration::from_secs(10)) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Some(e),
            Err(_) => return Some(Error::Ipc("threads did not become ready within 10 s".into())),
        }
    }
    None
}

/// The first error among the sensor threads.
fn join_sensors(handles: Vec<std::thread::ScopedJoinHandle<'_, Result<()>>>) -> Option<Error> {
    let mut first_err = None;
    for h in handles {
        match h.join() {
            Ok(Err(e)) => first_err = first_err.or(Some(e)),
            Err(_) => first_err = first_err.or(Some(Error::Internal("a sensor thread panicked".into()))),
            Ok(Ok(())) => {}
        }
    }
    first_err
}

/// Each pair thread's state at exit, and the first error among them.
fn join_pairs(pair_handles: Vec<(std::thread::ScopedJoinHandle<'_, Result<PairState>>, String)>) -> (RunReport, Option<Error>) {
    let mut report = RunReport::default();
    let mut first_err = None;
    for (h, name) in pair_handles {
        match h.join() {
            Ok(Ok(st)) => {
                report.state.pairs.insert(name, st);
            }
            Ok(Err(e)) => first_err = first_err.or(Some(e)),
            Err(_) => first_err = first_err.or(Some(Error::Internal("a pair thread panicked".into()))),
        }
    }
    (report, first_err)
}

/// The deployed vehicle-frame extrinsics: the store's current version, or
/// the config's (written as version 1 in active mode).
fn deployed_sensors(cfg: &Config, store: &Store) -> Result<BTreeMap<String, PoseDeg>> {
    if let Some(v) = store.current()? {
        if cfg.sensors.iter().all(|s| v.sensors.contains_key(&s.name)) {
            tracing::info!(version = v.version, "deployed calibration from the store");
            return Ok(v.sensors);
        }
        tracing::warn!(
            version = v.version,
            "the store's version lacks a configured sensor: using the config"
        );
    }
    let m: BTreeMap<String, PoseDeg> = cfg.sensors.iter().map(|s| (s.name.clone(), s.extrinsic)).collect();
    if cfg.daemon.mode == Mode::Active {
        store.commit(&cfg.sensors[0].name, m.clone(), "initial (config)")?;
    }
    Ok(m)
}
