//! The bounded, incremental GPIS map of one sensor.
//!
//! Surface points live in 0.5 m cells keyed by (⌊x/c⌋, ⌊y/c⌋) in a hash
//! index over a fixed-capacity pool (gpis-digest §6). Each cell keeps at
//! most `CELL_POINTS` fused surface points (one per `min_spacing`, the
//! digest's one-point-per-leaf rule) and one local GP trained on the points
//! of its 3×3 neighbourhood, so neighbouring fields overlap and agree at
//! cell borders. Cells farther than `keep_radius` from the vehicle are
//! evicted at every update and a full pool evicts its farthest cell: memory
//! never grows with the length of the drive.

use super::cell::{FieldSample, LocalGp, SurfacePoint, GRAD_TRUST_VAR};
use super::kernel::Tps;
use crate::geometry::Se2;
use crate::preprocess::bev::BevPoint;
use nalgebra::{Matrix2, Vector2};
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// Fused points per cell (a 0.5 m cell crossed by a wall holds ~4 at 0.125 m).
pub const CELL_POINTS: usize = 8;

/// GPIS map settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapConfig {
    /// Cell size (m): the map's resolution.
    pub cell_m: f64,
    /// Minimum spacing of surface points (m).
    pub min_spacing_m: f64,
    /// Pool capacity (cells).
    pub max_cells: usize,
    /// Cells farther than this from the vehicle are evicted (m).
    pub keep_radius_m: f64,
    /// TPS region radius R (m); must exceed the largest distance inside a GP's support.
    pub kernel_radius_m: f64,
    /// ε of the r → 0 treatment, relative to R.
    pub kernel_eps_rel: f64,
    /// At most this many points train one cell's GP (nearest to its centre).
    pub max_gp_points: usize,
    /// Neighbourhood radius for scan normals (m).
    pub normal_radius_m: f64,
    /// Floor of a fused point's position σ (m).
    pub min_sigma_m: f64,
    /// Points with a position σ above this do not train GPs (m).
    pub max_sigma_m: f64,
    /// Queries with a normalised variance above this are "unknown".
    pub query_var_max: f64,
}

impl Default for MapConfig {
    fn default() -> Self {
        MapConfig {
            cell_m: 0.5,
            min_spacing_m: 0.125,
            max_cells: 8192,
            keep_radius_m: 100.0,
            kernel_radius_m: 8.0,
            kernel_eps_rel: super::kernel::DEFAULT_EPS_REL,
            max_gp_points: 16,
            normal_radius_m: 0.5,
            min_sigma_m: 0.004,
            max_sigma_m: 0.3,
            query_var_max: 0.02,
        }
    }
}

/// FxHash-style hasher for integer cell keys: the std SipHash costs more
/// than the lookup itself on the odometry's hot path.
#[derive(Default, Clone, Copy)]
pub struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.write_u64(*b as u64);
        }
    }
    fn write_i32(&mut self, i: i32) {
        self.write_u64(i as u32 as u64);
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(5) ^ i).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

type Key = (i32, i32);
type Index = HashMap<Key, u32, BuildHasherDefault<KeyHasher>>;

#[derive(Debug, Clone)]
struct Cell {
    key: Key,
    pts: heapless::Vec<SurfacePoint, CELL_POINTS>,
    /// The GP's buffers live as long as the slot: retraining reuses them.
    gp: LocalGp,
    dirty: bool,
}

impl Cell {
    fn field(&self) -> Option<&LocalGp> {
        (!self.gp.is_empty()).then_some(&self.gp)
    }
}

/// Counters describing the map.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MapStats {
    /// Cells in use.
    pub cells: usize,
    /// Cells with a trained GP.
    pub gps: usize,
    /// Surface points stored.
    pub points: usize,
    /// Cells evicted so far.
    pub evicted: u64,
    /// GP trainings so far.
    pub trainings: u64,
    /// Observations rejected (pool full, cell full).
    pub rejected: u64,
    /// Approximate heap bytes.
    pub heap_bytes: usize,
    /// Pool slots (fixed).
    pub slots: usize,
}

