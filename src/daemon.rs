//! `selfcal run`: the always-on service.
//!
//! ```text
//!  scan services ──► sensor thread (one per LiDAR: WaitSet, SensorTrack)
//!                        │ crossbeam bounded, drop-oldest
//!                        ▼
//!                    pair thread (one per target: PairMonitor, calibrate_pair,
//!                        │        decisions, store)
//!                        ▼
//!            estimate (1 Hz) / alert (+ event) services, calibration store
//! ```
//!
//! The sensor threads own their subscribers and read each scan in place in
//! shared memory. A pair thread runs the same `calibrate_pair` as the
//! offline command on its bounded window; it can take a while, so it sits
//! behind the channel and never delays intake. Shutdown is cooperative:
//! a stop flag, checked at least every `POLL` by every thread.

use crate::calibrate::{calibrate_pair, nominal_ground, planar_of, Method, ScanCadence, SensorData, SensorInfo, SnapshotCadence, Status};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::geometry::{wrap_angle, PoseDeg, Se2};
use crate::handeye::clock::{clock_offset, shifted, ClockOffset};
use crate::handeye::drift::{chi2_quantile, chi2_survival};
use crate::handeye::pairs::travelled;
use crate::handeye::TrajSample;
use crate::ipc::{self, messages as msg};
use crate::monitor::{PairMonitor, HISTORY};
use crate::preprocess::ground::GroundEstimate;
use crate::refine::{ScanSample, SurfaceSnapshot};
use crate::store::Store;
use crate::track::{PoseSource, SensorTrack, TrackUpdate};
use crate::vertical::summarize;
use crossbeam_channel::{Receiver, Sender, TrySendError};
use heapless::HistoryBuf;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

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
        }
    }
}

/// The sensors the simulator's vehicle carries, as shipped defaults.
pub fn default_sensors() -> Vec<SensorConfig> {
    crate::sim::SimOptions::default()
        .sensors
        .into_iter()
        .map(|s| SensorConfig {
            name: s.name,
            extrinsic: s.nominal,
        })
        .collect()
}

/// A track update on its way to the pair threads.
#[derive(Debug, Clone)]
struct TrackMsg {
    update: TrackUpdate,
    snapshot: Option<SurfaceSnapshot>,
    /// A scan kept for the refinement (every `refine.scan_interval_s`).
    scan: Option<ScanSample>,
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
    /// The latest estimate and its σ.
    pub estimate: Option<(PoseDeg, PoseDeg, String)>,
    /// The target's clock offset as last resolved. Kept across restarts:
    /// what makes a clock run late (a driver stamping the end of the sweep,
    /// a fixed transport delay) is in the setup, not in the drive.
    pub clock: Option<ClockOffset>,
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
                    pair_thread(cfg, ti, deployed, prior, rx_ref, rx_tgt, live, &store, &stop, &ready_tx)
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
                Err(_) => first_err = first_err.or(Some(Error::Input("a sensor thread panicked".into()))),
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
                Err(_) => first_err = first_err.or(Some(Error::Input("a pair thread panicked".into()))),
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
    let mut track = SensorTrack::new(name, &nominal, cfg.calibration.track);
    let mut counters = msg::SensorCounters::default();
    let mut last_seq: Option<u64> = None;
    let mut snaps = SnapshotCadence::new(&cfg.calibration);
    let mut cadence = ScanCadence::new(&cfg.calibration.refine);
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
            counters.scans += 1;
            if let Some(l) = last_seq {
                if h.seq > l + 1 {
                    counters.dropped_scans += h.seq - l - 1;
                }
            }
            last_seq = Some(h.seq);
            if h.version != msg::IPC_VERSION || h.point_count as usize != pts.len() || Some(h.sensor) != expected {
                counters.dropped_scans += 1;
                tracing::debug!(sensor = name, seq = h.seq, "malformed scan header dropped");
                live.set(&counters);
                continue;
            }
            let processed = track.process(h.stamp_ns, pts);
            drop(sample);
            let tc = track.counters();
            counters.invalid_points =
                tc.invalid_points.non_finite + tc.invalid_points.origin + tc.invalid_points.too_close + tc.invalid_points.too_far;
            counters.predicted = tc.predicted;
            let u = match processed {
                Ok(u) => u,
                Err(e) => {
                    counters.dropped_scans += 1;
                    tracing::debug!(sensor = name, "scan dropped: {e}");
                    live.set(&counters);
                    continue;
                }
            };
            let now_ns = unix_ns();
            // Latency is measurable only when the driver stamps with this clock.
            if now_ns >= h.stamp_ns && now_ns - h.stamp_ns < 5_000_000_000 {
                latency.write(((now_ns - h.stamp_ns) / 1000) as u32);
            }
            let snapshot = snaps.take(&track, &u, u.source == PoseSource::Registered);
            let scan = cadence.take(&track, &u, u.source == PoseSource::Registered);
            let m = TrackMsg { update: u, snapshot, scan };
            for o in &outs {
                if o.send(m.clone()) {
                    counters.dropped_scans += 1;
                }
            }
            live.set(&counters);
        }
    }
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

fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The bounded window one pair thread holds of each sensor.
#[derive(Default)]
struct Window {
    grounds: Vec<(u64, GroundEstimate)>,
    /// Ground fits the track rejected: stamp, height, roll, pitch.
    ground_rejected: Vec<(u64, [f64; 3])>,
    snapshots: Vec<SurfaceSnapshot>,
    /// Scans for the refinement, over the monitor's history.
    scans: std::collections::VecDeque<ScanSample>,
    newest_ns: u64,
}

impl Window {
    fn push(&mut self, m: &TrackMsg, snapshots_kept: usize) {
        if let Some(g) = m.update.ground {
            if self.grounds.len() >= HISTORY {
                self.grounds.remove(0);
            }
            self.grounds.push((m.update.stamp_ns, g));
        }
        if let Some(g) = m.update.ground_rejected {
            if self.ground_rejected.len() >= HISTORY {
                self.ground_rejected.remove(0);
            }
            self.ground_rejected.push((m.update.stamp_ns, g));
        }
        if let Some(s) = &m.snapshot {
            if self.snapshots.len() >= snapshots_kept.max(1) {
                self.snapshots.remove(0);
            }
            self.snapshots.push(s.clone());
        }
        if let Some(s) = &m.scan {
            let horizon = (HISTORY as f64 / 10.0 * 1e9) as u64;
            while self.scans.front().is_some_and(|f| f.stamp_ns + horizon < s.stamp_ns) {
                self.scans.pop_front();
            }
            self.scans.push_back(s.clone());
        }
        self.newest_ns = self.newest_ns.max(m.update.stamp_ns);
    }

    /// Moves every stamp held through `f` (a clock offset resolved later).
    fn restamp(&mut self, f: impl Fn(u64) -> u64) {
        self.grounds.iter_mut().for_each(|(t, _)| *t = f(*t));
        self.ground_rejected.iter_mut().for_each(|(t, _)| *t = f(*t));
        self.snapshots.iter_mut().for_each(|s| s.0 = f(s.0));
        self.scans.iter_mut().for_each(|s| s.stamp_ns = f(s.stamp_ns));
        self.newest_ns = f(self.newest_ns);
    }

    /// The window from `from_ns` on, as the pair stage takes it.
    fn data(&self, traj: Vec<TrajSample>, from_ns: u64) -> SensorData {
        // The ground fits are kept by count, not time, and span longer than
        // the trajectory when some are rejected: the ones before its first
        // pose describe a stretch (perhaps a mount) the window has no poses for.
        let from_ns = from_ns.max(traj.first().map_or(0, |s| s.stamp_ns));
        SensorData {
            predicted: traj.iter().filter(|s| !s.ok).count() as u64,
            traj,
            grounds: self.grounds.iter().filter(|(t, _)| *t >= from_ns).copied().collect(),
            // Over the span the kept ground fits cover, so the two sets compare.
            ground_rejected: {
                let since = from_ns.max(self.grounds.first().map_or(0, |(t, _)| *t));
                self.ground_rejected.iter().filter(|(t, _)| *t >= since).map(|(_, g)| *g).collect()
            },
            snapshots: self.snapshots.iter().filter(|(t, ..)| *t >= from_ns).cloned().collect(),
            scans: self.scans.iter().filter(|s| s.stamp_ns >= from_ns).cloned().collect(),
            cloud: Vec::new(),
        }
    }
}

/// An estimate and how it compares with the deployed extrinsic.
struct Verdict {
    pose: PoseDeg,
    std: PoseDeg,
    status: Status,
    observable: [bool; 6],
    /// (x, y, yaw) block with its correlations.
    planar_cov: [[f64; 3]; 3],
}

fn pose_delta(a: &PoseDeg, b: &PoseDeg) -> [f64; 6] {
    [
        a.x - b.x,
        a.y - b.y,
        a.z - b.z,
        wrap_angle((a.roll_deg - b.roll_deg).to_radians()).to_degrees(),
        wrap_angle((a.pitch_deg - b.pitch_deg).to_radians()).to_degrees(),
        wrap_angle((a.yaw_deg - b.yaw_deg).to_radians()).to_degrees(),
    ]
}

/// What the store check last complained about, so each is said once.
#[derive(Default)]
struct StoreComplaints {
    unreadable: Option<String>,
    refused: Option<u32>,
}

/// The store's current version when this pair should test against it from
/// now on: not the one it deployed last, and holding both its sensors.
/// An unreadable store or a version lacking a sensor keeps the deployed
/// value, and is logged once.
fn newer_deployed(
    store: &std::sync::Mutex<Store>,
    pair: &str,
    sensors: [&str; 2],
    deployed_version: u32,
    said: &mut StoreComplaints,
) -> Option<crate::store::CalibrationVersion> {
    let v = match store.lock().ok()?.current() {
        Ok(v) => {
            said.unreadable = None;
            v?
        }
        Err(e) => {
            let msg = e.to_string();
            if said.unreadable.as_ref() != Some(&msg) {
                tracing::error!(pair = %pair, "store unreadable, keeping the deployed value: {msg}");
                said.unreadable = Some(msg);
            }
            return None;
        }
    };
    if v.version == deployed_version {
        return None;
    }
    if !sensors.iter().all(|s| v.sensors.contains_key(*s)) {
        if said.refused != Some(v.version) {
            tracing::warn!(pair = %pair, version = v.version, "the store's version lacks a sensor of this pair: keeping the deployed value");
            said.refused = Some(v.version);
        }
        return None;
    }
    Some(v)
}

