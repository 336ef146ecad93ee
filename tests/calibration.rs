//! Calibration on the project's own simulated drives: accuracy, honest
//! status on a straight drive, independence from the start, bad input.

mod common;

use selfcal::calibrate::{calibrate, CalibrationConfig, CalibrationResult, Method, Status};
use selfcal::geometry::PoseDeg;
use selfcal::recording::Recording;
use selfcal::sim::{compose_deg, simulate, trajectory::PathKind, SimOptions};
use std::sync::OnceLock;

/// The default 60 s urban loop, simulated once for all tests of this file.
fn loop_recording() -> &'static std::path::Path {
    static DIR: OnceLock<&'static std::path::Path> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = common::shared_temp_dir("calloop");
        simulate(&SimOptions::default(), d).unwrap();
        d
    })
}

/// Simulates a drive into a fresh temporary directory.
fn drive(name: &str, o: &SimOptions) -> common::TempDir {
    let d = common::TempDir::new(name);
    simulate(o, d.path()).unwrap();
    d
}

/// The default loop with 0.1 m range noise, for a seed.
fn noisy_drive(name: &str, seed: u64) -> common::TempDir {
    drive(
        name,
        &SimOptions {
            range_noise: 0.1,
            seed,
            ..SimOptions::default()
        },
    )
}

fn run(dir: &std::path::Path, method: Method) -> CalibrationResult {
    run_with(dir, &CalibrationConfig::default(), method)
}

fn run_with(dir: &std::path::Path, cfg: &CalibrationConfig, method: Method) -> CalibrationResult {
    let rec = Recording::open(dir).unwrap();
    calibrate(&rec, cfg, method, &|_| {}).unwrap().remove(0)
}

/// Every DoF the result calls determined (the planar ones, and with
/// `vertical` z, roll and pitch too) is within 3σ of the truth.
fn assert_determined_within_3_sigma(r: &CalibrationResult, delta: &PoseDeg, vertical: bool) {
    let ob = r.details.observable;
    let planar = [
        (ob.x, delta.x, r.std.x),
        (ob.y, delta.y, r.std.y),
        (ob.yaw, delta.yaw_deg, r.std.yaw_deg),
    ];
    let upright = [
        (ob.z, delta.z, r.std.z),
        (ob.roll, delta.roll_deg, r.std.roll_deg),
        (ob.pitch, delta.pitch_deg, r.std.pitch_deg),
    ];
    for (determined, e, s) in planar.into_iter().chain(upright.into_iter().filter(|_| vertical)) {
        assert!(!determined || e.abs() <= 3.0 * s, "{e} vs σ {s}: {delta:?} vs {:?}", r.std);
    }
}

fn errors(dir: &std::path::Path, r: &CalibrationResult) -> (f64, f64, PoseDeg) {
    errors_of(dir, r, "front", "rear")
}

/// Planar error, |yaw error| and the per-DoF error of `r` for the named pair.
fn errors_of(dir: &std::path::Path, r: &CalibrationResult, reference: &str, target: &str) -> (f64, f64, PoseDeg) {
    let rec = Recording::open(dir).unwrap();
    let gt = rec.ground_truth().unwrap().unwrap();
    let truth = gt.extrinsic[reference].to_iso().inverse() * gt.extrinsic[target].to_iso();
    let e = selfcal::eval::calibration_errors(&r.extrinsic.to_iso(), &truth, &[]);
    (e.planar_m, e.delta.yaw_deg.abs(), e.delta)
}

