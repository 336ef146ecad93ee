//! A procedural 2.5-D scene (ground, buildings, walls, parked and moving
//! cars, poles, trees) and ray casting against it.
//!
//! Static objects are indexed in a uniform 2-D grid and rays walk it with a
//! DDA (Amanatides & Woo 1987), so a ray costs the cells it crosses, not the
//! number of objects.

use super::ground::{Ground, RayOrigin, RoadKind};
use super::rng::Rng;
use super::trajectory::Path;
use nalgebra::Vector3;

/// A static or moving solid.
#[derive(Debug, Clone, Copy)]
pub enum Shape {
    /// Oriented box: centre (x, y), heading (as its sine and cosine: ray
    /// casting spent a third of its time recomputing them), half-lengths (a
    /// along, b across), z range. Built by [`Shape::oriented_box`].
    Box {
        cx: f64,
        cy: f64,
        sin: f64,
        cos: f64,
        a: f64,
        b: f64,
        z0: f64,
        z1: f64,
    },
    /// Vertical cylinder.
    Cylinder { cx: f64, cy: f64, r: f64, z0: f64, z1: f64 },
    /// Sphere (tree crowns).
    Sphere { cx: f64, cy: f64, cz: f64, r: f64 },
}

impl Shape {
    /// An oriented box of heading `heading` (rad); see [`Shape::Box`].
    pub fn oriented_box(cx: f64, cy: f64, heading: f64, a: f64, b: f64, z0: f64, z1: f64) -> Shape {
        let (sin, cos) = heading.sin_cos();
        Shape::Box {
            cx,
            cy,
            sin,
            cos,
            a,
            b,
            z0,
            z1,
        }
    }

    /// Ray parameter of the first hit with `t ∈ (tmin, tmax)`.
    pub fn intersect(&self, o: &Vector3<f64>, d: &Vector3<f64>, tmin: f64, tmax: f64) -> Option<f64> {
        match *self {
            Shape::Box {
                cx,
                cy,
                sin: s,
                cos: c,
                a,
                b,
                z0,
                z1,
            } => {
                let (ox, oy) = (o.x - cx, o.y - cy);
                let lo = [c * ox + s * oy, -s * ox + c * oy, o.z];
                let ld = [c * d.x + s * d.y, -s * d.x + c * d.y, d.z];
                let (mn, mx) = ([-a, -b, z0], [a, b, z1]);
                let (mut t0, mut t1) = (tmin, tmax);
                for k in 0..3 {
                    if ld[k].abs() < 1e-12 {
                        if lo[k] < mn[k] || lo[k] > mx[k] {
                            return None;
                        }
                    } else {
                        let inv = 1.0 / ld[k];
                        let (mut ta, mut tb) = ((mn[k] - lo[k]) * inv, (mx[k] - lo[k]) * inv);
                        if ta > tb {
                            std::mem::swap(&mut ta, &mut tb);
                        }
                        t0 = t0.max(ta);
                        t1 = t1.min(tb);
                        if t0 > t1 {
                            return None;
                        }
                    }
                }
                (t0 > tmin).then_some(t0)
            }
            Shape::Cylinder { cx, cy, r, z0, z1 } => {
                let (ox, oy) = (o.x - cx, o.y - cy);
                let qa = d.x * d.x + d.y * d.y;
                if qa < 1e-12 {
                    return None;
                }
                let qb = ox * d.x + oy * d.y;
                let qc = ox * ox + oy * oy - r * r;
                let disc = qb * qb - qa * qc;
                if disc < 0.0 {
                    return None;
                }
                let t = (-qb - disc.sqrt()) / qa;
                if t <= tmin || t >= tmax {
                    return None;
                }
                let z = o.z + t * d.z;
                (z >= z0 && z <= z1).then_some(t)
            }
            Shape::Sphere { cx, cy, cz, r } => {
                let oc = Vector3::new(o.x - cx, o.y - cy, o.z - cz);
                let qb = oc.dot(d);
                let qc = oc.norm_squared() - r * r;
                let disc = qb * qb - qc;
                if disc < 0.0 {
                    return None;
                }
                let t = -qb - disc.sqrt();
                (t > tmin && t < tmax).then_some(t)
            }
        }
    }

