//! `selfcal demo`: a simulated drive through the real daemon path.

use super::prelude::*;
use super::watch::{alert_line, Watcher};
use anyhow::bail;
use selfcal::config::Config;
use selfcal::daemon;
use selfcal::daemon::Mode;
use selfcal::ipc;
use selfcal::ipc::messages as msg;
use selfcal::recording::Recording;
use selfcal::store::Store;
use std::time::Duration;
use std::time::Instant;

#[derive(Args)]
pub struct DemoArgs {
    /// Working directory, kept afterwards (default: a fresh one under the
    /// system temp dir, removed when the demo passes; on a failure its log,
    /// config and store are kept, the 0.6 GB drive is not).
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Replay speed (the daemon runs at sensor rate × this).
    #[arg(long, default_value_t = 3.0)]
    speed: f64,
}

/// Sends SIGTERM (std's `Child::kill` is SIGKILL, which skips the daemon's cleanup).
fn terminate(child: &std::process::Child) {
    // SAFETY: kill(2) on a pid we spawned and have not yet reaped.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
}

/// `selfcal demo`: a simulated drive through the real daemon path. Three
/// processes: this one simulates and watches, `selfcal run` calibrates,
/// `selfcal replay` publishes the drive over iceoryx2. The deployed rear
/// extrinsic starts 0.32 m / 2° off (active mode corrects it); at 45 s the
/// rear mount is knocked by 5 cm / 0.5°, which must be alerted.
pub fn cmd_demo(a: DemoArgs) -> Result<ExitCode> {
    // Checked before the drive is simulated, not after (the replay refuses it).
    if !(a.speed > 0.0 && a.speed <= 100.0) {
        bail!(selfcal::error::Error::Input(format!(
            "--speed {}: expected a factor in (0, 100]",
            a.speed
        )));
    }
    let mut work = DemoDir {
        path: a
            .dir
            .clone()
            .unwrap_or_else(|| std::env::temp_dir().join(format!("selfcal-demo-{}", std::process::id()))),
        owned: a.dir.is_none(),
        passed: false,
    };
    let dir = work.path.clone();
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let rec = simulate_drive(&dir.join("drive"))?;
    let cfg = demo_config(&dir, &rec);
    // Declared before every node of the demo, so dropped after all of them.
    let _domain = PrivateDomain(cfg.ipc.clone());
    let cfg_path = dir.join("demo.toml");
    std::fs::write(&cfg_path, toml::to_string(&cfg)?).context("writing the demo config")?;
    let exe = std::env::current_exe()?;
    let log = std::fs::File::create(dir.join("daemon.log"))?;
    println!(
        "demo: starting `selfcal run` (active mode; log in {})",
        dir.join("daemon.log").display()
    );
    let mut daemon = std::process::Command::new(&exe)
        .args(["--log", "info", "run", "--config"])
        .arg(&cfg_path)
        .stdout(std::process::Stdio::piped())
        .stderr(log)
        .spawn()
        .context("starting the daemon")?;
    wait_ready(&mut daemon)?;
    let w = Watcher::new(&cfg)?;
    println!("demo: replaying the drive over iceoryx2 at {}× sensor rate", a.speed);
    let mut player = std::process::Command::new(&exe)
        .args(["replay", "--speed", &a.speed.to_string(), "--config"])
        .arg(&cfg_path)
        .arg(&rec.dir)
        .spawn()
        .context("starting the replay")?;
    let seen = watch_until_replayed(&w, &rec, &mut daemon, &mut player, &dir)?;
    drop(w);
    let t_term = Instant::now();
    terminate(&daemon);
    let st = daemon.wait()?;
    println!("demo: daemon stopped in {:.2} s ({st})", t_term.elapsed().as_secs_f64());
    print_versions(&cfg, &rec.meta.sensors[1].name)?;
    if !st.success() || !seen.report() {
        eprintln!("demo: FAILED (expected the knock alerted within 20 s, and the final estimate and deployed version within 3 cm / 0.1°)");
        return Ok(ExitCode::from(1));
    }
    println!("demo: OK");
    work.passed = true;
    Ok(ExitCode::SUCCESS)
}

/// When the rear is knocked (s from the start).
const CHANGE_AT_S: f64 = 45.0;

