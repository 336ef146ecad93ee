//! The importers on the real 64-beam scans in `shared/data/kitti-straight-22`.

mod common;

use selfcal::geometry::{se2_of_iso, PoseDeg};
use selfcal::recording::import::{import, list_source, read_source_file, SourceKind, Spin, SplitOptions};
use selfcal::recording::Recording;

#[test]
fn pcd_files_read_exactly_points_records() {
    let Some(dir) = common::shared_data_dir("kitti-straight-22") else {
        return;
    };
    let files = list_source(SourceKind::Pcd, &dir).unwrap();
    assert_eq!(files.len(), 22);
    let mut pts = Vec::new();
    for f in &files {
        read_source_file(SourceKind::Pcd, f, &mut pts).unwrap();
        let head = std::fs::read(f).unwrap();
        let text = String::from_utf8_lossy(&head[..400.min(head.len())]);
        let n: usize = text
            .lines()
            .find(|l| l.starts_with("POINTS"))
            .unwrap()
            .split_whitespace()
            .nth(1)
            .unwrap()
            .parse()
            .unwrap();
        assert_eq!(pts.len(), n, "{}", f.display());
        assert!(pts.len() > 100_000);
        // A 64-beam sensor ~1.7 m over the road: most points are finite and in range.
        let finite = pts.iter().filter(|p| p.x.is_finite() && p.x.abs() < 150.0).count();
        assert!(finite as f64 > 0.99 * n as f64);
    }
}

/// The front/rear split of `kitti-straight-22` with the CLI's default
/// rear transform, the deployed rear off by `perturbation`.
fn kitti_split(perturbation: PoseDeg) -> SplitOptions {
    SplitOptions {
        fov_deg: 120.0,
        sensor_pose: PoseDeg {
            z: 1.73,
            ..Default::default()
        },
        front_rear: PoseDeg {
            x: -0.5,
            y: 0.05,
            z: -0.02,
            roll_deg: 0.3,
            pitch_deg: -0.2,
            yaw_deg: 179.2,
        },
        nominal_perturbation: perturbation,
        period_ns: 100_000_000,
        start_ns: 1_000_000_000,
    }
}

#[test]
fn dual_split_and_odometry_on_real_scans() {
    let Some(dir) = common::shared_data_dir("kitti-straight-22") else {
        return;
    };
    let out = common::TempDir::new("kitti");
    let split = kitti_split(PoseDeg {
        x: 0.25,
        y: -0.2,
        yaw_deg: 2.0,
        ..Default::default()
    });
    let rep = import(
        SourceKind::Pcd,
        &dir,
        out.path(),
        Some(split),
        PoseDeg::default(),
        100_000_000,
        Spin::None,
    )
    .unwrap();
    assert_eq!(rep.scans, 22);
    let rec = Recording::open(out.path()).unwrap();
    let gt = rec.ground_truth().unwrap().unwrap();
    assert!((gt.extrinsic["rear"].yaw_deg.abs() - 179.2).abs() < 1e-6);
    // Both halves see the ~17 m straight drive (under 1° of yaw).
    for s in ["front", "rear"] {
        let traj = common::run_odometry(&rec, s);
        let last = se2_of_iso(&traj.last().unwrap().1);
        let dist = (last.x * last.x + last.y * last.y).sqrt();
        assert!((15.5..18.5).contains(&dist), "{s}: {dist} m");
        assert!(last.theta.to_degrees().abs() < 1.5, "{s}: yaw {}", last.theta.to_degrees());
    }
}

