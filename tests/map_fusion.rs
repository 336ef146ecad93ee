//! The map's fusion must not move noisy surfaces: clean scans registered
//! on a map built from the *true* poses out of scans with 0.1 m range
//! noise, by a backward-looking sensor on a straight road. While the map
//! fused each scan in the voxel grid's order (first come, first served),
//! the founders of a noisy wall were the returns nearest one side of it and
//! these registrations landed 19 mm to the sensor's right (seed 6; 6–15 mm
//! for the rig's rear sensor over four 60 s scenes): the odometry carried
//! it on as a 0.05° crab, and the hand-eye as a 0.07° yaw bias.

use selfcal::geometry::se2_of_iso;
use selfcal::gpis::map::{GpisMap, MapConfig};
use selfcal::odometry::{register, OdometryConfig};
use selfcal::preprocess::ground::GroundEstimate;
use selfcal::preprocess::{PreprocessConfig, Preprocessed, Preprocessor};
use selfcal::sim::{render_scan, rng::Rng, trajectory::PathKind, SimOptions, World};

/// Mean lateral error (m, sensor frame) of clean scans registered from the
/// truth on a noisy map built at the true poses, one map scan per second.
fn mean_lateral_error(seed: u64) -> (f64, usize) {
    let mut noisy = SimOptions {
        seed,
        range_noise: 0.1,
        path: PathKind::Straight,
        duration_s: 30.0,
        ..SimOptions::default()
    };
    // Flat road and a level mount: the map is the only thing under test.
    noisy.scene.slope = 0.0;
    noisy.scene.undulation = 0.0;
    let rear = 1;
    noisy.sensors[rear].truth.roll_deg = 0.0;
    noisy.sensors[rear].truth.pitch_deg = 0.0;
    noisy.sensors[rear].truth.yaw_deg = 180.0;
    let clean = SimOptions {
        range_noise: 0.0,
        ..noisy.clone()
    };
    let world = World::new(&noisy);
    let mount = noisy.sensors[rear].truth;
    let level = GroundEstimate::prior(mount.z, 0.0, 0.0);
    let mut pre = Preprocessor::new(PreprocessConfig::default());
    let mut map = GpisMap::new(MapConfig::default());
    let cfg = OdometryConfig::default();
    let (mut rng, mut pts, mut out, mut q) = (Rng::new(seed), Vec::new(), Preprocessed::default(), Vec::new());
    let (mut sum, mut n) = (0.0, 0);
    let scans = (noisy.duration_s * noisy.rate_hz) as usize;
    for k in 0..scans {
        let t = k as f64 / noisy.rate_hz;
        let truth = se2_of_iso(&(world.vehicle(t) * mount.to_iso()));
        let map_scan = k % 10 == 0;
        render_scan(if map_scan { &noisy } else { &clean }, &world, rear, t, &mut rng, &mut pts);
        pre.run(&pts, &level, &level, None, &mut out).unwrap();
        if map_scan {
            map.integrate(&out.bev, &truth);
        } else if k > 50 {
            let r = register(&map, &out.bev, truth, truth, 0.0, None, &cfg, &mut q).expect("registers");
            sum += truth.inverse().compose(&r.pose).y;
            n += 1;
        }
    }
    (sum / n as f64, n)
}

#[test]
fn noisy_walls_stay_where_they_are() {
    for seed in [6, 13] {
        let (ey, n) = mean_lateral_error(seed);
        eprintln!("seed {seed}: mean lateral error {:+.2} mm over {n} scans", 1e3 * ey);
        // Measured: +0.7 / +1.3 mm (−19 mm on seed 6 with the old order);
        // the per-scan scatter is ~8 mm, so 4 mm is > 5σ of a 225-scan mean.
        assert!(ey.abs() < 4e-3, "seed {seed}: registrations {:+.1} mm sideways", 1e3 * ey);
    }
}
