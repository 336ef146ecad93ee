//! The daemon and its publishers as separate processes over iceoryx2: what
//! needs processes (IPC, signals, the store under SIGKILL, publishers and
//! clocks coming and going). The decisions themselves are tested
//! in-process (`monitor.rs`). Every test has its own iceoryx2 prefix and
//! service root, so tests run in parallel and never meet a daemon running
//! on the machine.

mod common;

use common::TempDir;
use selfcal::config::Config;
use selfcal::daemon::{DaemonState, Mode, SensorConfig};
use selfcal::sim::SimOptions;
use selfcal::store::Store;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const EXE: &str = env!("CARGO_BIN_EXE_selfcal");

/// A config isolated to this test, deployed at `sensors`.
fn config(dir: &Path, tag: &str, mode: Mode, sensors: Vec<SensorConfig>) -> PathBuf {
    let mut c = Config::default();
    c.daemon.mode = mode;
    c.daemon.store_dir = dir.join("store");
    c.ipc.iceoryx_prefix = format!("selfcal_t_{tag}_{}_", std::process::id());
    c.ipc.service_root = format!("selfcal_{tag}");
    c.sensors = sensors;
    let p = dir.join("selfcal.toml");
    std::fs::write(&p, toml::to_string(&c).unwrap()).unwrap();
    p
}

/// Simulates `o` into the test's directory; returns the recording.
fn drive(tmp: &TempDir, o: &SimOptions) -> PathBuf {
    let rec = tmp.path().join("drive");
    selfcal::sim::simulate(o, &rec).unwrap();
    rec
}

/// Removes the test's iceoryx2 domain segment when the test ends (declare it
/// before the test's processes, so it drops after they are stopped).
struct Domain(PathBuf);

impl Drop for Domain {
    fn drop(&mut self) {
        if let Ok(c) = Config::load(&self.0) {
            let _ = selfcal::ipc::remove_private_domain(&c.ipc);
        }
    }
}

/// Files of iceoryx2 prefix `prefix` left in shared memory or in its
/// directory (file names start with the prefix, nodes' folders hold them).
fn leftovers(prefix: &str) -> Vec<PathBuf> {
    fn walk(d: &Path, prefix: &str, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, prefix, out);
            } else if e.file_name().to_string_lossy().starts_with(prefix) {
                out.push(p);
            }
        }
    }
    let mut out = Vec::new();
    walk(Path::new("/dev/shm"), prefix, &mut out);
    walk(Path::new("/tmp/iceoryx2"), prefix, &mut out);
    out
}

fn sensors(o: &SimOptions, truth: bool) -> Vec<SensorConfig> {
    o.sensors
        .iter()
        .map(|s| SensorConfig {
            name: s.name.clone(),
            extrinsic: if truth { s.truth } else { s.nominal },
        })
        .collect()
}

fn sigterm(c: &Child) {
    unsafe {
        libc::kill(c.id() as libc::pid_t, libc::SIGTERM);
    }
}

/// Starts `selfcal run` and waits for its "ready" line.
fn start_daemon(cfg: &Path, log: &Path) -> Child {
    let mut c = Command::new(EXE)
        .args(["--log", "info", "run", "--config"])
        .arg(cfg)
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap();
    let mut r = std::io::BufReader::new(c.stdout.take().unwrap());
    let mut line = String::new();
    r.read_line(&mut line).unwrap();
    assert!(
        line.contains("ready"),
        "daemon not ready: {line:?}; log: {}",
        std::fs::read_to_string(log).unwrap_or_default()
    );
    std::thread::spawn(move || std::io::copy(&mut r, &mut std::io::sink()));
    c
}

