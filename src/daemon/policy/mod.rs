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
use crate::handeye::sequential::ChangeAlarm;
use crate::handeye::TrajSample;
use crate::ipc::messages as msg;
use crate::monitor::{Decision, PairMonitor};
use crate::store::CalibrationVersion;
use crate::track::PoseSource;
use crate::vertical::summarize;
use std::collections::{BTreeMap, VecDeque};

mod apply;
mod clock;
mod messages;
mod refit;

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
        let mut monitor = PairMonitor::new(Se2::IDENTITY, cfg.monitor, cfg.calibration.pairs, cfg.calibration.handeye);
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
        // as noise and leave the knocked DoF undetermined; the drift test and
        // the epochs are what handle a change here. For the same reason a
        // refinement refused by the hand-eye does not widen its σ here: the
        // maps and the pairs of a straddling window disagree by the knock.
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