/// The 90 s loop, the rear knocked by 5 cm / 0.5° at `CHANGE_AT_S`.
fn simulate_drive(drive: &std::path::Path) -> Result<Recording> {
    let knock = selfcal::geometry::PoseDeg {
        x: 0.05,
        y: 0.0,
        z: 0.0,
        roll_deg: 0.0,
        pitch_deg: 0.0,
        yaw_deg: 0.5,
    };
    let o = selfcal::sim::SimOptions {
        duration_s: 90.0,
        change: Some((CHANGE_AT_S, knock)),
        ..selfcal::sim::SimOptions::default()
    };
    println!("demo: simulating a 90 s urban loop with two 32-beam LiDARs (rear knocked 5 cm / 0.5° at {CHANGE_AT_S} s) ...");
    selfcal::sim::simulate(&o, drive)?;
    Ok(Recording::open(drive)?)
}

/// Active mode on a private store and iceoryx2 prefix, the recording's
/// nominal extrinsics deployed.
fn demo_config(dir: &std::path::Path, rec: &Recording) -> Config {
    let mut cfg = Config::default();
    cfg.daemon.mode = Mode::Active;
    cfg.daemon.store_dir = dir.join("store");
    cfg.ipc.iceoryx_prefix = format!("selfcal_demo_{}_", std::process::id());
    cfg.sensors = rec
        .meta
        .sensors
        .iter()
        .map(|s| daemon::SensorConfig {
            name: s.name.clone(),
            extrinsic: s.nominal,
        })
        .collect();
    cfg
}

/// What the demo saw of the daemon, against the truth.
#[derive(Default)]
struct Seen {
    /// Alerts at or after the knock (s from the start).
    alerts_after_knock: Vec<f64>,
    /// The last estimate's planar (m) and yaw (deg) error, and when.
    last_err: Option<(f64, f64, f64)>,
    /// The deployed version's planar and yaw error at the end, and its number.
    last_deployed: Option<(f64, f64, u32)>,
}

impl Seen {
    /// Prints the outcome; true when the knock was alerted within 20 s and
    /// both the estimate and the deployed version end within 3 cm / 0.1°.
    fn report(&self) -> bool {
        let ok_alert = self.alerts_after_knock.iter().any(|t| *t <= CHANGE_AT_S + 20.0);
        match self.last_err {
            Some((planar, yaw, t)) => println!(
                "demo: final estimate (t = {t:.1} s) off truth by {:.2} cm / {yaw:.3}°; knock alerted: {}",
                planar * 100.0,
                self.alerts_after_knock
                    .first()
                    .map_or("no".to_string(), |t| format!("yes, {:.1} s after it", t - CHANGE_AT_S))
            ),
            None => println!("demo: no estimate was made"),
        }
        if let Some((p, y, v)) = self.last_deployed {
            println!("demo: deployed v{v} at the end off truth by {:.2} cm / {y:.3}°", p * 100.0);
        }
        // Active mode: what perception uses is the deployed version, so the
        // knock must have been written to it, not only estimated.
        let off = |e: Option<(f64, f64)>| e.is_none_or(|(p, y)| p > 0.03 || y > 0.1);
        ok_alert && !off(self.last_err.map(|(p, y, _)| (p, y))) && !off(self.last_deployed.map(|(p, y, _)| (p, y)))
    }
}

