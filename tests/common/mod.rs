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
