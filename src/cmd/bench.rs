//! `selfcal bench`: per-scan time and memory over a long simulated drive.

use super::prelude::*;
use anyhow::bail;
use selfcal::sim;
use selfcal::sim::SimOptions;
use selfcal::track::SensorTrack;
use selfcal::track::TrackConfig;

#[derive(Args)]
pub struct BenchArgs {
    /// Simulated drive length (minutes).
    #[arg(long, default_value_t = 10.0)]
    minutes: f64,
    /// Seed.
    #[arg(long, default_value_t = 7)]
    seed: u64,
}

/// Resident set size of this process (kB), from /proc.
fn rss_kb() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines().find(|l| l.starts_with("VmRSS:"))?.split_whitespace().nth(1)?.parse().ok()
}

/// `selfcal bench`: a long drive rendered on the fly (no disk) through one
/// `SensorTrack`, reporting per-scan time percentiles and the RSS at each
/// minute: memory must not grow with the length of the drive.
pub fn cmd_bench(a: BenchArgs) -> Result<ExitCode> {
    if !(a.minutes > 0.0 && a.minutes <= 120.0) {
        bail!(selfcal::error::Error::Input("--minutes must be in (0, 120]".into()));
    }
    let o = SimOptions {
        seed: a.seed,
        duration_s: a.minutes * 60.0,
        ..SimOptions::default()
    };
    let world = sim::World::new(&o);
    let mut track = SensorTrack::new("front", &o.sensors[0].nominal, TrackConfig::default());
    let n = (o.duration_s * o.rate_hz) as usize;
    let mut pts = Vec::new();
    let mut times = Vec::with_capacity(n);
    let mut rss = Vec::new();
    out!(
        "simulated drive: {:.1} min, {:.1} km, one 32-beam sensor",
        a.minutes,
        world.path.length() / 1000.0
    );
    for i in 0..n {
        let t = i as f64 / o.rate_hz;
        sim::render_scan(&o, &world, 0, t, &mut sim::rng::Rng::fork(o.seed, i as u64), &mut pts);
        let t0 = std::time::Instant::now();
        let _ = track.process(sim::stamp_ns(t), &pts);
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        if (i + 1) % (60.0 * o.rate_hz) as usize == 0 {
            let r = rss_kb().unwrap_or(0);
            let st = track.map_stats();
            rss.push(r);
            out!(
                "minute {:>3}: RSS {:>7} kB, map {} cells ({} slots, ~{} kB) / {} GPs / {} points, {} evicted",
                rss.len(),
                r,
                st.cells,
                st.slots,
                st.heap_bytes / 1024,
                st.gps,
                st.points,
                st.evicted
            );
        }
    }
    times.sort_by(f64::total_cmp);
    let pct = |q: f64| times[((times.len() - 1) as f64 * q) as usize];
    out!(
        "per scan (preprocess + odometry + amortised map): p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        pct(0.5),
        pct(0.9),
        pct(0.99),
        pct(1.0)
    );
    if rss.len() >= 2 {
        let (first, last) = (rss[0] as f64, *rss.last().unwrap() as f64);
        out!(
            "RSS minute 1 → minute {}: {:.0} → {:.0} kB ({:+.1} %)",
            rss.len(),
            first,
            last,
            100.0 * (last / first - 1.0)
        );
    }
    let c = track.counters();
    out!(
        "scans {} (dropped {}, predicted {}, recovered {}, map resets {})",
        c.scans,
        c.dropped_scans,
        c.predicted,
        c.recoveries,
        c.map_resets
    );
    Ok(ExitCode::SUCCESS)
}
