//! `selfcal odometry`: one sensor's GPIS odometry over a recording, as TUM.

use super::prelude::*;
use selfcal::recording::tum;
use selfcal::recording::Recording;
use selfcal::track::SensorTrack;

#[derive(Args)]
pub struct OdometryArgs {
    /// Recording directory.
    recording: PathBuf,
    /// Sensor name (default: the reference).
    #[arg(long)]
    sensor: Option<String>,
    /// Output TUM trajectory.
    #[arg(long)]
    out: PathBuf,
    /// Also print relative errors against `<recording>/<sensor>.tum`.
    #[arg(long)]
    eval: bool,
    /// Configuration file (default: built-in defaults, as config/selfcal.toml).
    #[arg(long)]
    config: Option<PathBuf>,
}

/// `selfcal odometry`: one sensor's GPIS odometry, as the daemon runs it.
pub fn cmd_odometry(a: OdometryArgs) -> Result<ExitCode> {
    let rec = Recording::open(&a.recording)?;
    let name = a.sensor.unwrap_or_else(|| rec.meta.reference.clone());
    let si = rec
        .meta
        .sensor_index(&name)
        .ok_or_else(|| selfcal::error::Error::Input(format!("no sensor {name:?} in {}", a.recording.display())))?;
    let cfg = load_config(&a.config)?;
    let mut track = SensorTrack::new(&name, &rec.meta.sensors[si].nominal, cfg.calibration.track);
    let mut poses = Vec::new();
    let mut pts = Vec::new();
    let t0 = std::time::Instant::now();
    let bar = progress_bar(rec.scans[si].len() as u64, "odometry");
    for s in &rec.scans[si] {
        bar.inc(1);
        rec.read_scan_into(si, s, &mut pts)?;
        match track.process(s.stamp_ns, &pts) {
            Ok(u) => {
                // Per scan, for tracing where a track lost itself (`--log selfcal=debug`).
                tracing::debug!(
                    t = s.stamp_ns as f64 * 1e-9,
                    source = ?u.source,
                    bev = u.bev_points,
                    inliers = u.inliers,
                    iterations = u.iterations,
                    x = u.pose.x,
                    y = u.pose.y,
                    yaw_deg = u.pose.theta.to_degrees(),
                    "scan"
                );
                poses.push((s.stamp_ns as f64 * 1e-9, track.pose3d(&u)))
            }
            Err(e) => tracing::warn!(scan = %s.path.display(), "dropped: {e}"),
        }
    }
    bar.finish_and_clear();
    let el = t0.elapsed().as_secs_f64();
    tum::write(&a.out, &poses)?;
    let c = track.counters();
    out!(
        "{}: {} scans ({} dropped, {} predicted, {} recovered), {} invalid points, {:.2} ms/scan, map {} cells",
        name,
        c.scans,
        c.dropped_scans,
        c.predicted,
        c.recoveries,
        c.invalid_points.total(),
        1e3 * el / c.scans.max(1) as f64,
        track.map_stats().cells
    );
    if a.eval {
        let gt_path = a.recording.join(format!("{name}.tum"));
        let gt = tum::read(&gt_path).with_context(|| "--eval needs the true trajectory")?;
        let e = selfcal::eval::odometry_errors(&poses, &gt);
        out!(
            "relative error (10-100 m, {} segments): 3-D {:.3} % translation, {:.3} deg/100 m rotation; planar {:.3} %, {:.3} deg/100 m; over 1 s: yaw {:.4} deg RMS, translation {:.4} m RMS",
            e.segments, e.trans3d_pct, e.rot3d_deg_per_100m, e.trans_pct, e.rot_deg_per_100m, e.yaw_rms_1s_deg, e.trans_rms_1s_m
        );
    }
    Ok(ExitCode::SUCCESS)
}
