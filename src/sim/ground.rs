//! The simulated road surface: a tilted plane, a sum of plane waves (roads
//! undulate by ±0.3–0.5 m over 40–150 m), and a crowned carriageway whose
//! crossfall drains to both kerbs.

use super::rng::Rng;
use super::trajectory::Path;
use nalgebra::Vector3;

/// One undulation: `amp · sin(kx·x + ky·y + phase)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wave {
    /// Amplitude (m).
    pub amp: f64,
    /// Wave vector (rad/m).
    pub kx: f64,
    /// Wave vector (rad/m).
    pub ky: f64,
    /// Phase (rad).
    pub phase: f64,
}

/// Which road `Scene::generate` lays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum RoadKind {
    /// Several undulation wavelengths (40–150 m) and a crowned carriageway.
    #[default]
    Rolling,
    /// One product sinusoid of 120 m and no crossfall (the first simulator's road).
    Classic,
}

/// Undulation components of a rolling road.
const WAVES: usize = 4;
/// Shortest and longest undulation wavelength (m).
const WAVELENGTH_M: (f64, f64) = (40.0, 150.0);

/// The crest of the crown sits this far left of the driven line (m): the
/// vehicle keeps to the right-hand lane of a two-lane road.
const CREST_OFFSET_M: f64 = 1.75;
/// Half-width of the carriageway from its crest (m); beyond, a level verge.
const CARRIAGEWAY_HALF_M: f64 = 6.0;
/// Rounding of the crest (m): a paved crown is not a knife edge.
const CREST_ROUNDING_M: f64 = 0.5;
/// Node spacing of the crown's height grid (m).
const CROWN_CELL_M: f64 = 1.0;
/// Nodes per tile side: only tiles near the path are stored, so an hour's
/// drive costs its corridor, not its bounding box.
const TILE: usize = 32;

/// The crown: height relative to the crest, on a sparse grid of tiles.
#[derive(Debug, Clone)]
pub struct Crown {
    x0: f64,
    y0: f64,
    tiles_w: usize,
    tiles_h: usize,
    tiles: Vec<Option<Box<[f32]>>>,
    /// Height of the verge (m, ≤ 0), and of everything off the corridor.
    floor: f32,
}

impl Crown {
    /// A crown of `crossfall` (dz per metre across) along `path`.
    pub fn along(path: &Path, crossfall: f64) -> Crown {
        let profile = |lat: f64| {
            let d = lat - CREST_OFFSET_M;
            -crossfall * ((d * d + CREST_ROUNDING_M * CREST_ROUNDING_M).sqrt() - CREST_ROUNDING_M).min(CARRIAGEWAY_HALF_M)
        };
        let floor = profile(CREST_OFFSET_M + 1e3) as f32;
        let reach = CREST_OFFSET_M + CARRIAGEWAY_HALF_M + 2.0;
        let step = 0.25;
        let samples: Vec<_> = (0..=(path.length() / step) as usize).map(|i| path.at(i as f64 * step)).collect();
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for (q, _) in &samples {
            (x0, y0, x1, y1) = (x0.min(q.x), y0.min(q.y), x1.max(q.x), y1.max(q.y));
        }
        let span = TILE as f64 * CROWN_CELL_M;
        let (x0, y0) = (x0 - reach - span, y0 - reach - span);
        let tiles_w = ((x1 + reach + span - x0) / span).ceil() as usize + 1;
        let tiles_h = ((y1 + reach + span - y0) / span).ceil() as usize + 1;
        let mut c = Crown {
            x0,
            y0,
            tiles_w,
            tiles_h,
            tiles: vec![None; tiles_w * tiles_h],
            floor,
        };
        let r = (reach / CROWN_CELL_M).ceil() as i64;
        for (q, kappa) in &samples {
            let (s, co) = q.theta.sin_cos();
            let (ci, cj) = (
                ((q.x - x0) / CROWN_CELL_M).round() as i64,
                ((q.y - y0) / CROWN_CELL_M).round() as i64,
            );
            for j in cj - r..=cj + r {
                for i in ci - r..=ci + r {
                    let (dx, dy) = (x0 + i as f64 * CROWN_CELL_M - q.x, y0 + j as f64 * CROWN_CELL_M - q.y);
                    let along = dx * co + dy * s;
                    let lat = -dx * s + dy * co;
                    // Each node takes the highest crown of the stretches
                    // passing by: where two roads meet (a corner, the
                    // figure-eight's crossing) the surface stays continuous.
                    // On the outside of a bend the samples' normals fan
                    // out: the window widens with them, leaving no node out.
                    let window = 0.5 * step * (1.0 + (lat * kappa).abs()) + 1e-9;
                    if along.abs() <= window && lat.abs() <= reach {
                        let v = profile(lat) as f32;
                        let n = c.node_mut(i as usize, j as usize);
                        *n = n.max(v);
                    }
                }
            }
        }
        c
    }

