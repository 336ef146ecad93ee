//! `selfcal import`: KITTI, nuScenes or PCD scans, or a ROS bag, into a recording.

use super::prelude::*;
use anyhow::bail;
use selfcal::geometry::PoseDeg;
use selfcal::recording::import::{self, SourceKind, SplitOptions};
use selfcal::sim;

#[derive(Args)]
pub struct ImportArgs {
    /// Source layout.
    #[arg(value_enum)]
    kind: ImportKind,
    /// Folder of source scans; for `bag`, a .mcap, .db3 or .bag file or a
    /// ROS 2 bag folder.
    src: PathBuf,
    /// Output recording directory.
    #[arg(long)]
    out: PathBuf,
    /// Split each scan into a front and a rear half (a dual recording).
    #[arg(long)]
    split: bool,
    /// FoV of each half (deg).
    #[arg(long, default_value_t = 120.0)]
    fov: f64,
    /// Pose of the source sensor in the vehicle frame.
    #[arg(long, value_parser = parse_pose, default_value = "0,0,1.73,0,0,0")]
    sensor_pose: PoseDeg,
    /// True pose of the virtual rear sensor in the front sensor's frame.
    #[arg(long, value_parser = parse_pose, default_value = "-0.5,0.05,-0.02,0.3,-0.2,179.2")]
    rear_transform: PoseDeg,
    /// Error of the rear's deployed extrinsic, applied as truth·error.
    #[arg(long, value_parser = parse_pose, default_value = "0.25,-0.2,0.03,0.2,-0.2,2")]
    nominal_error: PoseDeg,
    /// Scan period (ms) when files carry no stamps.
    #[arg(long, default_value_t = 100)]
    period_ms: u64,
    /// Spinning sensor without per-point times: derive them from azimuth
    /// (cw: Velodyne HDL-64 as in KITTI raw, cut behind the sensor), so the
    /// tracks de-skew the sweep. Wrong for already compensated scans.
    #[arg(long, value_enum, default_value_t = SpinArg::None)]
    spin: SpinArg,
    /// Replace an existing recording at --out.
    #[arg(long)]
    force: bool,
    /// bag: a PointCloud2 topic to take, "NAME=TOPIC"; repeatable. Without
    /// it every PointCloud2 topic is taken, named after its topic.
    #[arg(long = "topic", value_parser = parse_topic)]
    topics: Vec<(String, String)>,
    /// bag: the reference sensor (default: the first topic by name).
    #[arg(long)]
    reference: Option<String>,
    /// bag: the frame of the extrinsics, reached from each cloud's frame_id
    /// through /tf_static.
    #[arg(long, default_value = "base_link")]
    base_frame: String,
}

fn parse_topic(s: &str) -> std::result::Result<(String, String), String> {
    match s.split_once('=') {
        Some((n, t)) if !n.is_empty() && !t.is_empty() && !n.contains(['/', '\\']) && !n.starts_with('.') => {
            Ok((n.to_string(), t.to_string()))
        }
        _ => Err(format!(
            "{s:?}: expected NAME=TOPIC, NAME a folder name (e.g. front=/lidar/front/points)"
        )),
    }
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum SpinArg {
    None,
    Cw,
    Ccw,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ImportKind {
    Kitti,
    Nuscenes,
    Pcd,
    /// A ROS 1 or ROS 2 bag (PointCloud2 topics, extrinsics from /tf_static).
    Bag,
}

/// `selfcal import`: public dataset layouts into recording format v1.
pub fn cmd_import(a: ImportArgs) -> Result<ExitCode> {
    if a.force {
        selfcal::recording::format::remove_recording(&a.out)?;
    }
    let kind = match a.kind {
        ImportKind::Kitti => SourceKind::Kitti,
        ImportKind::Nuscenes => SourceKind::Nuscenes,
        ImportKind::Pcd => SourceKind::Pcd,
        ImportKind::Bag => return import_bag(&a),
    };
    if !a.topics.is_empty() || a.reference.is_some() {
        bail!(selfcal::error::Error::Input("import: --topic and --reference are for bags".into()));
    }
    let period_ns = a.period_ms * 1_000_000;
    let split = a.split.then_some(SplitOptions {
        fov_deg: a.fov,
        sensor_pose: a.sensor_pose,
        front_rear: a.rear_transform,
        nominal_perturbation: a.nominal_error,
        period_ns,
        start_ns: sim::START_NS,
    });
    let spin = match a.spin {
        SpinArg::None => import::Spin::None,
        SpinArg::Cw => import::Spin::Cw,
        SpinArg::Ccw => import::Spin::Ccw,
    };
    let bar = progress_bar(0, "importing");
    let progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64 + 1);
    };
    let job = import::ImportJob {
        kind,
        split,
        sensor_pose: a.sensor_pose,
        period_ns,
        spin,
    };
    let rep = import::import_reporting(&job, &a.src, &a.out, &progress)?;
    bar.finish_and_clear();
    out!("wrote {}: {} scans per sensor, {} points", a.out.display(), rep.scans, rep.points);
    Ok(ExitCode::SUCCESS)
}

/// `selfcal import bag`: the bag's clouds, with its deployed extrinsics.
fn import_bag(a: &ImportArgs) -> Result<ExitCode> {
    use selfcal::recording::bag;
    if a.split {
        bail!(selfcal::error::Error::Input(
            "import bag: --split is for single-sensor datasets".into()
        ));
    }
    let job = bag::BagJob {
        topics: a.topics.clone(),
        reference: a.reference.clone(),
        base_frame: a.base_frame.clone(),
    };
    let bar = progress_bar(0, "importing");
    let progress = |done: u64, total: u64| {
        bar.set_length(total);
        bar.set_position(done + 1);
    };
    let rep = bag::import_bag(&job, &a.src, &a.out, &progress)?;
    bar.finish_and_clear();
    for w in &rep.warnings {
        eprintln!("warning: {w}");
    }
    for s in &rep.sensors {
        let n = &s.nominal;
        out!(
            "{} ← {} (frame {}): {} scans, {} points; extrinsic {:.3} {:.3} {:.3} m, {:.3} {:.3} {:.3}°",
            s.name,
            s.topic,
            s.frame_id,
            s.scans,
            s.points,
            n.x,
            n.y,
            n.z,
            n.roll_deg,
            n.pitch_deg,
            n.yaw_deg
        );
        let dropped = [
            (s.dropped_points as usize, "non-finite points"),
            (s.dropped_out_of_order, "clouds out of order"),
            (s.dropped_empty, "empty clouds"),
            (s.dropped_malformed, "clouds that did not decode"),
        ];
        for (k, what) in dropped.iter().filter(|(k, _)| *k > 0) {
            out!("  dropped {k} {what}");
        }
    }
    out!("wrote {}", a.out.display());
    Ok(ExitCode::SUCCESS)
}