    /// Axis-aligned footprint (xmin, ymin, xmax, ymax).
    fn bounds(&self) -> (f64, f64, f64, f64) {
        match *self {
            Shape::Box {
                cx,
                cy,
                sin: s,
                cos: c,
                a,
                b,
                ..
            } => {
                let ex = (a * c).abs() + (b * s).abs();
                let ey = (a * s).abs() + (b * c).abs();
                (cx - ex, cy - ey, cx + ex, cy + ey)
            }
            Shape::Cylinder { cx, cy, r, .. } | Shape::Sphere { cx, cy, r, .. } => (cx - r, cy - r, cx + r, cy + r),
        }
    }
}

/// A car driving along the path at its own speed and lateral offset.
#[derive(Debug, Clone, Copy)]
pub struct Mover {
    /// Arc length at t = 0.
    pub s0: f64,
    /// Speed along the path (m/s), negative for oncoming traffic.
    pub speed: f64,
    /// Lateral offset from the path (m, left positive).
    pub offset: f64,
}

/// Scene generation parameters.
#[derive(Debug, Clone, Copy)]
pub struct SceneParams {
    /// Seed.
    pub seed: u64,
    /// 1.0 = dense urban; lower values leave gaps (0.3 is a sparse suburb).
    pub density: f64,
    /// Ground slope magnitude (dz/dx).
    pub slope: f64,
    /// Ground undulation amplitude (m): the sum of the rolling road's
    /// waves, the classic road's one.
    pub undulation: f64,
    /// Crossfall of the rolling road's crowned carriageway (dz/dy).
    pub crossfall: f64,
    /// Which road.
    pub road: RoadKind,
    /// Number of moving cars.
    pub movers: usize,
}

impl Default for SceneParams {
    fn default() -> Self {
        SceneParams {
            seed: 1,
            density: 1.0,
            slope: 0.01,
            undulation: 0.4,
            crossfall: 0.02,
            road: RoadKind::Rolling,
            movers: 4,
        }
    }
}

const CELL: f64 = 4.0;

/// Objects, ground and the grid index.
pub struct Scene {
    /// Static shapes.
    pub shapes: Vec<Shape>,
    /// The ground.
    pub ground: Ground,
    /// Moving cars.
    pub movers: Vec<Mover>,
    grid: Vec<Vec<u32>>,
    gx0: f64,
    gy0: f64,
    gw: usize,
    gh: usize,
}

impl Scene {
    /// Places objects along both sides of `path`, never on the road.
    pub fn generate(path: &Path, p: &SceneParams) -> Scene {
        let mut rng = Rng::new(p.seed);
        let mut pl = Placer::new(path);
        for side in [1.0f64, -1.0] {
            buildings(&mut pl, path, p, side, &mut rng);
            if p.density < 1.0 {
                fences(&mut pl, path, side, &mut rng);
            }
            street_furniture(&mut pl, path, p, side, &mut rng);
        }
        far_walls(&mut pl, path, p, &mut rng);
        let shapes = pl.shapes;
        // The road draws from its own stream: the objects stay where they
        // were whichever road is laid.
        let ground = match p.road {
            RoadKind::Classic => Ground::classic(p.slope, -0.5 * p.slope, p.undulation, 120.0),
            RoadKind::Rolling => Ground::rolling(
                &mut Rng::fork(p.seed, 0x40AD),
                p.slope,
                -0.5 * p.slope,
                p.undulation,
                p.crossfall,
                path,
            ),
        };
        let movers = (0..p.movers)
            .map(|i| {
                let oncoming = i % 2 == 1;
                Mover {
                    s0: rng.range(0.0, path.length()),
                    speed: if oncoming { -rng.range(6.0, 10.0) } else { rng.range(4.0, 10.0) },
                    offset: if oncoming { 2.8 } else { 0.0 },
                }
            })
            .collect();
        Scene::index(shapes, ground, movers)
    }

