//! The TOML configuration (`config/selfcal.toml`). Every section has
//! defaults; unknown keys are errors (a typo must not silently fall back to
//! a default on a vehicle), and range checks name the key.

use crate::calibrate::CalibrationConfig;
use crate::error::{Error, Result};
use serde::Deserialize;
use std::path::Path;

/// The whole file.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Per-sensor pipeline and calibration settings (the daemon's section
    /// joins when the daemon does).
    pub calibration: CalibrationConfig,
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
            ("calibration.pairs.interval_s", self.calibration.pairs.interval_s),
            ("calibration.pairs.step_s", self.calibration.pairs.step_s),
        ];
        for (k, v) in pos {
            if !(v > 0.0 && v.is_finite()) {
                return bad(k, "must be a positive number");
            }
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
    }
}
