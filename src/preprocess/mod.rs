//! Per-scan preprocessing, reading the scan slice in place: drop invalid
//! points → ground plane → levelled non-ground band → 2-D BEV points →
//! voxel grid.

pub mod bev;
pub mod ground;

use crate::scan::{DropCounts, Point, RangeGate, FLAG_HAS_T};
use bev::BevPoint;
use ground::{GroundConfig, GroundEstimate};
use nalgebra::{Vector2, Vector3};

/// Preprocessing settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct PreprocessConfig {
    /// Minimum valid range (m).
    pub min_range_m: f32,
    /// Maximum valid range (m).
    pub max_range_m: f32,
    /// Lower edge of the BEV band, above the ground (m).
    pub band_min_m: f64,
    /// Upper edge of the BEV band, above the ground (m).
    pub band_max_m: f64,
    /// BEV voxel size (m).
    pub voxel_m: f64,
    /// BEV points beyond this range are not used (m).
    pub bev_max_range_m: f64,
    /// Cell size of the local-ground grid (m).
    pub local_ground_cell_m: f64,
    /// A point this close above its cell's lowest point is ground when
    /// that lowest point is itself near the plane (m).
    pub local_ground_m: f64,
    /// How far the real ground may bend away from the fitted plane, per
    /// metre of range (vertical curves, crowned roads).
    pub ground_bend_per_m: f64,
    /// The tightest sag vertical curve the road may have (m of radius; 0:
    /// none): the road ahead or behind rises above the plane under the
    /// sensor by up to r²/2R at range r, which a linear bend does not
    /// follow past ~40 m. 1,000 m is tighter than a design-minimum sag at
    /// 50 km/h (≈ 1,300 m). The cost is at long range only: a cell whose
    /// lowest return is within the allowance loses its bottom
    /// `local_ground_m` (the lowest ring on a far wall).
    pub sag_radius_m: f64,
    /// Ground fit.
    pub ground: GroundConfig,
    /// Scans with more points than this are rejected (protects the core
    /// from a corrupt header claiming billions of points).
    pub max_points: usize,
}

impl Default for PreprocessConfig {
    fn default() -> Self {
        PreprocessConfig {
            min_range_m: 1.0,
            max_range_m: 120.0,
            band_min_m: 0.5,
            band_max_m: 4.0,
            voxel_m: 0.15,
            bev_max_range_m: 80.0,
            local_ground_cell_m: 1.0,
            local_ground_m: 0.3,
            ground_bend_per_m: 0.012,
            sag_radius_m: 1000.0,
            ground: GroundConfig::default(),
            max_points: 1_000_000,
        }
    }
}

/// What preprocessing hands to odometry and the map.
#[derive(Debug, Clone, Default)]
pub struct Preprocessed {
    /// Voxelised BEV points in the levelled sensor frame.
    pub bev: Vec<BevPoint>,
    /// This scan's ground estimate, if the ground was seen well enough.
    pub ground: Option<GroundEstimate>,
    /// Dropped points by reason.
    pub drops: DropCounts,
    /// Valid points.
    pub valid: u32,
    /// The scan carried per-point times.
    pub timed: bool,
    /// Those times were used to de-skew the BEV points.
    pub deskewed: bool,
    /// The time (s after the stamp) the de-skewed BEV points are expressed
    /// at: the middle of the band's point times; 0 when not de-skewed.
    pub t_ref: f64,
}

/// Rejection of a whole scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ScanRejected {
    /// No valid point at all.
    #[error("scan has no valid points")]
    Empty,
    /// More points than `max_points`.
    #[error("scan has {0} points, more than the configured maximum")]
    Oversized(usize),
}

/// Reusable preprocessing state (buffers only: no per-scan allocation).
#[derive(Debug, Default)]
pub struct Preprocessor {
    /// Settings.
    pub cfg: PreprocessConfig,
    cands: Vec<Vector3<f64>>,
    flat: Vec<Vector2<f64>>,
    keys: Vec<(u64, u32)>,
    seq: u64,
    /// Lowest height above the plane per cell of a square grid around the sensor.
    local_min: Vec<f32>,
    /// Points of the height band, levelled (derived values, not raw copies).
    band: Vec<BandPoint>,
}

/// A height-band point between the two passes.
#[derive(Debug, Clone, Copy)]
struct BandPoint {
    x: f64,
    y: f64,
    h: f32,
    r: f32,
    cell: u32,
    /// Point time, NaN when the scan has none.
    t: f32,
}

