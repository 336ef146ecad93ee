//! `selfcal import`: KITTI, nuScenes or PCD scans into a recording.

use super::prelude::*;
use selfcal::geometry::PoseDeg;
use selfcal::recording::import::{self, SourceKind, SplitOptions};
use selfcal::sim;

#[derive(Args)]
pub struct ImportArgs {
    /// Source layout.
    #[arg(value_enum)]
    kind: ImportKind,
    /// Folder of source scans.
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
}

/// `selfcal import`: public dataset layouts into recording format v1.
pub fn cmd_import(a: ImportArgs) -> Result<ExitCode> {
    let kind = match a.kind {
        ImportKind::Kitti => SourceKind::Kitti,
        ImportKind::Nuscenes => SourceKind::Nuscenes,
        ImportKind::Pcd => SourceKind::Pcd,
    };
    if a.force {
        selfcal::recording::format::remove_recording(&a.out)?;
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
