//! Per sensor: its thread (scans from iceoryx2, stale stamps and clock
//! steps told apart, the track) and the front end the offline monitor
//! drives the same way.

use super::*;

/// Tells a clock stepped back from stale scans. A scan stamped before the
/// last one accepted is dropped; a run of them, in order among themselves,
/// is a new time base (a PTP or NTP step at boot, a driver restarted with
/// its own clock). Without this, the sensor stayed dropped until its
/// stamps passed the old ones again: an hour, for a step of an hour.
#[derive(Debug, Default)]
pub(super) struct StepBack {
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
pub(super) struct LiveCounters([std::sync::atomic::AtomicU64; 4]);

impl LiveCounters {
    pub(super) fn set(&self, c: &msg::SensorCounters) {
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
            front: SensorFrontEnd::new(cfg, name, nominal),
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
pub(super) fn invalid_and_predicted(track: &SensorTrack) -> (u64, u64) {
    let c = track.counters();
    let i = c.invalid_points;
    (i.non_finite + i.origin + i.too_close + i.too_far, c.predicted)
}

pub(super) fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

#[cfg(test)]
mod tests {
    use super::StepBack;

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
