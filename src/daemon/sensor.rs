//! Per sensor: its thread (scans from iceoryx2, stale stamps and clock
//! steps told apart, the track) and the front end the offline monitor
//! drives the same way.

use super::*;
use crate::calibrate::FrontCounters;

/// A sensor's counters, written by its thread after every scan (dropped
/// ones too) and read by the pair threads when they publish: a sensor that
/// sends only garbage must still show up as such.
#[derive(Debug, Default)]
pub(super) struct LiveCounters([std::sync::atomic::AtomicU64; 4]);

impl LiveCounters {
    pub(super) fn set(&self, c: &FrontCounters) {
        for (a, v) in self.0.iter().zip([c.scans, c.dropped_scans, c.invalid_points, c.predicted]) {
            a.store(v, Ordering::Relaxed);
        }
    }

    pub(super) fn get(&self) -> msg::SensorCounters {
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
pub(super) struct DropOldest {
    pub(super) tx: Sender<TrackMsg>,
    pub(super) rx: Receiver<TrackMsg>,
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

/// One sensor: WaitSet on the scan event → SensorTrack → channels.
pub(super) fn sensor_thread(
    cfg: &Config,
    name: &str,
    nominal: PoseDeg,
    outs: Vec<DropOldest>,
    live: &LiveCounters,
    stop: &AtomicBool,
    ready: &Sender<Result<()>>,
) -> Result<()> {
    let ports = match ScanPorts::open(cfg, name) {
        Ok(p) => p,
        Err(e) => {
            let _ = ready.send(Err(Error::Ipc(e.to_string())));
            return Err(e);
        }
    };
    let timeout = Duration::from_secs_f64(cfg.daemon.sensor_timeout_s.max(0.01));
    let guard = ports
        .ws
        .attach_deadline(&ports.listener, timeout)
        .map_err(|e| Error::Ipc(format!("attach: {e:?}")))?;
    let _ = ready.send(Ok(()));
    let mut intake = Intake::new(cfg, name, nominal);
    while !stop.load(Ordering::Relaxed) {
        let (mut woke, mut missed) = (false, false);
        ports
            .ws
            .wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(&guard) {
                        woke = true;
                    } else if id.has_missed_deadline(&guard) {
                        missed = true;
                    }
                    CallbackProgression::Continue
                },
                POLL,
            )
            .map_err(|e| Error::Ipc(format!("wait on {name}: {e:?}")))?;
        if woke {
            let _ = ports.listener.try_wait(|_| {});
        }
        if missed && !intake.silent {
            tracing::warn!(sensor = name, "no scan for {:.1} s", timeout.as_secs_f64());
            intake.silent = true;
        }
        intake.drain(&ports.sub, &outs, live);
    }
    intake.log_latency();
    Ok(())
}

/// One sensor's iceoryx2 ports: its scans, their wake-up event, a waitset.
/// Fields drop in order: the ports before their services, the node last.
struct ScanPorts {
    sub: ipc::ScanSubscriber,
    listener: ipc::EventListener<ipc::Ipc>,
    ws: WaitSet<ipc::Ipc>,
    _ev: ipc::EventService,
    _svc: ipc::ScanService,
    _node: Node<ipc::Ipc>,
}

impl ScanPorts {
    fn open(cfg: &Config, name: &str) -> Result<ScanPorts> {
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
            .create::<ipc::Ipc>()
            .map_err(|e| Error::Ipc(format!("waitset: {e:?}")))?;
        Ok(ScanPorts {
            _node: node,
            _svc: svc,
            _ev: ev,
            sub,
            listener,
            ws,
        })
    }
}

/// What the sensor thread does with the scans it receives: checked, run
/// through the front end, handed to every pair.
struct Intake {
    name: String,
    expected: Option<[u8; msg::SENSOR_NAME_LEN]>,
    front: SensorFrontEnd,
    last_seq: Option<u64>,
    /// No scan within the sensor timeout (warned once per silence).
    silent: bool,
    /// Publish → track update (µs), the most recent.
    latency: HistoryBuf<u32, 1024>,
}

impl Intake {
    fn new(cfg: &Config, name: &str, nominal: PoseDeg) -> Intake {
        Intake {
            name: name.to_string(),
            expected: msg::encode_name(name),
            front: SensorFrontEnd::new(&cfg.calibration, cfg.daemon.clock_step_scans, name, nominal),
            last_seq: None,
            silent: false,
            latency: HistoryBuf::new(),
        }
    }

    /// Every scan queued (a missed wake-up must not strand a sample).
    fn drain(&mut self, sub: &ipc::ScanSubscriber, outs: &[DropOldest], live: &LiveCounters) {
        let name = self.name.as_str();
        loop {
            let sample = match sub.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(sensor = name, "receive failed: {e:?}");
                    break;
                }
            };
            self.silent = false;
            let h = *sample.user_header();
            let pts = sample.payload();
            self.front.counters.scans += 1;
            if let Some(l) = self.last_seq {
                if h.seq > l + 1 {
                    self.front.counters.dropped_scans += h.seq - l - 1;
                }
            }
            self.last_seq = Some(h.seq);
            if h.version != msg::IPC_VERSION || h.point_count as usize != pts.len() || Some(h.sensor) != self.expected {
                self.front.counters.dropped_scans += 1;
                tracing::debug!(sensor = name, seq = h.seq, "malformed scan header dropped");
                live.set(&self.front.counters);
                continue;
            }
            let m = self.front.scan(h.stamp_ns, pts);
            drop(sample);
            if let Some(m) = m {
                let now_ns = unix_ns();
                // Latency is measurable only when the driver stamps with this clock.
                if now_ns >= h.stamp_ns && now_ns - h.stamp_ns < 5_000_000_000 {
                    self.latency.write(((now_ns - h.stamp_ns) / 1000) as u32);
                }
                for o in outs {
                    if o.send(m.clone()) {
                        self.front.counters.dropped_scans += 1;
                    }
                }
            }
            live.set(&self.front.counters);
        }
    }

    fn log_latency(&self) {
        let counters = &self.front.counters;
        let mut l: Vec<u32> = self.latency.oldest_ordered().copied().collect();
        if !l.is_empty() {
            l.sort_unstable();
            tracing::info!(
                sensor = self.name,
                scans = counters.scans,
                dropped = counters.dropped_scans,
                p50_us = l[l.len() / 2],
                p99_us = l[(l.len() * 99 / 100).min(l.len() - 1)],
                "publish → track update latency"
            );
        }
    }
}

pub(super) fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}
