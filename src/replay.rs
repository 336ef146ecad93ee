//! `selfcal replay`: publishes a recording over iceoryx2 the way a LiDAR
//! driver would: one scan service per sensor, scans in stamp order, paced
//! by their stamps, an event after every send.

use crate::error::{Error, Result};
use crate::ipc::{self, messages as msg, IpcConfig};
use crate::recording::Recording;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Replay settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplayOptions {
    /// Playback speed relative to the stamps; `None` publishes as fast as
    /// possible (a slow subscriber then loses the oldest scans, as on a car).
    pub speed: Option<f64>,
    /// Stamp scans with the wall clock at publication (keeps the recording's
    /// spacing; with speed 1 this is a live driver, and the daemon can
    /// measure publish → track-update latency).
    pub restamp: bool,
    /// Wait this long for every scan service to have a subscriber (s);
    /// scans published before the daemon connects would be lost.
    pub wait_for_subscriber_s: f64,
    /// Start at this offset into the recording (s).
    pub start_s: f64,
    /// One sensor's clock steps during the replay (a PTP or NTP step of
    /// one driver's clock, to see what the daemon makes of it).
    pub clock_step: Option<ClockStep>,
}

/// A step of one sensor's published stamps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockStep {
    /// The sensor (index in the recording).
    pub sensor: usize,
    /// From this far into the recording (s)...
    pub at_s: f64,
    /// ...its stamps are this much off (s; negative: back).
    pub step_s: f64,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        ReplayOptions {
            speed: Some(1.0),
            restamp: false,
            wait_for_subscriber_s: 30.0,
            start_s: 0.0,
            clock_step: None,
        }
    }
}

/// What a replay did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReplayStats {
    /// Scans published.
    pub published: u64,
    /// Scans skipped (unreadable file, or too large to loan).
    pub skipped: u64,
}

/// How late a paced replay may fall before it resumes the pace from where
/// it is rather than catch up (wall time).
const STALL: Duration = Duration::from_millis(250);

/// Publishes `rec` until it ends or `stop` is set.
pub fn replay(
    rec: &Recording,
    ipc_cfg: &IpcConfig,
    opts: &ReplayOptions,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(f64),
) -> Result<ReplayStats> {
    let node = ipc::node(ipc_cfg, &format!("selfcal-replay-{}", std::process::id()))?;
    let ports = open_ports(&node, rec, ipc_cfg)?;
    if !await_subscribers(&ports, opts, stop)? {
        return Ok(ReplayStats::default());
    }
    // All scans in stamp order.
    let mut order: Vec<(u64, usize, usize)> = rec
        .scans
        .iter()
        .enumerate()
        .flat_map(|(si, v)| v.iter().enumerate().map(move |(k, s)| (s.stamp_ns, si, k)))
        .collect();
    order.sort_unstable();
    let Some(&(first, ..)) = order.first() else {
        return Ok(ReplayStats::default());
    };
    let start_ns = first + (opts.start_s.max(0.0) * 1e9) as u64;
    let mut wall0 = Instant::now();
    let mut unix0 = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let mut stats = ReplayStats::default();
    let mut seq = vec![0u64; ports.len()];
    let mut pts = Vec::new();
    let n = order.len();
    for (i, &(stamp, si, k)) in order.iter().enumerate() {
        if stamp < start_ns {
            continue;
        }
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let rel = (stamp - start_ns) as f64 * 1e-9;
        if let Some(speed) = opts.speed {
            keep_pace(rel, speed, &mut wall0, &mut unix0, stop);
        }
        if let Err(e) = rec.read_scan_into(si, &rec.scans[si][k], &mut pts) {
            tracing::warn!("skipping a scan: {e}");
            stats.skipped += 1;
            continue;
        }
        let mut out_stamp = if opts.restamp { unix0 + (stamp - start_ns) } else { stamp };
        if let Some(c) = opts
            .clock_step
            .filter(|c| c.sensor == si && (stamp - first) as f64 * 1e-9 >= c.at_s)
        {
            out_stamp = crate::handeye::clock::shifted_ns(out_stamp, -(c.step_s * 1e9).round() as i64);
        }
        let (_, publisher, notifier, name) = &ports[si];
        match ipc::publish_scan(publisher, notifier, name, seq[si], out_stamp, &pts) {
            Ok(()) => stats.published += 1,
            Err(e) => {
                tracing::warn!("skipping a scan: {e}");
                stats.skipped += 1;
            }
        }
        seq[si] += 1;
        if i % 20 == 0 {
            progress(i as f64 / n as f64);
        }
    }
    // Ports before the node, so the node leaves no stale files.
    drop(ports);
    drop(node);
    Ok(stats)
}

