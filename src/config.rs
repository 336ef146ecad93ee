//! The TOML configuration (`config/selfcal.toml`). Every section has
//! defaults; unknown keys are errors (a typo must not silently fall back to
//! a default on a vehicle), and range checks name the key.

use crate::error::{Error, Result};
use std::path::Path;

/// The whole file: its sections are the daemon's (`crate::daemon::Config`);
/// reading and checking it lives here.
pub use crate::daemon::Config;

impl Config {
    /// Parses and validates TOML text; `path` names the file in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Config> {
        let c: Config = toml::from_str(text).map_err(|e| Error::format(path, e.to_string()))?;
        if c.monitor.legacy_pairs.is_some() || c.monitor.legacy_handeye.is_some() {
            tracing::warn!(
                file = %path.display(),
                "[monitor.pairs] and [monitor.handeye] are no longer read: the monitor uses [calibration.pairs] and [calibration.handeye]"
            );
        }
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
        self.ranges()?.check()?;
        self.check_calibration()?;
        self.check_monitor()?;
        self.check_service()
    }

    /// Every numeric key with its kind of range: a table.
    fn ranges(&self) -> Result<Ranges> {
        let t = &self.calibration.track;
        let (p, g, m, o, k) = (&t.preprocess, &t.preprocess.ground, &t.map, &t.odometry, &t.kinematic);
        let (c, r, dm) = (&self.calibration, &self.calibration.refine, &self.daemon);
        let sq = &self.monitor.sequential;
        let owned = |v: &[(&str, f64)]| v.iter().map(|(k, v)| (k.to_string(), *v)).collect::<Vec<_>>();
        // Lengths, times, angles and scales. The ceiling is no physical
        // limit: it keeps a mistyped exponent from overflowing a stamp in
        // nanoseconds or sizing a grid past memory.
        let mut pos = owned(&[
            ("calibration.snapshot_interval_s", c.snapshot_interval_s),
            ("calibration.track.map_update_interval_s", t.map_update_interval_s),
            ("calibration.track.map.cell_m", m.cell_m),
            ("calibration.track.map.min_spacing_m", m.min_spacing_m),
            ("calibration.track.map.kernel_radius_m", m.kernel_radius_m),
            ("calibration.track.map.keep_radius_m", m.keep_radius_m),
            ("calibration.track.map.kernel_eps_rel", m.kernel_eps_rel),
            ("calibration.track.map.normal_radius_m", m.normal_radius_m),
            ("calibration.track.map.min_sigma_m", m.min_sigma_m),
            ("calibration.track.map.max_sigma_m", m.max_sigma_m),
            ("calibration.track.map.query_var_max", m.query_var_max),
            ("calibration.track.preprocess.voxel_m", p.voxel_m),
            ("calibration.track.preprocess.max_range_m", p.max_range_m as f64),
            ("calibration.track.preprocess.bev_max_range_m", p.bev_max_range_m),
            ("calibration.track.preprocess.local_ground_cell_m", p.local_ground_cell_m),
            ("calibration.track.preprocess.ground.gate_m", g.gate_m),
            ("calibration.track.preprocess.ground.acquire_gate_m", g.acquire_gate_m),
            ("calibration.track.preprocess.ground.max_range_m", g.max_range_m),
            ("calibration.track.preprocess.ground.max_tilt_deg", g.max_tilt_deg),
            ("calibration.track.preprocess.ground.ransac_threshold_m", g.ransac_threshold_m),
            ("calibration.track.odometry.converge_m", o.converge_m),
            ("calibration.track.odometry.robust_m", o.robust_m),
            ("calibration.track.odometry.robust_start_m", o.robust_start_m),
            ("calibration.track.odometry.max_residual_m", o.max_residual_m),
            ("calibration.track.odometry.var_half_weight", o.var_half_weight),
            ("calibration.track.odometry.max_var", o.max_var),
            ("calibration.track.odometry.regate_m", o.regate_m),
            ("calibration.track.odometry.prior_sigma_m", o.prior_sigma_m),
            ("calibration.track.odometry.prior_sigma_deg", o.prior_sigma_deg),
            ("calibration.track.kinematic.sigma_floor_mps", k.sigma_floor_mps),
            ("calibration.track.kinematic.memory_s", k.memory_s),
            ("calibration.track.kinematic.gate_sigma", k.gate_sigma),
            ("calibration.clock.max_offset_s", c.clock.max_offset_s),
            ("calibration.clock.interval_s", c.clock.interval_s),
            ("calibration.clock.significance", c.clock.significance),
            ("calibration.clock.min_offset_s", c.clock.min_offset_s),
            ("calibration.refine.gate_m", r.gate_m),
            ("calibration.refine.radius_m", r.radius_m),
            ("calibration.refine.chi2_accept", r.chi2_accept),
            ("calibration.refine.scan_interval_s", r.scan_interval_s),
            ("calibration.refine.max_scan_sigma_m", r.max_scan_sigma_m),
            ("calibration.refine.batch_s", r.batch_s),
            ("calibration.refine.huber", r.huber),
            ("monitor.window_s", self.monitor.window_s),
            ("monitor.decision_period_s", self.monitor.decision_period_s),
            ("monitor.drift.false_alarm_rate", self.monitor.drift.false_alarm_rate),
            ("monitor.drift.deployed_sigma_m", self.monitor.drift.deployed_sigma_m),
            ("monitor.drift.deployed_sigma_deg", self.monitor.drift.deployed_sigma_deg),
            ("monitor.sequential.arl_h", sq.arl_h),
            ("monitor.sequential.short_interval_s", sq.short_interval_s),
            ("monitor.sequential.max_post_s", sq.max_post_s),
            ("monitor.sequential.max_pair_share", sq.max_pair_share),
            ("monitor.sequential.scale_history_s", sq.scale_history_s),
            ("monitor.sequential.determined_sigma_m", sq.determined_sigma_m),
            ("monitor.sequential.determined_sigma_deg", sq.determined_sigma_deg),
            ("daemon.sensor_timeout_s", dm.sensor_timeout_s),
            ("daemon.estimate_period_s", dm.estimate_period_s),
            ("daemon.refit_period_s", dm.refit_period_s),
            ("daemon.state_period_s", dm.state_period_s),
            ("daemon.realert_period_s", dm.realert_period_s),
            ("daemon.min_apply_s", dm.min_apply_s),
        ]);
        let mut non_neg = owned(&[
            ("calibration.elevation_sigma_deg", c.elevation_sigma_deg),
            ("calibration.track.map_update_min_interval_s", t.map_update_min_interval_s),
            ("calibration.track.preprocess.min_range_m", p.min_range_m as f64),
            ("calibration.track.preprocess.local_ground_m", p.local_ground_m),
            ("calibration.track.preprocess.ground_bend_per_m", p.ground_bend_per_m),
            ("calibration.track.preprocess.ground.gate_per_m", g.gate_per_m),
            ("calibration.track.kinematic.min_steps", k.min_steps),
            ("calibration.track.kinematic.min_speed_mps", k.min_speed_mps),
            ("daemon.change_margin_s", dm.change_margin_s),
            ("calibration.refine.sigma_floor_m", r.sigma_floor_m),
            ("calibration.refine.basin_sigma_m", r.basin_sigma_m),
            ("calibration.refine.basin_sigma_deg", r.basin_sigma_deg),
            ("monitor.sequential.long_interval_s", sq.long_interval_s),
            ("monitor.sequential.min_post_s", sq.min_post_s),
            ("monitor.sequential.pre_s", sq.pre_s),
            ("monitor.sequential.scale_guard_s", sq.scale_guard_s),
            ("monitor.sequential.floor_sigma_m", sq.floor_sigma_m),
        ]);
        // Iteration counts and sizes: at least the least that works, and a
        // ceiling that keeps a typo from running for hours or allocating
        // the machine (max_cells = 2³² − 1 aborted on the pool's allocation).
        let mut counts: Vec<(String, usize, usize, usize)> = [
            ("calibration.track.preprocess.max_points", p.max_points, 1, usize::MAX),
            (
                "calibration.track.preprocess.ground.ransac_iterations",
                g.ransac_iterations as usize,
                1,
                100_000,
            ),
            (
                "calibration.track.preprocess.ground.min_inliers",
                g.min_inliers as usize,
                3,
                usize::MAX,
            ),
            ("calibration.track.map.max_cells", m.max_cells, 16, 1 << 16),
            ("calibration.track.map.max_gp_points", m.max_gp_points, 1, usize::MAX),
            ("calibration.track.odometry.max_iterations", o.max_iterations as usize, 1, 1000),
            ("calibration.track.odometry.min_points", o.min_points, 3, usize::MAX),
            ("calibration.track.kinematic.max_rejected", k.max_rejected as usize, 1, usize::MAX),
            ("calibration.refine.max_iterations", r.max_iterations as usize, 1, 1000),
            ("calibration.refine.min_points", r.min_points, 1, usize::MAX),
            ("monitor.drift.hysteresis", self.monitor.drift.hysteresis as usize, 1, 1000),
            ("monitor.sequential.warmup_pairs", sq.warmup_pairs, 2, 10_000),
            ("daemon.channel_capacity", dm.channel_capacity, 1, 1 << 16),
            ("daemon.snapshots_kept", dm.snapshots_kept, 1, 1000),
            ("daemon.clock_step_scans", dm.clock_step_scans, 2, 1000),
            ("ipc.scan_buffer", self.ipc.scan_buffer, 1, 1024),
            ("ipc.initial_max_points", self.ipc.initial_max_points, 1, 1 << 24),
        ]
        .iter()
        .map(|(k, v, lo, hi)| (k.to_string(), *v, *lo, *hi))
        .collect();
        // Orderings: a lower bound above its upper one panics in `clamp`
        // between them; key times further apart than the pairs' interval
        // leave the motion between the pairs unused.
        let mut order: Vec<(String, f64, f64, &str)> = [
            (
                "calibration.track.preprocess.min_range_m",
                p.min_range_m as f64,
                p.max_range_m as f64,
                "must not exceed max_range_m",
            ),
            (
                "calibration.track.preprocess.ground.gate_m",
                g.gate_m,
                g.acquire_gate_m,
                "must not exceed acquire_gate_m",
            ),
            (
                "calibration.track.map.min_sigma_m",
                m.min_sigma_m,
                m.max_sigma_m,
                "must not exceed max_sigma_m",
            ),
            (
                "calibration.track.odometry.robust_m",
                o.robust_m,
                o.robust_start_m,
                "must not exceed robust_start_m",
            ),
            (
                "calibration.track.odometry.min_points",
                o.min_points as f64,
                o.max_points as f64,
                "must not exceed max_points",
            ),
            (
                "calibration.track.preprocess.ground.min_inliers",
                g.min_inliers as f64,
                g.max_candidates as f64,
                "must not exceed max_candidates",
            ),
        ]
        .iter()
        .map(|(k, lo, hi, msg)| (k.to_string(), *lo, *hi, *msg))
        .collect();
        // The motion pairs and the hand-eye (the offline pipeline's and the monitor's).
        let (sec, pc, he) = ("calibration", &c.pairs, &c.handeye);
        let key = |f: &str| format!("{sec}.{f}");
        pos.extend(
            [
                ("pairs.interval_s", pc.interval_s),
                ("pairs.step_s", pc.step_s),
                ("pairs.rotation_gate_deg", pc.rotation_gate_deg),
                ("pairs.min_sigma_m", pc.min_sigma_m),
                ("pairs.max_lateral_accel", pc.max_lateral_accel),
                ("pairs.length_gate_sigma", pc.length_gate_sigma),
                ("handeye.huber", he.huber),
                ("handeye.prior_sigma_m", he.prior_sigma_m),
                ("handeye.prior_sigma_deg", he.prior_sigma_deg),
                ("handeye.observable_sigma_m", he.observable_sigma_m),
                ("handeye.observable_sigma_deg", he.observable_sigma_deg),
                ("handeye.lever_m", he.lever_m),
                ("handeye.variance_inflation", he.variance_inflation),
            ]
            .map(|(f, v)| (key(f), v)),
        );
        non_neg.extend(
            [
                ("pairs.long_interval_s", pc.long_interval_s),
                ("pairs.min_translation_m", pc.min_translation_m),
                ("pairs.drift_per_m", pc.drift_per_m),
                ("pairs.lever_margin_m", pc.lever_margin_m),
            ]
            .map(|(f, v)| (key(f), v)),
        );
        counts.push((key("handeye.max_iterations"), he.max_iterations as usize, 1, 1000));
        counts.push((key("handeye.min_pairs"), he.min_pairs, 1, usize::MAX));
        if he.jackknife_blocks == 1 || he.jackknife_blocks == 2 {
            return bad(&key("handeye.jackknife_blocks"), "must be 0 (off) or at least 3");
        }
        order.push((key("pairs.step_s"), pc.step_s, pc.interval_s, "must not exceed interval_s"));

        Ok(Ranges {
            pos,
            non_neg,
            counts,
            order,
        })
    }

    /// What the ranges cannot say of the calibration's settings.
    fn check_calibration(&self) -> Result<()> {
        let t = &self.calibration.track;
        let (p, g) = (&t.preprocess, &t.preprocess.ground);
        if g.max_tilt_deg >= 90.0 {
            return bad("calibration.track.preprocess.ground.max_tilt_deg", "must be below 90");
        }
        // The local-ground grid is dense over the BEV's range.
        if p.bev_max_range_m / p.local_ground_cell_m > 1000.0 {
            return bad(
                "calibration.track.preprocess.bev_max_range_m",
                "must be at most 1000 × local_ground_cell_m (the local-ground grid is dense)",
            );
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
        let sag = t.preprocess.sag_radius_m;
        if !(sag >= 0.0 && sag.is_finite()) {
            return bad("calibration.track.preprocess.sag_radius_m", "must be 0 (off) or a positive radius");
        }
        if t.preprocess.band_min_m >= t.preprocess.band_max_m {
            return bad("calibration.track.preprocess.band_min_m", "must be below band_max_m");
        }
        Ok(())
    }

    /// The monitor's spans and tests.
    fn check_monitor(&self) -> Result<()> {
        let sq = &self.monitor.sequential;
        if self.monitor.drift.false_alarm_rate >= 0.5 {
            return bad("monitor.drift.false_alarm_rate", "must be below 0.5");
        }
        // The spans held: bounded, so a typo neither loops on a pair of
        // zero length nor holds hours of evidence.
        for (key, v, lo, hi) in [
            ("monitor.history_s", self.monitor.history_s, 10.0, 600.0),
            ("monitor.sequential.short_interval_s", sq.short_interval_s, 0.05, 10.0),
            ("monitor.sequential.max_post_s", sq.max_post_s, 1.0, 600.0),
            ("monitor.sequential.pre_s", sq.pre_s, 0.0, 600.0),
            ("monitor.sequential.scale_history_s", sq.scale_history_s, 10.0, 3600.0),
            ("monitor.sequential.max_pair_share", sq.max_pair_share, 0.01, 1.0),
        ] {
            if !(lo..=hi).contains(&v) {
                return bad(key, &format!("must be within [{lo}, {hi}]"));
            }
        }
        if sq.long_interval_s != 0.0 && !(sq.short_interval_s..=60.0).contains(&sq.long_interval_s) {
            return bad(
                "monitor.sequential.long_interval_s",
                "must be 0 (none) or between short_interval_s and 60 s",
            );
        }
        if sq.min_post_s >= sq.max_post_s {
            return bad("monitor.sequential.min_post_s", "must be below max_post_s");
        }
        if sq.scale_guard_s >= sq.scale_history_s {
            return bad("monitor.sequential.scale_guard_s", "must be below scale_history_s");
        }
        if !(self.monitor.window_s > 0.0 && self.monitor.window_s <= self.monitor.history_s) {
            return bad("monitor.window_s", "must be positive and at most monitor.history_s");
        }
        Ok(())
    }

    /// The IPC names and the sensors.
    fn check_service(&self) -> Result<()> {
        if self.ipc.service_root.is_empty() || self.ipc.service_root.contains(char::is_whitespace) {
            return bad("ipc.service_root", "must be a non-empty name without spaces");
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
            if !s.extrinsic.is_plausible_mount() {
                return bad(
                    &format!("sensors[{i}].extrinsic"),
                    "must be finite, within 1 km, angles within ±360°",
                );
            }
        }
        Ok(())
    }
}