impl Preprocessor {
    /// A preprocessor with `cfg`.
    pub fn new(cfg: PreprocessConfig) -> Self {
        Preprocessor { cfg, ..Default::default() }
    }

    /// Processes one scan. `prior` is the expected ground (the last
    /// estimate, or the nominal mounting); `level` is the tilt used for the
    /// BEV (a smoothed ground estimate). `motion` is the sensor's planar
    /// velocity (vx, vy, ω) in its levelled frame, used to de-skew points
    /// that carry a time.
    pub fn run(
        &mut self,
        scan: &[Point],
        prior: &GroundEstimate,
        level: &GroundEstimate,
        motion: Option<Vector3<f64>>,
        out: &mut Preprocessed,
    ) -> Result<(), ScanRejected> {
        out.bev.clear();
        out.ground = None;
        out.drops = DropCounts::default();
        out.valid = 0;
        out.timed = false;
        out.deskewed = false;
        out.t_ref = 0.0;
        if scan.len() > self.cfg.max_points {
            return Err(ScanRejected::Oversized(scan.len()));
        }
        self.sort_points(scan, prior, level, out);
        // De-skew to the middle of the sweep, not to its start: an error of
        // the de-skew velocity then bends the scan symmetrically about the
        // time its pose is estimated at, and registration cannot turn that
        // error into a pose error (at the start, a yaw-rate error rotated
        // the whole scan by half of it, the next velocity took that up, and
        // the de-skew fed on itself).
        let (t0, t1) = self
            .band
            .iter()
            .filter(|b| !b.t.is_nan())
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), p| (a.min(p.t), b.max(p.t)));
        let t_ref = if motion.is_some() && t0 <= t1 {
            0.5 * (t0 as f64 + t1 as f64)
        } else {
            0.0
        };
        self.flatten(motion, t_ref, out);
        if out.valid == 0 {
            return Err(ScanRejected::Empty);
        }
        self.seq += 1;
        self.thin_candidates();
        out.ground = ground::fit(&self.cands, prior, &self.cfg.ground, self.seq);
        Ok(())
    }

    /// Pass 1 over the scan: validity, ground candidates, the band of
    /// levelled points the BEV is made of, and the lowest point of each
    /// local-ground cell. A single plane cannot follow a road that bends
    /// over 80 m; ground points above it would enter the BEV band as arcs
    /// that move with the sensor and drag the odometry.
    fn sort_points(&mut self, scan: &[Point], prior: &GroundEstimate, level: &GroundEstimate, out: &mut Preprocessed) {
        let gate = RangeGate {
            min: self.cfg.min_range_m,
            max: self.cfg.max_range_m,
        };
        let gc = self.cfg.ground;
        let up_prior = prior.up();
        let gate_h = gc.gate(prior);
        let up_level = level.up();
        let tilt = crate::geometry::tilt_rotation(level.roll, level.pitch);
        self.cands.clear();
        self.flat.clear();
        let bev_r2 = self.cfg.bev_max_range_m * self.cfg.bev_max_range_m;
        let ground_r2 = gc.max_range_m * gc.max_range_m;
        let cell = self.cfg.local_ground_cell_m;
        let half = (self.cfg.bev_max_range_m / cell).ceil() as usize + 1;
        let side = 2 * half;
        self.local_min.clear();
        self.local_min.resize(side * side, f32::INFINITY);
        let cell_of = |q: &Vector3<f64>| -> Option<usize> {
            // Offset to positive before truncating: cheaper than floor().
            let i = (q.x / cell + half as f64) as i64;
            let j = (q.y / cell + half as f64) as i64;
            (q.x / cell + half as f64 >= 0.0 && q.y / cell + half as f64 >= 0.0 && (i as usize) < side && (j as usize) < side)
                .then(|| j as usize * side + i as usize)
        };
        self.band.clear();
        for pt in scan {
            let r2 = match gate.check(pt) {
                Ok(r2) => r2 as f64,
                Err(why) => {
                    out.drops.add(why);
                    continue;
                }
            };
            out.valid += 1;
            let p = Vector3::new(pt.x as f64, pt.y as f64, pt.z as f64);
            let r = r2.sqrt();
            if r2 < ground_r2 && prior.height_of(&up_prior, &p).abs() < gate_h + gc.gate_per_m * r {
                self.cands.push(p);
            }
            if r2 < bev_r2 {
                let q = tilt * p;
                if let Some(c) = cell_of(&q) {
                    let h = level.height_of(&up_level, &p);
                    if (h as f32) < self.local_min[c] {
                        self.local_min[c] = h as f32;
                    }
                    if h >= self.cfg.band_min_m && h <= self.cfg.band_max_m {
                        let t = if pt.flags & FLAG_HAS_T != 0 { pt.t } else { f32::NAN };
                        self.band.push(BandPoint {
                            x: q.x,
                            y: q.y,
                            h: h as f32,
                            r: r as f32,
                            cell: c as u32,
                            t,
                        });
                    }
                }
            }
        }
    }

    /// Deterministic thinning keeps RANSAC bounded on dense sensors.
    fn thin_candidates(&mut self) {
        let cap = self.cfg.ground.max_candidates.max(1) as usize;
        if self.cands.len() > cap {
            let stride = self.cands.len().div_ceil(cap);
            let mut k = 0;
            self.cands.retain(|_| {
                k += 1;
                (k - 1) % stride == 0
            });
        }
    }

    /// De-skews the last scan's BEV points again, with another velocity:
    /// the band and the local ground are kept from `run`, the ground
    /// estimate in `out` is left as it was. For the track's second pass,
    /// with the velocity the scan's own pose gives (see `SensorTrack`).
    pub fn redeskew(&mut self, motion: Vector3<f64>, out: &mut Preprocessed) {
        if out.deskewed {
            self.flatten(Some(motion), out.t_ref, out);
        }
    }

    /// Pass 2, over the band only: drops ground that bends above the
    /// plane, de-skews and flattens the rest, voxelises it into `out.bev`.
    fn flatten(&mut self, motion: Option<Vector3<f64>>, t_ref: f64, out: &mut Preprocessed) {
        self.flat.clear();
        // The sag's r²/2R as r² × a coefficient: no division per band point.
        let sag_per_r2 = if self.cfg.sag_radius_m > 0.0 {
            0.5 / self.cfg.sag_radius_m
        } else {
            0.0
        };
        for bp in &self.band {
            let m = self.local_min[bp.cell as usize] as f64;
            let h = bp.h as f64;
            let r = bp.r as f64;
            if h - m < self.cfg.local_ground_m && m < self.cfg.band_min_m + self.cfg.ground_bend_per_m * r + sag_per_r2 * r * r {
                continue;
            }
            let mut f = Vector2::new(bp.x, bp.y);
            out.timed |= !bp.t.is_nan();
            if let (Some(m), false) = (motion, bp.t.is_nan()) {
                out.deskewed = true;
                out.t_ref = t_ref;
                // De-skew to t_ref: p(t_ref) = Exp(v·(t − t_ref))·p(t).
                let t = bp.t as f64 - t_ref;
                let e = crate::geometry::Se2::exp(m.x * t, m.y * t, m.z * t);
                f = e.apply(&f);
            }
            self.flat.push(f);
        }
        bev::voxel_downsample(&self.flat, self.cfg.voxel_m, &mut self.keys, &mut out.bev);
    }
}