#[test]
fn clean_loop_full_is_accurate_and_beats_the_baselines() {
    let d = loop_recording();
    let full = run(d, Method::Full);
    assert_eq!(full.status, Status::Converged, "{:?}", full.details);
    let (planar, yaw, delta) = errors(d, &full);
    eprintln!("full: planar {planar:.4} m, yaw {yaw:.4} deg, {delta:?}");
    // The clocks agree, and the estimate leaves them alone.
    let c = full.details.clock_offset.expect("clock offset");
    assert!(!c.applied && c.offset_s.abs() < 1e-3, "{c:?}");
    // Targets: ≤ 1 cm and ≤ 0.02°; measured 2.8 mm and 0.005° (README).
    assert!(planar <= 0.01, "planar error {planar}");
    assert!(yaw <= 0.03, "yaw error {yaw}");
    // Targets for the vertical part: ≤ 2 cm, ≤ 0.1°.
    assert!(delta.z.abs() <= 0.02, "z error {}", delta.z);
    assert!(delta.roll_deg.abs() <= 0.1 && delta.pitch_deg.abs() <= 0.1, "{delta:?}");
    let bev = run(d, Method::BevIcp);
    let (bp, _, _) = errors(d, &bev);
    assert!(planar < bp, "full {planar} vs bev-icp {bp}");
    // The refinement ran and was used: both directions localise most of
    // the kept scans (120 per sensor over 60 s; 180 measured).
    assert_eq!(
        full.details.refinement,
        selfcal::calibrate::RefineOutcome::Accepted,
        "{:?}",
        full.details
    );
    assert!(full.details.refine_scans >= 120, "{}", full.details.refine_scans);
    // Both estimates that were fused are in the result, consistent with
    // each other, and the fused σ is below the hand-eye's.
    let (he, rf) = (full.details.handeye_estimate.unwrap(), full.details.refinement_estimate.unwrap());
    assert!(full.std.x < he.std_x && full.std.y < he.std_y, "{:?} vs hand-eye {he:?}", full.std);
    assert!((rf.x - he.x).abs() < 3.0 * he.std_x.hypot(rf.std_x), "{rf:?} vs {he:?}");
    // The reported σ must cover the error (3σ): no confident wrong answer.
    assert!(
        delta.x.abs() <= 3.0 * full.std.x + 0.002 && delta.y.abs() <= 3.0 * full.std.y + 0.002,
        "{delta:?} vs {:?}",
        full.std
    );
    // The planar covariance is the one behind `std`, symmetric, positive
    // definite (a valid correlation for every pair of DoF).
    let c = nalgebra::Matrix3::from_fn(|i, j| full.details.planar_covariance[i][j]);
    let sd = [full.std.x, full.std.y, full.std.yaw_deg];
    for i in 0..3 {
        assert!((c[(i, i)].sqrt() - sd[i]).abs() <= 1e-9 * sd[i].max(1e-12), "{c} vs {sd:?}");
        for j in 0..3 {
            assert!((c[(i, j)] - c[(j, i)]).abs() <= 1e-12 * c[(i, i)].max(c[(j, j)]), "{c}");
        }
    }
    assert!(c.cholesky().is_some(), "{c}");
}

#[test]
fn range_noise_of_a_decimetre_stays_within_the_planar_target() {
    // The README's "0.1 m noise" row (seed 6), held to the targets,
    // 3 cm / 0.05° (measured 2.0 mm / 0.026°), and to the reported σ. Yaw
    // was 0.063° while the map's fusion moved noisy walls sideways (six
    // scenes: 0.045–0.087°, all one sign; now within ±0.031°).
    let d = noisy_drive("calnoise", 6);
    let r = run(d.path(), Method::Full);
    assert_eq!(r.status, Status::Converged, "{:?}", r.details);
    let (planar, yaw, delta) = errors(d.path(), &r);
    eprintln!("0.1 m noise: planar {planar:.4} m, yaw {yaw:.4} deg, {delta:?}, std {:?}", r.std);
    assert!(planar <= 0.03, "planar error {planar}");
    assert!(yaw <= 0.05, "yaw error {yaw}");
    // The refinement must add information: a smaller planar σ than the
    // motion alone. (The errors themselves no longer rank: since the road
    // rising in a sag stays out of the BEV, the hand-eye here is at 1.4 mm
    // and `full` at 2.0 mm, both a tenth of their σ; it was 10.5 against
    // 5.4 mm.) The bev-icp baseline must be worse and say so.
    let he = run(d.path(), Method::Handeye);
    let area = |r: &CalibrationResult| r.std.x * r.std.y;
    assert!(area(&r) < 0.8 * area(&he), "full σ {:?} vs handeye σ {:?}", r.std, he.std);
    let bev = run(d.path(), Method::BevIcp);
    let (bp, _, _) = errors(d.path(), &bev);
    assert!(
        planar < bp && bev.status != Status::Converged,
        "full {planar} vs bev-icp {bp}, {:?}",
        bev.status
    );
    assert!(
        delta.x.abs() <= 3.0 * r.std.x && delta.y.abs() <= 3.0 * r.std.y && delta.yaw_deg.abs() <= 3.0 * r.std.yaw_deg,
        "{delta:?} vs {:?}",
        r.std
    );
}

