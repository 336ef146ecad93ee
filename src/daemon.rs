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
mod window;

use crate::calibrate::{CalibrationConfig, ScanCadence, SnapshotCadence};
use crate::error::{Error, Result};
use crate::geometry::PoseDeg;
use crate::handeye::clock::ClockOffset;
use crate::ipc::{self, messages as msg, IpcConfig};
use crate::monitor::MonitorConfig;
use crate::refine::{ScanSample, SurfaceSnapshot};
use crate::scan::Point;
use crate::store::Store;
use crate::track::{PoseSource, ScanDropped, SensorTrack, TrackUpdate};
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

/// A track update on its way to the pair threads.
#[derive(Debug, Clone)]
pub struct TrackMsg {
    update: TrackUpdate,
    snapshot: Option<SurfaceSnapshot>,
    /// A scan kept for the refinement (every `refine.scan_interval_s`).
    scan: Option<ScanSample>,
    /// The first update of a track restarted after its clock stepped back,
    /// with the step (ns, new time base − old; negative): what the pairs
    /// hold of the sensor is on stamps that no longer apply, and its later
    /// stamps are that much off the other sensors' until theirs step too.
    restarted: Option<i64>,
}

/// Tells a clock stepped back from stale scans. A scan stamped before the
/// last one accepted is dropped; a run of them, in order among themselves,
/// is a new time base (a PTP or NTP step at boot, a driver restarted with
/// its own clock). Without this, the sensor stayed dropped until its
/// stamps passed the old ones again: an hour, for a step of an hour.
#[derive(Debug, Default)]
struct StepBack {
    run: usize,
    first: u64,
    last: Option<u64>,
}

impl StepBack {
    /// A scan dropped as out of order, `accepted_ns` the last scan accepted;
    /// when it completes a run of `n`, the step (ns, new time base − old).
    ///
    /// The run's first scan is taken to be the one after the last accepted
    /// (the step fell between them), a scan period later, the period being
    /// the run's own mean interval: a scan lost right at the step puts the
    /// step a period off, which the pairs' clock timing measures (±0.25 s).
    fn out_of_order(&mut self, stamp_ns: u64, accepted_ns: u64, n: usize) -> Option<i64> {
        if self.last.is_some_and(|l| stamp_ns > l) {
            self.run += 1;
        } else {
            (self.run, self.first) = (1, stamp_ns);
        }
        self.last = Some(stamp_ns);
        if self.run < n.max(2) {
            return None;
        }
        let period = (stamp_ns - self.first) as f64 / (self.run - 1) as f64;
        let step = self.first as f64 - (accepted_ns as f64 + period);
        *self = StepBack::default();
        Some(step.round() as i64)
    }

    /// A scan accepted: a stale scan or two are not a step.
    fn accepted(&mut self) {
        *self = StepBack::default();
    }
}

/// A sensor's counters, written by its thread after every scan (dropped
/// ones too) and read by the pair threads when they publish: a sensor that
/// sends only garbage must still show up as such.
#[derive(Debug, Default)]
struct LiveCounters([std::sync::atomic::AtomicU64; 4]);

impl LiveCounters {
    fn set(&self, c: &msg::SensorCounters) {
        for (a, v) in self.0.iter().zip([c.scans, c.dropped_scans, c.invalid_points, c.predicted]) {
            a.store(v, Ordering::Relaxed);
        }
    }

    fn get(&self) -> msg::SensorCounters {
        let v = |i: usize| self.0[i].load(Ordering::Relaxed);
        msg::SensorCounters {
            scans: v(0),
            dropped_scans: v(1),
            invalid_points: v(2),
            predicted: v(3),
        }
    }
}

/// A sender that drops the oldest queued message when the queue is full.
struct DropOldest {
    tx: Sender<TrackMsg>,
    rx: Receiver<TrackMsg>,
}

impl DropOldest {
    /// Sends; true when an older message had to go.
    fn send(&self, m: TrackMsg) -> bool {
        match self.tx.try_send(m) {
            Ok(()) => false,
            Err(TrySendError::Full(m)) => {
                let _ = self.rx.try_recv();
                let _ = self.tx.try_send(m);
                true
            }
            Err(TrySendError::Disconnected(_)) => false,
        }
    }
}

/// Monitor state that survives a restart (`state.json` in the store).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct PairState {
    /// Drift decisions made.
    pub decisions: u64,
    /// Decisions whose window agreed with the deployed extrinsic (conclusive
    /// negatives: see `DriftTest::conclusive`).
    pub agreements: u64,
    /// Refinements run.
    pub refinements: u64,
    /// Drift alerts published.
    pub alerts: u64,
    /// Shadow mode: confirmed estimates that would have been applied.
    pub would_apply: u64,
    /// A drift was suspected at the last save.
    pub suspect: bool,
    /// The last confirmed (alerted) estimate of T_ref_target.
    pub last_alert_pose: Option<PoseDeg>,
    /// The latest window estimate.
    pub estimate: Option<SavedEstimate>,
    /// The target's clock offset as last resolved. Kept across restarts:
    /// what makes a clock run late (a driver stamping the end of the sweep,
    /// a fixed transport delay) is in the setup, not in the drive.
    pub clock: Option<ClockOffset>,
}

