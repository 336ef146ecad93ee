//! The decisions of one pair, in sensor time, with no clock, IPC, store or
//! thread of their own: the daemon's pair thread feeds it the sensor
//! threads' messages and carries out what it returns, and `selfcal
//! monitor` does the same over a recording.
//!
//! [`PairPolicy::step`] reads as the procedure: time the target's clock,
//! re-level the planar extrinsic under test, and hand each decision of the
//! motion monitor to `decide`:
//!
//! 1. place the change point (the first positive test, less a margin);
//! 2. when the window is excited and a refit is due, re-estimate on the
//!    data after it (`calibrate_pair`, the offline command's pipeline);
//! 3. a confirmed change being applied (active mode): write what the
//!    estimate determined better than the deployed value;
//! 4. otherwise: confirm the drift (alert), or dismiss the suspicion.

use super::window::Window;
use super::{Mode, PairState, SavedEstimate, SensorConfig, TrackMsg, CLOCK_TRACK};
use crate::calibrate::{calibrate_pair, nominal_ground, planar_of, CalibrationConfig, CalibrationResult, Method, SensorInfo, Status};
use crate::confirm::{RefitRun, RefitTest};
use crate::daemon::Config;
use crate::error::Error;
use crate::geometry::{wrap_angle, PoseDeg, Se2};
use crate::handeye::clock::{clock_offset, shifted, shifted_ns, ClockOffset};
use crate::handeye::drift::{chi2_quantile, chi2_survival};
use crate::handeye::pairs::travelled;
use crate::handeye::sequential::ChangeAlarm;
use crate::handeye::TrajSample;
use crate::ipc::messages as msg;
use crate::monitor::{Decision, PairMonitor};
use crate::store::CalibrationVersion;
use crate::track::PoseSource;
use crate::vertical::summarize;
use std::collections::{BTreeMap, VecDeque};

/// What the policy asks its adapter to do.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Publish a drift alert (and notify its event).
    Alert(msg::DriftAlert),
    /// Active mode: commit the target's new extrinsic in the vehicle frame
    /// as a store version, then report it (`committed`, `commit_failed`).
    Apply {
        reference: String,
        target: String,
        pose: PoseDeg,
        reason: String,
    },
}

/// What an apply changed, to take it back when the store refuses it.
struct Undo {
    deployed: PoseDeg,
    deployed_sensors: BTreeMap<String, PoseDeg>,
    change: Change,
    last_alert_deployed: bool,
    suspect: bool,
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

/// One refit of the window and its test of the deployed extrinsic.
struct Refit {
    res: CalibrationResult,
    /// The DoF it determined (x, y, z, roll, pitch, yaw) and their indices.
    observable: [bool; 6],
    idx: Vec<usize>,
    /// Estimate − deployed, its σ, and the variance of the difference.
    delta: [f64; 6],
    sd: [f64; 6],
    var: [f64; 6],
    /// Its status allows a verdict at all.
    usable: bool,
    test: RefitTest,
}

/// What the pair knows of a change: where it began, and what of it is
/// still to be written.
#[derive(Default, Clone)]
struct Change {
    /// Estimates use data from here on: data from before a confirmed
    /// change describe another mount.
    epoch_from: u64,
    /// The change point of a suspicion: the first positive test, less
    /// `change_margin_s`.
    segment_from: Option<u64>,
    /// Active mode: a confirmed change waits for the epoch's estimate.
    pending_apply: bool,
    /// A version has been written for it; retries wait a refit period.
    partially_applied: bool,
    /// DoF an alert found changed that no post-change estimate has determined yet.
    pending_dofs: [bool; 6],
    /// The run of refits that saw a drift the motion test does not cover.
    refits: RefitRun,
}

impl Change {
    /// Forgets a suspicion and an apply in progress (not the epoch): they
    /// were about a deployed value or stamps no longer current, or done.
    fn forget(&mut self) {
        self.segment_from = None;
        self.pending_apply = false;
        self.partially_applied = false;
        self.pending_dofs = [false; 6];
        self.refits.reset();
    }
}

/// The last alert this run published (`PairState::last_alert_pose` is its value).
struct LastAlert {
    /// When (sensor time, ns).
    at_ns: u64,
    /// The DoF it determined and their σ.
    determined: [bool; 6],
    sd: [f64; 6],
    /// Its estimate has been written (active mode): a drift against the
    /// deployed value is then a new change, whatever the alert said.
    /// Without this, a knock after an applied correction was taken for the
    /// old drift persisting: its first confirming refit (d² 51.6 > 28.4)
    /// was within the persistence test's doubled variance of the last
    /// alert, and the demo's knock was alerted 19.4 s after it, not
    /// 16.3–16.4 s (two runs, before the segment rule).
    deployed: bool,
}

/// The decisions of one pair, in sensor time: fed the tracks' messages,
/// it returns what to do (`Action`); the daemon's pair thread and
/// `selfcal monitor` are its adapters.
pub struct PairPolicy<'a> {
    cfg: &'a Config,
    reference: &'a SensorConfig,
    target: &'a SensorConfig,
    name: String,
    name_bytes: [u8; msg::PAIR_NAME_LEN],
    /// The window's calibration settings (see `Pair::new`).
    window_cal: CalibrationConfig,
    /// The deployed value's σ per DoF, from the drift test's settings.
    cov_deployed: [f64; 6],
    st: PairState,