/// One sensor's GPIS map.
#[derive(Debug, Clone)]
pub struct GpisMap {
    /// Settings.
    pub cfg: MapConfig,
    cells: Vec<Cell>,
    free: Vec<u32>,
    index: Index,
    updates: u32,
    stats: MapStats,
    // Scratch for normals.
    grid: HashMap<Key, heapless::Vec<u32, 16>, BuildHasherDefault<KeyHasher>>,
}

/// A surface observation from one scan, in the sensor frame.
#[derive(Debug, Clone, Copy)]
struct Obs {
    p: Vector2<f64>,
    n: Vector2<f64>,
    var_pos: f64,
    var_grad: f64,
}

impl GpisMap {
    /// An empty map.
    pub fn new(cfg: MapConfig) -> Self {
        let kern = Tps::with_eps(cfg.kernel_radius_m, cfg.kernel_eps_rel);
        GpisMap {
            // The whole pool is allocated and touched up front: the memory
            // budget is fixed from the first scan, whatever the drive brings.
            cells: vec![
                Cell {
                    key: (i32::MIN, i32::MIN),
                    pts: heapless::Vec::new(),
                    gp: LocalGp::new(kern),
                    dirty: false
                };
                cfg.max_cells
            ],
            free: (0..cfg.max_cells as u32).rev().collect(),
            index: Index::default(),
            updates: 0,
            stats: MapStats::default(),
            grid: HashMap::default(),
            cfg,
        }
    }

    fn key(&self, p: &Vector2<f64>) -> Key {
        ((p.x / self.cfg.cell_m).floor() as i32, (p.y / self.cfg.cell_m).floor() as i32)
    }

    fn centre(&self, k: Key) -> Vector2<f64> {
        Vector2::new((k.0 as f64 + 0.5) * self.cfg.cell_m, (k.1 as f64 + 0.5) * self.cfg.cell_m)
    }

    /// A map holding exactly `surface` (already fused points, map frame),
    /// with a pool sized to them: how a monitor rebuilds a sensor's field
    /// from the small surface snapshot a track sends it.
    pub fn from_surface(cfg: MapConfig, surface: &[SurfacePoint]) -> Self {
        // The pool is allocated and touched up front: size it to the cells
        // the points occupy, not to the points (ten or more per cell).
        let cells: std::collections::HashSet<Key> = surface
            .iter()
            .map(|sp| ((sp.p.x / cfg.cell_m).floor() as i32, (sp.p.y / cfg.cell_m).floor() as i32))
            .collect();
        let mut m = GpisMap::new(MapConfig {
            max_cells: cells.len() + 16,
            keep_radius_m: f64::INFINITY,
            ..cfg
        });
        for sp in surface {
            let key = m.key(&sp.p);
            let ci = match m.index.get(&key) {
                Some(&ci) => ci,
                None => match m.alloc(key, &sp.p) {
                    Some(ci) => ci,
                    None => continue,
                },
            };
            let _ = m.cells[ci as usize].pts.push(*sp);
        }
        m.retrain();
        m
    }

    /// Forgets everything (after the track was lost): the pool is kept.
    pub fn clear(&mut self) {
        let all: Vec<u32> = self.index.values().copied().collect();
        for ci in all {
            self.remove(ci);
        }
    }

    /// True before the first update.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Number of updates so far.
    pub fn updates(&self) -> u32 {
        self.updates
    }