/// A window estimate of T_ref_target as `state.json` keeps it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SavedEstimate {
    pub pose: PoseDeg,
    /// 1-σ per DoF.
    pub std: PoseDeg,
    pub status: crate::calibrate::Status,
}

/// `state.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct DaemonState {
    /// Per pair name.
    pub pairs: BTreeMap<String, PairState>,
}

const STATE_FILE: &str = "state.json";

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
    let mut state: DaemonState = store
        .read_json(STATE_FILE)
        .unwrap_or_else(|e| {
            tracing::warn!("ignoring unreadable daemon state: {e}");
            None
        })
        .unwrap_or_default();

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
            // Sensor si feeds pair p's channel 0 (reference) or 1 (target).
            let outs: Vec<DropOldest> = pairs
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
                .collect();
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
        let want = handles.len() + pair_handles.len();
        let mut got = 0;
        let mut failure = None;
        while got < want && failure.is_none() {
            match ready_rx.recv_timeout(Duration::from_secs(10)) {
                Ok(Ok(())) => got += 1,
                Ok(Err(e)) => failure = Some(e),
                Err(_) => failure = Some(Error::Ipc("threads did not become ready within 10 s".into())),
            }
        }
        if failure.is_none() {
            tracing::info!(sensors = sensors.len(), mode = ?cfg.daemon.mode, "selfcal daemon ready");
            ready();
        }
        while failure.is_none() && !stop.load(Ordering::Relaxed) {
            std::thread::sleep(POLL);
            if handles.iter().any(|h| h.is_finished()) || pair_handles.iter().any(|(h, _)| h.is_finished()) {
                break;
            }
            alive();
        }
        stop.store(true, Ordering::Relaxed);
        let mut first_err = failure;
        for h in handles {
            match h.join() {
                Ok(Err(e)) => first_err = first_err.or(Some(e)),
                Err(_) => first_err = first_err.or(Some(Error::Internal("a sensor thread panicked".into()))),
                Ok(Ok(())) => {}
            }
        }
        let mut report = RunReport::default();
        for (h, name) in pair_handles {
            match h.join() {
                Ok(Ok(st)) => {
                    report.state.pairs.insert(name, st);
                }
                Ok(Err(e)) => first_err = first_err.or(Some(e)),
                Err(_) => first_err = first_err.or(Some(Error::Internal("a pair thread panicked".into()))),
            }
        }
        state.pairs.extend(report.state.pairs.clone());
        if let Ok(s) = shared_store.lock() {
            if let Err(e) = s.write_json(STATE_FILE, &state) {
                tracing::warn!("could not save the daemon state: {e}");
            }
        }
        match first_err {
            Some(e) => Err(e),
            None => Ok(report),
        }
    })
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

