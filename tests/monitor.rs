//! The daemon's decisions in-process: `monitor_recording` runs the same
//! front ends and pair policies as `selfcal run`, in sensor time, over a
//! simulated drive, deterministic and at full speed. The multi-process
//! tests (`daemon.rs`) keep what needs processes: IPC, signals, the store
//! under SIGKILL, publishers coming and going.

mod common;

use common::TempDir;
use selfcal::config::Config;
use selfcal::daemon::offline::{monitor_recording, MonitorReport};
use selfcal::daemon::policy::Action;
use selfcal::daemon::{Mode, SensorConfig};
use selfcal::geometry::{wrap_angle, PoseDeg};
use selfcal::ipc::messages::DriftAlert;
use selfcal::recording::Recording;
use selfcal::sim::{trajectory::PathKind, SimOptions};
use selfcal::store::CalibrationVersion;

/// The sensors of `o` deployed at their true extrinsics.
fn truth(o: &SimOptions) -> Vec<SensorConfig> {
    o.sensors
        .iter()
        .map(|s| SensorConfig {
            name: s.name.clone(),
            extrinsic: s.truth,
        })
        .collect()
}

/// Simulates `o`, runs the policy deployed at `sensors`; the alerts (with
/// their sensor time from the start, s) and the report.
fn monitor(tag: &str, o: &SimOptions, sensors: Vec<SensorConfig>, mode: Mode) -> (Vec<(f64, DriftAlert)>, MonitorReport) {
    let tmp = TempDir::new(tag);
    let dir = tmp.path().join("drive");
    selfcal::sim::simulate(o, &dir).unwrap();
    let rec = Recording::open(&dir).unwrap();
    let t0 = rec.scans.iter().filter_map(|s| s.first()).map(|s| s.stamp_ns).min().unwrap();
    let mut cfg = Config {
        sensors,
        ..Config::default()
    };
    cfg.daemon.mode = mode;
    let mut alerts = Vec::new();
    let report = monitor_recording(&cfg, &rec, &mut |_, _, a| {
        if let Action::Alert(a) = a {
            alerts.push(((a.stamp_ns - t0) as f64 * 1e-9, *a));
        }
    })
    .unwrap();
    (alerts, report)
}

/// T_ref_target after `knock` (applied as truth·knock to the target).
fn knocked(o: &SimOptions, knock: &PoseDeg) -> PoseDeg {
    let s = truth(o);
    PoseDeg::from_iso(&(s[0].extrinsic.to_iso().inverse() * s[1].extrinsic.to_iso() * knock.to_iso()))
}

fn last_version(r: &MonitorReport) -> &CalibrationVersion {
    r.versions.last().expect("nothing applied")
}

const OBS_X: u32 = 1;
const OBS_Y: u32 = 2;

/// The false-alarm rate itself is measured over hours by
/// `benches/drift.sh none`; here, a drive long enough for the noise scale
/// to settle and the refits to run.
#[test]
fn five_minutes_without_drift_give_no_alert() {
    let o = SimOptions {
        duration_s: 300.0,
        seed: 11,
        ..SimOptions::default()
    };
    let (alerts, r) = monitor("tenmin", &o, truth(&o), Mode::Shadow);
    let p = &r.pairs["front-rear"];
    assert!(p.decisions >= 250 && p.refinements > 0, "{p:?}");
    assert!(alerts.is_empty(), "{alerts:?}");
}

#[test]
fn straight_drive_gives_no_xy_alert() {
    let o = SimOptions {
        duration_s: 40.0,
        path: PathKind::Straight,
        ..SimOptions::default()
    };
    // Deployed rear wrong in x and y only: a straight drive cannot see it.
    let mut s = truth(&o);
    s[1].extrinsic.x += 0.3;
    s[1].extrinsic.y -= 0.2;
    let (alerts, r) = monitor("straight", &o, s, Mode::Shadow);
    assert!(r.pairs["front-rear"].decisions > 5, "{r:?}");
    assert!(alerts.iter().all(|(_, a)| a.observable & (OBS_X | OBS_Y) == 0), "{alerts:?}");
    assert!(alerts.is_empty(), "{alerts:?}");
}

