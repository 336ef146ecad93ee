//! The TOML configuration (`config/selfcal.toml`). Every section has
//! defaults; unknown keys are errors (a typo must not silently fall back to
//! a default on a vehicle), and range checks name the key.

use crate::calibrate::CalibrationConfig;
use crate::daemon::{default_sensors, DaemonConfig, SensorConfig};
use crate::error::{Error, Result};
use crate::ipc::IpcConfig;
use crate::monitor::MonitorConfig;
use serde::Deserialize;
use std::path::Path;

/// The whole file.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Per-sensor pipeline and calibration settings (offline and daemon).
    pub calibration: CalibrationConfig,
    /// The daemon's sliding-window drift monitor.
    pub monitor: MonitorConfig,
    /// The daemon.
    pub daemon: DaemonConfig,
    /// Shared-memory services.
    pub ipc: IpcConfig,
    /// The vehicle's LiDARs; the first is the reference.
    pub sensors: Vec<SensorConfig>,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            calibration: CalibrationConfig::default(),
            monitor: MonitorConfig::default(),
            daemon: DaemonConfig::default(),
            ipc: IpcConfig::default(),
            sensors: default_sensors(),
        }
    }
}

impl Config {
    /// Parses and validates TOML text; `path` names the file in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Config> {
        let c: Config = toml::from_str(text).map_err(|e| Error::format(path, e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// Reads and validates a file.
    pub fn load(path: &Path) -> Result<Config> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Config::parse(&text, path)
    }

    /// Range checks, naming the key.
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, msg: &str| {
            Err(Error::Config {
                key: key.into(),
                msg: msg.into(),
            })
        };
        let t = &self.calibration.track;
        let pos = [
            ("calibration.track.map_update_interval_s", t.map_update_interval_s),
            ("calibration.track.map.cell_m", t.map.cell_m),
            ("calibration.track.map.min_spacing_m", t.map.min_spacing_m),
            ("calibration.track.map.kernel_radius_m", t.map.kernel_radius_m),
            ("calibration.track.map.keep_radius_m", t.map.keep_radius_m),
            ("calibration.track.preprocess.voxel_m", t.preprocess.voxel_m),
            ("calibration.track.preprocess.max_range_m", t.preprocess.max_range_m as f64),
            ("calibration.track.odometry.robust_m", t.odometry.robust_m),
            ("calibration.track.odometry.regate_m", t.odometry.regate_m),
            ("calibration.pairs.interval_s", self.calibration.pairs.interval_s),
            ("calibration.pairs.step_s", self.calibration.pairs.step_s),
            ("calibration.clock.max_offset_s", self.calibration.clock.max_offset_s),
            ("calibration.clock.interval_s", self.calibration.clock.interval_s),
            ("calibration.clock.significance", self.calibration.clock.significance),
            ("calibration.clock.min_offset_s", self.calibration.clock.min_offset_s),
            ("calibration.refine.gate_m", self.calibration.refine.gate_m),
            ("calibration.refine.chi2_accept", self.calibration.refine.chi2_accept),
            ("calibration.refine.scan_interval_s", self.calibration.refine.scan_interval_s),
            ("calibration.refine.max_scan_sigma_m", self.calibration.refine.max_scan_sigma_m),
            ("calibration.refine.batch_s", self.calibration.refine.batch_s),
            ("calibration.refine.huber", self.calibration.refine.huber),
            ("monitor.window_s", self.monitor.window_s),
            ("monitor.decision_period_s", self.monitor.decision_period_s),
            ("monitor.drift.false_alarm_rate", self.monitor.drift.false_alarm_rate),
            ("daemon.sensor_timeout_s", self.daemon.sensor_timeout_s),
            ("daemon.estimate_period_s", self.daemon.estimate_period_s),
            ("daemon.refit_period_s", self.daemon.refit_period_s),
            ("daemon.state_period_s", self.daemon.state_period_s),
            ("daemon.realert_period_s", self.daemon.realert_period_s),
        ];
        for (k, v) in pos {
            if !(v > 0.0 && v.is_finite()) {
                return bad(k, "must be a positive number");
            }
        }
        if self.calibration.clock.max_offset_s > 1.0 {
            // The search is a 1 ms grid: a second each way is 2,000 costs.
            return bad("calibration.clock.max_offset_s", "must be at most 1 s");
        }
        if t.map.max_cells < 16 {
            return bad("calibration.track.map.max_cells", "must be at least 16");
        }
        if t.map.kernel_radius_m < 6.0 * t.map.cell_m {
            return bad(
                "calibration.track.map.kernel_radius_m",
                "must exceed twice a GP's support (6 cells)",
            );
        }
        let fc = self.calibration.refine.facing_cos;
        if !(-1.0..1.0).contains(&fc) {
            return bad("calibration.refine.facing_cos", "must be a cosine in [-1, 1)");
        }
        if self.monitor.drift.false_alarm_rate >= 0.5 {
            return bad("monitor.drift.false_alarm_rate", "must be below 0.5");
        }
        // The window must fit the fixed-capacity history at 10 Hz.
        if self.monitor.window_s > crate::monitor::HISTORY as f64 / 10.0 {
            return bad("monitor.window_s", "must fit the 512-sample history (≤ 51.2 s at 10 Hz)");
        }
        if self.daemon.channel_capacity == 0 {
            return bad("daemon.channel_capacity", "must be at least 1");
        }
        if self.daemon.snapshots_kept == 0 {
            return bad("daemon.snapshots_kept", "must be at least 1");
        }
        if self.ipc.service_root.is_empty() || self.ipc.service_root.contains(char::is_whitespace) {
            return bad("ipc.service_root", "must be a non-empty name without spaces");
        }
        if self.ipc.scan_buffer == 0 || self.ipc.initial_max_points == 0 {
            return bad("ipc.scan_buffer", "scan_buffer and initial_max_points must be at least 1");
        }
        if self.sensors.len() < 2 {
            return bad("sensors", "needs at least two sensors (the first is the reference)");
        }
        for (i, s) in self.sensors.iter().enumerate() {
            let ok_name = !s.name.is_empty()
                && s.name.len() <= crate::ipc::messages::SENSOR_NAME_LEN
                && s.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
            if !ok_name {
                return bad(&format!("sensors[{i}].name"), "must be 1–32 characters of [A-Za-z0-9_]");
            }
            if self.sensors[..i].iter().any(|o| o.name == s.name) {
                return bad(&format!("sensors[{i}].name"), "duplicate sensor name");
            }
            if !s.extrinsic.is_finite() {
                return bad(&format!("sensors[{i}].extrinsic"), "must be finite");
            }
        }
        let sag = t.preprocess.sag_radius_m;
        if !(sag >= 0.0 && sag.is_finite()) {
            return bad("calibration.track.preprocess.sag_radius_m", "must be 0 (off) or a positive radius");
        }
        if t.preprocess.band_min_m >= t.preprocess.band_max_m {
            return bad("calibration.track.preprocess.band_min_m", "must be below band_max_m");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_parses_and_equals_defaults() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/selfcal.toml");
        let c = Config::load(&p).unwrap();
        let d = Config::default();
        assert_eq!(c, d);
    }

    #[test]
    fn errors_name_the_key() {
        let e = Config::parse("[calibration.pairs]\nintervall_s = 1.0\n", Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("intervall_s") && e.contains("c.toml"), "{e}");
        let e = Config::parse("[calibration.track.preprocess]\nband_min_m = 5.0\n", Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("band_min_m"), "{e}");
        let e = Config::parse("[calibration.track.map]\ncell_m = -1\n", Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("calibration.track.map.cell_m"), "{e}");
        assert!(Config::parse("[daemon\n", Path::new("c.toml")).is_err());
        let e = Config::parse("[daemon]\nmode = \"loud\"\n", Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("mode"), "{e}");
        let e = Config::parse(
            "[[sensors]]\nname = \"a\"\nextrinsic = { x = 0, y = 0, z = 0, roll_deg = 0, pitch_deg = 0, yaw_deg = 0 }\n",
            Path::new("c.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("sensors"), "{e}");
    }
}