    /// Integrates one scan's BEV points (levelled sensor frame) taken at
    /// `pose` (map frame): surface points and normals from the scan, fusion
    /// with the stored points, eviction, retraining of the touched GPs.
    pub fn integrate(&mut self, scan: &[BevPoint], pose: &Se2) {
        self.updates = self.updates.wrapping_add(1);
        let mut obs = self.observe(scan);
        let (r, t) = (pose.r(), pose.t());
        // Fusion is first come, first served: the first observation of a
        // spot founds the stored point, the ones within `min_spacing` of it
        // are averaged into it, the rest found neighbours until the cell is
        // full. In scan order (the voxel grid's, sorted by x then y) the
        // founders of a noisy wall are the returns nearest one side of it,
        // so the wall moved that way: 6–15 mm sideways on a rear sensor at
        // 0.1 m range noise, which the odometry carried on as a 0.05° crab
        // (the hand-eye's range-noise yaw bias). Most certain first is an
        // order the noise's sign does not enter (ties by position: the
        // order the points came in does not matter either).
        obs.sort_unstable_by(|a, b| {
            a.var_pos
                .total_cmp(&b.var_pos)
                .then(a.p.x.total_cmp(&b.p.x))
                .then(a.p.y.total_cmp(&b.p.y))
        });
        for o in &obs {
            let p = r * o.p + t;
            let n = r * o.n;
            self.fuse(Obs { p, n, ..*o });
        }
        self.evict_far(&t);
        self.retrain();
    }

    /// The observation model: a normal per scan point from the PCA of its
    /// neighbours (a BEV scan of a multi-beam LiDAR is not a single ray fan,
    /// so the local geometry is the reliable source), oriented toward the
    /// sensor, with noise from the fit residual and the incidence angle.
    fn observe(&mut self, scan: &[BevPoint]) -> Vec<Obs> {
        // Neighbours within `normal_radius`, widened to the 4 nearest within
        // twice that: far or grazing surfaces return sparse points, and a
        // fence seen edge-on still has a normal across it.
        let rad = self.cfg.normal_radius_m;
        let wide = 2.0 * rad;
        self.grid.clear();
        let gk = |p: &Vector2<f64>| ((p.x / wide).floor() as i32, (p.y / wide).floor() as i32);
        for (i, b) in scan.iter().enumerate() {
            let e = self.grid.entry(gk(&b.p)).or_default();
            let _ = e.push(i as u32); // a full bucket only thins a dense spot
        }
        let mut out = Vec::with_capacity(scan.len());
        let mut cand: Vec<(f64, Vector2<f64>)> = Vec::with_capacity(64);
        for b in scan {
            let (kx, ky) = gk(&b.p);
            cand.clear();
            for dx in -1..=1 {
                for dy in -1..=1 {
                    if let Some(bucket) = self.grid.get(&(kx + dx, ky + dy)) {
                        for &j in bucket {
                            let q = scan[j as usize].p;
                            let d2 = (q - b.p).norm_squared();
                            if d2 <= wide * wide {
                                cand.push((d2, q));
                            }
                        }
                    }
                }
            }
            cand.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
            let close = cand.iter().take_while(|c| c.0 <= rad * rad).count();
            let take = close.max(4.min(cand.len()));
            let nb = &cand[..take];
            out.extend(observation(b, nb));
        }
        out
    }

    fn fuse(&mut self, o: Obs) {
        let min_var = self.cfg.min_sigma_m * self.cfg.min_sigma_m;
        let upd = self.updates;
        if let Some((ci, k)) = self.nearest_compatible(&o) {
            let sp = &mut self.cells[ci as usize].pts[k];
            if merge(sp, &o, min_var, upd) {
                self.mark_dirty(cell_key(&self.cells[ci as usize]));
            }
            return;
        }
        let sp = SurfacePoint {
            p: o.p,
            n: o.n,
            var_pos: o.var_pos.max(min_var),
            var_grad: o.var_grad,
            hits: 1,
            last_seen: upd,
        };
        self.insert(sp);
    }