#[cfg(test)]
mod deskew_tests {
    use super::*;
    use crate::sim::{render_scan, rng::Rng, SimOptions, World};

    /// Nearest-neighbour mean distance from `a` to `b` (brute force, small sets).
    fn mean_nn(a: &[BevPoint], b: &[BevPoint]) -> f64 {
        a.iter()
            .map(|p| b.iter().map(|q| (p.p - q.p).norm()).fold(f64::MAX, f64::min))
            .sum::<f64>()
            / a.len() as f64
    }

    #[test]
    fn deskew_with_the_true_motion_undoes_the_sweep() {
        let timed = SimOptions {
            per_point_time: true,
            ..SimOptions::default()
        };
        // A denser reference scan: the mean nearest-neighbour distance then
        // measures the de-skew, not the two scans' different sampling.
        let still = SimOptions {
            az_step_deg: SimOptions::default().az_step_deg / 4.0,
            ..SimOptions::default()
        };
        let world = World::new(&timed);
        let t0 = 3.0;
        let (mut a, mut b) = (Vec::new(), Vec::new());
        render_scan(&timed, &world, 1, t0, &mut Rng::new(1), &mut a);
        // True body velocity of the rear sensor at t0 (levelled ≈ sensor frame here).
        let p0 = crate::geometry::se2_of_iso(&(world.vehicle(t0) * timed.sensors[1].truth.to_iso()));
        let p1 = crate::geometry::se2_of_iso(&(world.vehicle(t0 + 0.01) * timed.sensors[1].truth.to_iso()));
        let d = p0.inverse().compose(&p1);
        let v = nalgebra::Vector3::new(d.x, d.y, d.theta) / 0.01;
        let mut pre = Preprocessor::new(PreprocessConfig::default());
        let g = crate::preprocess::ground::GroundEstimate::prior(1.88, 0.0, 0.0);
        let (mut skewed, mut fixed, mut truth) = (Preprocessed::default(), Preprocessed::default(), Preprocessed::default());
        pre.run(&a, &g, &g, None, &mut skewed).unwrap();
        pre.run(&a, &g, &g, Some(v), &mut fixed).unwrap();
        // The de-skewed points are expressed at the middle of the sweep.
        let period = 1.0 / timed.rate_hz;
        assert!((fixed.t_ref - 0.5 * period).abs() < 0.05 * period, "t_ref {}", fixed.t_ref);
        render_scan(&still, &world, 1, t0 + fixed.t_ref, &mut Rng::new(1), &mut b);
        pre.run(&b, &g, &g, None, &mut truth).unwrap();
        let (e_skew, e_fix) = (mean_nn(&skewed.bev, &truth.bev), mean_nn(&fixed.bev, &truth.bev));
        let mut neg = Preprocessed::default();
        pre.run(&a, &g, &g, Some(-v), &mut neg).unwrap();
        let mut half = Preprocessed::default();
        pre.run(&a, &g, &g, Some(v * 0.5), &mut half).unwrap();
        let mut dbl = Preprocessed::default();
        pre.run(&a, &g, &g, Some(v * 1.5), &mut dbl).unwrap();
        eprintln!(
            "skewed {e_skew:.3} m, de-skewed {e_fix:.3} m, -v {:.3} 0.5v {:.3} 1.5v {:.3}, v {v:?}",
            mean_nn(&neg.bev, &truth.bev),
            mean_nn(&half.bev, &truth.bev),
            mean_nn(&dbl.bev, &truth.bev)
        );
        // The residual is the two scans' different sampling of the same
        // surfaces; the sign and scale of the correction are what matter.
        assert!(e_fix < 0.75 * e_skew, "de-skew does not help: {e_fix} vs {e_skew}");
        assert!(e_fix < mean_nn(&half.bev, &truth.bev) && e_fix < mean_nn(&dbl.bev, &truth.bev) && e_fix < mean_nn(&neg.bev, &truth.bev));
    }
}