/// Prints the daemon's alerts and, every 2 s, its estimate against the
/// truth, until 3 s after the replay ended.
fn watch_until_replayed(
    w: &Watcher,
    rec: &Recording,
    daemon: &mut std::process::Child,
    player: &mut std::process::Child,
    dir: &std::path::Path,
) -> Result<Seen> {
    let subs = w.subscribers()?;
    let gt = rec.ground_truth()?.context("the simulated drive has no ground truth")?;
    let (rs, ts) = (&rec.meta.sensors[0].name, &rec.meta.sensors[1].name);
    let t_start = rec.scans[0].first().map_or(0, |s| s.stamp_ns);
    let truth_at = |stamp: u64| -> Option<selfcal::geometry::PoseDeg> {
        let r = gt.extrinsic_at(rs, stamp)?;
        let t = gt.extrinsic_at(ts, stamp)?;
        Some(selfcal::geometry::PoseDeg::from_iso(&(r.to_iso().inverse() * t.to_iso())))
    };
    let mut seen = Seen::default();
    let mut last_print = Instant::now() - Duration::from_secs(10);
    let mut finished_at: Option<Instant> = None;
    loop {
        if finished_at.is_none() {
            if let Some(st) = player.try_wait()? {
                if !st.success() {
                    terminate(daemon);
                    let _ = daemon.wait();
                    bail!("the replay failed ({st})");
                }
                finished_at = Some(Instant::now());
            }
        }
        if finished_at.is_some_and(|t| t.elapsed() > Duration::from_secs(3)) {
            return Ok(seen);
        }
        if let Some(st) = daemon.try_wait()? {
            let _ = player.kill();
            bail!("the daemon exited early ({st}); see {}", dir.join("daemon.log").display());
        }
        for (es, al, l) in &subs {
            ipc::wait_drain(l, Duration::from_millis(100))?;
            while let Ok(Some(s)) = al.receive() {
                let t = (s.stamp_ns.saturating_sub(t_start)) as f64 * 1e-9;
                println!("demo: t = {t:5.1} s  {}", alert_line(&s));
                if t >= CHANGE_AT_S {
                    seen.alerts_after_knock.push(t);
                }
            }
            while let Ok(Some(s)) = es.receive() {
                let t = (s.stamp_ns.saturating_sub(t_start)) as f64 * 1e-9;
                let Some(truth) = truth_at(s.stamp_ns) else { continue };
                let p = msg::array_pose(&s.pose);
                let planar = (p.x - truth.x).hypot(p.y - truth.y);
                let yaw = (p.yaw_deg - truth.yaw_deg + 540.0).rem_euclid(360.0) - 180.0;
                if s.source != msg::SOURCE_DEPLOYED {
                    seen.last_err = Some((planar, yaw.abs(), t));
                }
                let d = msg::array_pose(&s.deployed);
                let dep = (d.x - truth.x).hypot(d.y - truth.y);
                let dep_yaw = (d.yaw_deg - truth.yaw_deg + 540.0).rem_euclid(360.0) - 180.0;
                seen.last_deployed = Some((dep, dep_yaw.abs(), s.deployed_version));
                if last_print.elapsed() >= Duration::from_secs(2) {
                    last_print = Instant::now();
                    println!(
                        "demo: t = {t:5.1} s  estimate off truth {:6.2} cm / {:.3}°  deployed v{} off {:6.2} cm  (scans {}+{}, dropped {}+{})",
                        planar * 100.0,
                        yaw.abs(),
                        s.deployed_version,
                        dep * 100.0,
                        s.reference.scans,
                        s.target.scans,
                        s.reference.dropped_scans,
                        s.target.dropped_scans
                    );
                }
            }
        }
    }
}

/// The store's versions, with the target's planar extrinsic in each.
fn print_versions(cfg: &Config, target: &str) -> Result<()> {
    let store = Store::open(&cfg.daemon.store_dir)?;
    let versions = store.list()?;
    println!("demo: calibration store holds {} versions:", versions.len());
    for v in &versions {
        if let Some(p) = v.sensors.get(target) {
            println!(
                "  v{}  {:<32} {target}: x {:.4} y {:.4} yaw {:.4}°",
                v.version, v.reason, p.x, p.y, p.yaw_deg
            );
        }
    }
    Ok(())
}

/// The demo's working directory. One the demo made itself is removed when
/// it ends: a vehicle computer or a CI machine should not collect 0.6 GB
/// per run. On a failure the small files that explain it stay.
struct DemoDir {
    path: PathBuf,
    owned: bool,
    passed: bool,
}

impl Drop for DemoDir {
    fn drop(&mut self) {
        if !self.owned {
            return;
        }
        let doomed = if self.passed { self.path.clone() } else { self.path.join("drive") };
        if let Err(e) = std::fs::remove_dir_all(&doomed) {
            if e.kind() != std::io::ErrorKind::NotFound {
                tracing::warn!("demo cleanup of {}: {e}", doomed.display());
            }
        }
        if !self.passed && self.path.exists() {
            eprintln!("demo: log, config and store kept in {}", self.path.display());
        }
    }
}

/// The demo's private iceoryx2 prefix, whose leftover segment is removed
/// when the demo ends, however it ends.
struct PrivateDomain(ipc::IpcConfig);

impl Drop for PrivateDomain {
    fn drop(&mut self) {
        if let Err(e) = ipc::remove_private_domain(&self.0) {
            tracing::warn!("demo cleanup: {e}");
        }
    }
}

/// Waits for the daemon's "ready" line.
pub fn wait_ready(child: &mut std::process::Child) -> Result<()> {
    use std::io::BufRead;
    let out = child.stdout.take().context("daemon stdout")?;
    let mut line = String::new();
    let mut r = std::io::BufReader::new(out);
    loop {
        line.clear();
        if r.read_line(&mut line)? == 0 {
            bail!("the daemon exited before it was ready");
        }
        if line.contains("ready") {
            // Keep draining stdout so the daemon never blocks on a full pipe.
            std::thread::spawn(move || std::io::copy(&mut r, &mut std::io::sink()));
            return Ok(());
        }
    }
}