    /// The nearest stored point within the spacing with a compatible
    /// normal, in the observation's cell or a neighbour: (cell, index).
    fn nearest_compatible(&self, o: &Obs) -> Option<(u32, usize)> {
        let key = self.key(&o.p);
        let s2 = self.cfg.min_spacing_m * self.cfg.min_spacing_m;
        let mut best: Option<(u32, usize, f64)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                if let Some(&ci) = self.index.get(&(key.0 + dx, key.1 + dy)) {
                    for (k, sp) in self.cells[ci as usize].pts.iter().enumerate() {
                        let d2 = (sp.p - o.p).norm_squared();
                        if d2 < s2 && sp.n.dot(&o.n) > 0.5 && best.is_none_or(|b| d2 < b.2) {
                            best = Some((ci, k, d2));
                        }
                    }
                }
            }
        }
        best.map(|(ci, k, _)| (ci, k))
    }

    /// A new point into its cell (allocated if need be); a full cell keeps
    /// the better of it and its least certain point.
    fn insert(&mut self, sp: SurfacePoint) {
        let key = self.key(&sp.p);
        let ci = match self.index.get(&key) {
            Some(&ci) => ci,
            None => match self.alloc(key, &sp.p) {
                Some(ci) => ci,
                None => {
                    self.stats.rejected += 1;
                    return;
                }
            },
        };
        let cell = &mut self.cells[ci as usize];
        if cell.pts.push(sp).is_err() {
            let (wk, wv) = cell
                .pts
                .iter()
                .enumerate()
                .map(|(k, p)| (k, p.var_pos / p.hits as f64))
                .fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
            if sp.var_pos < wv {
                cell.pts[wk] = sp;
            } else {
                self.stats.rejected += 1;
                return;
            }
        }
        self.mark_dirty(key);
    }

    fn mark_dirty(&mut self, key: Key) {
        for dx in -1..=1 {
            for dy in -1..=1 {
                if let Some(&ci) = self.index.get(&(key.0 + dx, key.1 + dy)) {
                    self.cells[ci as usize].dirty = true;
                }
            }
        }
    }

    fn alloc(&mut self, key: Key, near: &Vector2<f64>) -> Option<u32> {
        let ci = if let Some(ci) = self.free.pop() {
            ci
        } else {
            // Pool full: evict the cell farthest from this observation
            // (which is near the vehicle), unless the new one is farther.
            let (far, d2) = self
                .index
                .iter()
                .map(|(k, &ci)| (ci, (self.centre(*k) - near).norm_squared()))
                .fold((u32::MAX, 0.0), |a, b| if b.1 > a.1 { b } else { a });
            if far == u32::MAX || d2 < (self.cfg.keep_radius_m * 0.5).powi(2) {
                return None;
            }
            self.remove(far);
            self.free.pop()?
        };
        let cell = &mut self.cells[ci as usize];
        cell.key = key;
        cell.pts.clear();
        cell.gp.fit(&[]);
        cell.dirty = true;
        self.index.insert(key, ci);
        Some(ci)
    }

    fn remove(&mut self, ci: u32) {
        let key = self.cells[ci as usize].key;
        self.index.remove(&key);
        self.cells[ci as usize].gp.fit(&[]);
        self.cells[ci as usize].pts.clear();
        self.free.push(ci);
        self.stats.evicted += 1;
        self.mark_dirty(key);
    }

    fn evict_far(&mut self, vehicle: &Vector2<f64>) {
        let r2 = self.cfg.keep_radius_m * self.cfg.keep_radius_m;
        let far: Vec<u32> = self
            .index
            .iter()
            .filter(|(k, _)| (self.centre(**k) - vehicle).norm_squared() > r2)
            .map(|(_, &ci)| ci)
            .collect();
        for ci in far {
            self.remove(ci);
        }
    }

    fn retrain(&mut self) {
        let max_var = self.cfg.max_sigma_m * self.cfg.max_sigma_m;
        let dirty: Vec<u32> = self.index.values().copied().filter(|&ci| self.cells[ci as usize].dirty).collect();
        let mut support: Vec<(f64, SurfacePoint)> = Vec::with_capacity(9 * CELL_POINTS);
        for ci in dirty {
            let key = self.cells[ci as usize].key;
            let c = self.centre(key);
            support.clear();
            for dx in -1..=1 {
                for dy in -1..=1 {
                    if let Some(&cj) = self.index.get(&(key.0 + dx, key.1 + dy)) {
                        for sp in &self.cells[cj as usize].pts {
                            // A point without a trusted normal carries no sign
                            // of the field: GPisMap demotes it to a value-only
                            // observation of huge noise, which is the same as
                            // leaving it out.
                            if sp.var_pos <= max_var && sp.var_grad <= GRAD_TRUST_VAR {
                                // A point seen once may be a moving object: trust it less.
                                let mut sp = *sp;
                                if sp.hits == 1 {
                                    sp.var_pos *= 4.0;
                                }
                                support.push(((sp.p - c).norm_squared(), sp));
                            }
                        }
                    }
                }
            }
            support.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
            support.truncate(self.cfg.max_gp_points.min(super::cell::MAX_TRAIN));
            let pts: Vec<SurfacePoint> = support.iter().map(|s| s.1).collect();
            let cell = &mut self.cells[ci as usize];
            let own = cell.pts.iter().any(|p| p.var_pos <= max_var && p.var_grad <= GRAD_TRUST_VAR);
            if !own || !cell.gp.fit(&pts) {
                cell.gp.fit(&[]);
            }
            cell.dirty = false;
            self.stats.trainings += 1;
        }
    }

    /// The GP that answers for `x`: its own cell's, else the nearest
    /// neighbouring cell's.
    #[inline]
    fn gp_for(&self, x: &Vector2<f64>) -> Option<&LocalGp> {
        let key = self.key(x);
        if let Some(&ci) = self.index.get(&key) {
            if let Some(gp) = self.cells[ci as usize].field() {
                return Some(gp);
            }
        }
        let mut best: Option<(&LocalGp, f64)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                if dx == 0 && dy == 0 {
                    continue;
                }
                let k = (key.0 + dx, key.1 + dy);
                if let Some(&ci) = self.index.get(&k) {
                    if let Some(gp) = self.cells[ci as usize].field() {
                        let d2 = (self.centre(k) - x).norm_squared();
                        if best.is_none_or(|b| d2 < b.1) {
                            best = Some((gp, d2));
                        }
                    }
                }
            }
        }
        best.map(|b| b.0)
    }

    /// SDF value, gradient and normalised variance at `x` (map frame);
    /// `None` where the map knows nothing or is too uncertain.
    pub fn query(&self, x: &Vector2<f64>, scratch: &mut Vec<f64>) -> Option<FieldSample> {
        let s = self.gp_for(x)?.query(x, scratch);
        (s.var <= self.cfg.query_var_max).then_some(s)
    }

    /// SDF value and gradient only (no variance): the cheap query.
    #[inline]
    pub fn mean_grad(&self, x: &Vector2<f64>) -> Option<(f64, Vector2<f64>)> {
        self.gp_for(x).map(|gp| gp.mean_grad(x))
    }

    /// Zero-level surface points with normals (map frame) of confident
    /// regions: the stored points, projected onto their GP's zero level.
    pub fn surface_points(&self, max_sigma_m: f64, min_hits: u32) -> Vec<SurfacePoint> {
        let mut out = Vec::new();
        let v2 = max_sigma_m * max_sigma_m;
        for &ci in self.index.values() {
            let cell = &self.cells[ci as usize];
            let Some(gp) = cell.field() else { continue };
            for sp in &cell.pts {
                if sp.var_pos > v2 || sp.hits < min_hits {
                    continue;
                }
                let (f, g) = gp.mean_grad(&sp.p);
                let g2 = g.norm_squared();
                if g2 < 0.25 || f.abs() > 0.1 {
                    continue;
                }
                let p = sp.p - g * (f / g2);
                out.push(SurfacePoint {
                    p,
                    n: g / g2.sqrt(),
                    ..*sp
                });
            }
        }
        out
    }

    /// Counters and memory.
    pub fn stats(&self) -> MapStats {
        let mut s = self.stats;
        s.cells = self.index.len();
        s.gps = 0;
        s.points = 0;
        let heap = self.cells.capacity() * std::mem::size_of::<Cell>() + self.index.capacity() * 24 + self.free.capacity() * 4;
        for &ci in self.index.values() {
            let c = &self.cells[ci as usize];
            s.points += c.pts.len();
            if c.field().is_some() {
                s.gps += 1;
            }
        }
        s.heap_bytes = heap;
        s.slots = self.cells.len();
        s
    }
}