/// One pair: window → decisions → (suspect and excited) re-estimate → confirm or dismiss.
#[allow(clippy::too_many_arguments)]
fn pair_thread(
    cfg: &Config,
    ti: usize,
    mut deployed_sensors: BTreeMap<String, PoseDeg>,
    mut st: PairState,
    rx_ref: Receiver<TrackMsg>,
    rx_tgt: Receiver<TrackMsg>,
    live: &[LiveCounters],
    store: &std::sync::Mutex<Store>,
    stop: &AtomicBool,
    ready: &Sender<Result<()>>,
) -> Result<PairState> {
    let (rs, ts) = (&cfg.sensors[0], &cfg.sensors[ti]);
    let pair = ipc::pair_name(&rs.name, &ts.name);
    let setup = || -> Result<_> {
        let node = ipc::node(&cfg.ipc, &format!("selfcal-{pair}"))?;
        let est = ipc::estimate_service(&node, &cfg.ipc, &pair)?;
        let alert = ipc::alert_service(&node, &cfg.ipc, &pair)?;
        let alert_ev = ipc::event_service(&node, &ipc::alert_service_name(&cfg.ipc, &pair))?;
        let est_pub = est.publisher_builder().create().map_err(|e| Error::Ipc(format!("{e:?}")))?;
        let alert_pub = alert.publisher_builder().create().map_err(|e| Error::Ipc(format!("{e:?}")))?;
        let notifier = alert_ev.notifier_builder().create().map_err(|e| Error::Ipc(format!("{e:?}")))?;
        Ok((node, est, alert, alert_ev, est_pub, alert_pub, notifier))
    };
    let (node, _e, _a, _ae, est_pub, alert_pub, notifier) = match setup() {
        Ok(v) => v,
        Err(e) => {
            let _ = ready.send(Err(Error::Ipc(e.to_string())));
            return Err(e);
        }
    };
    let _ = ready.send(Ok(()));
    let pair_name_bytes: [u8; msg::PAIR_NAME_LEN] = msg::encode_name(&pair).unwrap_or([0; msg::PAIR_NAME_LEN]);
    let mode = cfg.daemon.mode;
    let mode_code = if mode == Mode::Active { msg::MODE_ACTIVE } else { msg::MODE_SHADOW };
    let mut deployed_version = store.lock().ok().and_then(|s| s.current().ok().flatten()).map_or(0, |v| v.version);

    let info = |d: &BTreeMap<String, PoseDeg>, s: &SensorConfig| SensorInfo {
        name: s.name.clone(),
        nominal: d.get(&s.name).copied().unwrap_or(s.extrinsic),
    };
    let t_rt = |d: &BTreeMap<String, PoseDeg>| PoseDeg::from_iso(&(info(d, rs).nominal.to_iso().inverse() * info(d, ts).nominal.to_iso()));
    let mut deployed = t_rt(&deployed_sensors);
    let mut monitor = PairMonitor::new(Se2::IDENTITY, cfg.monitor);
    monitor.restore_suspicion(st.suspect);
    let (mut wr, mut wt) = (Window::default(), Window::default());
    let mut last_test: Option<(f64, f64)> = None;
    let mut next_refit_ns = 0u64;
    // The run of refits that saw a drift the motion test does not cover.
    let mut refits = crate::confirm::RefitRun::default();
    let mut segment_from: Option<u64> = None;
    let mut pending_apply = false;
    // DoF an alert found changed that no post-change estimate has determined yet.
    let mut pending_dofs = [false; 6];
    let mut partially_applied = false;
    let mut epoch_from = 0u64;
    // The target's clock (`st.clock`), corrected as its messages arrive, by what the
    // last minutes of both tracks resolved (`clock_tracks`, on the corrected
    // stamps, measure what is left). Correcting at the door, not per
    // window, because every consumer pairs by stamp: the drift test's
    // motion pairs too, whose rotation gate rejects every turn at 50 ms
    // (no window excited, so no refit, ever). A clock does not move with
    // the mount: the offset spans epochs, and restarts (`state.json`).
    st.clock = st.clock.filter(|c| c.applied);
    let mut clock_tracks = (
        std::collections::VecDeque::with_capacity(CLOCK_TRACK),
        std::collections::VecDeque::with_capacity(CLOCK_TRACK),
    );
    let mut next_clock_ns = 0u64;
    if let Some(c) = st.clock {
        tracing::info!(pair = %pair, offset_ms = c.offset_s * 1e3, std_ms = c.std_s * 1e3, "the target's stamps are corrected by the clock offset saved in the state");
    }
    // The window's estimates without the hand-eye's block jackknife: until
    // a change is confirmed, a window straddles it, and blocks before and
    // after a knock disagree by the knock. The jackknife would report that
    // as noise and leave the knocked DoF undetermined (measured: the demo's
    // knock alerted 40 s after it instead of 16 s, and not applied); the
    // drift test and the epochs are what handle a change here. For the
    // same reason a refinement refused by the hand-eye does not widen its
    // σ here: the maps and the pairs of a straddling window disagree by the
    // knock (with the widening the demo's knock was alerted 31 s after it,
    // not 17 s).
    let window_cal = crate::calibrate::CalibrationConfig {
        handeye: crate::handeye::HandEyeConfig {
            jackknife_blocks: 0,
            ..cfg.calibration.handeye
        },
        refine: crate::refine::RefineConfig {
            refusal_widens: false,
            ..cfg.calibration.refine
        },
        ..cfg.calibration
    };
    let margin_ns = (cfg.daemon.change_margin_s.max(0.0) * 1e9) as u64;
    let min_apply_ns = (cfg.daemon.min_apply_s.max(1.0) * 1e9) as u64;
    let mut last_alert_at: Option<Instant> = None;
    // The last alert's estimate has been written (active mode): a drift
    // against the deployed value is then a new change, whatever the last
    // alert said. Without this, a knock after an applied correction was
    // taken for the old drift persisting: its first confirming refit (d²
    // 51.6 > 28.4) was within the persistence test's doubled variance of
    // the last alert, and the demo's knock was alerted 19.4 s after it,
    // not 16.3–16.4 s (two runs, before the segment rule below). (Not
    // saved: after a restart the old, cautious rule holds.)
    let mut alert_deployed = false;
    // The DoF the last alert determined and their σ (`st.last_alert_pose`
    // is its value). After a restart: all of them, at the refit's own σ.
    let mut last_alert: Option<([bool; 6], [f64; 6])> = None;
    let mut next_publish = Instant::now();
    let mut next_save = Instant::now() + Duration::from_secs_f64(cfg.daemon.state_period_s.max(1.0));
    let mut estimate: Option<Verdict> = None;
    let mut next_store_check = Instant::now();
    let mut complaints = StoreComplaints::default();
    let cov_deployed = {
        let d = cfg.monitor.drift;
        [
            d.deployed_sigma_m,
            d.deployed_sigma_m,
            d.deployed_sigma_m,
            d.deployed_sigma_deg,
            d.deployed_sigma_deg,
            d.deployed_sigma_deg,
        ]
    };

    while !stop.load(Ordering::Relaxed) {
        let mut got = Vec::new();
        crossbeam_channel::select! {
            recv(rx_ref) -> m => if let Ok(m) = m { got.push((true, m)) },
            recv(rx_tgt) -> m => if let Ok(m) = m { got.push((false, m)) },
            default(POLL) => {},
        }
        got.extend(rx_ref.try_iter().map(|m| (true, m)));
        got.extend(rx_tgt.try_iter().map(|m| (false, m)));
        for (is_ref, mut m) in got {
            if let (false, Some(c)) = (is_ref, st.clock) {
                m.update.stamp_ns = shifted(m.update.stamp_ns, c.offset_s);
                if let Some(sn) = &mut m.snapshot {
                    sn.0 = shifted(sn.0, c.offset_s);
                }
                if let Some(sc) = &mut m.scan {
                    sc.stamp_ns = shifted(sc.stamp_ns, c.offset_s);
                }
            }
            let s = TrajSample {
                stamp_ns: m.update.stamp_ns,
                pose: m.update.pose,
                cov: m.update.cov,
                ok: m.update.source != PoseSource::Predicted,
            };
            let (track, fresh) = if is_ref {
                wr.push(&m, cfg.daemon.snapshots_kept);
                (&mut clock_tracks.0, monitor.push_reference(s))
            } else {
                wt.push(&m, cfg.daemon.snapshots_kept);
                (&mut clock_tracks.1, monitor.push_target(s))
            };
            if fresh {
                if track.len() == CLOCK_TRACK {
                    track.pop_front();
                }
                track.push_back(s);
            }
        }
        // The clock, every refit period, excited or not. A newly resolved
        // offset moves every later target stamp: what the windows hold on
        // the old stamps starts a new epoch, as after a confirmed change.
        if window_cal.clock.enabled && wr.newest_ns >= next_clock_ns {
            next_clock_ns = wr.newest_ns + (cfg.daemon.refit_period_s.max(1.0) * 1e9) as u64;
            let left = clock_offset(
                clock_tracks.0.make_contiguous(),
                clock_tracks.1.make_contiguous(),
                &window_cal.clock,
            );
            if let Some(r) = left.filter(|r| r.applied) {
                let total = ClockOffset {
                    offset_s: st.clock.map_or(0.0, |c| c.offset_s) + r.offset_s,
                    ..r
                };
                tracing::warn!(pair = %pair, stamp_ns = wr.newest_ns, offset_ms = total.offset_s * 1e3, std_ms = total.std_s * 1e3, "the target's clock is off: its stamps are corrected, those held too, from here on");
                // What the windows hold is re-stamped, not dropped: dropped,
                // the pair saw nothing for a window's length (51 s) after a
                // correction. Verdicts taken on the old stamps are not kept.
                let fix = |t: u64| shifted(t, r.offset_s);
                clock_tracks.1.iter_mut().for_each(|s| s.stamp_ns = fix(s.stamp_ns));
                monitor.restamp_target(fix);
                monitor.reset_suspicion();
                wt.restamp(fix);
                st.clock = Some(total);
                segment_from = None;
                pending_apply = false;
                partially_applied = false;
                pending_dofs = [false; 6];
                refits.reset();
            }
        }
        // A version someone else deployed (`selfcal store rollback`, an
        // operator's commit, another pair's apply) is what perception now
        // uses, so it is what this pair tests from now on. Once a second:
        // a file read, against a decision about every second.
        if Instant::now() >= next_store_check {
            next_store_check = Instant::now() + Duration::from_secs(1);
            if let Some(v) = newer_deployed(store, &pair, [&rs.name, &ts.name], deployed_version, &mut complaints) {
                let moved = t_rt(&v.sensors) != deployed;
                deployed_sensors = v.sensors;
                deployed = t_rt(&deployed_sensors);
                deployed_version = v.version;
                if moved {
                    // Suspicions and a pending apply were about the old value.
                    tracing::warn!(pair = %pair, version = v.version, reason = %v.reason, "following a version deployed by someone else");
                    monitor.reset_suspicion();
                    pending_apply = false;
                    partially_applied = false;
                    pending_dofs = [false; 6];
                    segment_from = None;
                    refits.reset();
                }
            }
        }
        // The planar extrinsic under test lives in levelled frames: re-level
        // it with the grounds seen so far.
        let (hr, ht) = monitor.histories();
        let gr = summarize(&wr.grounds, travelled(&hr)).unwrap_or_else(|| nominal_ground(&info(&deployed_sensors, rs).nominal));
        let gt = summarize(&wt.grounds, travelled(&ht)).unwrap_or_else(|| nominal_ground(&info(&deployed_sensors, ts).nominal));
        monitor.set_deployed(planar_of(&deployed.to_iso(), &gr, &gt));

        if let Some(d) = monitor.poll() {
            st.decisions += 1;
            // A window that could not have seen a drift (standing, or a
            // suspicion about DoF it did not determine) agrees with nothing.
            if !d.test.positive && d.test.conclusive {
                st.agreements += 1;
            }
            last_test = Some((d.test.statistic, d.test.threshold));
            let now = d.stamp_ns;
            // Change point: the window before the first positive test may
            // predate the change, so a value to deploy is estimated only on
            // what follows it (detection may use the whole, blended window).
            // Only a conclusive negative drops it: a window that saw nothing
            // between two positives is no evidence the change went away.
            if d.test.positive && segment_from.is_none() {
                segment_from = Some(if st.decisions == 1 { 0 } else { now.saturating_sub(margin_ns) });
            } else if !d.test.positive && d.test.conclusive && !d.suspect && !pending_apply {
                segment_from = None;
            }
            let excited = d.test.window.excitation.observable.iter().all(|o| *o);
            // Estimates use the current epoch only: data from before a confirmed change describe another mount.
            // A suspected change is tested on what followed its change point:
            // a window straddling it blends the two mounts and is no test of
            // either. (Measured on the demo: the first refit after the knock
            // was suspected, 12 s after it, held 18 s of the old mount, found
            // d² 0.4 and dismissed it; the alert came 5 s later.) A short
            // segment determines yaw at once and x, y once it holds a turn;
            // what it did not determine neither confirms nor dismisses.
            let from = match segment_from {
                Some(c) if d.suspect && !pending_apply => c.max(epoch_from),
                _ => epoch_from,
            };
            let segment_ready = !pending_apply || now.saturating_sub(from.max(hr.first().map_or(now, |s| s.stamp_ns))) >= min_apply_ns;
            let want = if pending_apply {
                segment_ready && (!partially_applied || now >= next_refit_ns)
            } else {
                d.suspect || now >= next_refit_ns
            };
            if excited && want {
                next_refit_ns = now + (cfg.daemon.refit_period_s.max(1.0) * 1e9) as u64;
                st.refinements += 1;
                let cut = |v: &[TrajSample]| v.iter().filter(|s| s.stamp_ns >= from).copied().collect::<Vec<_>>();
                let (r, t) = (wr.data(cut(&hr), from), wt.data(cut(&ht), from));
                match calibrate_pair(
                    &info(&deployed_sensors, rs),
                    &info(&deployed_sensors, ts),
                    &r,
                    &t,
                    &window_cal,
                    Method::Full,
                ) {
                    Ok(res) => {
                        let o = res.details.observable;
                        let observable = [o.x, o.y, o.z, o.roll, o.pitch, o.yaw];
                        let delta = pose_delta(&res.extrinsic, &deployed);
                        let sd = [
                            res.std.x,
                            res.std.y,
                            res.std.z,
                            res.std.roll_deg,
                            res.std.pitch_deg,
                            res.std.yaw_deg,
                        ];
                        let idx: Vec<usize> = (0..6).filter(|&i| observable[i]).collect();
                        let usable = matches!(res.status, Status::Converged | Status::InsufficientExcitation);
                        let var: [f64; 6] = std::array::from_fn(|i| sd[i].powi(2) + cov_deployed[i].powi(2));
                        // (While a confirmed change is being applied the run is
                        // moot; it is reset once the apply is done.)
                        let rt = refits.test(now, &delta, &var, &observable, usable, cfg.monitor.drift.false_alarm_rate);
                        let (d2, thr, drifted) = (rt.statistic, rt.threshold, rt.positive);
                        tracing::info!(
                            pair = %pair, stamp_ns = now, suspect = d.suspect, pending_apply, d2 = format!("{d2:.1}"), threshold = format!("{thr:.1}"),
                            conclusive = rt.conclusive, status = ?res.status, x = res.extrinsic.x, y = res.extrinsic.y,
                            z = res.extrinsic.z, roll = res.extrinsic.roll_deg, pitch = res.extrinsic.pitch_deg, yaw = res.extrinsic.yaw_deg,
                            std = ?sd.map(|v| (v * 1e4).round() / 1e4), ?observable,
                            clock_ms = ?res.details.clock_offset.map(|c| (format!("{:+.1} ± {:.1}", c.offset_s * 1e3, c.std_s * 1e3), c.applied)),
                            corrected_ms = st.clock.map(|c| format!("{:+.1} ± {:.1}", c.offset_s * 1e3, c.std_s * 1e3)),
                            "window estimate"
                        );
                        if pending_apply {
                            // The change is confirmed: the epoch's estimate replaces what it
                            // is expected to know better (`confirm::applied_dofs`).
                            let apply = crate::confirm::applied_dofs(&observable, &delta, &sd, &cov_deployed);
                            // A retry writes a version only for a DoF still awaited: the
                            // others ride along then, but alone they are the last
                            // apply's values moved by the estimate's noise (the demo
                            // wrote a fifth version, z by 0.1 mm, waiting for a y
                            // that the epoch determined and found unmoved).
                            let writes_awaited = !partially_applied || apply.iter().any(|&i| pending_dofs[i]);
                            if usable && !idx.is_empty() && apply.is_empty() {
                                tracing::warn!(pair = %pair, ?delta, "the epoch's estimate is no better on any DoF it determined: kept as deployed");
                                for &i in &idx {
                                    pending_dofs[i] = false;
                                }
                            } else if usable && !apply.is_empty() && writes_awaited {
                                // Only what the data determined changes; the rest stays as deployed.
                                let mut a = msg::pose_array(&deployed);
                                let e = msg::pose_array(&res.extrinsic);
                                for &i in &apply {
                                    a[i] = e[i];
                                }
                                let new_rt = msg::array_pose(&a);
                                let target_vehicle = info(&deployed_sensors, rs).nominal.to_iso() * new_rt.to_iso();
                                // Only this pair's target changes, on top of whatever the
                                // other pairs have deployed since this thread last looked.
                                let committed = store.lock().map_err(|_| Error::Input("store lock poisoned".into()))?.commit_sensor(
                                    &rs.name,
                                    &ts.name,
                                    PoseDeg::from_iso(&target_vehicle),
                                    &format!("drift confirmed on {pair}"),
                                );
                                match committed {
                                    Ok(ver) => {
                                        deployed_sensors = ver.sensors.clone();
                                        deployed = t_rt(&deployed_sensors);
                                        deployed_version = ver.version;
                                        tracing::warn!(pair = %pair, version = ver.version, dofs = ?apply, determined = ?idx, "applied a confirmed extrinsic");
                                        // A DoF found moved stays awaited until written: one
                                        // determined but looser than its change is not evidence
                                        // that it stayed (the demo: x 3.8 cm off the deployed at
                                        // σ 4.2 cm, dropped, and never written; the next refit
                                        // had it at σ 2.7 cm).
                                        for &i in &apply {
                                            pending_dofs[i] = false;
                                        }
                                        alert_deployed = true;
                                    }
                                    Err(e) => tracing::error!(pair = %pair, "store write failed, nothing applied: {e}"),
                                }
                            }
                            // DoF still undetermined since the change (x, y need a turn) are
                            // retried as the epoch grows, up to a full history.
                            let span = now.saturating_sub(from) as f64 * 1e-9;
                            partially_applied = true;
                            if !pending_dofs.iter().any(|p| *p) || span > crate::monitor::HISTORY as f64 / 10.0 {
                                if pending_dofs.iter().any(|p| *p) {
                                    tracing::warn!(pair = %pair, dofs = ?pending_dofs, "awaited since the change and not written (undetermined, or never expected nearer the truth): kept as deployed");
                                }
                                pending_apply = false;
                                partially_applied = false;
                                segment_from = None;
                                refits.reset();
                                monitor.reset_suspicion();
                            }
                        } else {
                            // A confirmation is the refinement agreeing with the
                            // motion test, or every refit that could see it over
                            // a whole history (51.2 s) seeing a drift on DoF the
                            // motion test does not cover (`confirm`). Two refits
                            // in a row were not enough: both held the same 20 s
                            // of a rear track sliding, and the road model read it
                            // as 0.19° of roll (a false alarm on a 10-minute
                            // drive, seed 7); a stretch like that leaves the
                            // history, a moved mount stays.
                            let history_ns = (crate::monitor::HISTORY as f64 / 10.0 * 1e9) as u64;
                            let confirmed = drifted && (d.suspect || refits.held(now).is_some_and(|h| h >= history_ns));
                            if confirmed {
                                // Compared on the DoF both determined, each at both
                                // σ: a refit on a short segment alerts on yaw alone,
                                // or with a roll at σ 0.19°, and those are no value
                                // to compare a later refit's 0.02° against (the rear
                                // yawed 0.3°, shadow mode: a second alert 2 s after
                                // the first, on a pitch the first had not determined;
                                // in CI, one 29 s after it, on a roll the first had
                                // 0.14° off at σ 0.19°).
                                let persists = !alert_deployed
                                    && st.last_alert_pose.is_some_and(|p| {
                                        let dd = pose_delta(&res.extrinsic, &p);
                                        let (determined, sd_alert) = last_alert.unwrap_or(([true; 6], sd));
                                        let both: Vec<usize> = idx.iter().copied().filter(|&i| determined[i]).collect();
                                        both.iter()
                                            .map(|&i| dd[i].powi(2) / (sd[i].powi(2) + sd_alert[i].powi(2) + cov_deployed[i].powi(2)))
                                            .sum::<f64>()
                                            <= chi2_quantile(both.len().max(1), cfg.monitor.drift.false_alarm_rate)
                                    });
                                let realert = last_alert_at.is_none_or(|t| t.elapsed().as_secs_f64() >= cfg.daemon.realert_period_s);
                                if !persists || realert {
                                    epoch_from = segment_from.unwrap_or(epoch_from);
                                    if mode == Mode::Active {
                                        pending_apply = true;
                                        partially_applied = false;
                                        // What the confirming refit found moved (2σ), and
                                        // what it could not see (a refit on the segment after
                                        // the change point holds yaw long before x and y), is
                                        // waited for until the epoch's estimate determines it.
                                        let moved = crate::confirm::moved(&delta, &var, &observable);
                                        pending_dofs = std::array::from_fn(|i| moved[i] || !observable[i]);
                                    } else {
                                        st.would_apply += 1;
                                        tracing::warn!(pair = %pair, ?delta, "shadow mode: would apply a confirmed extrinsic");
                                    }
                                    st.alerts += 1;
                                    st.last_alert_pose = Some(res.extrinsic);
                                    last_alert_at = Some(Instant::now());
                                    alert_deployed = false;
                                    last_alert = Some((observable, sd));
                                    let a = msg::DriftAlert {
                                        version: msg::IPC_VERSION,
                                        severity: if idx.iter().any(|&i| delta[i].abs() >= if i < 3 { 0.1 } else { 1.0 }) {
                                            msg::SEVERITY_MAJOR
                                        } else {
                                            msg::SEVERITY_DRIFT
                                        },
                                        stamp_ns: now,
                                        pair: pair_name_bytes,
                                        delta,
                                        pose: msg::pose_array(&res.extrinsic),
                                        std: sd,
                                        statistic: d2,
                                        threshold: thr,
                                        confidence: 1.0 - chi2_survival(idx.len(), d2),
                                        observable: msg::observable_bits(observable),
                                        mode: mode_code,
                                        applied: 0,
                                        new_version: 0,
                                    };
                                    tracing::warn!(pair = %pair, d2, thr, ?delta, ?observable, "DRIFT ALERT");
                                    if let Err(e) = alert_pub.send_copy(a) {
                                        tracing::error!("alert publish failed: {e:?}");
                                    }
                                    let _ = notifier.notify();
                                }
                            } else if d.suspect && !drifted && [0, 1, 5].iter().all(|&i| observable[i]) {
                                // Only a refit that determined the planar DoF the
                                // motion test suspects can dismiss it.
                                tracing::info!(pair = %pair, "refinement dismissed the suspected drift");
                                monitor.reset_suspicion();
                                segment_from = None;
                            }
                        }
                        st.estimate = Some((res.extrinsic, res.std, format!("{:?}", res.status)));
                        estimate = Some(Verdict {
                            pose: res.extrinsic,
                            std: res.std,
                            status: res.status,
                            observable,
                            planar_cov: res.details.planar_covariance,
                        });
                    }
                    Err(e) => tracing::debug!(pair = %pair, "window estimate failed: {e}"),
                }
                release_heap();
            }
            st.suspect = monitor.is_suspect();
        }

        if Instant::now() >= next_publish {
            next_publish += Duration::from_secs_f64(cfg.daemon.estimate_period_s.max(0.05));
            if next_publish < Instant::now() {
                next_publish = Instant::now();
            }
            let (pose, std, status, source, observable, planar_cov) = match &estimate {
                Some(v) => (
                    v.pose,
                    v.std,
                    status_code(v.status),
                    msg::SOURCE_REFINED,
                    msg::observable_bits(v.observable),
                    Some(v.planar_cov),
                ),
                None => {
                    let s = cov_deployed;
                    (
                        deployed,
                        PoseDeg {
                            x: s[0],
                            y: s[1],
                            z: s[2],
                            roll_deg: s[3],
                            pitch_deg: s[4],
                            yaw_deg: s[5],
                        },
                        msg::STATUS_DEPLOYED,
                        msg::SOURCE_DEPLOYED,
                        0,
                        None,
                    )
                }
            };
            let sd = msg::pose_array(&std);
            let mut covariance = [0.0; 36];
            for i in 0..6 {
                covariance[i * 7] = sd[i] * sd[i];
            }
            // The estimate's planar block keeps its x–y–yaw correlations
            // (indices 0, 1, 5 of x y z roll pitch yaw); the vertical DoF
            // come from independent ground fits and stay diagonal.
            if let Some(c) = planar_cov {
                const IDX: [usize; 3] = [0, 1, 5];
                for (a, &i) in IDX.iter().enumerate() {
                    for (b, &j) in IDX.iter().enumerate() {
                        covariance[i * 6 + j] = c[a][b];
                    }
                }
            }
            let (statistic, threshold) = last_test.unwrap_or((0.0, 0.0));
            let e = msg::ExtrinsicEstimate {
                version: msg::IPC_VERSION,
                status,
                stamp_ns: wr.newest_ns.max(wt.newest_ns),
                pair: pair_name_bytes,
                pose: msg::pose_array(&pose),
                covariance,
                observable,
                source,
                mode: mode_code,
                deployed_version,
                deployed: msg::pose_array(&deployed),
                statistic,
                threshold,
                reference: live[0].get(),
                target: live[ti].get(),
                decisions: st.decisions,
                agreements: st.agreements,
                refinements: st.refinements,
                alerts: st.alerts,
            };
            if let Err(e) = est_pub.send_copy(e) {
                tracing::warn!("estimate publish failed: {e:?}");
            }
        }
        if Instant::now() >= next_save {
            next_save = Instant::now() + Duration::from_secs_f64(cfg.daemon.state_period_s.max(1.0));
            save_pair_state(store, &pair, &st);
        }
    }
    save_pair_state(store, &pair, &st);
    drop(est_pub);
    drop(alert_pub);
    drop(notifier);
    drop(node);
    Ok(st)
}