    deployed_sensors: BTreeMap<String, PoseDeg>,
    /// T_ref_target of `deployed_sensors`.
    deployed: PoseDeg,
    deployed_version: u32,

    monitor: PairMonitor,
    reference_window: Window,
    target_window: Window,
    /// The last minutes of both tracks, on corrected stamps, for the clock.
    clock_tracks: (VecDeque<TrajSample>, VecDeque<TrajSample>),
    next_clock_ns: u64,
    /// How far the target's time base is ahead of the reference's from
    /// clock steps (ns, as the sensor threads measured them), taken off
    /// its stamps at the door, before the clock offset. Not saved: a step
    /// is in the drive, the offset is in the setup.
    stepped_ns: i64,

    change: Change,
    next_refit_ns: u64,
    last_alert: Option<LastAlert>,

    /// What is published: the motion test's last statistic and threshold,
    /// the last refit's estimate.
    last_test: Option<(f64, f64)>,
    estimate: Option<Verdict>,
    /// What `step` returns.
    actions: Vec<Action>,
    /// How to take back an apply the store refused.
    undo: Option<Undo>,
}

impl<'a> PairPolicy<'a> {
    /// The policy of the pair (sensor 0, sensor `ti`), testing
    /// `deployed_sensors` (store version `deployed_version`), resumed from `st`.
    pub fn new(
        cfg: &'a Config,
        ti: usize,
        name: String,
        deployed_sensors: BTreeMap<String, PoseDeg>,
        deployed_version: u32,
        mut st: PairState,
    ) -> Self {
        let mut monitor = PairMonitor::new(Se2::IDENTITY, cfg.monitor);
        monitor.restore_suspicion(st.suspect);
        // The target's clock (`st.clock`), corrected as its messages arrive, by what the
        // last minutes of both tracks resolved (`clock_tracks`, on the corrected
        // stamps, measure what is left). Correcting at the door, not per
        // window, because every consumer pairs by stamp: the drift test's
        // motion pairs too, whose rotation gate rejects every turn at 50 ms
        // (no window excited, so no refit, ever). A clock does not move with
        // the mount: the offset spans epochs, and restarts (`state.json`).
        st.clock = st.clock.filter(|c| c.applied);
        if let Some(c) = st.clock {
            tracing::info!(pair = %name, offset_ms = c.offset_s * 1e3, std_ms = c.std_s * 1e3, "the target's stamps are corrected by the clock offset saved in the state");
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
        let window_cal = CalibrationConfig {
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
        let d = cfg.monitor.drift;
        let (m, deg) = (d.deployed_sigma_m, d.deployed_sigma_deg);
        let (reference, target) = (&cfg.sensors[0], &cfg.sensors[ti]);
        PairPolicy {
            cfg,
            reference,
            target,
            name_bytes: msg::encode_name(&name).unwrap_or([0; msg::PAIR_NAME_LEN]),
            name,
            window_cal,
            cov_deployed: [m, m, m, deg, deg, deg],
            st,
            deployed: t_ref_target(reference, target, &deployed_sensors),
            deployed_sensors,
            deployed_version,
            monitor,
            reference_window: Window::new(cfg.monitor.history_s),
            target_window: Window::new(cfg.monitor.history_s),
            clock_tracks: (VecDeque::with_capacity(CLOCK_TRACK), VecDeque::with_capacity(CLOCK_TRACK)),
            next_clock_ns: 0,
            stepped_ns: 0,
            change: Change::default(),
            next_refit_ns: 0,
            last_alert: None,
            last_test: None,
            estimate: None,
            actions: Vec::new(),
            undo: None,
        }
    }

    /// The pair's name (`<reference>-<target>`).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The sensors of the pair: (reference, target).
    pub fn sensors(&self) -> (&SensorConfig, &SensorConfig) {
        (self.reference, self.target)
    }

    /// The store version under test.
    pub fn deployed_version(&self) -> u32 {
        self.deployed_version
    }

    /// What is saved in `state.json`.
    pub fn state(&self) -> &PairState {
        &self.st
    }

    /// A sensor as the pair stage takes it, at its deployed extrinsic.
    fn info(&self, s: &SensorConfig) -> SensorInfo {
        SensorInfo {
            name: s.name.clone(),
            nominal: self.deployed_sensors.get(&s.name).copied().unwrap_or(s.extrinsic),
        }
    }

    /// T_ref_target of vehicle-frame extrinsics.
    fn t_ref_target(&self, sensors: &BTreeMap<String, PoseDeg>) -> PoseDeg {
        t_ref_target(self.reference, self.target, sensors)
    }

    /// After the messages of a turn of the loop: time the target's clock,
    /// re-level the planar extrinsic under test, and decide when the
    /// motion monitor has a decision due. What to do is returned.
    pub fn step(&mut self) -> Vec<Action> {
        self.time_clock();
        self.relevel();
        if let Some(a) = self.monitor.poll_change() {
            self.sudden_change(&a);
        }
        if let Some(d) = self.monitor.poll() {
            self.decide(&d);
            self.st.suspect = self.monitor.is_suspect();
        }
        std::mem::take(&mut self.actions)
    }

    /// Takes one message of a sensor thread (the reference's or the
    /// target's), the target's stamps corrected by the clock offset.
    pub fn take(&mut self, is_ref: bool, mut m: TrackMsg) {
        if let Some(step) = m.restarted {
            // A step of one sensor's clock leaves the two in different
            // time bases; a step of both (one host clock) cancels here.
            self.stepped_ns += if is_ref { -step } else { step };
            self.clock_stepped(if is_ref { self.reference } else { self.target }, step);
        }
        // The target's stamps onto the reference's clock: its steps,
        // then its offset, in one move.
        let late_ns = if is_ref {
            0
        } else {
            self.stepped_ns + self.st.clock.map_or(0, |c| (c.offset_s * 1e9).round() as i64)
        };
        if late_ns != 0 {
            m.update.stamp_ns = shifted_ns(m.update.stamp_ns, late_ns);
            if let Some(sn) = &mut m.snapshot {
                sn.0 = shifted_ns(sn.0, late_ns);
            }
            if let Some(sc) = &mut m.scan {
                sc.stamp_ns = shifted_ns(sc.stamp_ns, late_ns);
            }
        }
        let s = TrajSample {
            stamp_ns: m.update.stamp_ns,
            pose: m.update.pose,
            cov: m.update.cov,
            ok: m.update.source != PoseSource::Predicted,
        };
        let kept = self.cfg.daemon.snapshots_kept;
        let (track, fresh) = if is_ref {
            self.reference_window.push(&m, kept);
            (&mut self.clock_tracks.0, self.monitor.push_reference(s))
        } else {
            self.target_window.push(&m, kept);
            (&mut self.clock_tracks.1, self.monitor.push_target(s))
        };
        if fresh {
            if track.len() == CLOCK_TRACK {
                track.pop_front();
            }
            track.push_back(s);
        }
    }

    /// A sensor's clock stepped back, and its thread restarted the track
    /// on the new stamps: everything held on the old ones is dropped (the
    /// windows, both histories, the clock's tracks, the epoch and any
    /// suspicion), as it can no longer be paired by stamp. What belongs to
    /// the setup stays: the deployed value, the counters, the target's
    /// clock offset. When both sensors share the clock that stepped, this
    /// runs once for each, a scan or so apart. The step itself is taken off
    /// the target's later stamps (`stepped_ns`), so a step of one sensor's
    /// clock alone still pairs; what the step's measure missed (a scan lost
    /// at the step: a period) the clock timing then resolves.
    fn clock_stepped(&mut self, sensor: &SensorConfig, step_ns: i64) {
        tracing::warn!(
            pair = %self.name,
            sensor = %sensor.name,
            step_s = step_ns as f64 * 1e-9,
            target_ahead_s = self.stepped_ns as f64 * 1e-9,
            "a clock stepped back: the pair's windows start over"
        );
        self.monitor.forget_history();
        self.reference_window = Window::new(self.cfg.monitor.history_s);
        self.target_window = Window::new(self.cfg.monitor.history_s);
        self.clock_tracks.0.clear();
        self.clock_tracks.1.clear();
        self.next_clock_ns = 0;
        self.next_refit_ns = 0;
        self.change = Change::default();
    }

    /// The clock, every refit period, excited or not. A newly resolved
    /// offset moves every later target stamp: what the windows hold on
    /// the old stamps starts a new epoch, as after a confirmed change.
    fn time_clock(&mut self) {
        let now = self.reference_window.newest_ns;
        if !self.window_cal.clock.enabled || now < self.next_clock_ns {
            return;
        }
        self.next_clock_ns = now + (self.cfg.daemon.refit_period_s.max(1.0) * 1e9) as u64;
        let left = clock_offset(
            self.clock_tracks.0.make_contiguous(),
            self.clock_tracks.1.make_contiguous(),
            &self.window_cal.clock,
        );
        let Some(r) = left.filter(|r| r.applied) else { return };
        let total = ClockOffset {
            offset_s: self.st.clock.map_or(0.0, |c| c.offset_s) + r.offset_s,
            ..r
        };
        tracing::warn!(pair = %self.name, stamp_ns = now, offset_ms = total.offset_s * 1e3, std_ms = total.std_s * 1e3, "the target's clock is off: its stamps are corrected, those held too, from here on");
        // What the windows hold is re-stamped, not dropped: dropped, the
        // pair saw nothing for a window's length (51 s) after a correction.
        // Verdicts taken on the old stamps are not kept.
        let fix = |t: u64| shifted(t, r.offset_s);
        self.clock_tracks.1.iter_mut().for_each(|s| s.stamp_ns = fix(s.stamp_ns));
        self.monitor.restamp_target(fix);
        self.monitor.reset_suspicion();
        self.target_window.restamp(fix);
        self.st.clock = Some(total);
        self.change.forget();
    }

    /// A version someone else deployed (`selfcal store rollback`, an
    /// operator's commit, another pair's apply) is what perception now
    /// uses, so it is what this pair tests from now on.
    pub fn follow(&mut self, v: CalibrationVersion) {
        let moved = self.t_ref_target(&v.sensors) != self.deployed;
        self.deployed_sensors = v.sensors;
        self.deployed = self.t_ref_target(&self.deployed_sensors);
        self.deployed_version = v.version;
        if moved {
            // Suspicions and a pending apply were about the old value.
            tracing::warn!(pair = %self.name, version = v.version, reason = %v.reason, "following a version deployed by someone else");
            self.monitor.reset_suspicion();
            self.change.forget();
        }
    }

    /// The planar extrinsic under test lives in levelled frames: re-level
    /// it with the grounds seen so far.
    fn relevel(&mut self) {
        let (hr, ht) = self.monitor.histories();
        let gr = summarize(&self.reference_window.ground_fits(), travelled(&hr))
            .unwrap_or_else(|| nominal_ground(&self.info(self.reference).nominal));
        let gt =
            summarize(&self.target_window.ground_fits(), travelled(&ht)).unwrap_or_else(|| nominal_ground(&self.info(self.target).nominal));
        self.monitor.set_deployed(planar_of(&self.deployed.to_iso(), &gr, &gt));
    }

    /// One decision of the motion monitor: change point, refit when due,
    /// then apply, confirm or dismiss.
    fn decide(&mut self, d: &Decision) {
        self.st.decisions += 1;
        // A window that could not have seen a drift (standing, or a
        // suspicion about DoF it did not determine) agrees with nothing.
        if !d.test.positive && d.test.conclusive {
            self.st.agreements += 1;
        }
        self.last_test = Some((d.test.statistic, d.test.threshold));
        let now = d.stamp_ns;
        self.place_change_point(d);
        let from = self.estimate_from(d.suspect);
        let excited = d.test.window.excitation.observable.iter().all(|o| *o);
        if !(excited && self.refit_due(now, from, d.suspect)) {
            return;
        }
        self.next_refit_ns = now + (self.cfg.daemon.refit_period_s.max(1.0) * 1e9) as u64;
        self.st.refinements += 1;
        if let Some(r) = self.refit(now, from, d.suspect) {
            if self.change.pending_apply {
                self.apply(&r, now, from);
            } else {
                self.confirm_or_dismiss(&r, d, now);
            }
            self.st.estimate = Some(SavedEstimate {
                pose: r.res.extrinsic,
                std: r.res.std,
                status: r.res.status,
            });
            self.estimate = Some(Verdict {
                pose: r.res.extrinsic,
                std: r.res.std,
                status: r.res.status,
                observable: r.observable,
                planar_cov: r.res.details.planar_covariance,
            });
        }
        release_heap();
    }

    /// The sequential test found a change: it is alerted at once, on the
    /// DoF the data after it determined, and suspected from its change
    /// time on. The refits then estimate it on what followed the change
    /// (and, in active mode, apply it); a refit that determined x, y and
    /// yaw and saw no drift dismisses it.
    fn sudden_change(&mut self, a: &ChangeAlarm) {
        if self.change.pending_apply {
            return;
        }
        self.monitor.suspect_change(a.delta);
        self.st.suspect = true;
        self.change.segment_from = Some(a.change_ns.max(self.change.epoch_from));
        let recent = self
            .last_alert
            .as_ref()
            .is_some_and(|l| !l.deployed && a.stamp_ns.saturating_sub(l.at_ns) as f64 * 1e-9 < self.cfg.daemon.realert_period_s);
        tracing::warn!(
            pair = %self.name, stamp_ns = a.stamp_ns, change_ns = a.change_ns,
            d2 = format!("{:.1}", a.statistic), threshold = format!("{:.1}", a.threshold),
            dx = a.delta[0], dy = a.delta[1], dyaw_deg = a.delta[2].to_degrees(), determined = ?a.determined,
            "sequential test: a change of the planar extrinsic"
        );
        if recent {
            return;
        }
        // Planar (x, y, yaw) onto (x, y, z, roll, pitch, yaw): the levelled
        // frames' planar DoF are the extrinsic's own to first order.
        const PLANAR: [usize; 3] = [0, 1, 5];
        let mut delta = [0.0; 6];
        let mut sd = self.cov_deployed;
        let mut observable = [false; 6];
        for (k, &i) in PLANAR.iter().enumerate() {
            let angle = if k == 2 { f64::to_degrees } else { |v: f64| v };
            if a.determined[k] {
                delta[i] = angle(a.delta[k]);
                sd[i] = angle(a.sigma[k]);
                observable[i] = true;
            }
        }
        let mut pose = msg::pose_array(&self.deployed);
        for i in 0..6 {
            pose[i] += delta[i];
        }
        if self.cfg.daemon.mode == Mode::Active {
            let c = &mut self.change;
            c.epoch_from = c.segment_from.unwrap_or(c.epoch_from);
            c.pending_apply = true;
            c.partially_applied = false;
            // Every DoF waits for the epoch's estimate: the alert's are moved,
            // the others unseen so far.
            c.pending_dofs = [true; 6];
        } else {
            self.st.would_apply += 1;
        }
        self.publish_alert(a.stamp_ns, delta, pose, sd, observable, (a.statistic, a.threshold));
    }

    /// Change point: the window before the first positive test may
    /// predate the change, so a value to deploy is estimated only on what
    /// follows it (detection may use the whole, blended window). Only a
    /// conclusive negative drops it: a window that saw nothing between two
    /// positives is no evidence the change went away.
    fn place_change_point(&mut self, d: &Decision) {
        let c = &mut self.change;
        if d.test.positive && c.segment_from.is_none() {
            let margin_ns = (self.cfg.daemon.change_margin_s.max(0.0) * 1e9) as u64;
            c.segment_from = Some(if self.st.decisions == 1 {
                0
            } else {
                d.stamp_ns.saturating_sub(margin_ns)
            });
        } else if !d.test.positive && d.test.conclusive && !d.suspect && !c.pending_apply {
            c.segment_from = None;
        }
    }

    /// Where a refit's data begin. Estimates use the current epoch only. A
    /// suspected change is tested on what followed its change point: a
    /// window straddling it blends the two mounts and is no test of either.
    /// (Measured on the demo: the first refit after the knock was
    /// suspected, 12 s after it, held 18 s of the old mount, found d² 0.4
    /// and dismissed it; the alert came 5 s later.) A short segment
    /// determines yaw at once and x, y once it holds a turn; what it did
    /// not determine neither confirms nor dismisses.
    fn estimate_from(&self, suspect: bool) -> u64 {
        let c = &self.change;
        match c.segment_from {
            Some(s) if suspect && !c.pending_apply => s.max(c.epoch_from),
            _ => c.epoch_from,
        }
    }

    /// A refit is due every refit period, on every decision while a drift
    /// is suspected, and, for a change being applied, once the data since
    /// the change span `min_apply_s` (then every refit period for the DoF
    /// still awaited).
    fn refit_due(&self, now: u64, from: u64, suspect: bool) -> bool {
        let c = &self.change;
        if !c.pending_apply {
            return suspect || now >= self.next_refit_ns;
        }
        let first = self.monitor.histories().0.first().map_or(now, |s| s.stamp_ns);
        let min_apply_ns = (self.cfg.daemon.min_apply_s.max(1.0) * 1e9) as u64;
        now.saturating_sub(from.max(first)) >= min_apply_ns && (!c.partially_applied || now >= self.next_refit_ns)
    }

    /// The pair stage on the window from `from`, tested against the
    /// deployed value. None when the estimate failed (too little data).
    fn refit(&mut self, now: u64, from: u64, suspect: bool) -> Option<Refit> {
        let (hr, ht) = self.monitor.histories();
        let cut = |v: &[TrajSample]| v.iter().filter(|s| s.stamp_ns >= from).copied().collect::<Vec<_>>();
        let (r, t) = (self.reference_window.data(cut(&hr), from), self.target_window.data(cut(&ht), from));
        let res = match calibrate_pair(
            &self.info(self.reference),
            &self.info(self.target),
            &r,
            &t,
            &self.window_cal,
            Method::Full,
        ) {
            Ok(res) => res,
            Err(e) => {
                tracing::debug!(pair = %self.name, "window estimate failed: {e}");
                return None;
            }
        };
        let o = res.details.observable;
        let observable = [o.x, o.y, o.z, o.roll, o.pitch, o.yaw];
        let delta = pose_delta(&res.extrinsic, &self.deployed);
        let s = &res.std;
        let sd = [s.x, s.y, s.z, s.roll_deg, s.pitch_deg, s.yaw_deg];
        let idx: Vec<usize> = (0..6).filter(|&i| observable[i]).collect();
        let usable = matches!(res.status, Status::Converged | Status::InsufficientExcitation);
        let var: [f64; 6] = std::array::from_fn(|i| sd[i].powi(2) + self.cov_deployed[i].powi(2));
        // (While a confirmed change is being applied the run is moot; it is
        // reset once the apply is done.)
        let test = self
            .change
            .refits
            .test(now, &delta, &var, &observable, usable, self.cfg.monitor.drift.false_alarm_rate);
        let e = &res.extrinsic;
        tracing::info!(
            pair = %self.name, stamp_ns = now, suspect, pending_apply = self.change.pending_apply,
            d2 = format!("{:.1}", test.statistic), threshold = format!("{:.1}", test.threshold),
            conclusive = test.conclusive, status = ?res.status, x = e.x, y = e.y,
            z = e.z, roll = e.roll_deg, pitch = e.pitch_deg, yaw = e.yaw_deg,
            std = ?sd.map(|v| (v * 1e4).round() / 1e4), ?observable,
            clock_ms = ?res.details.clock_offset.map(|c| (format!("{:+.1} ± {:.1}", c.offset_s * 1e3, c.std_s * 1e3), c.applied)),
            corrected_ms = self.st.clock.map(|c| format!("{:+.1} ± {:.1}", c.offset_s * 1e3, c.std_s * 1e3)),
            "window estimate"
        );
        Some(Refit {
            res,
            observable,
            idx,
            delta,
            sd,
            var,
            usable,
            test,
        })
    }

    /// Active mode, a change confirmed: the epoch's estimate replaces what
    /// it is expected to know better (`confirm::applied_dofs`), as a new
    /// store version. DoF still undetermined since the change (x, y need a
    /// turn) are retried as the epoch grows, up to a full history.
    fn apply(&mut self, r: &Refit, now: u64, from: u64) {
        let apply = crate::confirm::applied_dofs(&r.observable, &r.delta, &r.sd, &self.cov_deployed);
        let c = &mut self.change;
        // A retry writes a version only for a DoF still awaited: the others
        // ride along then, but alone they are the last apply's values moved
        // by the estimate's noise (the demo wrote a fifth version, z by
        // 0.1 mm, waiting for a y that the epoch determined and found unmoved).
        let writes_awaited = !c.partially_applied || apply.iter().any(|&i| c.pending_dofs[i]);
        if r.usable && !r.idx.is_empty() && apply.is_empty() {
            tracing::warn!(pair = %self.name, delta = ?r.delta, "the epoch's estimate is no better on any DoF it determined: kept as deployed");
            for &i in &r.idx {
                c.pending_dofs[i] = false;
            }
        } else if r.usable && !apply.is_empty() && writes_awaited {
            // Only what the data determined changes; the rest stays as deployed.
            let mut a = msg::pose_array(&self.deployed);
            let e = msg::pose_array(&r.res.extrinsic);
            for &i in &apply {
                a[i] = e[i];
            }
            let target_vehicle = self.info(self.reference).nominal.to_iso() * msg::array_pose(&a).to_iso();
            // Written optimistically: the adapter commits it (on top of
            // whatever the other pairs have deployed since) and reports
            // the version, or the refusal, which takes it back.
            self.undo = Some(Undo {
                deployed: self.deployed,
                deployed_sensors: self.deployed_sensors.clone(),
                change: self.change.clone(),
                last_alert_deployed: self.last_alert.as_ref().is_some_and(|l| l.deployed),
                suspect: self.monitor.is_suspect(),
            });
            let pose = PoseDeg::from_iso(&target_vehicle);
            self.actions.push(Action::Apply {
                reference: self.reference.name.clone(),
                target: self.target.name.clone(),
                pose,
                reason: format!("drift confirmed on {}", self.name),
            });
            self.deployed_sensors.insert(self.target.name.clone(), pose);
            self.deployed = self.t_ref_target(&self.deployed_sensors);
            tracing::warn!(pair = %self.name, dofs = ?apply, determined = ?r.idx, "applying a confirmed extrinsic");
            // A DoF found moved stays awaited until written: one
            // determined but looser than its change is not evidence that
            // it stayed (an x 3.8 cm off the deployed at σ 4.2 cm would
            // never be written).
            for &i in &apply {
                self.change.pending_dofs[i] = false;
            }
            if let Some(l) = &mut self.last_alert {
                l.deployed = true;
            }
        }
        let c = &mut self.change;
        let span = now.saturating_sub(from) as f64 * 1e-9;
        c.partially_applied = true;
        let awaited = c.pending_dofs.iter().any(|p| *p);
        if !awaited || span > self.cfg.monitor.history_s {
            if awaited {
                tracing::warn!(pair = %self.name, dofs = ?c.pending_dofs, "awaited since the change and not written (undetermined, or never expected nearer the truth): kept as deployed");
            }
            c.forget();
            self.monitor.reset_suspicion();
        }
    }

    /// The store took the apply: the version now under test.
    pub fn committed(&mut self, v: &CalibrationVersion) {
        self.undo = None;
        self.deployed = self.t_ref_target(&v.sensors);
        self.deployed_sensors = v.sensors.clone();
        self.deployed_version = v.version;
        tracing::warn!(pair = %self.name, version = v.version, "applied a confirmed extrinsic");
    }

    /// The store refused the apply: nothing was written, and the change
    /// waits a refit period for the next try.
    pub fn commit_failed(&mut self, e: &Error) {
        tracing::error!(pair = %self.name, "store write failed, nothing applied: {e}");
        let Some(u) = self.undo.take() else { return };
        self.deployed = u.deployed;
        self.deployed_sensors = u.deployed_sensors;
        self.change = u.change;
        self.change.partially_applied = true;
        if let Some(l) = &mut self.last_alert {
            l.deployed = u.last_alert_deployed;
        }
        self.monitor.restore_suspicion(u.suspect);
    }

    /// A confirmation is the refinement agreeing with the motion test, or
    /// every refit that could see it over a whole history (`monitor.history_s`) seeing
    /// a drift on DoF the motion test does not cover (`confirm`). Two
    /// refits in a row were not enough: both held the same 20 s of a rear
    /// track sliding, and the road model read it as 0.19° of roll (a false
    /// alarm on a 10-minute drive, seed 7); a stretch like that leaves the
    /// history, a moved mount stays. Only a refit that determined the
    /// planar DoF the motion test suspects can dismiss it.
    fn confirm_or_dismiss(&mut self, r: &Refit, d: &Decision, now: u64) {
        let history_ns = (self.cfg.monitor.history_s * 1e9) as u64;
        let confirmed = r.test.positive && (d.suspect || self.change.refits.held(now).is_some_and(|h| h >= history_ns));
        if confirmed {
            if !self.persists(r)
                || self
                    .last_alert
                    .as_ref()
                    .is_none_or(|l| now.saturating_sub(l.at_ns) as f64 * 1e-9 >= self.cfg.daemon.realert_period_s)
            {
                self.alert(r, now);
            }
        } else if d.suspect && !r.test.positive && [0, 1, 5].iter().all(|&i| r.observable[i]) {
            tracing::info!(pair = %self.name, "refinement dismissed the suspected drift");
            self.monitor.reset_suspicion();
            self.change.segment_from = None;
        }
    }

    /// The confirmed drift is the last alert's, not yet deployed: compared
    /// on the DoF both determined, each at both σ. A refit on a short
    /// segment alerts on yaw alone, or with a roll at σ 0.19°, and those
    /// are no value to compare a later refit's 0.02° against (the rear
    /// yawed 0.3°, shadow mode: a second alert 2 s after the first, on a
    /// pitch the first had not determined; in CI, one 29 s after it, on a
    /// roll the first had 0.14° off at σ 0.19°).
    fn persists(&self, r: &Refit) -> bool {
        let (Some(last), Some(pose)) = (&self.last_alert, &self.st.last_alert_pose) else {
            return false;
        };
        if last.deployed {
            return false;
        }
        let dd = pose_delta(&r.res.extrinsic, pose);
        let both: Vec<usize> = r.idx.iter().copied().filter(|&i| last.determined[i]).collect();
        let d2: f64 = both
            .iter()
            .map(|&i| dd[i].powi(2) / (r.sd[i].powi(2) + last.sd[i].powi(2) + self.cov_deployed[i].powi(2)))
            .sum();
        d2 <= chi2_quantile(both.len().max(1), self.cfg.monitor.drift.false_alarm_rate)
    }

    /// Publishes a drift alert for a confirmed change and starts its epoch;
    /// active mode then waits to apply it.
    fn alert(&mut self, r: &Refit, now: u64) {
        let c = &mut self.change;
        c.epoch_from = c.segment_from.unwrap_or(c.epoch_from);
        if self.cfg.daemon.mode == Mode::Active {
            c.pending_apply = true;
            c.partially_applied = false;
            // What the confirming refit found moved (2σ), and what it could
            // not see (a refit on the segment after the change point holds
            // yaw long before x and y), is waited for until the epoch's
            // estimate determines it.
            let moved = crate::confirm::moved(&r.delta, &r.var, &r.observable);
            c.pending_dofs = std::array::from_fn(|i| moved[i] || !r.observable[i]);
        } else {
            self.st.would_apply += 1;
            tracing::warn!(pair = %self.name, delta = ?r.delta, "shadow mode: would apply a confirmed extrinsic");
        }
        let (d2, thr, delta) = (r.test.statistic, r.test.threshold, r.delta);
        tracing::warn!(pair = %self.name, d2, thr, ?delta, observable = ?r.observable, "DRIFT ALERT");
        self.publish_alert(now, delta, msg::pose_array(&r.res.extrinsic), r.sd, r.observable, (d2, thr));
    }

    /// The alert message for a change `delta` (estimate `pose`, its σ `sd`,
    /// on the DoF `observable`), remembered as the last alert and queued.
    fn publish_alert(&mut self, now: u64, delta: [f64; 6], pose: [f64; 6], sd: [f64; 6], observable: [bool; 6], (d2, thr): (f64, f64)) {
        self.st.alerts += 1;
        self.st.last_alert_pose = Some(msg::array_pose(&pose));
        self.last_alert = Some(LastAlert {
            at_ns: now,
            determined: observable,
            sd,
            deployed: false,
        });
        let dofs = observable.iter().filter(|o| **o).count();
        let major = (0..6).any(|i| observable[i] && delta[i].abs() >= if i < 3 { 0.1 } else { 1.0 });
        self.actions.push(Action::Alert(msg::DriftAlert {
            version: msg::IPC_VERSION,
            severity: if major { msg::SEVERITY_MAJOR } else { msg::SEVERITY_DRIFT },
            stamp_ns: now,
            pair: self.name_bytes,
            delta,
            pose,
            std: sd,
            statistic: d2,
            threshold: thr,
            confidence: 1.0 - chi2_survival(dofs, d2),
            observable: msg::observable_bits(observable),
            mode: self.mode_code(),
            applied: 0,
            new_version: 0,
        }));
    }

    fn mode_code(&self) -> u32 {
        if self.cfg.daemon.mode == Mode::Active {
            msg::MODE_ACTIVE
        } else {
            msg::MODE_SHADOW
        }
    }

    /// The estimate message: the last refit's estimate, or the deployed
    /// value at its σ before there is one.
    pub fn estimate_message(&self, reference: msg::SensorCounters, target: msg::SensorCounters) -> msg::ExtrinsicEstimate {
        let (pose, std, status, source, observable, planar_cov) = match &self.estimate {
            Some(v) => (
                v.pose,
                v.std,
                status_code(v.status),
                msg::SOURCE_REFINED,
                msg::observable_bits(v.observable),
                Some(v.planar_cov),
            ),
            None => (
                self.deployed,
                msg::array_pose(&self.cov_deployed),
                msg::STATUS_DEPLOYED,
                msg::SOURCE_DEPLOYED,
                0,
                None,
            ),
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
        let (statistic, threshold) = self.last_test.unwrap_or((0.0, 0.0));
        msg::ExtrinsicEstimate {
            version: msg::IPC_VERSION,
            status,
            stamp_ns: self.reference_window.newest_ns.max(self.target_window.newest_ns),
            pair: self.name_bytes,
            pose: msg::pose_array(&pose),
            covariance,
            observable,
            source,
            mode: self.mode_code(),
            deployed_version: self.deployed_version,
            deployed: msg::pose_array(&self.deployed),
            statistic,
            threshold,
            reference,
            target,
            decisions: self.st.decisions,
            agreements: self.st.agreements,
            refinements: self.st.refinements,
            alerts: self.st.alerts,
        }
    }
}

/// T_ref_target of vehicle-frame extrinsics (`sensors`, falling back on
/// the config's for a sensor they do not name).
fn t_ref_target(reference: &SensorConfig, target: &SensorConfig, sensors: &BTreeMap<String, PoseDeg>) -> PoseDeg {
    let pose = |s: &SensorConfig| sensors.get(&s.name).copied().unwrap_or(s.extrinsic).to_iso();
    PoseDeg::from_iso(&(pose(reference).inverse() * pose(target)))
}

/// a − b per DoF (m, deg), the angles wrapped.
pub fn pose_delta(a: &PoseDeg, b: &PoseDeg) -> [f64; 6] {
    [
        a.x - b.x,
        a.y - b.y,
        a.z - b.z,
        wrap_angle((a.roll_deg - b.roll_deg).to_radians()).to_degrees(),
        wrap_angle((a.pitch_deg - b.pitch_deg).to_radians()).to_degrees(),
        wrap_angle((a.yaw_deg - b.yaw_deg).to_radians()).to_degrees(),
    ]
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

fn status_code(s: Status) -> u32 {
    match s {
        Status::Converged => msg::STATUS_CONVERGED,
        Status::InsufficientExcitation => msg::STATUS_INSUFFICIENT_EXCITATION,
        Status::DegenerateScene => msg::STATUS_DEGENERATE_SCENE,
        Status::Diverged => msg::STATUS_DIVERGED,
    }
}
