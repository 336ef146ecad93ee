//! The pair stage's own checks, on small synthetic data.

use super::*;
use crate::track::SensorTrack;

#[test]
fn a_clock_widens_along_the_travel_by_its_sigma_or_by_what_it_left_alone() {
    // 8 m/s along the reference's x for 10 s.
    let traj: Vec<TrajSample> = (0..=100)
        .map(|k| TrajSample {
            stamp_ns: k * 100_000_000,
            pose: crate::geometry::Se2::new(0.8 * k as f64, 0.0, 0.0),
            cov: Matrix3::identity() * 1e-6,
            ok: true,
        })
        .collect();
    let c = |offset_s: f64, std_s: f64, applied: bool| ClockOffset {
        offset_s,
        std_s,
        samples: 100,
        applied,
    };
    let sx = |c: Option<ClockOffset>| {
        let m = clock_covariance(c.as_ref(), &traj);
        assert!(m[(1, 1)].abs() < 1e-12 && m[(2, 2)] == 0.0 && m[(0, 1)].abs() < 1e-12, "{m}");
        m[(0, 0)].sqrt()
    };
    assert!((sx(Some(c(0.02, 0.001, true))) - 0.008).abs() < 1e-6);
    assert!((sx(Some(c(0.0195, 0.135, false))) - 0.156).abs() < 1e-6);
    assert_eq!(sx(None), 0.0);
}

#[test]
fn a_refinement_below_its_floor_keeps_its_weight_and_reports_the_floor() {
    // A refinement at σ 0.6 mm / 3 mm in x / y (batch means), a hand-eye
    // at 12 mm; a floor of 3 mm raises x only.
    let cr = Matrix3::from_diagonal(&Vector3::new(0.0006f64.powi(2), 0.003f64.powi(2), 1e-10));
    let floored = widened_to(&cr, &Vector3::new(0.003, 0.003, 0.0));
    assert!((floored[(0, 0)].sqrt() - 0.003).abs() < 1e-12 && floored[(1, 1)] == cr[(1, 1)] && floored[(2, 2)] == cr[(2, 2)]);
    let h = Matrix3::from_diagonal(&Vector3::new(0.012f64.powi(2), 0.012f64.powi(2), 1e-8));
    let (xh, xr) = (Se2::new(-1.742, 0.054, 3.13), Se2::new(-1.7475, 0.0505, 3.1301));
    let (m0, c0) = crate::refine::fuse_weighted(&xh, &h, &h, &xr, &cr, &cr).unwrap();
    let (m1, c1) = crate::refine::fuse_weighted(&xh, &h, &h, &xr, &cr, &floored).unwrap();
    // The same estimate, and a σ(x) of about the floor, not 0.6 mm.
    assert_eq!((m0.x, m0.y, m0.theta), (m1.x, m1.y, m1.theta));
    assert!(c0[(0, 0)].sqrt() < 0.001 && (c1[(0, 0)].sqrt() - 0.003).abs() < 2e-4, "{c0} {c1}");
    assert!((c1[(1, 1)] - c0[(1, 1)]).abs() < 1e-15);
}

#[test]
fn a_disagreement_widens_only_the_dof_it_exceeds() {
    // σ 4 cm, 5 cm, 0.01 rad, x and y correlated at 0.5; the refinement
    // 20 cm off in x, 1 cm in y, nothing in yaw.
    let cov = Matrix3::new(16e-4, 10e-4, 0.0, 10e-4, 25e-4, 0.0, 0.0, 0.0, 1e-4);
    let w = widened_to(&cov, &Vector3::new(-0.2, 0.01, 0.0));
    assert!((w[(0, 0)].sqrt() - 0.2).abs() < 1e-12, "{w}");
    assert_eq!(w[(1, 1)], cov[(1, 1)]);
    assert_eq!(w[(2, 2)], cov[(2, 2)]);
    let rho = |c: &Matrix3<f64>| c[(0, 1)] / (c[(0, 0)] * c[(1, 1)]).sqrt();
    assert!((rho(&w) - rho(&cov)).abs() < 1e-12, "{w}");
    // A DoF with no variance at all still reaches the disagreement.
    let w = widened_to(&Matrix3::zeros(), &Vector3::new(0.0, 0.03, 0.0));
    assert!((w[(1, 1)] - 9e-4).abs() < 1e-15 && w[(0, 0)] == 0.0, "{w}");
}

#[test]
fn an_undetermined_lever_arm_is_at_least_as_uncertain_as_its_move() {
    let cov = Matrix3::from_diagonal(&Vector3::new(0.38f64.powi(2), 0.01f64.powi(2), 0.005f64.powi(2)));
    // x flagged and moved 5 m; y determined and moved 2 cm; yaw flagged
    // and moved 0.035 rad (across ±π), seven times its σ.
    let x0 = Se2::new(-2.8, 0.05, 3.13);
    let x = Se2::new(2.2, 0.07, -3.118);
    let w = undetermined_widened(&cov, &x, &x0, &[false, true, false]);
    assert!((w[(0, 0)].sqrt() - 5.0).abs() < 1e-9, "{w}");
    assert_eq!(w[(1, 1)], cov[(1, 1)]);
    assert_eq!(w[(2, 2)], cov[(2, 2)]);
    // Flagged y moved the other way: its σ reaches that too.
    let w = undetermined_widened(&cov, &Se2::new(-2.8, -3.85, 3.13), &x0, &[true, false, true]);
    assert!((w[(1, 1)].sqrt() - 3.9).abs() < 1e-9 && w[(0, 0)] == cov[(0, 0)], "{w}");
    // Every DoF determined: nothing changes.
    assert_eq!(undetermined_widened(&cov, &x, &x0, &[true; 3]), cov);
}