#[test]
fn the_ground_lock_does_not_walk_to_a_wrong_plane() {
    // Seed 8 at 0.1 m range noise. While the ground search followed the
    // track's lock, each slightly low far-plane fit moved the search down,
    // and the front locked on a plane 1.88 m and 3.5° off (the lowest
    // ring's cone through the sensor): insufficient_excitation, only yaw
    // determined. Searched around the nominal mount, the lock holds.
    let d = drive(
        "callock",
        &common::rigid_classic(SimOptions {
            range_noise: 0.1,
            seed: 8,
            ..SimOptions::default()
        }),
    );
    let r = run(d.path(), Method::Full);
    let (planar, _, delta) = errors(d.path(), &r);
    eprintln!("seed 8: {:?}, planar {planar:.4}, {delta:?}, std {:?}", r.details.observable, r.std);
    let o = r.details.observable;
    assert!(o.z && o.roll && o.pitch, "{o:?}");
    assert!(
        delta.z.abs() <= 0.02 && delta.roll_deg.abs() <= 0.1 && delta.pitch_deg.abs() <= 0.1,
        "{delta:?}"
    );
    assert!(planar <= 0.03 && delta.yaw_deg.abs() <= 0.05, "planar {planar}, {delta:?}");
    for (e, s) in [
        (delta.x, r.std.x),
        (delta.y, r.std.y),
        (delta.yaw_deg, r.std.yaw_deg),
        (delta.z, r.std.z),
        (delta.roll_deg, r.std.roll_deg),
        (delta.pitch_deg, r.std.pitch_deg),
    ] {
        assert!(e.abs() <= 3.0 * s, "{delta:?} vs {:?}", r.std);
    }
}

#[test]
fn vertical_follows_the_road_under_the_wheels() {
    // The sparse suburb (seed 4) and the figure-eight (seed 3): both sensors
    // see the ground only 27–60 m away, where the undulating road tilts by
    // tenths of a degree. Medians of per-scan fits were 0.12° off in pitch
    // (sparse) and 2.2 cm in z (figure-eight); the road model (`road.rs`)
    // measured 0.013° / 1.9 mm and 0.002° / 0.3 mm. Held to the targets.
    // And a rolling road (0.4 m over 120 m, seed 7): two in three per-scan
    // fits miss the levelling gate there, which used to flag the vertical
    // as an untrusted lock (pitch 0.43° off, σ 0.46°); the road model gets
    // it to 0.4 mm / 0.011°.
    for (name, path, density, undulation, seed) in [
        ("calsparse", PathKind::Loop, 0.3, 0.15, 4),
        ("calf8", PathKind::FigureEight, 1.0, 0.15, 3),
        ("calrolling", PathKind::Loop, 1.0, 0.4, 7),
    ] {
        let mut o = SimOptions {
            path,
            seed,
            ..SimOptions::default()
        };
        o.scene.density = density;
        o.scene.undulation = undulation;
        let d = drive(name, &o);
        let r = run(d.path(), Method::Full);
        let (_, _, delta) = errors(d.path(), &r);
        eprintln!("{name}: {delta:?}, std {:?}", r.std);
        let ob = r.details.observable;
        // The σ is the road model's own (its jackknife, at least 5 mm /
        // 0.02°). While it was the per-scan fits' spread, the figure-eight's
        // pitch sat at the 0.2° threshold (0.19–0.20°) and was flagged.
        assert!(ob.z && ob.roll && ob.pitch, "{name}: {ob:?}");
        assert!(delta.z.abs() <= 0.02, "{name}: z error {}", delta.z);
        assert!(delta.roll_deg.abs() <= 0.1 && delta.pitch_deg.abs() <= 0.1, "{name}: {delta:?}");
        assert!(
            delta.z.abs() <= 3.0 * r.std.z
                && delta.roll_deg.abs() <= 3.0 * r.std.roll_deg
                && delta.pitch_deg.abs() <= 3.0 * r.std.pitch_deg,
            "{name}: {delta:?} vs {:?}",
            r.std
        );
    }
}