fn cell_key(c: &Cell) -> Key {
    c.key
}

/// A scan point's surface observation from its neighbours `nb` (squared
/// distance, point): the normal of their local line toward the sensor,
/// with variances from the line's planarity, the incidence and the range.
fn observation(b: &BevPoint, nb: &[(f64, Vector2<f64>)]) -> Option<Obs> {
    let cnt = nb.len() as f64;
    let mut mean = Vector2::zeros();
    for q in nb {
        mean += q.1;
    }
    let range = b.p.norm();
    if nb.len() < 2 {
        // An isolated return (a pole, a post) has no local geometry:
        // its surface faces the sensor, as the occupancy gradient of
        // GPisMap's observation model would say. A weak normal.
        let n = -b.p / range;
        return Some(Obs {
            p: b.p,
            n,
            var_pos: 4e-4 + (2e-4 * range).powi(2),
            var_grad: 0.08,
        });
    }
    mean /= cnt;
    let mut c = Matrix2::zeros();
    for (_, q) in nb {
        let d = q - mean;
        c += d * d.transpose();
    }
    c /= cnt;
    let eig = c.symmetric_eigen();
    let (imin, imax) = if eig.eigenvalues[0] < eig.eigenvalues[1] { (0, 1) } else { (1, 0) };
    let (lmin, lmax) = (eig.eigenvalues[imin].max(0.0), eig.eigenvalues[imax]);
    if lmax < 1e-6 {
        return None;
    }
    let mut n: Vector2<f64> = eig.eigenvectors.column(imin).into_owned();
    if n.dot(&b.p) > 0.0 {
        n = -n; // toward the sensor: free space
    }
    let cos_inc = (n.dot(&(-b.p)) / range).clamp(0.0, 1.0);
    // Planarity: 0 on a clean line, 0.5 for an isotropic blob.
    let curv = lmin / (lmin + lmax);
    // Few neighbours: a line through 2–3 points is a weak normal.
    let var_grad = (4.0 * curv).powi(2) + 0.01 / cos_inc.max(0.2) + if nb.len() < 4 { 0.1 } else { 0.0 };
    let var_pos = (lmin + 2.5e-5 + (2e-4 * range).powi(2)) / cos_inc.max(0.3).powi(2);
    // The point itself, not its projection on the fitted line: on a
    // curved surface (a pole, a tree) the projection is biased
    // inward; noise is averaged by fusion over scans instead.
    Some(Obs {
        p: b.p,
        n,
        var_pos,
        var_grad,
    })
}

