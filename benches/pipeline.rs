//! Per-scan cost of the sensor pipeline (preprocess + odometry + amortised
//! map update), on simulated 32-beam scans and on the real 120k-point scans
//! of `shared/data/kitti-straight-22`; the simulated scans also with
//! per-point times (de-skewed). Run: `cargo bench --bench pipeline`.

use criterion::{criterion_group, criterion_main, Criterion};
use selfcal::geometry::PoseDeg;
use selfcal::recording::import::{list_source, read_source_file, SourceKind};
use selfcal::scan::Point;
use selfcal::sim::{render_scan, rng::Rng, SimOptions, World};
use selfcal::track::{SensorTrack, TrackConfig};
use std::time::{Duration, Instant};

/// Times `track.process` on scans in sequence, restarting the track (outside
/// the timed region) when the sequence ends. The first `warm` scans of each
/// pass build the map and are not timed.
fn bench_sequence(c: &mut Criterion, name: &str, scans: &[(u64, Vec<Point>)], nominal: PoseDeg, warm: usize) {
    let mut track = SensorTrack::new("bench", &nominal, TrackConfig::default());
    let mut next = 0usize;
    let restart = |track: &mut SensorTrack, next: &mut usize| {
        *track = SensorTrack::new("bench", &nominal, TrackConfig::default());
        for (st, p) in &scans[..warm] {
            let _ = track.process(*st, p);
        }
        *next = warm;
    };
    restart(&mut track, &mut next);
    c.bench_function(name, |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                if next >= scans.len() {
                    restart(&mut track, &mut next);
                }
                let (st, p) = &scans[next];
                let t0 = Instant::now();
                let _ = std::hint::black_box(track.process(*st, p));
                total += t0.elapsed();
                next += 1;
            }
            total
        })
    });
}

/// Simulated 32-beam scans of the default loop; `swept` gives the points
/// their sweep times, so the track de-skews them (and runs its second pass).
fn sim32_scans(swept: bool) -> (SimOptions, Vec<(u64, Vec<Point>)>) {
    let o = SimOptions {
        per_point_time: swept,
        ..SimOptions::default()
    };
    let world = World::new(&o);
    let scans = (0..300)
        .map(|i| {
            let t = i as f64 * 0.1;
            let mut pts = Vec::new();
            render_scan(&o, &world, 0, t, &mut Rng::new(i), &mut pts);
            (selfcal::sim::stamp_ns(t), pts)
        })
        .collect();
    (o, scans)
}

fn sim32(c: &mut Criterion) {
    for swept in [false, true] {
        let (o, scans) = sim32_scans(swept);
        let n = scans.iter().map(|s| s.1.len()).sum::<usize>() / scans.len();
        eprintln!("sim32: {n} points per scan on average");
        let name = format!("track/sim32_{}k{}", n / 1000, if swept { "_swept" } else { "" });
        bench_sequence(c, &name, &scans, o.sensors[0].nominal, 20);
    }
}

fn kitti(c: &mut Criterion) {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/kitti-straight-22");
    let Ok(files) = list_source(SourceKind::Pcd, &dir) else {
        eprintln!("kitti: {} not found, skipped", dir.display());
        return;
    };
    let scans: Vec<(u64, Vec<Point>)> = files
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let mut pts = Vec::new();
            read_source_file(SourceKind::Pcd, f, &mut pts).unwrap();
            (1_000_000_000 + i as u64 * 100_000_000, pts)
        })
        .collect();
    let n = scans.iter().map(|s| s.1.len()).sum::<usize>() / scans.len();
    bench_sequence(
        c,
        &format!("track/kitti_{}k", n / 1000),
        &scans,
        PoseDeg {
            z: 1.73,
            ..Default::default()
        },
        2,
    );
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(Duration::from_secs(8));
    targets = sim32, kitti
}
criterion_main!(benches);