    /// Builds the grid index over `shapes`.
    pub fn index(shapes: Vec<Shape>, ground: Ground, movers: Vec<Mover>) -> Scene {
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for s in &shapes {
            let b = s.bounds();
            x0 = x0.min(b.0);
            y0 = y0.min(b.1);
            x1 = x1.max(b.2);
            y1 = y1.max(b.3);
        }
        if shapes.is_empty() {
            (x0, y0, x1, y1) = (0.0, 0.0, 1.0, 1.0);
        }
        let gw = (((x1 - x0) / CELL).ceil() as usize).max(1);
        let gh = (((y1 - y0) / CELL).ceil() as usize).max(1);
        let mut grid = vec![Vec::new(); gw * gh];
        for (i, s) in shapes.iter().enumerate() {
            let b = s.bounds();
            let (i0, j0) = (((b.0 - x0) / CELL) as usize, ((b.1 - y0) / CELL) as usize);
            let (i1, j1) = (
                (((b.2 - x0) / CELL) as usize).min(gw - 1),
                (((b.3 - y0) / CELL) as usize).min(gh - 1),
            );
            for j in j0..=j1 {
                for ii in i0..=i1 {
                    grid[j * gw + ii].push(i as u32);
                }
            }
        }
        Scene {
            shapes,
            ground,
            movers,
            grid,
            gx0: x0,
            gy0: y0,
            gw,
            gh,
        }
    }

    /// The origin `p` of rays to [`Scene::cast`].
    pub fn origin(&self, p: &Vector3<f64>) -> RayOrigin {
        RayOrigin {
            p: *p,
            height: p.z - self.ground.z(p.x, p.y),
            grad: self.ground.grad(p.x, p.y),
        }
    }

    /// Casts a ray (unit `d`) from `from`; `movers` are the moving shapes at this instant.
    pub fn cast(&self, from: &RayOrigin, d: &Vector3<f64>, tmax: f64, movers: &[Shape]) -> Option<f64> {
        let o = &from.p;
        let mut best = self.ground.intersect(from, d, tmax).unwrap_or(f64::INFINITY).min(tmax);
        for m in movers {
            if let Some(t) = m.intersect(o, d, 1e-6, best) {
                best = t;
            }
        }
        // 2-D DDA over the grid.
        let (px, py) = ((o.x - self.gx0) / CELL, (o.y - self.gy0) / CELL);
        let dl = (d.x * d.x + d.y * d.y).sqrt();
        if dl > 1e-9 {
            let (dx, dy) = (d.x / CELL, d.y / CELL);
            let mut i = px.floor() as i64;
            let mut j = py.floor() as i64;
            let step_i: i64 = if dx >= 0.0 { 1 } else { -1 };
            let step_j: i64 = if dy >= 0.0 { 1 } else { -1 };
            let tdx = if dx.abs() > 1e-12 { (1.0 / dx).abs() } else { f64::INFINITY };
            let tdy = if dy.abs() > 1e-12 { (1.0 / dy).abs() } else { f64::INFINITY };
            let mut tx = if dx.abs() > 1e-12 {
                ((if dx > 0.0 { i as f64 + 1.0 } else { i as f64 }) - px) / dx
            } else {
                f64::INFINITY
            };
            let mut ty = if dy.abs() > 1e-12 {
                ((if dy > 0.0 { j as f64 + 1.0 } else { j as f64 }) - py) / dy
            } else {
                f64::INFINITY
            };
            let mut t_enter = 0.0;
            // A shape spans several cells, and a ray need not test it twice:
            // its interval only shrinks as `best` does, so a second test
            // returns the hit already taken or none (the result is exact).
            let mut tested = [u32::MAX; 16];
            let mut next = 0;
            while t_enter < best {
                if i >= 0 && j >= 0 && (i as usize) < self.gw && (j as usize) < self.gh {
                    for &k in &self.grid[j as usize * self.gw + i as usize] {
                        if tested.contains(&k) {
                            continue;
                        }
                        tested[next] = k;
                        next = (next + 1) % tested.len();
                        if let Some(t) = self.shapes[k as usize].intersect(o, d, 1e-6, best) {
                            best = t;
                        }
                    }
                } else if (i < 0 && step_i < 0)
                    || (j < 0 && step_j < 0)
                    || (i >= self.gw as i64 && step_i > 0)
                    || (j >= self.gh as i64 && step_j > 0)
                {
                    break;
                }
                if tx < ty {
                    t_enter = tx;
                    tx += tdx;
                    i += step_i;
                } else {
                    t_enter = ty;
                    ty += tdy;
                    j += step_j;
                }
            }
        }
        (best < tmax).then_some(best)
    }