/// One sensor's publishing side: service, publisher, notifier, name.
type ScanPort = (
    ipc::ScanService,
    ipc::ScanPublisher,
    ipc::EventNotifier<ipc::Ipc>,
    [u8; msg::SENSOR_NAME_LEN],
);

fn open_ports(node: &iceoryx2::node::Node<ipc::Ipc>, rec: &Recording, ipc_cfg: &IpcConfig) -> Result<Vec<ScanPort>> {
    let mut ports = Vec::new();
    for s in &rec.meta.sensors {
        let svc = ipc::scan_service(node, ipc_cfg, &s.name)?;
        let ev = ipc::event_service(node, &ipc::scan_service_name(ipc_cfg, &s.name))?;
        let publisher = ipc::scan_publisher(&svc, ipc_cfg)?;
        let notifier = ev
            .notifier_builder()
            .create()
            .map_err(|e| Error::Ipc(format!("scan notifier {}: {e:?}", s.name)))?;
        let name: [u8; msg::SENSOR_NAME_LEN] =
            msg::encode_name(&s.name).ok_or_else(|| Error::Input(format!("sensor name {:?} is longer than 32 bytes", s.name)))?;
        ports.push((svc, publisher, notifier, name));
    }
    Ok(ports)
}

/// Handshake: every scan service has a subscriber before the first scan
/// (false: stopped while waiting).
fn await_subscribers(ports: &[ScanPort], opts: &ReplayOptions, stop: &AtomicBool) -> Result<bool> {
    let t0 = Instant::now();
    while ports.iter().any(|(svc, ..)| ipc::scan_subscribers(svc) == 0) {
        if stop.load(Ordering::Relaxed) {
            return Ok(false);
        }
        if t0.elapsed().as_secs_f64() > opts.wait_for_subscriber_s {
            return Err(Error::Ipc(format!(
                "no subscriber on the scan services after {:.0} s (is `selfcal run` up with the same ipc settings?)",
                opts.wait_for_subscriber_s
            )));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(true)
}

/// Waits until a scan `rel` seconds into the drive is due at `speed`.
fn keep_pace(rel: f64, speed: f64, wall0: &mut Instant, unix0: &mut u64, stop: &AtomicBool) {
    let due = Duration::from_secs_f64(rel / speed.max(1e-3));
    let el = wall0.elapsed();
    if el > due + STALL {
        // This process stalled (a disk busy with the recording's
        // own pages, the scheduler): resume the pace from here,
        // as a driver would, instead of publishing the backlog at
        // once. A burst overflows the daemon's few-scan buffers,
        // and the scans it drops delay every decision. Restamped scans keep
        // the wall clock: the stall shows as a gap in the stamps.
        let late = el - due;
        *wall0 += late;
        *unix0 += (late.as_secs_f64() * speed.max(1e-3) * 1e9) as u64;
    } else if due > el {
        // Sleep in short steps so a stop request is honoured promptly.
        let mut left = due - el;
        while left > Duration::ZERO && !stop.load(Ordering::Relaxed) {
            let step = left.min(Duration::from_millis(50));
            std::thread::sleep(step);
            left = left.saturating_sub(step);
        }
    }
}