/// One sensor: WaitSet on the scan event → SensorTrack → channels.
fn sensor_thread(
    cfg: &Config,
    name: &str,
    nominal: PoseDeg,
    outs: Vec<DropOldest>,
    live: &LiveCounters,
    stop: &AtomicBool,
    ready: &Sender<Result<()>>,
) -> Result<()> {
    let setup = || -> Result<_> {
        let node = ipc::node(&cfg.ipc, &format!("selfcal-{name}"))?;
        let svc = ipc::scan_service(&node, &cfg.ipc, name)?;
        let ev = ipc::event_service(&node, &ipc::scan_service_name(&cfg.ipc, name))?;
        let sub = svc
            .subscriber_builder()
            .buffer_size(cfg.ipc.scan_buffer.max(1))
            .create()
            .map_err(|e| Error::Ipc(format!("scan subscriber {name}: {e:?}")))?;
        let listener = ev
            .listener_builder()
            .create()
            .map_err(|e| Error::Ipc(format!("scan listener {name}: {e:?}")))?;
        let ws = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<iceoryx2::service::ipc::Service>()
            .map_err(|e| Error::Ipc(format!("waitset: {e:?}")))?;
        Ok((node, svc, ev, sub, listener, ws))
    };
    let (node, _svc, _ev, sub, listener, ws) = match setup() {
        Ok(v) => v,
        Err(e) => {
            let _ = ready.send(Err(Error::Ipc(e.to_string())));
            return Err(e);
        }
    };
    let timeout = Duration::from_secs_f64(cfg.daemon.sensor_timeout_s.max(0.01));
    let guard = ws
        .attach_deadline(&listener, timeout)
        .map_err(|e| Error::Ipc(format!("attach: {e:?}")))?;
    let _ = ready.send(Ok(()));

    let expected: Option<[u8; msg::SENSOR_NAME_LEN]> = msg::encode_name(name);
    let mut front = SensorFrontEnd::new(cfg, name, nominal);
    let mut last_seq: Option<u64> = None;
    let mut silent = false;
    let mut latency = HistoryBuf::<u32, 1024>::new();
    while !stop.load(Ordering::Relaxed) {
        let mut woke = false;
        let mut missed = false;
        let res = ws.wait_and_process_once_with_timeout(
            |id| {
                if id.has_event_from(&guard) {
                    woke = true;
                } else if id.has_missed_deadline(&guard) {
                    missed = true;
                }
                CallbackProgression::Continue
            },
            POLL,
        );
        if let Err(e) = res {
            return Err(Error::Ipc(format!("wait on {name}: {e:?}")));
        }
        if woke {
            let _ = listener.try_wait(|_| {});
        }
        if missed && !silent {
            tracing::warn!(sensor = name, "no scan for {:.1} s", timeout.as_secs_f64());
            silent = true;
        }
        // Drain every scan queued (a missed wake-up must not strand a sample).
        loop {
            let sample = match sub.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(sensor = name, "receive failed: {e:?}");
                    break;
                }
            };
            silent = false;
            let h = *sample.user_header();
            let pts = sample.payload();
            front.counters.scans += 1;
            if let Some(l) = last_seq {
                if h.seq > l + 1 {
                    front.counters.dropped_scans += h.seq - l - 1;
                }
            }
            last_seq = Some(h.seq);
            if h.version != msg::IPC_VERSION || h.point_count as usize != pts.len() || Some(h.sensor) != expected {
                front.counters.dropped_scans += 1;
                tracing::debug!(sensor = name, seq = h.seq, "malformed scan header dropped");
                live.set(&front.counters);
                continue;
            }
            let m = front.scan(h.stamp_ns, pts);
            drop(sample);
            if let Some(m) = m {
                let now_ns = unix_ns();
                // Latency is measurable only when the driver stamps with this clock.
                if now_ns >= h.stamp_ns && now_ns - h.stamp_ns < 5_000_000_000 {
                    latency.write(((now_ns - h.stamp_ns) / 1000) as u32);
                }
                for o in &outs {
                    if o.send(m.clone()) {
                        front.counters.dropped_scans += 1;
                    }
                }
            }
            live.set(&front.counters);
        }
    }
    let counters = front.counters;
    let mut l: Vec<u32> = latency.oldest_ordered().copied().collect();
    if !l.is_empty() {
        l.sort_unstable();
        tracing::info!(
            sensor = name,
            scans = counters.scans,
            dropped = counters.dropped_scans,
            p50_us = l[l.len() / 2],
            p99_us = l[(l.len() * 99 / 100).min(l.len() - 1)],
            "publish → track update latency"
        );
    }
    drop(sub);
    drop(node);
    Ok(())
}

/// One sensor's front end, the same in the daemon and in `selfcal
/// monitor`: a scan in, its track update with what the pairs keep of it
/// out, a clock stepped back told apart from stale scans.
pub struct SensorFrontEnd {
    name: String,
    nominal: PoseDeg,
    track_cfg: crate::track::TrackConfig,
    calibration: CalibrationConfig,
    clock_step_scans: usize,
    track: SensorTrack,
    step_back: StepBack,
    /// Invalid points and predicted poses of the tracks before a restart.
    before_restart: (u64, u64),
    /// Told to the pairs with the restarted track's first update, which
    /// need not be the scan that told the step (it may be rejected).
    restarted: Option<i64>,
    snaps: SnapshotCadence,
    cadence: ScanCadence,
    /// Scans seen and dropped, points refused, poses predicted.
    pub counters: msg::SensorCounters,
}

impl SensorFrontEnd {
    /// The front end of sensor `name` at its deployed `nominal`.
    pub fn new(cfg: &Config, name: &str, nominal: PoseDeg) -> Self {
        SensorFrontEnd {
            name: name.to_string(),
            nominal,
            track_cfg: cfg.calibration.track,
            calibration: cfg.calibration,
            clock_step_scans: cfg.daemon.clock_step_scans,
            track: SensorTrack::new(name, &nominal, cfg.calibration.track),
            step_back: StepBack::default(),
            before_restart: (0, 0),
            restarted: None,
            snaps: SnapshotCadence::new(&cfg.calibration),
            cadence: ScanCadence::new(&cfg.calibration.refine),
            counters: msg::SensorCounters::default(),
        }
    }