    /// The moving cars as boxes at time `t` (s).
    pub fn movers_at(&self, path: &Path, t: f64) -> Vec<Shape> {
        self.movers
            .iter()
            .map(|m| {
                let (q, _) = path.at(m.s0 + m.speed * t);
                let (sn, cs) = q.theta.sin_cos();
                let (cx, cy) = (q.x - m.offset * sn, q.y + m.offset * cs);
                let gz = self.ground.z(cx, cy);
                Shape::oriented_box(cx, cy, q.theta, 2.3, 0.9, gz - 0.5, gz + 1.6)
            })
            .collect()
    }
}

/// Shapes placed clear of the road (the path sampled every 2 m).
struct Placer {
    road: Vec<(f64, f64)>,
    shapes: Vec<Shape>,
}

impl Placer {
    fn new(path: &Path) -> Placer {
        let road = (0..=(path.length() / 2.0) as usize)
            .map(|i| {
                let q = path.at(i as f64 * 2.0).0;
                (q.x, q.y)
            })
            .collect();
        Placer { road, shapes: Vec::new() }
    }

    /// Keeps a shape at least `need` m from every road sample.
    fn push(&mut self, sh: Shape, need: f64) {
        let (x0, y0, x1, y1) = sh.bounds();
        let clear = self.road.iter().all(|&(x, y)| {
            let dx = (x0 - x).max(0.0).max(x - x1);
            let dy = (y0 - y).max(0.0).max(y - y1);
            dx * dx + dy * dy > need * need
        });
        if clear {
            self.shapes.push(sh);
        }
    }
}

/// Buildings on one side: a row of blocks with gaps, facade 9–14 m from the road.
fn buildings(pl: &mut Placer, path: &Path, p: &SceneParams, side: f64, rng: &mut Rng) {
    let mut s = rng.range(0.0, 10.0);
    while s < path.length() {
        let w = rng.range(8.0, 25.0);
        if rng.uniform() < p.density {
            let (q, _) = path.at(s + w / 2.0);
            let depth = rng.range(8.0, 15.0);
            let off = rng.range(9.0, 14.0) + depth / 2.0;
            let (sn, cs) = q.theta.sin_cos();
            let (cx, cy) = (q.x - side * off * sn, q.y + side * off * cs);
            let tilt = rng.range(-0.15, 0.15);
            pl.push(
                Shape::oriented_box(cx, cy, q.theta + tilt, w / 2.0, depth / 2.0, -5.0, rng.range(6.0, 20.0)),
                7.0,
            );
        }
        s += w + rng.range(2.0, 12.0) / p.density.max(0.1);
    }
}

/// Suburbs: where buildings are sparse, property lines carry fences and
/// hedges (low, long, with gaps for driveways).
fn fences(pl: &mut Placer, path: &Path, side: f64, rng: &mut Rng) {
    let mut s = rng.range(0.0, 10.0);
    while s < path.length() {
        let w = rng.range(6.0, 20.0);
        if rng.uniform() < 0.6 {
            let (q, _) = path.at(s + w / 2.0);
            let off = rng.range(6.5, 9.0);
            let (sn, cs) = q.theta.sin_cos();
            let thick = if rng.uniform() < 0.5 { 0.08 } else { 0.6 }; // fence or hedge
            pl.push(
                Shape::oriented_box(
                    q.x - side * off * sn,
                    q.y + side * off * cs,
                    q.theta + rng.range(-0.05, 0.05),
                    w / 2.0,
                    thick / 2.0,
                    -1.0,
                    rng.range(1.0, 1.8),
                ),
                5.0,
            );
        }
        s += w + rng.range(2.0, 8.0);
    }
}

