//! The drive written as a recording: its scans rendered in parallel, its
//! ground truth, and each sensor's true trajectory in TUM.

use super::*;

/// Simulates a drive and writes it as a recording in `dir`.
pub fn simulate(o: &SimOptions, dir: &FsPath) -> Result<SimReport> {
    simulate_reporting(o, dir, &|_, _| {})
}

/// `simulate`, telling `progress(scans written, scans)` as the workers go.
pub fn simulate_reporting(o: &SimOptions, dir: &FsPath, progress: &(dyn Fn(u64, u64) + Sync)) -> Result<SimReport> {
    let world = World::new(o);
    let mut fields = vec![Field::X, Field::Y, Field::Z, Field::Intensity, Field::Ring];
    if o.per_point_time {
        fields.push(Field::T);
    }
    let meta = RecordingMeta {
        format: 1,
        reference: o.sensors[0].name.clone(),
        sensors: o
            .sensors
            .iter()
            .map(|s| SensorMeta {
                name: s.name.clone(),
                fields: fields.clone(),
                nominal: s.nominal,
            })
            .collect(),
    };
    let writer = RecordingWriter::create(dir, meta)?;
    write_truth(o, &writer)?;
    let nscan: Vec<usize> = (0..o.sensors.len()).map(|si| o.scan_count(si)).collect();
    let points = render_scans(o, &world, &writer, &fields, &nscan, progress)?;
    write_trajectories(o, &world, dir, &nscan)?;
    Ok(SimReport {
        scans: nscan,
        points,
        path_length: world.path.length(),
    })
}

/// The true extrinsics, and the last sensor's change if there is one.
fn write_truth(o: &SimOptions, writer: &RecordingWriter) -> Result<()> {
    let mut gt = GroundTruth::default();
    for s in &o.sensors {
        gt.extrinsic.insert(s.name.clone(), s.truth);
    }
    if let Some((at, _)) = o.change {
        let last = o.sensors.len() - 1;
        let ch = ExtrinsicChange {
            at_ns: START_NS + (at * 1e9) as u64,
            extrinsic: truth_at(o, last, at),
        };
        gt.change.insert(o.sensors[last].name.clone(), vec![ch]);
    }
    writer.write_ground_truth(&gt)
}

/// Every scan ray-cast and written; the points written.
fn render_scans(
    o: &SimOptions,
    world: &World,
    writer: &RecordingWriter,
    fields: &[Field],
    nscan: &[usize],
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<u64> {
    let most = nscan.iter().copied().max().unwrap_or(0);
    // Interleaved by scan index, so that a drive whose sensors all scan
    // alike draws the same noise streams (`Rng::fork` by job) as before
    // sensors had models of their own.
    let jobs: Vec<(usize, usize)> = (0..most)
        .flat_map(|i| (0..o.sensors.len()).map(move |s| (i, s)))
        .filter(|&(i, s)| i < nscan[s])
        .collect();
    let done = std::sync::atomic::AtomicU64::new(0);
    let workers = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).min(8);
    let results: Vec<Result<u64>> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                let (jobs, done) = (&jobs, &done);
                sc.spawn(move || -> Result<u64> {
                    let (mut pts, mut buf, mut n) = (Vec::new(), Vec::new(), 0u64);
                    for (k, &(i, si)) in jobs.iter().enumerate().skip(w).step_by(workers) {
                        let t = i as f64 / o.model(si).rate_hz + o.sensors[si].stamp_offset_s;
                        let mut rng = Rng::fork(o.seed, k as u64);
                        render_scan(o, world, si, t, &mut rng, &mut pts);
                        encode_points(&pts, fields, &mut buf);
                        let stamp = stamp_ns(t + o.sensors[si].clock_error_s);
                        let p = writer.dir().join(&o.sensors[si].name).join(format!("{stamp}.bin"));
                        std::fs::write(&p, &buf).map_err(|e| crate::error::Error::io(&p, e))?;
                        n += pts.len() as u64;
                        progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1, jobs.len() as u64);
                    }
                    Ok(n)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(crate::error::Error::Internal("a simulation worker panicked".into())))
            })
            .collect()
    });
    let mut points = 0;
    for r in results {
        points += r?;
    }
    Ok(points)
}

/// Each sensor's true trajectory (`<sensor>.tum`), at its scan stamps.
fn write_trajectories(o: &SimOptions, world: &World, dir: &FsPath, nscan: &[usize]) -> Result<()> {
    for (si, s) in o.sensors.iter().enumerate() {
        let poses: Vec<tum::TimedPose> = (0..nscan[si])
            .map(|i| {
                let t = i as f64 / o.model(si).rate_hz + s.stamp_offset_s;
                (
                    stamp_ns(t + s.clock_error_s) as f64 * 1e-9,
                    world.vehicle(t) * truth_at(o, si, t).to_iso(),
                )
            })
            .collect();
        tum::write(&dir.join(format!("{}.tum", s.name)), &poses)?;
    }
    Ok(())
}
