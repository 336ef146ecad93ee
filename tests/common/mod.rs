//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// A directory removed when dropped.
pub struct TempDir(pub PathBuf);

impl TempDir {
    /// A fresh, unique directory under the system temp dir.
    pub fn new(tag: &str) -> TempDir {
        let p = std::env::temp_dir().join(format!("selfcal-test-{tag}-{}-{}", std::process::id(), unique()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }

    /// The path.
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A directory shared by every test of a binary, removed when the test
/// process exits. A `static` is never dropped, so a `TempDir` in one would
/// leave its files behind on every run (366 MB for the simulated loop).
pub fn shared_temp_dir(tag: &str) -> &'static Path {
    static DIRS: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());
    extern "C" fn remove_all() {
        if let Ok(dirs) = DIRS.lock() {
            for d in dirs.iter() {
                let _ = std::fs::remove_dir_all(d);
            }
        }
    }
    let d = std::mem::ManuallyDrop::new(TempDir::new(tag)).0.clone();
    let mut dirs = DIRS.lock().unwrap();
    if dirs.is_empty() {
        // SAFETY: registers a plain `extern "C"` function, which only
        // touches a static; libtest exits through `exit(3)`, which runs it.
        assert_eq!(unsafe { libc::atexit(remove_all) }, 0, "atexit");
    }
    dirs.push(d.clone());
    Box::leak(d.into_boxed_path())
}

fn unique() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::Relaxed)
        ^ (std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos() as u64)
}

/// The shared test data folder (`../shared/data` beside the checkout).
pub fn shared_data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data")
}

/// The real-data folder `name` of `../shared/data`, or None, with a one-line
/// skip message, on a clone of the repository alone (CI has it).
pub fn shared_data_dir(name: &str) -> Option<PathBuf> {
    let d = shared_data().join(name);
    if d.is_dir() {
        Some(d)
    } else {
        eprintln!("skipped: {} is not here (real data beside the checkout)", d.display());
        None
    }
}

/// Runs one sensor of a recording through a `SensorTrack`, returning TUM poses.
pub fn run_odometry(rec: &selfcal::recording::Recording, sensor: &str) -> Vec<selfcal::recording::tum::TimedPose> {
    use selfcal::track::{SensorTrack, TrackConfig};
    let si = rec.meta.sensor_index(sensor).unwrap();
    let mut tr = SensorTrack::new(sensor, &rec.meta.sensors[si].nominal, TrackConfig::default());
    let mut pts = Vec::new();
    let mut out = Vec::new();
    for s in &rec.scans[si] {
        rec.read_scan_into(si, s, &mut pts).unwrap();
        let u = tr.process(s.stamp_ns, &pts).unwrap();
        out.push((s.stamp_ns as f64 * 1e-9, tr.pose3d(&u)));
    }
    out
}

/// `o` in the first simulator's world: a rigid vehicle on one sinusoid of
/// road, at one speed through the corners. A test whose scenario was found there (a track that slips, a
/// lock that walks, a clock timed from the yaw increments) keeps it; the
/// suspension's effect on the same DoF is measured by
/// `benches/suspension.sh` and the tests of the default world.
pub fn rigid_classic(mut o: selfcal::sim::SimOptions) -> selfcal::sim::SimOptions {
    o.body.rigid = true;
    o.scene.road = selfcal::sim::ground::RoadKind::Classic;
    o.scene.undulation = 0.15;
    o.max_lateral_accel = 0.0;
    o
}

/// Runs `python3 ARGS`: its stdout, or None (with a message naming what is
/// missing) where it fails. CI installs python/requirements.txt and sets
/// SELFCAL_REQUIRE_PYTHON, so there a failure fails the test.
pub fn python(args: &[&str], needs: &str) -> Option<String> {
    let out = std::process::Command::new("python3").args(args).output();
    match out {
        Ok(o) if o.status.success() => Some(String::from_utf8_lossy(&o.stdout).into_owned()),
        other => {
            assert!(
                std::env::var_os("SELFCAL_REQUIRE_PYTHON").is_none(),
                "python3 {args:?} failed: {other:?}"
            );
            eprintln!("skipped: python3 with {needs} is not here (pip install -r python/requirements.txt): {other:?}");
            None
        }
    }
}