#[cfg(test)]
mod ground_tests {
    use super::*;

    fn point(x: f64, y: f64, z: f64) -> Point {
        Point {
            x: x as f32,
            y: y as f32,
            z: z as f32,
            intensity: 0.0,
            t: 0.0,
            ring: 0,
            flags: 0,
        }
    }

    /// A road in a sag (vertical curve of 1,200 m radius, the road ahead
    /// rising r²/2R above the plane under the sensor, 1.5 m at 60 m) seen
    /// as rings out to 80 m, and one wall 30 m ahead. Only the wall may
    /// reach the BEV: a rising road let through draws rings that move with
    /// the sensor, and the odometry follows them (measured on a simulated
    /// 0.4 m / 120 m undulation: a rear track 20° off over 1 s pairs).
    #[test]
    fn a_road_rising_in_a_sag_stays_out_of_the_bev() {
        let (h0, radius) = (1.9, 1200.0);
        let mut scan = Vec::new();
        for ring in 0..26 {
            let r = 5.0 + 3.0 * ring as f64;
            for k in 0..720 {
                let a = (k as f64 * 0.5).to_radians();
                scan.push(point(r * a.cos(), r * a.sin(), -h0 + r * r / (2.0 * radius)));
            }
        }
        for i in 0..100 {
            for j in 0..30 {
                scan.push(point(30.0, -5.0 + 0.1 * i as f64, -h0 + 0.2 + 0.1 * j as f64));
            }
        }
        let g = ground::GroundEstimate::prior(h0, 0.0, 0.0);
        let stray = |cfg: PreprocessConfig| {
            let mut out = Preprocessed::default();
            Preprocessor::new(cfg).run(&scan, &g, &g, None, &mut out).unwrap();
            let wall = out.bev.iter().filter(|b| (b.p.x - 30.0).abs() < 0.3).count();
            assert!(wall > 50, "the wall must stay: {wall} BEV points on it");
            out.bev.len() - wall
        };
        assert_eq!(stray(PreprocessConfig::default()), 0);
        // Without the sag allowance the far rings leak in.
        let linear_only = PreprocessConfig {
            sag_radius_m: 0.0,
            ..PreprocessConfig::default()
        };
        assert!(stray(linear_only) > 100);
    }
}
