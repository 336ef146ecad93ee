//! Odometry accuracy on the project's own simulated 60 s urban loop
//! (32 beams, 120° FoV), against the targets.

mod common;

use selfcal::eval::{odometry_errors, OdometryErrors};
use selfcal::recording::{tum, Recording};
use selfcal::sim::{simulate, SimOptions};

/// Simulates `o` and returns each sensor's odometry errors against its truth.
fn drive_errors(tag: &str, o: &SimOptions, sensors: &[&str]) -> Vec<OdometryErrors> {
    let dir = common::TempDir::new(tag);
    simulate(o, dir.path()).unwrap();
    let rec = Recording::open(dir.path()).unwrap();
    sensors
        .iter()
        .map(|s| {
            let est = common::run_odometry(&rec, s);
            let gt = tum::read(&dir.path().join(format!("{s}.tum"))).unwrap();
            odometry_errors(&est, &gt)
        })
        .collect()
}

fn check(noise: f64, seed: u64, sensors: &[&str], max_trans_pct: f64, max_rot: f64, max_yaw_1s: Option<f64>) {
    let o = SimOptions {
        seed,
        range_noise: noise,
        ..SimOptions::default()
    };
    for (s, e) in sensors.iter().zip(drive_errors(&format!("odo{seed}"), &o, sensors)) {
        eprintln!("noise {noise} {s}: {e:?}");
        assert!(e.segments > 400, "{e:?}");
        assert!(
            e.trans_pct <= max_trans_pct,
            "{s}: relative translation {:.3} % > {max_trans_pct}",
            e.trans_pct
        );
        assert!(
            e.rot_deg_per_100m <= max_rot,
            "{s}: rotation {:.3} deg/100 m > {max_rot}",
            e.rot_deg_per_100m
        );
        if let Some(m) = max_yaw_1s {
            assert!(e.yaw_rms_1s_deg <= m, "{s}: 1 s yaw RMS {:.4} deg > {m}", e.yaw_rms_1s_deg);
        }
    }
}

#[test]
fn clean_loop_meets_targets() {
    // Targets: ≤ 0.3 %, ≤ 0.1 deg/100 m, ≤ 0.02 deg RMS over 1 s.
    check(0.0, 1, &["front", "rear"], 0.3, 0.1, Some(0.02));
}

#[test]
fn noisy_loop_meets_target() {
    // Target with 0.05 m range noise: ≤ 0.6 %.
    check(0.05, 2, &["front", "rear"], 0.6, 0.3, None);
}

#[test]
fn a_slow_sparse_drive_does_not_slide_along_what_it_sees() {
    // At 3 m/s through a suburb of density 0.15 (a 180 m loop, 4.5 m
    // corners) the front sees little but a few facades and trees for
    // seconds. Held only by the constant-velocity prediction, its track
    // slides (33 % drift over 10–100 m segments, 14° yaw RMS over 1 s with
    // `kinematic.enabled = false`); the vehicle's learned no-sideways-slip
    // prior holds it (0.8 %, 0.5°).
    // The first simulator's rigid vehicle: on a body on its springs the
    // same drive's front drifts 4.9 % (limits.md).
    let mut o = common::rigid_classic(SimOptions {
        speed: 3.0,
        ..SimOptions::default()
    });
    o.scene.density = 0.15;
    let e = drive_errors("odoslow", &o, &["front"])[0];
    eprintln!("slow front: {e:?}");
    assert!(e.segments > 300, "{e:?}");
    assert!(e.trans_pct <= 3.0, "relative translation {:.3} %", e.trans_pct);
    assert!(e.yaw_rms_1s_deg <= 1.5, "1 s yaw RMS {:.3}°", e.yaw_rms_1s_deg);
}

#[test]
fn a_fast_narrow_sensor_learns_its_lever_from_turns_not_from_noise() {
    // A 70° rear at 20 Hz sees almost nothing for the drive's first
    // seconds. Learning the vehicle's kinematics from single 50 ms steps,
    // the registration's yaw noise read as turns, and the fit took a lever
    // of −18 m (the true one: 1.2 m) before the first corner, where the
    // prior then held the track sideways: 46 % drift. Learned over spans
    // of a 10 Hz step (`LEARN_SPAN_S`): 1.0 %, as at 10 Hz (1.3 %).
    let mut o = SimOptions {
        seed: 304,
        ..SimOptions::default()
    };
    o.scene.density = 0.5;
    o.sensors[1].model = Some(selfcal::sim::SensorModel {
        fov_deg: 70.0,
        rate_hz: 20.0,
        ..o.model(1)
    });
    let e = drive_errors("odofast", &o, &["rear"])[0];
    eprintln!("20 Hz 70° rear: {e:?}");
    assert!(e.segments > 800, "{e:?}");
    assert!(e.trans_pct <= 3.0, "relative translation {:.3} %", e.trans_pct);
    assert!(e.yaw_rms_1s_deg <= 3.0, "1 s yaw RMS {:.3}°", e.yaw_rms_1s_deg);
}

#[test]
fn a_pitched_sensor_is_reported_in_its_levelled_frame() {
    // The rear pitched 8° (a LiDAR tilted toward the road), 30 s with the
    // loop's first turn. The track is planar in the ground-levelled frame;
    // written in its first sensor frame, the motion after the turn ran along
    // a tilted axis and its planar part read short by 1 − cos 8° (1 %) and
    // off in heading (0.97 %, 0.35° RMS over 1 s). In the levelled frame:
    // 0.05 %, 0.03° (the truth's heading of a sensor tilted on a sloped
    // road is itself off by a few hundredths of a degree, hence 0.05°).
    // On the rigid vehicle: on a body on its springs a pitched sensor's
    // heading (the yaw of its Euler angles) moves with the body's roll, by
    // sin 8° of it, which no planar track has; the 3-D errors measure that.
    let mut o = common::rigid_classic(SimOptions {
        duration_s: 30.0,
        ..SimOptions::default()
    });
    o.sensors[1].truth.pitch_deg = 8.0;
    o.sensors[1].nominal.pitch_deg = 8.0;
    let e = drive_errors("odotilt", &o, &["rear"])[0];
    eprintln!("pitched rear: {e:?}");
    assert!(e.segments > 100, "{e:?}");
    assert!(e.trans_pct <= 0.3, "relative translation {:.3} %", e.trans_pct);
    assert!(e.yaw_rms_1s_deg <= 0.05, "1 s yaw RMS {:.4}°", e.yaw_rms_1s_deg);
}
