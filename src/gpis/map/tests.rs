use super::*;

/// BEV points of a square room seen from `at` (map frame = sensor frame at identity).
fn room(at: Vector2<f64>, half: f64, step: f64) -> Vec<BevPoint> {
    let mut v = Vec::new();
    let n = (2.0 * half / step) as i32;
    for i in 0..=n {
        let s = -half + i as f64 * step;
        for p in [
            Vector2::new(s, half),
            Vector2::new(s, -half),
            Vector2::new(half, s),
            Vector2::new(-half, s),
        ] {
            v.push(BevPoint { p: p - at, count: 1 });
        }
    }
    v
}

#[test]
fn field_of_a_room_is_zero_on_walls() {
    let mut m = GpisMap::new(MapConfig::default());
    m.integrate(&room(Vector2::zeros(), 5.0, 0.05), &Se2::IDENTITY);
    let mut s = Vec::new();
    for x in [-3.0, -1.1, 0.0, 2.2, 4.0] {
        let q = m.query(&Vector2::new(x, 5.0), &mut s).expect("wall is known");
        assert!(q.f.abs() < 0.01, "f on wall at x={x}: {}", q.f);
        assert!(q.grad.normalize().dot(&Vector2::new(0.0, -1.0)) > 0.999);
        let inside = m.query(&Vector2::new(x, 4.8), &mut s).unwrap();
        assert!((inside.f - 0.2).abs() < 0.03, "f 0.2 m inside: {}", inside.f);
    }
    assert!(m.query(&Vector2::new(0.0, 0.0), &mut s).is_none(), "room centre is unknown");
}

/// A corridor of two walls (y = ±6 m) seen from the origin looking
/// along +x, rays every 0.5° with 0.1 m range noise, four returns per
/// ray (beams at different heights), thinned by the preprocessor's
/// voxel grid and so handed over in its order (x, then y).
fn noisy_corridor(rng: &mut crate::rng::Rng) -> Vec<BevPoint> {
    let mut flat = Vec::new();
    for i in 0..=240 {
        let a = (60.0 - i as f64 * 0.5).to_radians();
        let d = Vector2::new(a.cos(), a.sin());
        if d.y.abs() < 0.2 {
            continue;
        }
        let r = 6.0 / d.y.abs();
        for _ in 0..4 {
            flat.push(d * (r + 0.1 * rng.normal()));
        }
    }
    let (mut keys, mut out) = (Vec::new(), Vec::new());
    crate::preprocess::bev::voxel_downsample(&flat, 0.15, &mut keys, &mut out);
    out
}

#[test]
fn the_map_does_not_depend_on_the_order_of_the_points() {
    // Fusion is first come, first served; fed in the voxel grid's
    // order, the founders of a noisy wall were the returns nearest one
    // side of it (the sideways shift this caused, 6–15 mm on a rear
    // sensor, needs a whole simulated drive to show: README,
    // Calibration). The same scans in reverse must give the same map.
    for seed in 0..4 {
        let mut rng = crate::rng::Rng::new(seed);
        let (mut a, mut b) = (GpisMap::new(MapConfig::default()), GpisMap::new(MapConfig::default()));
        // Moving away from what it sees, as a rear sensor does.
        for k in 0..6 {
            let pose = Se2::new(-0.8 * k as f64, 0.0, 0.0);
            let scan = noisy_corridor(&mut rng);
            a.integrate(&scan, &pose);
            let rev: Vec<BevPoint> = scan.iter().rev().copied().collect();
            b.integrate(&rev, &pose);
        }
        let key = |m: &GpisMap| {
            let mut v: Vec<(f64, f64)> = m.surface_points(1.0, 1).iter().map(|s| (s.p.x, s.p.y)).collect();
            v.sort_by(|p, q| p.0.total_cmp(&q.0).then(p.1.total_cmp(&q.1)));
            v
        };
        let (ka, kb) = (key(&a), key(&b));
        assert!(ka.len() > 200, "seed {seed}: only {} surface points", ka.len());
        assert_eq!(ka, kb, "seed {seed}: the map depends on the order of the points");
    }
}

#[test]
fn pool_is_bounded_and_evicts_by_distance() {
    let cfg = MapConfig {
        max_cells: 300,
        keep_radius_m: 30.0,
        ..MapConfig::default()
    };
    let mut m = GpisMap::new(cfg);
    // Drive along a corridor of two walls for 200 m.
    for k in 0..100 {
        let x0 = k as f64 * 2.0;
        let mut v = Vec::new();
        for i in 0..200 {
            let x = -20.0 + i as f64 * 0.1;
            v.push(BevPoint {
                p: Vector2::new(x, 3.0),
                count: 1,
            });
            v.push(BevPoint {
                p: Vector2::new(x, -3.0),
                count: 1,
            });
        }
        m.integrate(&v, &Se2::new(x0, 0.0, 0.0));
        let st = m.stats();
        assert!(st.cells <= 300, "pool exceeded: {}", st.cells);
        for &ci in m.index.values() {
            let c = m.centre(m.cells[ci as usize].key);
            assert!((c - Vector2::new(x0, 0.0)).norm() <= 30.0 + 1.0);
        }
    }
    assert!(m.stats().evicted > 0);
    let mut s = Vec::new();
    // Near the vehicle the field still exists, far behind it is gone.
    assert!(m.query(&Vector2::new(198.0, 3.0), &mut s).is_some());
    assert!(m.query(&Vector2::new(20.0, 3.0), &mut s).is_none());
}