#[test]
fn a_bias_in_the_beam_elevations_never_gives_a_confident_wrong_pitch() {
    // Both sensors report every return 0.15° higher than cast (an off
    // elevation table, as on KITTI's HDL-64): each sees the ground as a
    // shallow cone, which a front or rear view reads as a tilt towards
    // itself, and the relative pitch moves by about twice that. The road
    // both saw is seen through the same bias, so the data cannot say; the
    // σ must (`calibration.elevation_sigma_deg`). Without that term the
    // answer is off beyond 3σ and called converged.
    let d = drive(
        "calelevbias",
        &SimOptions {
            elevation_bias_deg: 0.15,
            ..SimOptions::default()
        },
    );
    let with_sigma = |elevation_sigma_deg: f64| {
        let cfg = CalibrationConfig {
            elevation_sigma_deg,
            ..CalibrationConfig::default()
        };
        run_with(d.path(), &cfg, Method::Full)
    };
    let blind = with_sigma(0.0);
    let (_, _, delta) = errors(d.path(), &blind);
    assert!(
        blind.details.observable.pitch && delta.pitch_deg.abs() > 3.0 * blind.std.pitch_deg,
        "the bias should show as a pitch error beyond the data's σ: {delta:?} vs {:?}",
        blind.std
    );
    let r = with_sigma(CalibrationConfig::default().elevation_sigma_deg);
    let (_, _, delta) = errors(d.path(), &r);
    eprintln!("elevation bias 0.15°: {delta:?}, std {:?}", r.std);
    assert_determined_within_3_sigma(&r, &delta, true);
}

#[test]
fn answer_does_not_depend_on_the_start() {
    let near = run(loop_recording(), Method::Full);
    let mut o = SimOptions::default();
    o.sensors[1].nominal = compose_deg(
        &o.sensors[1].truth,
        &PoseDeg {
            x: 0.8,
            y: -0.6,
            z: 0.05,
            roll_deg: 0.5,
            pitch_deg: -0.5,
            yaw_deg: 10.0,
        },
    );
    let d = drive("calfar", &o);
    let far = run(d.path(), Method::Full);
    assert_eq!(far.status, Status::Converged);
    let (n, f) = (near.extrinsic, far.extrinsic);
    assert!((n.x - f.x).abs() <= 3.0 * near.std.x.hypot(far.std.x), "{n:?} vs {f:?}");
    assert!((n.y - f.y).abs() <= 3.0 * near.std.y.hypot(far.std.y), "{n:?} vs {f:?}");
    assert!(
        (n.yaw_deg - f.yaw_deg).abs() <= 3.0 * near.std.yaw_deg.hypot(far.std.yaw_deg),
        "{n:?} vs {f:?}"
    );
}

#[test]
fn straight_drive_is_insufficient_excitation_with_yaw() {
    let d = drive(
        "calstraight",
        &SimOptions {
            path: PathKind::Straight,
            duration_s: 30.0,
            seed: 1,
            ..SimOptions::default()
        },
    );
    let r = run(d.path(), Method::Full);
    assert_eq!(r.status, Status::InsufficientExcitation, "{:?}", r.details);
    let o = r.details.observable;
    assert!(!o.x && !o.y && o.yaw, "{o:?}");
    let (_, yaw, _) = errors(d.path(), &r);
    assert!(yaw < 0.05, "yaw error {yaw}");
}