/// A refit allocates ~10 MB for a fraction of a second (maps rebuilt from
/// the snapshots); glibc keeps freed memory in the thread's arena, which
/// would read as RSS growth. Handing it back keeps RSS at what is live.
fn release_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free heap pages; it has no preconditions.
    unsafe {
        libc::malloc_trim(0);
    }
}

fn save_pair_state(store: &std::sync::Mutex<Store>, pair: &str, st: &PairState) {
    if let Ok(s) = store.lock() {
        let mut all: DaemonState = s.read_json(STATE_FILE).ok().flatten().unwrap_or_default();
        all.pairs.insert(pair.to_string(), st.clone());
        if let Err(e) = s.write_json(STATE_FILE, &all) {
            tracing::warn!("could not save the daemon state: {e}");
        }
    }
}

fn status_code(s: Status) -> u32 {
    match s {
        Status::Converged => msg::STATUS_CONVERGED,
        Status::InsufficientExcitation => msg::STATUS_INSUFFICIENT_EXCITATION,
        Status::DegenerateScene => msg::STATUS_DEGENERATE_SCENE,
        Status::Diverged => msg::STATUS_DIVERGED,
    }
}

/// Reads the daemon's saved state from a store directory (for `selfcal status`).
pub fn read_state(dir: &std::path::Path) -> Result<Option<DaemonState>> {
    Store::open(dir)?.read_json(STATE_FILE)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_newer_version_is_followed_only_when_whole_and_readable() {
        let dir = std::env::temp_dir().join(format!("selfcal-daemon-store-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let store = std::sync::Mutex::new(Store::open(&dir).unwrap());
        let mut said = StoreComplaints::default();
        let both = ["front", "rear"];
        let poses = |names: &[&str]| names.iter().map(|n| (n.to_string(), PoseDeg::default())).collect();
        // Nothing deployed yet.
        assert!(newer_deployed(&store, "front-rear", both, 0, &mut said).is_none());
        let v1 = store.lock().unwrap().commit("front", poses(&both), "one").unwrap();
        assert_eq!(
            newer_deployed(&store, "front-rear", both, 0, &mut said).map(|v| v.version),
            Some(v1.version)
        );
        // The one already deployed is not news.
        assert!(newer_deployed(&store, "front-rear", both, v1.version, &mut said).is_none());
        // A version without this pair's target is refused, once said.
        let v2 = store.lock().unwrap().commit("front", poses(&["front", "left"]), "two").unwrap();
        assert!(newer_deployed(&store, "front-rear", both, v1.version, &mut said).is_none());
        assert_eq!(said.refused, Some(v2.version));
        // A truncated current.json keeps the deployed value, no panic.
        std::fs::write(dir.join("current.json"), "{\"version\": 3, \"sens").unwrap();
        assert!(newer_deployed(&store, "front-rear", both, v1.version, &mut said).is_none());
        assert!(said.unreadable.is_some());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