    fn node_mut(&mut self, i: usize, j: usize) -> &mut f32 {
        let (ti, tj) = (i / TILE, j / TILE);
        let floor = self.floor;
        let tile = self.tiles[tj * self.tiles_w + ti].get_or_insert_with(|| vec![floor; TILE * TILE].into_boxed_slice());
        &mut tile[(j % TILE) * TILE + i % TILE]
    }

    fn node(&self, i: i64, j: i64) -> f32 {
        if i < 0 || j < 0 {
            return self.floor;
        }
        let (i, j) = (i as usize, j as usize);
        let (ti, tj) = (i / TILE, j / TILE);
        if ti >= self.tiles_w || tj >= self.tiles_h {
            return self.floor;
        }
        match &self.tiles[tj * self.tiles_w + ti] {
            Some(t) => t[(j % TILE) * TILE + i % TILE],
            None => self.floor,
        }
    }

    /// Height and gradient at (x, y), bilinear between the nodes.
    fn eval(&self, x: f64, y: f64) -> (f64, f64, f64) {
        let (fx, fy) = ((x - self.x0) / CROWN_CELL_M, (y - self.y0) / CROWN_CELL_M);
        let (i, j) = (fx.floor() as i64, fy.floor() as i64);
        let (u, v) = (fx - i as f64, fy - j as f64);
        let h00 = self.node(i, j) as f64;
        let h10 = self.node(i + 1, j) as f64;
        let h01 = self.node(i, j + 1) as f64;
        let h11 = self.node(i + 1, j + 1) as f64;
        let z = h00 * (1.0 - u) * (1.0 - v) + h10 * u * (1.0 - v) + h01 * (1.0 - u) * v + h11 * u * v;
        let gx = ((h10 - h00) * (1.0 - v) + (h11 - h01) * v) / CROWN_CELL_M;
        let gy = ((h01 - h00) * (1.0 - u) + (h11 - h10) * u) / CROWN_CELL_M;
        (z, gx, gy)
    }
}

/// The ground surface.
#[derive(Debug, Clone)]
pub struct Ground {
    /// Slope along x (dz/dx).
    pub sx: f64,
    /// Slope along y.
    pub sy: f64,
    /// Undulations.
    pub waves: Vec<Wave>,
    /// The carriageway's crown, if any.
    pub crown: Option<Crown>,
}

impl Ground {
    /// A plane with `amp · sin(w x) cos(w y)` on it (w = 2π / wavelength):
    /// two plane waves of half the amplitude along the diagonals.
    pub fn classic(sx: f64, sy: f64, amp: f64, wavelength: f64) -> Ground {
        let w = std::f64::consts::TAU / wavelength;
        let wave = |ky: f64| Wave {
            amp: 0.5 * amp,
            kx: w,
            ky,
            phase: 0.0,
        };
        Ground {
            sx,
            sy,
            waves: vec![wave(w), wave(-w)],
            crown: None,
        }
    }

    /// A rolling road along `path`: `WAVES` undulations of wavelengths
    /// drawn in `WAVELENGTH_M`, in random directions, their amplitudes
    /// (longer waves higher) summing to `amplitude`, and a crown of
    /// `crossfall`.
    pub fn rolling(rng: &mut Rng, sx: f64, sy: f64, amplitude: f64, crossfall: f64, path: &Path) -> Ground {
        let (lo, hi) = WAVELENGTH_M;
        let mut waves: Vec<Wave> = (0..WAVES)
            .map(|_| {
                let lambda = lo * (hi / lo).powf(rng.uniform());
                let dir = rng.range(0.0, std::f64::consts::TAU);
                let k = std::f64::consts::TAU / lambda;
                Wave {
                    amp: lambda,
                    kx: k * dir.cos(),
                    ky: k * dir.sin(),
                    phase: rng.range(0.0, std::f64::consts::TAU),
                }
            })
            .collect();
        let total: f64 = waves.iter().map(|w| w.amp).sum();
        for w in &mut waves {
            w.amp *= amplitude / total;
        }
        Ground {
            sx,
            sy,
            waves,
            crown: (crossfall != 0.0).then(|| Crown::along(path, crossfall)),
        }
    }

    /// Height at (x, y).
    pub fn z(&self, x: f64, y: f64) -> f64 {
        let mut z = self.sx * x + self.sy * y;
        for w in &self.waves {
            z += w.amp * (w.kx * x + w.ky * y + w.phase).sin();
        }
        if let Some(c) = &self.crown {
            z += c.eval(x, y).0;
        }
        z
    }