/// An observation of a stored point merged into it; true when the point
/// moved enough for its cells' GPs to be refit.
fn merge(sp: &mut SurfacePoint, o: &Obs, min_var: f64, upd: u32) -> bool {
    let e = (o.p - sp.p).dot(&sp.n);
    let gate = 3.0 * (sp.var_pos + o.var_pos).sqrt() + 0.05;
    if e.abs() > gate {
        // Contradicting evidence (a moved object, a bad pose):
        // a young point is replaced, an established one loses confidence.
        if sp.hits < 3 {
            *sp = SurfacePoint {
                p: o.p,
                n: o.n,
                var_pos: o.var_pos,
                var_grad: o.var_grad,
                hits: 1,
                last_seen: upd,
            };
        } else {
            sp.var_pos *= 2.0;
        }
        return true;
    }
    // 1-D Kalman update along the stored normal (the position along the
    // surface is arbitrary); inverse-variance normals.
    let kg = sp.var_pos / (sp.var_pos + o.var_pos);
    sp.p += sp.n * (kg * e);
    sp.var_pos = (sp.var_pos * o.var_pos / (sp.var_pos + o.var_pos)).max(min_var);
    let n = (sp.n / sp.var_grad + o.n / o.var_grad).normalize();
    let dn = (n - sp.n).norm();
    sp.n = n;
    sp.var_grad = (sp.var_grad * o.var_grad / (sp.var_grad + o.var_grad)).max(1e-4);
    sp.hits = sp.hits.saturating_add(1);
    sp.last_seen = upd;
    (kg * e).abs() > 0.002 || dn > 0.01 || sp.hits <= 3
}

#[cfg(test)]
mod tests;