/// The numeric keys by kind of range (`Config::ranges`).
struct Ranges {
    /// Lengths, times, angles and scales: positive, at most 1e6.
    pos: Vec<(String, f64)>,
    /// The same, zero allowed.
    non_neg: Vec<(String, f64)>,
    /// Iteration counts and sizes: (key, value, least, most).
    counts: Vec<(String, usize, usize, usize)>,
    /// (key, lower bound, upper bound, what to say when they cross).
    order: Vec<(String, f64, f64, &'static str)>,
}

impl Ranges {
    fn check(self) -> Result<()> {
        let Ranges {
            pos,
            non_neg,
            counts,
            order,
        } = self;
        for (k, v) in pos {
            if !(v > 0.0 && v <= 1e6) {
                return bad(&k, "must be a positive number (at most 1e6)");
            }
        }
        for (k, v) in non_neg {
            if !(0.0..=1e6).contains(&v) {
                return bad(&k, "must be zero or a positive number (at most 1e6)");
            }
        }
        for (k, v, lo, hi) in counts {
            if v < lo || v > hi {
                let msg = if hi == usize::MAX {
                    format!("must be at least {lo}")
                } else {
                    format!("must be in {lo}..={hi}")
                };
                return bad(&k, &msg);
            }
        }
        // (Each bound is range-checked above, so none is NaN here.)
        for (k, lo, hi, msg) in order {
            if lo > hi {
                return bad(&k, msg);
            }
        }
        Ok(())
    }
}

/// A config error naming its key.
fn bad<T>(key: &str, msg: &str) -> Result<T> {
    Err(Error::Config {
        key: key.into(),
        msg: msg.into(),
    })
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

    /// Older files set the monitor's pairs and hand-eye apart: still read,
    /// and ignored (the monitor uses the calibration's).
    #[test]
    fn older_monitor_pair_sections_are_read_and_ignored() {
        let c = Config::parse(
            "[monitor.pairs]\ninterval_s = 2.0\n[monitor.handeye]\nhuber = 1.0\n",
            Path::new("c.toml"),
        )
        .unwrap();
        assert!(c.monitor.legacy_pairs.is_some() && c.monitor.legacy_handeye.is_some());
        assert_eq!(c.calibration, Config::default().calibration);
        assert!(!toml::to_string(&c).unwrap().contains("[monitor.pairs]"));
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