    /// Gradient (dz/dx, dz/dy).
    pub fn grad(&self, x: f64, y: f64) -> (f64, f64) {
        let (mut gx, mut gy) = (self.sx, self.sy);
        for w in &self.waves {
            let c = w.amp * (w.kx * x + w.ky * y + w.phase).cos();
            gx += c * w.kx;
            gy += c * w.ky;
        }
        if let Some(c) = &self.crown {
            let (_, cx, cy) = c.eval(x, y);
            gx += cx;
            gy += cy;
        }
        (gx, gy)
    }

    /// First ray hit with the ground, for rays going down relative to it.
    pub(super) fn intersect(&self, from: &RayOrigin, d: &Vector3<f64>, tmax: f64) -> Option<f64> {
        // h(t) = o_z + t d_z − g(o + t d); march coarse steps then bisect.
        let o = &from.p;
        let h = |t: f64| o.z + t * d.z - self.z(o.x + t * d.x, o.y + t * d.y);
        let h0 = from.height;
        if h0 <= 0.0 {
            return None;
        }
        // Plane estimate seeds the search; slopes are small, so a few
        // secant steps from there converge.
        let (gx, gy) = from.grad;
        let denom = d.z - gx * d.x - gy * d.y;
        if denom >= -1e-4 {
            return None;
        }
        let mut t = (h0 / -denom).min(tmax);
        let mut tp = 0.0;
        let (mut hp, mut ht) = (h0, h(t));
        for _ in 0..12 {
            if (ht).abs() < 1e-5 {
                break;
            }
            let tn = t - ht * (t - tp) / (ht - hp);
            if !tn.is_finite() {
                return None;
            }
            tp = t;
            hp = ht;
            t = tn.clamp(0.0, tmax * 1.5);
            ht = h(t);
        }
        (ht.abs() < 1e-3 && t > 0.0 && t < tmax).then_some(t)
    }
}

/// A ray's origin with the ground under it: the same for every ray of a
/// sensor pose, so computed once per pose (the ground's sines and cosines
/// were a fifth of ray casting).
#[derive(Debug, Clone, Copy)]
pub struct RayOrigin {
    pub(super) p: Vector3<f64>,
    /// Height above the ground, h(0) of [`Ground::intersect`].
    pub(super) height: f64,
    /// The ground's gradient under the origin.
    pub(super) grad: (f64, f64),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::trajectory::PathKind;

    /// The classic road is the product sinusoid it always was.
    #[test]
    fn classic_is_the_product_sinusoid() {
        let g = Ground::classic(0.01, -0.005, 0.15, 120.0);
        let w = std::f64::consts::TAU / 120.0;
        for (x, y) in [(3.0, 7.0), (-40.0, 12.5), (100.0, -60.0)] {
            let want = 0.01 * x - 0.005 * y + 0.15 * (w * x).sin() * (w * y).cos();
            assert!((g.z(x, y) - want).abs() < 1e-12);
            let (gx, gy) = g.grad(x, y);
            let e = 1e-5;
            assert!((gx - (g.z(x + e, y) - g.z(x - e, y)) / (2.0 * e)).abs() < 1e-8);
            assert!((gy - (g.z(x, y + e) - g.z(x, y - e)) / (2.0 * e)).abs() < 1e-8);
        }
    }

    /// Across the driven line the crown falls to the right at the
    /// crossfall, peaks left of the vehicle, and is level on the verge;
    /// the undulations sum to the amplitude asked for.
    #[test]
    fn a_rolling_road_is_crowned_and_undulates() {
        let path = Path::new(PathKind::Straight, 200.0);
        let mut rng = Rng::new(3);
        let g = Ground::rolling(&mut rng, 0.0, 0.0, 0.4, 0.025, &path);
        assert!((g.waves.iter().map(|w| w.amp).sum::<f64>() - 0.4).abs() < 1e-12);
        let crown = g.crown.as_ref().unwrap();
        let h = |y: f64| crown.eval(100.0, y).0;
        // Both wheels right of the crest: the lane falls to the right.
        let slope = (h(0.8) - h(-0.8)) / 1.6;
        assert!((slope - 0.025).abs() < 0.004, "crossfall {slope}");
        assert!(h(CREST_OFFSET_M) > h(0.0) && h(CREST_OFFSET_M) > h(2.0 * CREST_OFFSET_M));
        assert!((h(20.0) - h(25.0)).abs() < 1e-6 && (h(-20.0) - crown.floor as f64).abs() < 1e-6);
    }
}