fn replay(cfg: &Path, rec: &Path, speed: &str, start: f64) -> Child {
    Command::new(EXE)
        .args(["replay", "--speed", speed, "--start", &start.to_string(), "--config"])
        .arg(cfg)
        .arg(rec)
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// Runs a daemon on `cfg` while the whole recording is replayed at `speed`,
/// lets it drain, stops it; returns its log.
fn drive_daemon(dir: &Path, cfg: &Path, rec: &Path, speed: &str) -> PathBuf {
    let log = dir.join("daemon.log");
    let d = start_daemon(cfg, &log);
    assert!(replay(cfg, rec, speed, 0.0).wait().unwrap().success());
    std::thread::sleep(Duration::from_millis(1500));
    stop_daemon(d);
    log
}

/// SIGTERM, then the exit must come within 1 s, cleanly.
fn stop_daemon(mut d: Child) -> Duration {
    let t = Instant::now();
    sigterm(&d);
    loop {
        if let Some(st) = d.try_wait().unwrap() {
            assert!(st.success(), "daemon exit {st}");
            return t.elapsed();
        }
        if t.elapsed() > Duration::from_secs(5) {
            let _ = d.kill();
            panic!("daemon did not exit within 5 s of SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn state(dir: &Path) -> DaemonState {
    selfcal::daemon::read_state(&dir.join("store")).unwrap().expect("no state saved")
}

/// Every test that runs a daemon takes this in turn, and simulates its
/// drive after taking it: a daemon keeps up
/// with a replay against the wall clock only with the cores to itself. On
/// 2 cores, the demo beside the ten-minute replay let the pair thread fall
/// behind, and the knock's alert came 23 s of drive after it instead of
/// 16 s (the demo's own criterion is 20 s); with only the long replays
/// taking turns, the demo beside a shorter one dropped 27 scans and
/// alerted after 24.8 s (CI, once). A simulation at nice 19 beside a
/// replay (to overlap the two) was not enough either: in CI the demo then
/// dropped 27 scans per sensor and alerted 28.4 s after the knock.
static WALL_CLOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn wall_clock() -> std::sync::MutexGuard<'static, ()> {
    WALL_CLOCK.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn demo_converges_and_alerts_the_knock() {
    let _turn = wall_clock();
    let tmp = TempDir::new("demo");
    // The speed `selfcal demo` runs at.
    let out = Command::new(EXE)
        .args(["demo", "--speed", "3", "--dir"])
        .arg(tmp.path().join("demo"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "demo failed:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("knock alerted: yes"), "{text}");
    // The knock's alert reports the knock (the rear yawed 0.5° at 45 s),
    // not a blend of the mounts before and after it: the refits of a
    // suspicion use what followed its change point. (Fitted on windows
    // straddling the knock, the alert said +0.17–0.21°.)
    let knock_yaw = text
        .lines()
        .filter(|l| l.contains("ALERT"))
        .filter_map(|l| {
            let t: f64 = l.split("t =").nth(1)?.split(" s").next()?.trim().parse().ok()?;
            let yaw: f64 = l.split("yaw ").nth(1)?.split('°').next()?.parse().ok()?;
            (t > 45.0).then_some(yaw)
        })
        .next();
    assert!(knock_yaw.is_some_and(|y| (y - 0.5).abs() < 0.05), "{knock_yaw:?}\n{text}");
    // Active mode wrote the correction and the knock as store versions.
    let store = Store::open(&tmp.path().join("demo/store")).unwrap();
    assert!(store.list().unwrap().len() >= 3, "{text}");
}

#[test]
fn no_drift_gives_no_alert_and_a_killed_publisher_is_survived() {
    let _turn = wall_clock();
    let tmp = TempDir::new("nodrift");
    let o = SimOptions {
        duration_s: 60.0,
        ..SimOptions::default()
    };
    let rec = drive(&tmp, &o);
    let cfg = config(tmp.path(), "nodrift", Mode::Shadow, sensors(&o, true));
    let _domain = Domain(cfg.clone());
    let log = tmp.path().join("daemon.log");
    let d = start_daemon(&cfg, &log);
    // The driver dies after ~20 s of driving and comes back at 24 s.
    let mut p = replay(&cfg, &rec, "4", 0.0);
    std::thread::sleep(Duration::from_secs(5));
    p.kill().unwrap();
    p.wait().unwrap();
    let p = replay(&cfg, &rec, "4", 24.0);
    let st = p.wait_with_output().unwrap();
    assert!(st.status.success());
    std::thread::sleep(Duration::from_millis(1500));
    let took = stop_daemon(d);
    assert!(took < Duration::from_secs(1), "SIGTERM took {took:?}");
    let s = state(tmp.path());
    let p = &s.pairs["front-rear"];
    let logtext = std::fs::read_to_string(&log).unwrap();
    assert!(p.decisions >= 20, "{p:?}\n{logtext}");
    assert_eq!(p.alerts, 0, "false alarm: {p:?}\n{logtext}");
    // A restart resumes the saved monitor state.
    let d = start_daemon(&cfg, &log);
    std::thread::sleep(Duration::from_millis(300));
    stop_daemon(d);
    assert_eq!(state(tmp.path()).pairs["front-rear"].decisions, p.decisions);
    // Nothing of this test stays behind, not even the killed driver's node.
    let prefix = Config::load(&cfg).unwrap().ipc.iceoryx_prefix;
    drop(_domain);
    assert_eq!(leftovers(&prefix), Vec::<PathBuf>::new());
}

#[test]
fn a_version_deployed_while_running_is_the_one_tested() {
    let _turn = wall_clock();
    let tmp = TempDir::new("redeploy");
    let o = SimOptions {
        duration_s: 60.0,
        ..SimOptions::default()
    };
    let rec = drive(&tmp, &o);
    // The daemon starts with the truth deployed (shadow mode: no version
    // written), then an operator deploys the old, wrong calibration.
    let cfg = config(tmp.path(), "redeploy", Mode::Shadow, sensors(&o, true));
    let _domain = Domain(cfg.clone());
    let log = tmp.path().join("daemon.log");
    let d = start_daemon(&cfg, &log);
    let wrong = sensors(&o, false).into_iter().map(|s| (s.name, s.extrinsic)).collect();
    let v = Store::open(&tmp.path().join("store"))
        .unwrap()
        .commit("front", wrong, "operator: the workshop's old values")
        .unwrap();
    assert!(replay(&cfg, &rec, "3", 0.0).wait().unwrap().success());
    std::thread::sleep(Duration::from_millis(1500));
    stop_daemon(d);
    let logtext = std::fs::read_to_string(&log).unwrap();
    let p = state(tmp.path()).pairs["front-rear"].clone();
    // With the truth it started from, this drive gives no alert (see
    // `no_drift_gives_no_alert…`); against the version deployed, it must.
    assert!(p.alerts >= 1, "{p:?}\n{logtext}");
    assert!(
        logtext.contains("following a version deployed by someone else") && logtext.contains(&format!("version={}", v.version)),
        "{logtext}"
    );
}

#[test]
fn sigkill_during_store_writes_leaves_a_whole_version() {
    let _turn = wall_clock();
    let tmp = TempDir::new("storekill");
    let dir = tmp.path().join("store");
    for delay_ms in [30u64, 90, 200] {
        let mut c = Command::new(EXE)
            .args(["store", "stress", "100000", "--dir"])
            .arg(&dir)
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(delay_ms));
        c.kill().unwrap(); // SIGKILL
        c.wait().unwrap();
        let s = Store::open(&dir).unwrap();
        let versions = s.list().expect("every version file parses");
        if let Some(cur) = s.current().expect("current.json parses") {
            assert!(versions.contains(&cur), "current is not a written version");
        }
    }
}

#[test]
fn replay_without_a_daemon_is_a_clear_error() {
    let tmp = TempDir::new("nodaemon");
    let o = SimOptions {
        duration_s: 1.0,
        ..SimOptions::default()
    };
    let rec = drive(&tmp, &o);
    let cfg = config(tmp.path(), "nod", Mode::Shadow, sensors(&o, true));
    let _domain = Domain(cfg.clone());
    // Wait only briefly: the error must name the missing subscriber.
    let out = Command::new(EXE)
        .env("SELFCAL_REPLAY_WAIT_S", "0.5")
        .args(["replay", "--config"])
        .arg(&cfg)
        .arg(&rec)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("no subscriber"), "{e}");
}

/// The Python publisher (PyPI iceoryx2) feeds the daemon every scan.
/// CI installs the package (`.ci/run`) and sets SELFCAL_REQUIRE_PYTHON, so
/// there a missing package fails; elsewhere the test says it skipped.
#[test]
fn python_publisher_feeds_the_daemon() {
    let _turn = wall_clock();
    let has = Command::new("python3")
        .args(["-c", "import iceoryx2"])
        .status()
        .is_ok_and(|s| s.success());
    if !has {
        assert!(
            std::env::var_os("SELFCAL_REQUIRE_PYTHON").is_none(),
            "python3 with iceoryx2 is required here: pip install -r python/requirements.txt"
        );
        eprintln!("skipped: python3 -c 'import iceoryx2' failed (pip install -r python/requirements.txt)");
        return;
    }
    let tmp = TempDir::new("python");
    let o = SimOptions {
        duration_s: 3.0,
        ..SimOptions::default()
    };
    let rec = drive(&tmp, &o);
    let cfg = config(tmp.path(), "python", Mode::Shadow, sensors(&o, true));
    let _domain = Domain(cfg.clone());
    let c = Config::load(&cfg).unwrap();
    let d = start_daemon(&cfg, &tmp.path().join("daemon.log"));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/selfcal_publish.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(&rec)
        .args(["--speed", "2", "--prefix", &c.ipc.iceoryx_prefix, "--root", &c.ipc.service_root])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    std::thread::sleep(Duration::from_millis(1500));
    let status = Command::new(EXE).args(["status", "--config"]).arg(&cfg).output().unwrap();
    stop_daemon(d);
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(text.contains("scans 30/30 dropped 0/0"), "{text}");
}

/// Garbage over shared memory is counted, never fatal: empty and NaN-only
/// scans, a wrong sensor name, an out-of-order stamp, a sequence gap and an
/// oversized scan, then a good scan that is still processed.
#[test]
fn bad_scans_over_ipc_are_counted_drops() {
    let _turn = wall_clock();
    use selfcal::ipc;
    use selfcal::scan::Point;
    let tmp = TempDir::new("badipc");
    let o = SimOptions {
        duration_s: 1.0,
        ..SimOptions::default()
    };
    let rec_dir = tmp.path().join("drive");
    selfcal::sim::simulate(&o, &rec_dir).unwrap();
    let rec = selfcal::recording::Recording::open(&rec_dir).unwrap();
    let good = rec.read_scan(0, &rec.scans[0][0]).unwrap();
    let good2 = rec.read_scan(0, &rec.scans[0][1]).unwrap();
    let t0 = rec.scans[0][0].stamp_ns;
    let cfg_path = config(tmp.path(), "badipc", Mode::Shadow, sensors(&o, true));
    let _domain = Domain(cfg_path.clone());
    let mut c = Config::load(&cfg_path).unwrap();
    c.calibration.track.preprocess.max_points = 50_000;
    std::fs::write(&cfg_path, toml::to_string(&c).unwrap()).unwrap();
    let d = start_daemon(&cfg_path, &tmp.path().join("daemon.log"));
    {
        let node = ipc::node(&c.ipc, "badipc-test").unwrap();
        let svc = ipc::scan_service(&node, &c.ipc, "front").unwrap();
        let ev = ipc::event_service(&node, &ipc::scan_service_name(&c.ipc, "front")).unwrap();
        let publisher = ipc::scan_publisher(&svc, &c.ipc).unwrap();
        let notifier = ev.notifier_builder().create().unwrap();
        let front: [u8; 32] = selfcal::ipc::messages::encode_name("front").unwrap();
        let bogus: [u8; 32] = selfcal::ipc::messages::encode_name("bogus").unwrap();
        let nan = vec![
            Point {
                x: f32::NAN,
                ..Point::default()
            };
            100
        ];
        let big = vec![
            Point {
                x: 10.0,
                y: 1.0,
                z: 0.5,
                ..Point::default()
            };
            60_000
        ];
        let ms = 100_000_000;
        let send = |name: &[u8; 32], seq: u64, stamp: u64, pts: &[Point]| {
            ipc::publish_scan(&publisher, &notifier, name, seq, stamp, pts).unwrap();
            // The subscriber buffers 4: pace so nothing is overwritten.
            std::thread::sleep(Duration::from_millis(60));
        };
        send(&front, 0, t0, &good);
        send(&front, 1, t0 + ms, &[]); // empty
        send(&front, 2, t0 + 2 * ms, &nan); // no valid point
        send(&bogus, 3, t0 + 3 * ms, &good); // wrong sensor
        send(&front, 4, t0 - ms, &good); // out of order
        send(&front, 10, t0 + 5 * ms, &big); // gap of 5, and oversized
        send(&front, 11, t0 + 6 * ms, &good2); // still processed
        std::thread::sleep(Duration::from_millis(1500));
    }
    let status = Command::new(EXE).args(["status", "--config"]).arg(&cfg_path).output().unwrap();
    let took = stop_daemon(d);
    assert!(took < Duration::from_secs(1));
    let text = String::from_utf8_lossy(&status.stdout);
    // 7 scans received; dropped: empty, NaN, bogus, out of order, 5 missing, oversized = 10.
    assert!(text.contains("scans 7/0 dropped 10/0"), "{text}");
    let invalid: u64 = text
        .split("invalid points ")
        .nth(1)
        .and_then(|r| r.split('/').next())
        .and_then(|n| n.parse().ok())
        .expect("no invalid-points counter");
    assert!(invalid >= 100, "the NaN points were not counted: {text}");
}

/// The vehicle's clock steps back (here: the same drive replayed again, so
/// every stamp is 40 s earlier than the last one accepted). The first
/// `daemon.clock_step_scans` − 1 scans of each sensor are dropped as
/// stale; then its track and the pair's windows restart on the new stamps
/// and the drift test decides again, with no false alarm. Before, every
/// scan after the step was dropped until the stamps passed the old ones.
#[test]
fn clock_stepped_back_restarts_the_tracks_and_the_windows() {
    let _turn = wall_clock();
    let tmp = TempDir::new("stepback");
    let o = SimOptions {
        duration_s: 40.0,
        ..SimOptions::default()
    };
    let rec = drive(&tmp, &o);
    let cfg = config(tmp.path(), "stepback", Mode::Shadow, sensors(&o, true));
    let _domain = Domain(cfg.clone());
    let log = tmp.path().join("daemon.log");
    let d = start_daemon(&cfg, &log);
    let status = || {
        std::thread::sleep(Duration::from_millis(1500));
        let out = Command::new(EXE).args(["status", "--config"]).arg(&cfg).output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout).into_owned();
        let decisions = text
            .lines()
            .find(|l| l.contains("counters:"))
            .and_then(|l| l.split("decisions ").nth(1))
            .and_then(|r| r.split(',').next())
            .and_then(|n| n.trim().parse::<u64>().ok())
            .unwrap_or_else(|| panic!("no live decisions: {text}"));
        (decisions, text)
    };
    assert!(replay(&cfg, &rec, "4", 0.0).wait().unwrap().success());
    let (first, _) = status();
    assert!(replay(&cfg, &rec, "4", 0.0).wait().unwrap().success());
    let (second, text) = status();
    stop_daemon(d);
    let logtext = std::fs::read_to_string(&log).unwrap();
    assert!(first >= 10, "{first} decisions on the first pass\n{logtext}");
    assert!(second >= first + first * 2 / 3, "{first} then {second} decisions\n{logtext}");
    assert_eq!(logtext.matches("the clock stepped back").count(), 2, "{logtext}");
    // Dropped per sensor: the run that told the step, besides the scans a
    // loaded machine never delivered (CI once received 798 and 796 of the
    // 800 sent, and counted their gaps).
    let pair_of = |key: &str| -> Vec<u64> {
        text.split(key)
            .nth(1)
            .and_then(|r| r.split_whitespace().next())
            .map(|v| v.split('/').filter_map(|n| n.parse().ok()).collect())
            .unwrap_or_default()
    };
    let (received, dropped) = (pair_of("scans "), pair_of("dropped "));
    let sent = 2 * (o.duration_s * o.rate_hz) as u64;
    eprintln!("decisions: {first} on the first pass, {second} after the second; received {received:?} of {sent}, dropped {dropped:?}");
    assert!(received.len() == 2 && dropped.len() == 2, "{text}");
    for (r, d) in received.iter().zip(&dropped) {
        let by_the_step = d.saturating_sub(sent.saturating_sub(*r));
        assert!(
            (9..=12).contains(&by_the_step),
            "{received:?} received, {dropped:?} dropped: {text}"
        );
    }
    assert_eq!(state(tmp.path()).pairs["front-rear"].alerts, 0, "{logtext}");
}

/// One sensor's clock steps back 30 s mid-drive (its driver's PTP or NTP
/// step), the other's not: the sensor's track restarts on the new stamps,
/// and the pair takes the step off its stamps, so the two still pair:
/// 19 decisions over the drive (three runs; the same drive without a
/// step: 23–29).
/// Before, the pair made none after the step (5 in all: the clock is timed
/// only within ±0.25 s).
#[test]
fn a_clock_step_of_one_sensor_is_taken_off_its_stamps() {
    let _turn = wall_clock();
    let tmp = TempDir::new("onestep");
    let o = SimOptions {
        duration_s: 40.0,
        ..SimOptions::default()
    };
    let rec = drive(&tmp, &o);
    let cfg = config(tmp.path(), "onestep", Mode::Shadow, sensors(&o, true));
    let _domain = Domain(cfg.clone());
    let log = tmp.path().join("daemon.log");
    let d = start_daemon(&cfg, &log);
    let replayed = Command::new(EXE)
        .args(["replay", "--speed", "4", "--clock-step", "rear=15,-30", "--config"])
        .arg(&cfg)
        .arg(&rec)
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(replayed.success());
    std::thread::sleep(Duration::from_millis(1500));
    stop_daemon(d);
    let logtext = std::fs::read_to_string(&log).unwrap();
    assert_eq!(logtext.matches("the clock stepped back: the track").count(), 1, "{logtext}");
    // The step as measured: 30 s back, to a scan period.
    let step_s: f64 = logtext
        .split("step_s=")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no measured step\n{logtext}"));
    assert!((step_s + 30.0).abs() < 0.15, "step {step_s} s\n{logtext}");
    // Decisions on the stamps after the step: the pair's decisions are
    // stamped by the reference, whose clock did not step.
    let st = state(tmp.path());
    let pair = &st.pairs["front-rear"];
    eprintln!("decisions {}, alerts {}", pair.decisions, pair.alerts);
    assert!(pair.decisions >= 12, "{} decisions\n{logtext}", pair.decisions);
    assert_eq!(pair.alerts, 0, "{logtext}");
}

/// Three sensors in active mode: each pair applies its own target, and no
/// pair's store version undoes another's (read-modify-write under the
/// store's lock).
#[test]
fn two_pairs_applying_keep_each_others_versions() {
    let _turn = wall_clock();
    let tmp = TempDir::new("threepairs");
    let o = SimOptions {
        duration_s: 40.0,
        ..SimOptions::default()
    }
    .with_rig(selfcal::sim::Rig::Three, &selfcal::sim::DEFAULT_NOMINAL_ERROR);
    let rec = drive(&tmp, &o);
    let cfg = config(tmp.path(), "threepairs", Mode::Active, sensors(&o, false));
    let _domain = Domain(cfg.clone());
    // Twice real time, not faster: three tracks share two cores with the
    // other tests, and a loaded machine that drops scans leaves the rear's
    // x/y undetermined in the window (seen once at 4×).
    let log = drive_daemon(tmp.path(), &cfg, &rec, "2");
    let store = Store::open(&tmp.path().join("store")).unwrap();
    let cur = store.current().unwrap().unwrap();
    let logtext = std::fs::read_to_string(&log).unwrap();
    let versions = store.list().unwrap();
    for t in ["rear", "left"] {
        let truth = o.sensors.iter().find(|s| s.name == t).unwrap();
        let planar = |p: &selfcal::geometry::PoseDeg| (p.x - truth.truth.x).hypot(p.y - truth.truth.y);
        assert!(
            versions.iter().any(|v| v.reason.contains(&format!("front-{t}"))),
            "{t} never applied: {versions:?}\n{logtext}"
        );
        // The deployed value of both targets is the applied one, not the config's.
        assert!(
            planar(&cur.sensors[t]) < 0.05 && planar(&truth.nominal) > 0.3,
            "{t}: deployed {:?}, truth {:?}\n{versions:?}\n{logtext}",
            cur.sensors[t],
            truth.truth
        );
    }
}