/// Shadow mode, the truth deployed, the rear yawed 0.25° at 60 s: the
/// sequential test alerts it within 6 s (it waits for 3 s of data after
/// the change) with its yaw (3σ), once, and says nothing of the DoF it did
/// not determine.
#[test]
fn a_quarter_degree_yaw_knock_is_alerted_within_seconds_and_once() {
    let knock = PoseDeg {
        yaw_deg: 0.25,
        ..Default::default()
    };
    let o = SimOptions {
        duration_s: 100.0,
        seed: 5,
        change: Some((60.0, knock)),
        ..SimOptions::default()
    };
    let (alerts, r) = monitor("yaw", &o, truth(&o), Mode::Shadow);
    assert_eq!(alerts.len(), 1, "{alerts:?}");
    let (t, a) = alerts[0];
    assert!((60.0..66.0).contains(&t), "alerted at {t:.2} s: {a:?}");
    assert!(a.observable & (1 << 5) != 0, "{a:?}");
    assert!((a.delta[5] - 0.25).abs() < 3.0 * a.std[5], "{a:?}");
    for i in 0..6 {
        if a.observable & (1 << i) == 0 {
            assert_eq!(a.delta[i], 0.0, "DoF {i}: {a:?}");
        }
    }
    let truth_after = knocked(&o, &knock);
    let dyaw = wrap_angle((a.pose[5] - truth_after.yaw_deg).to_radians()).to_degrees();
    assert!(dyaw.abs() < 3.0 * a.std[5], "{a:?} vs {truth_after:?}");
    assert!(r.versions.is_empty(), "shadow mode wrote a version");
}

/// A knock in pitch alone: the motion test cannot see it, and the refits
/// determine pitch only now and then. The refits that could see it must
/// confirm it; in active mode it is written to pitch, and the other DoF
/// stay near their (true) deployed values.
#[test]
fn a_pitch_knock_is_confirmed_by_the_refits_that_saw_it() {
    let knock = PoseDeg {
        pitch_deg: 0.5,
        ..Default::default()
    };
    let o = SimOptions {
        duration_s: 200.0,
        seed: 5,
        change: Some((30.0, knock)),
        ..SimOptions::default()
    };
    let s = truth(&o);
    let rear_after = PoseDeg::from_iso(&(s[1].extrinsic.to_iso() * knock.to_iso()));
    let truth_after = knocked(&o, &knock);
    let (alerts, r) = monitor("pitch", &o, s, Mode::Active);
    assert!(!alerts.is_empty(), "{r:?}");
    let a = r.pairs["front-rear"].last_alert_pose.unwrap();
    assert!((a.pitch_deg - truth_after.pitch_deg).abs() < 0.05, "{a:?} vs {truth_after:?}");
    assert!((a.roll_deg - truth_after.roll_deg).abs() < 0.05, "{a:?} vs {truth_after:?}");
    assert!((a.x - truth_after.x).hypot(a.y - truth_after.y) < 0.02, "{a:?} vs {truth_after:?}");
    // Written: the pitch to a few hundredths, the rest where the truth is.
    let v = last_version(&r).sensors["rear"];
    assert!((v.pitch_deg - rear_after.pitch_deg).abs() < 0.05, "{v:?} vs {rear_after:?}");
    assert!((v.roll_deg - rear_after.roll_deg).abs() < 0.05, "{v:?} vs {rear_after:?}");
    assert!((v.x - rear_after.x).hypot(v.y - rear_after.y) < 0.015, "{v:?} vs {rear_after:?}");
    assert!((v.z - rear_after.z).abs() < 0.01, "{v:?} vs {rear_after:?}");
    assert!((v.yaw_deg - rear_after.yaw_deg).abs() < 0.02, "{v:?} vs {rear_after:?}");
}

/// A rear whose stamps run 50 ms late, the truth deployed: the pair times
/// the clock on its longer tracks, corrects the stamps, saves the offset,
/// and raises no alert.
#[test]
fn a_late_clock_is_timed_and_corrected_without_an_alert() {
    // The first simulator's rigid vehicle: on a body on its springs the
    // offset's σ from the yaw increments is 4.9 ms, not under 2 ms.
    let mut o = common::rigid_classic(SimOptions {
        duration_s: 180.0,
        seed: 5,
        ..SimOptions::default()
    });
    o.sensors[1].clock_error_s = 0.05;
    let (alerts, r) = monitor("clock", &o, truth(&o), Mode::Shadow);
    let p = &r.pairs["front-rear"];
    let c = p.clock.unwrap_or_else(|| panic!("no clock offset: {p:?}"));
    assert!((c.offset_s - 0.05).abs() < 2e-3 && c.std_s < 2e-3, "{c:?}");
    assert!(p.refinements > 0, "{p:?}");
    assert!(alerts.is_empty(), "{alerts:?}");
}