/// An undetermined DoF publishes the deployed value, with a σ that
/// covers the data's guess; a determined one is left as estimated.
#[test]
fn an_undetermined_dof_keeps_the_deployed_value() {
    let est = PoseDeg::from_array([-2.8, 0.05, 0.31, 0.3, 1.9, 179.9]);
    let std = PoseDeg::from_array([0.01, 0.01, 0.02, 0.02, 0.2, 0.01]);
    let deployed = PoseDeg::from_array([-2.7, 0.0, 0.0, 0.5, -0.2, -179.8]);
    let obs = Observability {
        x: true,
        y: true,
        z: false,
        roll: true,
        pitch: false,
        yaw: true,
    };
    let (v, s) = deployed_where_undetermined(&est, &std, &deployed, &obs);
    assert_eq!([v.x, v.y, v.roll_deg, v.yaw_deg], [est.x, est.y, est.roll_deg, est.yaw_deg]);
    assert_eq!((v.z, v.pitch_deg), (deployed.z, deployed.pitch_deg));
    assert!((s.z - 0.31).abs() < 1e-12 && (s.pitch_deg - 2.1).abs() < 1e-9 && s.x == std.x);
}

#[test]
fn an_untrusted_lock_gets_a_sigma_that_covers_the_nominal() {
    // A lock 1.9 m and 3.5° below the nominal with a tight spread: most
    // fits disagreed with it, so its σ must reach the nominal.
    let nominal = PoseDeg {
        z: 1.9,
        ..PoseDeg::default()
    };
    let g = GroundSummary {
        height: 0.02,
        roll: 0.0,
        pitch: -3.5f64.to_radians(),
        std_height: 0.08,
        std_roll: 0.001,
        std_pitch: 0.004,
        n: 200,
        centroid: [30.0, 0.0],
    };
    let fits = |n: usize| (0..n as u64).map(|k| (k, GroundEstimate::prior(0.02, 0.0, -0.06))).collect();
    // The rejected fits are at the nominal: most fits are, so the lock is not trusted.
    let at_nominal = |n: usize| vec![[1.9, 0.0, 0.0]; n];
    let untrusted = SensorData {
        grounds: fits(200),
        ground_rejected: at_nominal(400),
        ..SensorData::default()
    };
    let s = undecided_spread(&untrusted, g, &nominal);
    assert!(s.std_height >= 1.88 && s.std_pitch >= 3.5f64.to_radians() - 1e-12, "{s:?}");
    assert_eq!((s.height, s.pitch), (g.height, g.pitch));
    // Trusted: the data's own spread stands.
    let trusted = SensorData {
        grounds: fits(400),
        ground_rejected: at_nominal(200),
        ..SensorData::default()
    };
    assert_eq!(undecided_spread(&trusted, g, &nominal), g);
    // A rolling road: two in three fits miss the gate, on both sides of
    // the lock (±2° of pitch). The lock is where the fits are: trusted.
    let rolling = SensorData {
        grounds: fits(200),
        ground_rejected: (0..400)
            .map(|k| [0.02, 0.0, -0.06 + if k % 2 == 0 { 0.035 } else { -0.035 }])
            .collect(),
        ..SensorData::default()
    };
    assert!(lock_trusted(&rolling));
    assert_eq!(undecided_spread(&rolling, g, &nominal), g);
}

#[test]
fn snapshots_follow_their_grid_and_an_outage_gives_one_not_a_burst() {
    let cfg = CalibrationConfig::default();
    let track = SensorTrack::new("s", &PoseDeg::default(), cfg.track);
    let mut c = SnapshotCadence::new(&cfg);
    let period = (cfg.snapshot_interval_s * 1e9) as u64;
    let u = |t: u64| crate::track::TrackUpdate {
        stamp_ns: t,
        pose: Se2::IDENTITY,
        scan_pose: Se2::IDENTITY,
        cov: Matrix3::zeros(),
        ground: None,
        ground_rejected: None,
        level: GroundEstimate::prior(0.0, 0.0, 0.0),
        vertical: crate::attitude::VerticalPose {
            z: 0.0,
            roll: 0.0,
            pitch: 0.0,
            registered: false,
            matched: 0,
        },
        source: crate::track::PoseSource::Registered,
        bev_points: 0,
        inliers: 0,
        iterations: 0,
    };
    let scan = 100_000_000;
    let mut taken = Vec::new();
    // 12 s of scans, an outage to 40 s, 6 s more.
    let stamps = (0..120)
        .map(|k| 1_000 + k * scan)
        .chain((0..60).map(|k| 1_000 + 40 * 1_000_000_000 + k * scan));
    for t in stamps {
        // An unusable scan when one is due is skipped, and the next usable one taken.
        let usable = t != 1_000 + period;
        taken.extend(c.take(&track, &u(t), usable).map(|s| s.0));
    }
    let want: Vec<u64> = [period + scan, 2 * period, 40_000_000_000, 40_000_000_000 + period]
        .iter()
        .map(|t| 1_000 + t)
        .collect();
    assert_eq!(taken, want);
}