#[test]
fn empty_sensor_and_no_overlap_are_errors() {
    let d = drive(
        "calbad",
        &SimOptions {
            duration_s: 3.0,
            ..SimOptions::default()
        },
    );
    // No time overlap: move the rear's scans 100 s later.
    let rear = d.path().join("rear");
    for e in std::fs::read_dir(&rear).unwrap() {
        let p = e.unwrap().path();
        let stamp: u64 = p.file_stem().unwrap().to_str().unwrap().parse().unwrap();
        std::fs::rename(&p, rear.join(format!("{}.bin", stamp + 100_000_000_000))).unwrap();
    }
    let rec = Recording::open(d.path()).unwrap();
    let e = calibrate(&rec, &CalibrationConfig::default(), Method::Full, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("overlap"), "{e}");
    // One sensor empty.
    for e in std::fs::read_dir(&rear).unwrap() {
        std::fs::remove_file(e.unwrap().path()).unwrap();
    }
    let rec = Recording::open(d.path()).unwrap();
    let e = calibrate(&rec, &CalibrationConfig::default(), Method::Full, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("rear"), "{e}");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_selfcal"))
        .args([
            "calibrate",
            d.path().to_str().unwrap(),
            "--out",
            d.path().join("r.json").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(3));
}

/// Three sensors: every target is calibrated against the reference. The
/// left one looks sideways: its planar pose is as good as the rear's, but
/// the ground it sees is the roadside, so z, roll and pitch are flagged
/// rather than reported from a plane the vehicle never drives on.
#[test]
fn three_sensors_each_against_the_reference_and_a_side_mount_flags_its_vertical() {
    let o = SimOptions::default().with_rig(selfcal::sim::Rig::Three, &selfcal::sim::DEFAULT_NOMINAL_ERROR);
    let d = drive("calthree", &o);
    let rec = Recording::open(d.path()).unwrap();
    let res = calibrate(&rec, &CalibrationConfig::default(), Method::Full, &|_| {}).unwrap();
    let gt = rec.ground_truth().unwrap().unwrap();
    assert_eq!(res.iter().map(|r| r.target.as_str()).collect::<Vec<_>>(), ["rear", "left"]);
    for r in &res {
        let truth = gt.extrinsic["front"].to_iso().inverse() * gt.extrinsic[&r.target].to_iso();
        let e = selfcal::eval::calibration_errors(&r.extrinsic.to_iso(), &truth, &[]);
        eprintln!("{}: {:?} planar {:.4} m, {:?}", r.target, r.status, e.planar_m, e.delta);
        let o = r.details.observable;
        assert!(o.x && o.y && o.yaw, "{}: {o:?}", r.target);
        assert!(e.planar_m <= 0.02 && e.delta.yaw_deg.abs() <= 0.05, "{}: {e:?}", r.target);
    }
    assert_eq!(res[0].status, Status::Converged, "{:?}", res[0].details);
    assert_eq!(res[0].details.ground_on_path, (true, true));
    assert_eq!(res[1].status, Status::InsufficientExcitation);
    assert_eq!(res[1].details.ground_on_path, (true, false));
    let o = res[1].details.observable;
    assert!(!o.z && !o.roll && !o.pitch, "{o:?}");
}

/// Real rigs mix models: a 32-beam 120° front at 10 Hz and a 16-beam 360°
/// rear at 20 Hz (twice the scans, other stamps, another field of view).
/// Nothing in the pairs, the clock, the vertical or the refinement may
/// assume the sensors scan alike.
#[test]
fn unlike_sensors_at_unlike_rates_calibrate_as_alike_ones() {
    let mut o = SimOptions::default();
    o.sensors[1].model = Some(selfcal::sim::SensorModel {
        beams: 16,
        elev_max_deg: 15.0,
        elev_min_deg: -15.0,
        fov_deg: 360.0,
        rate_hz: 20.0,
        az_step_deg: 0.2,
    });
    let d = drive("calunlike", &o);
    let rec = Recording::open(d.path()).unwrap();
    assert_eq!((rec.scans[0].len(), rec.scans[1].len()), (600, 1200));
    let r = run(d.path(), Method::Full);
    let (planar, yaw, delta) = errors(d.path(), &r);
    eprintln!("{:?} planar {planar:.4} m, {delta:?}, σ {:?}", r.status, r.std);
    assert_eq!(r.status, Status::Converged, "{:?}", r.details);
    assert!(planar <= 0.01 && yaw <= 0.02, "{delta:?}");
    assert!(
        delta.z.abs() <= 0.02 && delta.roll_deg.abs() <= 0.1 && delta.pitch_deg.abs() <= 0.1,
        "{delta:?}"
    );
    assert_determined_within_3_sigma(&r, &delta, true);
    // The clock is timed from both sensors' yaw increments at their own rates.
    let clock = r.details.clock_offset.expect("the clock is timed");
    assert!(clock.offset_s.abs() <= 0.005 && clock.samples > 500, "{clock:?}");
}

/// Left/right mounts on the loop: the right sensor faces the outside of the
/// block, where the simulated scene has little more than one long wall, and
/// its odometry slips along it. The pair must not converge, and what it
/// still calls determined (yaw, when the pairs that survive pin it) must be
/// right: `degenerate_scene`, or `insufficient_excitation` with only yaw.
#[test]
fn a_sensor_that_sees_one_wall_gives_degenerate_scene() {
    let o = SimOptions::default().with_rig(selfcal::sim::Rig::LeftRight, &selfcal::sim::DEFAULT_NOMINAL_ERROR);
    let d = drive("calleftright", &o);
    let rec = Recording::open(d.path()).unwrap();
    let r = calibrate(&rec, &CalibrationConfig::default(), Method::Full, &|_| {})
        .unwrap()
        .remove(0);
    assert!(
        matches!(r.status, Status::DegenerateScene | Status::InsufficientExcitation),
        "{:?}",
        r.details
    );
    let o = r.details.observable;
    assert!(!(o.x || o.y || o.z || o.roll || o.pitch), "{o:?}");
    if r.status == Status::InsufficientExcitation && o.yaw {
        let (_, yaw, delta) = errors_of(d.path(), &r, "left", "right");
        assert!(yaw <= 3.0 * r.std.yaw_deg, "{delta:?} vs {:?}", r.std);
    }
}

#[test]
fn swept_scans_never_give_a_confident_wrong_lever_arm() {
    // Per-point times, motion during the sweep, seed 9: the rear track
    // turned 0.4 % short in the turns (de-skew with the last scan's
    // velocity lags the yaw rate), and the hand-eye read 11 cm of lever arm
    // from it at a σ of 1.8 cm (6σ, "converged"). The disagreement in
    // rotation enters the σ, and the track's second de-skew pass (with the
    // scan's own velocity) removes most of the lag: converged, within the
    // clean drive's targets (with a margin) and 3σ.
    let o = SimOptions {
        per_point_time: true,
        seed: 9,
        ..SimOptions::default()
    };
    let d = drive("calswept", &o);
    let r = run(d.path(), Method::Full);
    let (_, _, delta) = errors(d.path(), &r);
    eprintln!("swept seed 9: {:?}, {delta:?}, std {:?}", r.details.observable, r.std);
    let o = r.details.observable;
    assert!(
        delta.x.abs() <= 3.0 * r.std.x && delta.y.abs() <= 3.0 * r.std.y,
        "{delta:?} vs {:?}",
        r.std
    );
    assert_eq!(r.status, Status::Converged, "{:?}", r.details);
    // Swept tracks drift about twice the instantaneous ones (limits.md):
    // on the body on its springs this drive's planar error is 2.1 cm.
    assert!(delta.x.hypot(delta.y) <= 0.025, "{delta:?}");
    assert!(
        o.yaw && delta.yaw_deg.abs() <= 0.05 && delta.yaw_deg.abs() <= 3.0 * r.std.yaw_deg,
        "{delta:?}"
    );
}

#[test]
fn a_front_track_that_slips_gets_a_sigma_that_covers_its_yaw() {
    // Sparse suburb, seed 43: the front track slips for seconds (8.6 %
    // drift) on pairs the rotation gate passes, and the information
    // matrix counted their errors as independent: yaw 0.096° off at σ
    // 0.030° (3.2σ, "converged"). The block jackknife widens the σ to
    // 0.051°. Every determined planar DoF within 3σ, and the sparse
    // targets held.
    let mut o = common::rigid_classic(SimOptions {
        seed: 43,
        ..SimOptions::default()
    });
    o.scene.density = 0.3;
    let d = drive("calslip", &o);
    let r = run(d.path(), Method::Full);
    let (planar, yaw, delta) = errors(d.path(), &r);
    eprintln!("sparse seed 43: {:?}, {delta:?}, std {:?}", r.status, r.std);
    let ob = r.details.observable;
    for (determined, e, s) in [
        (ob.x, delta.x, r.std.x),
        (ob.y, delta.y, r.std.y),
        (ob.yaw, delta.yaw_deg, r.std.yaw_deg),
    ] {
        assert!(!determined || e.abs() <= 3.0 * s, "{e} vs σ {s}: {delta:?} vs {:?}", r.std);
    }
    assert!(planar <= 0.05 && yaw <= 0.2, "{delta:?}");
}

#[test]
fn a_reference_track_lost_in_open_land_gives_no_confident_vertical() {
    // A slow figure-eight (3 m/s, 12 m loops): the scene's clearance
    // leaves the loops nearly empty, and the front's track registers on a
    // few dozen points. A road model that took the body's attitude from
    // the road under the wheels, laid along that track, put the pitch
    // 0.46° off at a σ of 0.14° ("determined"). Whatever the pair calls
    // determined must be within 3σ.
    let o = common::rigid_classic(SimOptions {
        speed: 3.0,
        path: PathKind::FigureEight,
        ..SimOptions::default()
    });
    let d = drive("callost", &o);
    let r = run(d.path(), Method::Full);
    let (_, _, delta) = errors(d.path(), &r);
    eprintln!("slow figure-eight: {:?}, {delta:?}, std {:?}", r.details.observable, r.std);
    assert_determined_within_3_sigma(&r, &delta, true);
}

#[test]
fn a_refinement_refused_as_inconsistent_widens_what_it_disagrees_on() {
    // Left/right roof-edge LiDARs pitched 10° outward, toward the road
    // beside the car: each sees the ground to 28 m and little of the
    // block, and the right track is poor in the turns. The hand-eye put x
    // 22 cm off at σ 4.5 cm; the refinement, 1.5 cm off, was refused at d² 21
    // and x was reported as determined. Now what is reported determined is
    // within 3σ, and x is not among it.
    let mut sensors = selfcal::sim::Rig::LeftRight.sensors();
    for s in sensors.iter_mut() {
        s.truth.pitch_deg += 10.0;
        s.nominal = s.truth;
    }
    let o = SimOptions::default().with_sensors(sensors, &selfcal::sim::DEFAULT_NOMINAL_ERROR);
    let d = drive("calpitchedlr", &o);
    let rec = Recording::open(d.path()).unwrap();
    let r = calibrate(&rec, &CalibrationConfig::default(), Method::Full, &|_| {})
        .unwrap()
        .remove(0);
    let (_, _, delta) = errors_of(d.path(), &r, "left", "right");
    eprintln!(
        "pitched left/right: {:?} {:?}, {delta:?}, std {:?}",
        r.status, r.details.observable, r.std
    );
    assert_ne!(r.status, Status::Converged, "{:?}", r.details);
    assert_determined_within_3_sigma(&r, &delta, false);
}

#[test]
fn a_late_clock_is_measured_from_the_rotations_and_corrected() {
    // The rear's scans stamped 20 ms late (an unsynchronised clock, a
    // driver's latency). Pairing poses by stamp put the rear where the
    // front was 20 ms later: x 15 cm off at 8 m/s, "converged". The two
    // tracks' yaw increments give the offset; corrected, the clean loop's
    // targets hold.
    let mut o = common::rigid_classic(SimOptions::default());
    o.sensors[1].clock_error_s = 0.02;
    let d = drive("calclock", &o);
    let r = run(d.path(), Method::Full);
    let (planar, yaw, delta) = errors(d.path(), &r);
    let c = r.details.clock_offset.expect("clock offset");
    eprintln!("rear 20 ms late: {c:?}, {delta:?}, std {:?}", r.std);
    assert!(c.applied && (c.offset_s - 0.02).abs() < 1e-3 && c.std_s < 2e-3, "{c:?}");
    assert_eq!(r.status, Status::Converged, "{:?}", r.details);
    assert!(planar <= 0.01 && yaw <= 0.02, "{delta:?}");
    assert!(
        delta.x.abs() <= 3.0 * r.std.x && delta.y.abs() <= 3.0 * r.std.y,
        "{delta:?} vs {:?}",
        r.std
    );
}
