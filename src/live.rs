//! The commands that run or talk to the daemon over iceoryx2: `run`,
//! `replay`, `watch`, `status`, `store`, `demo`. Part of the binary only;
//! the work itself is in the library (`daemon`, `replay`, `store`).

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use iceoryx2::prelude::*;
use selfcal::config::Config;
use selfcal::daemon::{self, Mode};
use selfcal::ipc::{self, messages as msg};
use selfcal::recording::Recording;
use selfcal::replay::{replay, ReplayOptions};
use selfcal::store::Store;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// SIGTERM and SIGINT set the returned flag; threads look at it.
fn stop_flag() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, stop.clone()).context("installing a signal handler")?;
    }
    Ok(stop)
}

fn load(p: &Option<PathBuf>) -> Result<Config> {
    Ok(match p {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    })
}

#[derive(Args)]
pub struct RunArgs {
    /// Configuration file (default: built-in defaults, as config/selfcal.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override `daemon.mode`.
    #[arg(long, value_enum)]
    mode: Option<Mode>,
    /// Override `daemon.store_dir`.
    #[arg(long)]
    store: Option<PathBuf>,
}

/// `selfcal run`: the daemon. READY goes to systemd once every subscriber
/// is connected; WATCHDOG while all threads run, so a wedged thread gets
/// the service restarted.
pub fn cmd_run(a: RunArgs) -> Result<ExitCode> {
    let mut cfg = load(&a.config)?;
    if let Some(m) = a.mode {
        cfg.daemon.mode = m;
    }
    if let Some(s) = a.store {
        cfg.daemon.store_dir = s;
    }
    let stop = stop_flag()?;
    let watchdog = sd_notify::watchdog_enabled();
    let mut last_ping = Instant::now();
    let mut ready = || {
        let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
        // Tests and the demo wait for this line on stdout.
        println!("selfcal: ready");
    };
    let mut alive = || {
        if let Some(w) = watchdog {
            if last_ping.elapsed() >= w / 2 {
                let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
                last_ping = Instant::now();
            }
        }
    };
    let report = daemon::run(&cfg, stop, &mut ready, &mut alive);
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    let report = report?;
    for (pair, st) in &report.state.pairs {
        tracing::info!(pair = %pair, decisions = st.decisions, agreements = st.agreements, alerts = st.alerts, "stopped");
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
pub struct ReplayArgs {
    /// Recording directory.
    recording: PathBuf,
    /// Playback speed: a factor ("1.0", "4") or "max".
    #[arg(long, default_value = "1.0")]
    speed: String,
    /// Stamp scans with the wall clock at publication (a live driver).
    #[arg(long)]
    restamp: bool,
    /// Start this many seconds into the recording.
    #[arg(long, default_value_t = 0.0)]
    start: f64,
    /// Wait this long for the daemon's subscribers (s).
    #[arg(long, default_value_t = 30.0, env = "SELFCAL_REPLAY_WAIT_S")]
    wait: f64,
    /// Configuration file (its `[ipc]` section names the services).
    #[arg(long)]
    config: Option<PathBuf>,
    /// "NAME=AT,STEP": from AT seconds into the recording, sensor NAME's
    /// stamps are STEP seconds off (negative: back), as when one driver's
    /// clock steps (PTP, NTP).
    #[arg(long, allow_hyphen_values = true)]
    clock_step: Option<String>,
}

/// `selfcal replay`: a recording published as LiDAR drivers would.
pub fn cmd_replay(a: ReplayArgs) -> Result<ExitCode> {
    let cfg = load(&a.config)?;
    let rec = Recording::open(&a.recording)?;
    let speed = match a.speed.as_str() {
        "max" => None,
        s => match s.parse::<f64>() {
            Ok(v) if v > 0.0 && v.is_finite() => Some(v),
            _ => bail!(selfcal::error::Error::Input(format!(
                "--speed {s:?}: expected a positive factor or \"max\""
            ))),
        },
    };
    let clock_step = a.clock_step.as_deref().map(|s| clock_step(&rec, s)).transpose()?;
    let stop = stop_flag()?;
    let opts = ReplayOptions {
        speed,
        restamp: a.restamp,
        start_s: a.start,
        wait_for_subscriber_s: a.wait,
        clock_step,
    };
    let t0 = Instant::now();
    let stats = replay(&rec, &cfg.ipc, &opts, &stop, &mut |_| {})?;
    eprintln!(
        "selfcal: replayed {} scans ({} skipped) in {:.1} s",
        stats.published,
        stats.skipped,
        t0.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

/// `--clock-step NAME=AT,STEP` against the recording's sensors.
fn clock_step(rec: &Recording, s: &str) -> Result<selfcal::replay::ClockStep> {
    let bad = || selfcal::error::Error::Input(format!("--clock-step {s:?}: expected \"NAME=AT,STEP\" (s)"));
    let (name, v) = s.split_once('=').ok_or_else(bad)?;
    let (at, step) = v.split_once(',').ok_or_else(bad)?;
    let (at_s, step_s): (f64, f64) = (at.trim().parse().map_err(|_| bad())?, step.trim().parse().map_err(|_| bad())?);
    if !(at_s.is_finite() && step_s.is_finite() && at_s >= 0.0) {
        bail!(bad());
    }
    let Some(sensor) = rec.meta.sensors.iter().position(|x| x.name == name.trim()) else {
        bail!(selfcal::error::Error::Input(format!(
            "--clock-step: no sensor {name:?} in the recording"
        )));
    };
    Ok(selfcal::replay::ClockStep { sensor, at_s, step_s })
}

/// Subscribers to every pair's estimates and alerts.
struct Watcher {
    pairs: Vec<(String, ipc::EstimateService, ipc::AlertService, ipc::EventService)>,
    // Declared last: fields drop in order, and the node must outlive its services.
    _node: Node<ipc::Ipc>,
}

type EstSub = iceoryx2::port::subscriber::Subscriber<ipc::Ipc, msg::ExtrinsicEstimate, ()>;
type AlertSub = iceoryx2::port::subscriber::Subscriber<ipc::Ipc, msg::DriftAlert, ()>;

impl Watcher {
    fn new(cfg: &Config) -> Result<Watcher> {
        let node = ipc::node(&cfg.ipc, &format!("selfcal-watch-{}", std::process::id()))?;
        let mut pairs = Vec::new();
        for t in &cfg.sensors[1..] {
            let p = ipc::pair_name(&cfg.sensors[0].name, &t.name);
            let e = ipc::estimate_service(&node, &cfg.ipc, &p)?;
            let a = ipc::alert_service(&node, &cfg.ipc, &p)?;
            let ev = ipc::event_service(&node, &ipc::alert_service_name(&cfg.ipc, &p))?;
            pairs.push((p, e, a, ev));
        }
        Ok(Watcher { pairs, _node: node })
    }

    #[allow(clippy::type_complexity)]
    fn subscribers(&self) -> Result<Vec<(EstSub, AlertSub, ipc::EventListener<ipc::Ipc>)>> {
        self.pairs
            .iter()
            .map(|(_, e, a, ev)| {
                Ok((
                    e.subscriber_builder()
                        .create()
                        .map_err(|e| anyhow::anyhow!("estimate subscriber: {e:?}"))?,
                    a.subscriber_builder()
                        .create()
                        .map_err(|e| anyhow::anyhow!("alert subscriber: {e:?}"))?,
                    ev.listener_builder()
                        .create()
                        .map_err(|e| anyhow::anyhow!("alert listener: {e:?}"))?,
                ))
            })
            .collect()
    }
}

/// One estimate as a line of text.
fn estimate_line(e: &msg::ExtrinsicEstimate) -> String {
    let status = match e.status {
        msg::STATUS_CONVERGED => "converged",
        msg::STATUS_INSUFFICIENT_EXCITATION => "insufficient_excitation",
        msg::STATUS_DEGENERATE_SCENE => "degenerate_scene",
        msg::STATUS_DIVERGED => "diverged",
        _ => "deployed",
    };
    let p = &e.pose;
    let sd = |i: usize| e.covariance[i * 7].max(0.0).sqrt();
    format!(
        "estimate {} {status}: x {:.4} y {:.4} z {:.4} m  roll {:.3} pitch {:.3} yaw {:.4} deg  (σ {:.4} m, {:.4}°)  \
         drift d² {:.1}/{:.1}  deployed v{}  scans {}/{} dropped {}/{} alerts {}",
        msg::decode_name(&e.pair),
        p[0],
        p[1],
        p[2],
        p[3],
        p[4],
        p[5],
        sd(0).hypot(sd(1)),
        sd(5),
        e.statistic,
        e.threshold,
        e.deployed_version,
        e.reference.scans,
        e.target.scans,
        e.reference.dropped_scans,
        e.target.dropped_scans,
        e.alerts
    )
}

/// One alert as a line of text.
fn alert_line(a: &msg::DriftAlert) -> String {
    // DoF the data did not determine carry no delta worth printing.
    let names = ["x", "y", "z", "roll", "pitch", "yaw"];
    let dofs: Vec<String> = (0..6)
        .map(|i| {
            if a.observable & (1 << i) != 0 {
                format!("{} {:+.4}{}", names[i], a.delta[i], if i < 3 { " m" } else { "°" })
            } else {
                format!("{} n/o", names[i])
            }
        })
        .collect();
    format!(
        "ALERT {} {}: Δ {}  d² {:.1} > {:.1} (confidence {:.6}){}",
        msg::decode_name(&a.pair),
        if a.severity == msg::SEVERITY_MAJOR { "major" } else { "drift" },
        dofs.join(", "),
        a.statistic,
        a.threshold,
        a.confidence,
        if a.applied == 1 {
            format!("  applied as v{}", a.new_version)
        } else {
            if a.mode == msg::MODE_ACTIVE {
                "  (applied once post-change data suffice)".into()
            } else {
                "  (shadow: not applied)".into()
            }
        }
    )
}

#[derive(Args)]
pub struct WatchArgs {
    /// Configuration file (its `[ipc]` and `[[sensors]]` name the services).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Stop after this many seconds (default: until SIGINT).
    #[arg(long)]
    seconds: Option<f64>,
}

/// `selfcal watch`: estimates and alerts, live, one line each.
pub fn cmd_watch(a: WatchArgs) -> Result<ExitCode> {
    let cfg = load(&a.config)?;
    let stop = stop_flag()?;
    let w = Watcher::new(&cfg)?;
    let subs = w.subscribers()?;
    let t0 = Instant::now();
    while !stop.load(Ordering::Relaxed) && a.seconds.is_none_or(|s| t0.elapsed().as_secs_f64() < s) {
        // Alerts wake us at once; estimates are looked at on the way.
        if let Some((_, _, l)) = subs.first() {
            ipc::wait_drain(l, Duration::from_millis(200))?;
        }
        for (es, al, l) in &subs {
            let _ = l.try_wait(|_| {});
            while let Ok(Some(s)) = al.receive() {
                crate::out_line(&alert_line(&s));
            }
            while let Ok(Some(s)) = es.receive() {
                crate::out_line(&estimate_line(&s));
            }
        }
    }
    drop(subs);
    drop(w);
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
pub struct StatusArgs {
    /// Configuration file.
    #[arg(long)]
    config: Option<PathBuf>,
    /// How long to wait for a live estimate (s).
    #[arg(long, default_value_t = 2.5)]
    wait: f64,
}

/// `selfcal status`: the deployed version, the saved monitor state and the
/// live counters of a running daemon (its newest estimate).
pub fn cmd_status(a: StatusArgs) -> Result<ExitCode> {
    let cfg = load(&a.config)?;
    let store = Store::open(&cfg.daemon.store_dir)?;
    match store.current()? {
        Some(v) => crate::out_line(&format!("deployed: v{} ({}), reference {}", v.version, v.reason, v.reference)),
        None => crate::out_line("deployed: from the config (the store has no version)"),
    }
    if let Some(st) = daemon::read_state(&cfg.daemon.store_dir)? {
        for (p, s) in &st.pairs {
            crate::out_line(&format!(
                "state {p}: decisions {} (agreeing {}), refinements {}, alerts {}, would apply {}, suspect {}",
                s.decisions, s.agreements, s.refinements, s.alerts, s.would_apply, s.suspect
            ));
        }
    }
    let w = Watcher::new(&cfg)?;
    let subs = w.subscribers()?;
    let t0 = Instant::now();
    let mut seen = vec![false; subs.len()];
    while t0.elapsed().as_secs_f64() < a.wait && seen.iter().any(|s| !s) {
        for (i, (es, ..)) in subs.iter().enumerate() {
            while let Ok(Some(s)) = es.receive() {
                if !seen[i] {
                    crate::out_line(&format!("live {}", estimate_line(&s)));
                    crate::out_line(&format!(
                        "  counters: invalid points {}/{}, predicted {}/{}, decisions {}, refinements {}",
                        s.reference.invalid_points,
                        s.target.invalid_points,
                        s.reference.predicted,
                        s.target.predicted,
                        s.decisions,
                        s.refinements
                    ));
                }
                seen[i] = true;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    if seen.iter().any(|s| !s) {
        crate::out_line("live: no estimate received (is `selfcal run` up with this config?)");
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
pub struct StoreArgs {
    #[command(subcommand)]
    cmd: StoreCmd,
    /// Configuration file (its `daemon.store_dir`).
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// Store directory (overrides the config).
    #[arg(long, global = true)]
    dir: Option<PathBuf>,
}

#[derive(Subcommand)]
enum StoreCmd {
    /// Every version, oldest first; `*` marks the deployed one.
    List,
    /// Deploy an earlier version again (recorded as a new version).
    Rollback {
        /// The version to bring back.
        version: u32,
    },
    /// Commit versions in a loop (crash-safety test helper).
    #[command(hide = true)]
    Stress {
        /// Versions to write.
        count: u32,
    },
}

/// `selfcal store`: the calibration history.
pub fn cmd_store(a: StoreArgs) -> Result<ExitCode> {
    let cfg = load(&a.config)?;
    let store = Store::open(a.dir.as_deref().unwrap_or(&cfg.daemon.store_dir))?;
    match a.cmd {
        StoreCmd::List => {
            let cur = store.current()?.map(|v| v.version);
            for v in store.list()? {
                let mark = if Some(v.version) == cur { "*" } else { " " };
                crate::out_line(&format!("{mark} v{:<4} {:>10}  {}", v.version, v.created_unix_s, v.reason));
                for (name, p) in &v.sensors {
                    crate::out_line(&format!(
                        "        {name}: x {:.4} y {:.4} z {:.4} roll {:.3} pitch {:.3} yaw {:.4}",
                        p.x, p.y, p.z, p.roll_deg, p.pitch_deg, p.yaw_deg
                    ));
                }
            }
        }
        StoreCmd::Rollback { version } => {
            let v = store.rollback(version)?;
            crate::out_line(&format!("deployed v{} ({})", v.version, v.reason));
        }
        StoreCmd::Stress { count } => {
            let base: std::collections::BTreeMap<_, _> = cfg.sensors.iter().map(|s| (s.name.clone(), s.extrinsic)).collect();
            for k in 0..count {
                let mut m = base.clone();
                for p in m.values_mut() {
                    p.x += k as f64 * 1e-3;
                }
                store.commit(&cfg.sensors[0].name, m, &format!("stress {k}"))?;
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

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
    let drive = dir.join("drive");
    let change_at = 45.0;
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
        change: Some((change_at, knock)),
        ..selfcal::sim::SimOptions::default()
    };
    println!("demo: simulating a 90 s urban loop with two 32-beam LiDARs (rear knocked 5 cm / 0.5° at {change_at} s) ...");
    selfcal::sim::simulate(&o, &drive)?;
    let rec = Recording::open(&drive)?;
    let gt = rec.ground_truth()?.context("the simulated drive has no ground truth")?;

    let mut cfg = Config::default();
    cfg.daemon.mode = Mode::Active;
    cfg.daemon.store_dir = dir.join("store");
    cfg.ipc.iceoryx_prefix = format!("selfcal_demo_{}_", std::process::id());
    // Declared before every node of the demo, so dropped after all of them.
    let _domain = PrivateDomain(cfg.ipc.clone());
    cfg.sensors = rec
        .meta
        .sensors
        .iter()
        .map(|s| daemon::SensorConfig {
            name: s.name.clone(),
            extrinsic: s.nominal,
        })
        .collect();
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
    let subs = w.subscribers()?;
    println!("demo: replaying the drive over iceoryx2 at {}× sensor rate", a.speed);
    let mut player = std::process::Command::new(&exe)
        .args(["replay", "--speed", &a.speed.to_string(), "--config"])
        .arg(&cfg_path)
        .arg(&drive)
        .spawn()
        .context("starting the replay")?;

    let (rs, ts) = (&rec.meta.sensors[0].name, &rec.meta.sensors[1].name);
    let t_start = rec.scans[0].first().map_or(0, |s| s.stamp_ns);
    let truth_at = |stamp: u64| -> Option<selfcal::geometry::PoseDeg> {
        let r = gt.extrinsic_at(rs, stamp)?;
        let t = gt.extrinsic_at(ts, stamp)?;
        Some(selfcal::geometry::PoseDeg::from_iso(&(r.to_iso().inverse() * t.to_iso())))
    };
    let mut alerts_after_knock = Vec::new();
    let mut last_err = None;
    let mut last_deployed: Option<(f64, f64, u32)> = None;
    let mut last_print = Instant::now() - Duration::from_secs(10);
    let mut finished_at: Option<Instant> = None;
    loop {
        if finished_at.is_none() {
            if let Some(st) = player.try_wait()? {
                if !st.success() {
                    terminate(&daemon);
                    let _ = daemon.wait();
                    bail!("the replay failed ({st})");
                }
                finished_at = Some(Instant::now());
            }
        }
        if finished_at.is_some_and(|t| t.elapsed() > Duration::from_secs(3)) {
            break;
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
                if t >= change_at {
                    alerts_after_knock.push(t);
                }
            }
            while let Ok(Some(s)) = es.receive() {
                let t = (s.stamp_ns.saturating_sub(t_start)) as f64 * 1e-9;
                let Some(truth) = truth_at(s.stamp_ns) else { continue };
                let p = msg::array_pose(&s.pose);
                let planar = (p.x - truth.x).hypot(p.y - truth.y);
                let yaw = (p.yaw_deg - truth.yaw_deg + 540.0).rem_euclid(360.0) - 180.0;
                if s.source != msg::SOURCE_DEPLOYED {
                    last_err = Some((planar, yaw.abs(), t));
                }
                let d = msg::array_pose(&s.deployed);
                let dep = (d.x - truth.x).hypot(d.y - truth.y);
                let dep_yaw = (d.yaw_deg - truth.yaw_deg + 540.0).rem_euclid(360.0) - 180.0;
                last_deployed = Some((dep, dep_yaw.abs(), s.deployed_version));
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
    drop(subs);
    drop(w);
    let t_term = Instant::now();
    terminate(&daemon);
    let st = daemon.wait()?;
    println!("demo: daemon stopped in {:.2} s ({st})", t_term.elapsed().as_secs_f64());
    let store = Store::open(&cfg.daemon.store_dir)?;
    let versions = store.list()?;
    println!("demo: calibration store holds {} versions:", versions.len());
    for v in &versions {
        if let Some(p) = v.sensors.get(ts) {
            println!(
                "  v{}  {:<32} {ts}: x {:.4} y {:.4} yaw {:.4}°",
                v.version, v.reason, p.x, p.y, p.yaw_deg
            );
        }
    }
    let ok_alert = alerts_after_knock.iter().any(|t| *t <= change_at + 20.0);
    match last_err {
        Some((planar, yaw, t)) => println!(
            "demo: final estimate (t = {t:.1} s) off truth by {:.2} cm / {yaw:.3}°; knock alerted: {}",
            planar * 100.0,
            alerts_after_knock
                .first()
                .map_or("no".to_string(), |t| format!("yes, {:.1} s after it", t - change_at))
        ),
        None => println!("demo: no estimate was made"),
    }
    if let Some((p, y, v)) = last_deployed {
        println!("demo: deployed v{v} at the end off truth by {:.2} cm / {y:.3}°", p * 100.0);
    }
    // Active mode: what perception uses is the deployed version, so the
    // knock must have been written to it, not only estimated.
    let off = |e: Option<(f64, f64)>| e.is_none_or(|(p, y)| p > 0.03 || y > 0.1);
    if !st.success() || !ok_alert || off(last_err.map(|(p, y, _)| (p, y))) || off(last_deployed.map(|(p, y, _)| (p, y))) {
        eprintln!("demo: FAILED (expected the knock alerted within 20 s, and the final estimate and deployed version within 3 cm / 0.1°)");
        return Ok(ExitCode::from(1));
    }
    println!("demo: OK");
    work.passed = true;
    Ok(ExitCode::SUCCESS)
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