/// Parked cars, poles, trees: the street furniture.
fn street_furniture(pl: &mut Placer, path: &Path, p: &SceneParams, side: f64, rng: &mut Rng) {
    let mut s = rng.range(0.0, 8.0);
    while s < path.length() {
        let (q, _) = path.at(s);
        let (sn, cs) = q.theta.sin_cos();
        let at = |off: f64| (q.x - side * off * sn, q.y + side * off * cs);
        let u = rng.uniform();
        if u < 0.45 * p.density {
            let (cx, cy) = at(rng.range(3.6, 4.4));
            pl.push(
                Shape::oriented_box(cx, cy, q.theta + rng.range(-0.05, 0.05), 2.3, 0.9, -1.0, rng.range(1.4, 1.8)),
                2.4,
            );
        } else if u < 0.65 {
            let (cx, cy) = at(rng.range(5.5, 7.0));
            pl.push(
                Shape::Cylinder {
                    cx,
                    cy,
                    r: rng.range(0.08, 0.2),
                    z0: -1.0,
                    z1: rng.range(4.0, 8.0),
                },
                4.0,
            );
        } else if u < 0.85 {
            let (cx, cy) = at(rng.range(6.0, 8.0));
            let h = rng.range(2.5, 3.5);
            let r = rng.range(1.5, 2.5);
            pl.push(
                Shape::Cylinder {
                    cx,
                    cy,
                    r: rng.range(0.15, 0.3),
                    z0: -1.0,
                    z1: h + 0.5,
                },
                4.0,
            );
            pl.push(Shape::Sphere { cx, cy, cz: h + r, r }, 3.5);
        }
        s += rng.range(5.0, 14.0);
    }
}

/// A few long walls far out give structure at range.
fn far_walls(pl: &mut Placer, path: &Path, p: &SceneParams, rng: &mut Rng) {
    for _ in 0..(6.0 * p.density).ceil() as usize {
        let (q, _) = path.at(rng.range(0.0, path.length()));
        let side = if rng.uniform() < 0.5 { 1.0 } else { -1.0 };
        let off = rng.range(25.0, 45.0);
        let (sn, cs) = q.theta.sin_cos();
        pl.push(
            Shape::oriented_box(
                q.x - side * off * sn,
                q.y + side * off * cs,
                q.theta + rng.range(-0.6, 0.6),
                rng.range(10.0, 30.0),
                0.3,
                -5.0,
                rng.range(2.0, 4.0),
            ),
            8.0,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_intersect() {
        let o = Vector3::new(0.0, 0.0, 1.0);
        let d = Vector3::new(1.0, 0.0, 0.0);
        let b = Shape::oriented_box(10.0, 0.0, 0.3, 1.0, 1.0, 0.0, 3.0);
        let t = b.intersect(&o, &d, 0.0, 100.0).unwrap();
        assert!(t > 8.5 && t < 9.5);
        let c = Shape::Cylinder {
            cx: 5.0,
            cy: 0.0,
            r: 0.5,
            z0: 0.0,
            z1: 3.0,
        };
        assert!((c.intersect(&o, &d, 0.0, 100.0).unwrap() - 4.5).abs() < 1e-9);
        let s = Shape::Sphere {
            cx: 5.0,
            cy: 0.0,
            cz: 1.0,
            r: 1.0,
        };
        assert!((s.intersect(&o, &d, 0.0, 100.0).unwrap() - 4.0).abs() < 1e-9);
    }

    #[test]
    fn ground_hit_matches_height() {
        let g = Ground::classic(0.02, -0.01, 0.2, 50.0);
        let o = Vector3::new(3.0, 1.0, g.z(3.0, 1.0) + 1.9);
        let d = Vector3::new(1.0, 0.2, -0.06).normalize();
        let scene = Scene::index(vec![], g.clone(), vec![]);
        let from = scene.origin(&o);
        let t = g.intersect(&from, &d, 200.0).unwrap();
        let p = o + d * t;
        assert!((p.z - g.z(p.x, p.y)).abs() < 1e-3);
        assert!((scene.cast(&from, &d, 200.0, &[]).unwrap() - t).abs() < 1e-9);
    }
}