#[test]
fn kitti_bin_and_nuscenes_folders_import() {
    let src = common::TempDir::new("rawbin");
    let out = common::TempDir::new("rawout");
    // Two KITTI scans (x y z i) and two nuScenes scans (x y z i ring).
    for (i, name) in ["000000.bin", "000001.bin"].iter().enumerate() {
        let mut b = Vec::new();
        for k in 0..100 {
            for v in [10.0f32 + k as f32 * 0.1, i as f32, -1.5, 0.3] {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        std::fs::write(src.path().join(name), b).unwrap();
    }
    let rep = import(
        SourceKind::Kitti,
        src.path(),
        out.path(),
        None,
        PoseDeg {
            z: 1.73,
            ..Default::default()
        },
        100_000_000,
        Spin::None,
    )
    .unwrap();
    assert_eq!((rep.scans, rep.points), (2, 200));
    let rec = Recording::open(out.path()).unwrap();
    let p = rec.read_scan(0, &rec.scans[0][1]).unwrap();
    assert_eq!((p[5].x, p[5].y, p[5].intensity), (10.5, 1.0, 0.3));
    assert_eq!(rec.meta.sensors[0].nominal.z, 1.73);

    let ns = common::TempDir::new("nus");
    let nout = common::TempDir::new("nusout");
    let mut b = Vec::new();
    for k in 0..50 {
        for v in [5.0f32, k as f32 * 0.2, 0.0, 1.0, (k % 32) as f32] {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    std::fs::write(ns.path().join("n015-LIDAR_TOP-0001.pcd.bin"), &b).unwrap();
    // A truncated record is an error naming the file.
    std::fs::write(ns.path().join("n015-LIDAR_TOP-0002.pcd.bin"), &b[..b.len() - 3]).unwrap();
    let e = import(
        SourceKind::Nuscenes,
        ns.path(),
        nout.path(),
        None,
        PoseDeg::default(),
        50_000_000,
        Spin::None,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("0002.pcd.bin") && e.contains("truncated"), "{e}");
    std::fs::remove_file(ns.path().join("n015-LIDAR_TOP-0002.pcd.bin")).unwrap();
    let nout2 = common::TempDir::new("nusout2");
    import(
        SourceKind::Nuscenes,
        ns.path(),
        nout2.path(),
        None,
        PoseDeg::default(),
        50_000_000,
        Spin::None,
    )
    .unwrap();
    let rec = Recording::open(nout2.path()).unwrap();
    assert_eq!(rec.read_scan(0, &rec.scans[0][0]).unwrap()[33].ring, 1);
}

/// The real-data case: the 2.1 s straight KITTI drive split into a
/// front and a rear half with a known transform. The HDL-64 sweeps
/// clockwise with its cut behind the car, so the rear half's two sides are
/// 0.8 m apart unless de-skewed (`Spin::Cw`). Only yaw is excited, and in
/// 17 m not enough to be sure of it: x and y are flagged, and the yaw
/// itself must be within 0.2° of the truth.
#[test]
fn kitti_split_straight_drive_yaw_within_a_fifth_of_a_degree() {
    use selfcal::calibrate::{calibrate, CalibrationConfig, Method, Status};
    let out = common::TempDir::new("kittical");
    let split = kitti_split(selfcal::sim::DEFAULT_NOMINAL_ERROR);
    let Some(src) = common::shared_data_dir("kitti-straight-22") else {
        return;
    };
    import(
        SourceKind::Pcd,
        &src,
        out.path(),
        Some(split),
        PoseDeg::default(),
        100_000_000,
        Spin::Cw,
    )
    .unwrap();
    let rec = Recording::open(out.path()).unwrap();
    let r = calibrate(&rec, &CalibrationConfig::default(), Method::Full, &|_| {})
        .unwrap()
        .remove(0);
    let gt = rec.ground_truth().unwrap().unwrap();
    let truth = gt.extrinsic["front"].to_iso().inverse() * gt.extrinsic["rear"].to_iso();
    let e = selfcal::eval::calibration_errors(&r.extrinsic.to_iso(), &truth, &[]);
    eprintln!("{:?}, yaw error {:.3}° ± {:.3}°", r.status, e.delta.yaw_deg, r.std.yaw_deg);
    assert_eq!(r.status, Status::InsufficientExcitation);
    assert!(!r.details.observable.x && !r.details.observable.y, "{:?}", r.details.observable);
    // The data's yaw, determined or not, is within 0.2° (flagged, the
    // result carries the deployed yaw, 2° off, with a σ that covers it).
    let guess = selfcal::eval::calibration_errors(&r.details.unconstrained_estimate.to_iso(), &truth, &[]);
    assert!(guess.delta.yaw_deg.abs() <= 0.2, "yaw error {:.3}°", guess.delta.yaw_deg);
    if !r.details.observable.yaw {
        let (n0, n1) = (rec.meta.sensors[0].nominal.to_iso(), rec.meta.sensors[1].nominal.to_iso());
        let deployed = PoseDeg::from_iso(&(n0.inverse() * n1));
        assert!(
            (r.extrinsic.yaw_deg - deployed.yaw_deg).abs() < 1e-9,
            "{:?} vs {deployed:?}",
            r.extrinsic
        );
    }
    // Whatever the flag, the reported σ must cover the error.
    assert!(
        e.delta.yaw_deg.abs() <= 2.0 * r.std.yaw_deg,
        "{:.3}° vs σ {:.3}°",
        e.delta.yaw_deg,
        r.std.yaw_deg
    );
}