    /// One scan (already counted in `counters.scans`): the message for the
    /// pairs, or None when the scan was dropped (counted).
    pub fn scan(&mut self, stamp_ns: u64, pts: &[Point]) -> Option<TrackMsg> {
        let mut processed = self.track.process(stamp_ns, pts);
        let step = match processed {
            Err(ScanDropped::OutOfOrder { stamp_ns, last_ns }) => self.step_back.out_of_order(stamp_ns, last_ns, self.clock_step_scans),
            Ok(_) => {
                self.step_back.accepted();
                None
            }
            Err(_) => None,
        };
        if let Some(step_ns) = step {
            tracing::warn!(
                sensor = %self.name,
                step_s = step_ns as f64 * 1e-9,
                "the clock stepped back: the track restarts on the new stamps"
            );
            let (invalid, predicted) = invalid_and_predicted(&self.track);
            self.before_restart = (self.before_restart.0 + invalid, self.before_restart.1 + predicted);
            self.track = SensorTrack::new(&self.name, &self.nominal, self.track_cfg);
            self.snaps = SnapshotCadence::new(&self.calibration);
            self.cadence = ScanCadence::new(&self.calibration.refine);
            self.restarted = step;
            processed = self.track.process(stamp_ns, pts);
        }
        let (invalid, predicted) = invalid_and_predicted(&self.track);
        self.counters.invalid_points = self.before_restart.0 + invalid;
        self.counters.predicted = self.before_restart.1 + predicted;
        let u = match processed {
            Ok(u) => u,
            Err(e) => {
                self.counters.dropped_scans += 1;
                tracing::debug!(sensor = %self.name, "scan dropped: {e}");
                return None;
            }
        };
        let registered = u.source == PoseSource::Registered;
        let snapshot = self.snaps.take(&self.track, &u, registered);
        let scan = self.cadence.take(&self.track, &u, registered);
        Some(TrackMsg {
            update: u,
            snapshot,
            scan,
            restarted: self.restarted.take(),
        })
    }
}

/// A track's invalid points (every reason) and predicted poses.
fn invalid_and_predicted(track: &SensorTrack) -> (u64, u64) {
    let c = track.counters();
    let i = c.invalid_points;
    (i.non_finite + i.origin + i.too_close + i.too_far, c.predicted)
}

fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Reads the daemon's saved state from a store directory (for `selfcal status`).
pub fn read_state(dir: &std::path::Path) -> Result<Option<DaemonState>> {
    Store::open(dir)?.read_json(STATE_FILE)
}

#[cfg(test)]
mod tests {
    use super::StepBack;

    #[test]
    fn a_saved_estimate_reads_back_typed_and_from_the_older_tuple() {
        use super::{PairState, SavedEstimate};
        use crate::calibrate::Status;
        let pose = crate::geometry::PoseDeg {
            x: 1.0,
            y: 2.0,
            z: 0.1,
            roll_deg: 0.2,
            pitch_deg: -0.3,
            yaw_deg: 179.0,
        };
        let st = PairState {
            estimate: Some(SavedEstimate {
                pose,
                std: pose,
                status: Status::InsufficientExcitation,
            }),
            ..PairState::default()
        };
        let json = serde_json::to_string(&st).unwrap();
        assert!(json.contains(r#""status":"insufficient_excitation""#), "{json}");
        let back: PairState = serde_json::from_str(&json).unwrap();
        assert_eq!(back.estimate, st.estimate);
        // Saved before the status was typed: [pose, σ, Debug text].
        let p = serde_json::to_string(&pose).unwrap();
        let older = format!(r#"{{"estimate": [{p}, {p}, "Converged"]}}"#);
        let back: PairState = serde_json::from_str(&older).unwrap();
        assert_eq!(back.estimate.map(|e| e.status), Some(Status::Converged));
    }

    #[test]
    fn a_run_of_scans_in_order_before_the_last_accepted_is_a_clock_step() {
        let mut s = StepBack::default();
        let accepted = 2_000;
        // Stale scans (a repeated stamp, one from the past) between
        // accepted ones are drops, not a step.
        for k in 0..20 {
            assert_eq!(s.out_of_order(1_000 + k, accepted, 3), None);
            s.accepted();
        }
        // Out of order among themselves: no new time base either.
        for t in [500, 400, 300, 200] {
            assert_eq!(s.out_of_order(t, accepted, 3), None);
        }
        // In order, 10 apart: the third completes the run, which started
        // a period after the last accepted scan (200 = 2000 + 10 + step),
        // and the run starts over.
        assert_eq!(s.out_of_order(210, accepted, 3), None);
        assert_eq!(s.out_of_order(220, accepted, 3), Some(200 - 2_010));
        assert_eq!(s.out_of_order(230, accepted, 3), None);
    }
}
