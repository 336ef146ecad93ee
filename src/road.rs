//! The road both sensors saw: z, roll and pitch of the target relative to
//! the reference, from a height field stitched along the path out of both
//! sensors' ground samples.
//!
//! A sensor aimed level sees the ground only tens of metres away (27–60 m
//! for a 32-beam unit at −4°), and at any instant a front and a rear sensor
//! see different stretches of road, which undulate and bend. The body the
//! sensors sit on moves too: it rolls in turns, pitches under braking and
//! vibrates on its springs, so neither sensor's attitude over the road
//! under the wheels is constant. What is constant is the rigid mount
//! between the two, and the road: the rear sees, seconds later, the road
//! the front saw. So:
//!
//! 1. place every ground sample (bin means of a scan's ground inliers, in
//!    the sensor's levelled frame) in the reference's odometry frame with
//!    the planar poses and the planar extrinsic X;
//! 2. model the road as a height field H, bilinear on a grid along the
//!    vehicle's path (the samples off the path are left out: the roadside
//!    is not the road);
//! 3. model the body at each reference scan ("knot") as a plane of the
//!    world, height Z and gradient G at the body point q, free per knot
//!    (linear between knots): the body's own motion is a nuisance the data
//!    estimate, not noise to average;
//! 4. a sample (x, y, h) of sensor i, seen at world position w at time t, is
//!    linear in the unknowns: h = Aᵢ x + Bᵢ y + Cᵢ + H(w) − Z(t) − G(t)·(w − q),
//!    the sensor's plane relative to the body (A, B, C, as in
//!    `preprocess::ground::fit`) plus the road's height over the body's
//!    plane; the reference's plane is its levelling (A₀ = B₀ = 0, C₀ = −h₀):
//!    any common tilt of both mounts is a tilt of the body;
//! 5. solve (A₁, B₁, C₁, Z, G, H) by sparse least squares with weak
//!    smoothness priors on H and on the body, reweighted with a Cauchy loss.
//!
//! Each scan sees its stretch of road over a span of ranges, so the field
//! is pinned up to a plane by the overlapping views, and the road the rear
//! saw must be the road the front saw: that fixes the target's plane
//! relative to the reference's. Adding a plane to H (and to the body) leaves
//! every equation unchanged: a tiny ridge fixes it.

use crate::geometry::{tilt_from_up, tilt_rotation, Se2};
use crate::handeye::pairs::{pose_at, travelled, TrajSample};
use crate::preprocess::ground::GroundEstimate;
use crate::vertical::GroundSummary;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat};
use faer::Side;
use nalgebra::{Vector2, Vector3};
use rustc_hash::FxHashMap;

/// Grid spacing of the height field (m): a road bends over tens of metres.
const CELL_M: f64 = 3.0;
/// Half-width of the corridor along the path where H is modelled (m): the
/// lane and its neighbour.
const CORRIDOR_M: f64 = 5.0;
/// σ of one sample's height (m): a bin mean of a few dozen returns.
const SIGMA_SAMPLE_M: f64 = 0.02;
/// σ of H's second difference over one cell (m): curvature up to
/// ~2·10⁻³ /m² passes (a 500 m vertical curve), a kerb step does not.
const SIGMA_BEND_M: f64 = 0.02;
/// σ of the body's height change from one knot to the next beyond what its
/// tilt carries it (m): loose, the road and the springs move it.
const SIGMA_BODY_STEP_M: f64 = 0.05;
/// σ of the body's tilt change from one knot to the next (rad, ~0.6°):
/// loose, a turn's roll builds up within a few tenths of a second.
const SIGMA_BODY_TILT: f64 = 0.01;
/// Least-squares passes: the first unweighted, then reweighted (Cauchy).
/// A redescending loss, not Huber: bins of a car's sill or a kerb sit
/// centimetres above the road on one side of the path, and even at Huber's
/// linear weight they bend the field, which reads as the sensors pitched
/// towards their view.
const PASSES: usize = 6;
/// Samples needed per sensor for an answer.
const MIN_SAMPLES: usize = 200;
/// Cells of road both sensors must have seen: the rear must see road the
/// front saw (a short drive seen only from far away shares none, and
/// nothing ties the two sensors' planes together).
const MIN_SHARED_CELLS: usize = 12;
/// Columns of the target's plane (A₁, B₁, C₁).
const MOUNT_COLS: usize = 3;
/// Terms of one observation row: the mount, 4 field corners, 2 knots × 3.
const ROW_TERMS: usize = 13;

/// One sensor's input to the road model.
pub struct RoadSensor<'a> {
    /// Stamped ground estimates (their samples are in the sensor frame).
    pub grounds: &'a [(u64, GroundEstimate)],
    /// The sensor's levelling over the drive (the frame the samples are
    /// placed in; the answer is relative to it).
    pub level: &'a GroundSummary,
    /// Planar pose of this sensor's levelled frame in the reference's.
    pub mount: Se2,
}

/// Contiguous stretches of the drive the jackknife leaves out in turn.
pub const JACKKNIFE_BLOCKS: usize = 10;

/// The road model's answer.
#[derive(Debug, Clone)]
pub struct RoadSolution {
    /// Each sensor's height, roll and pitch over the body's plane: the
    /// reference's is its levelling, the target's is relative to it (the
    /// summaries' σ kept).
    pub mounts: [GroundSummary; 2],
    /// The same, solved again without each of `JACKKNIFE_BLOCKS`
    /// contiguous stretches of the drive (delete-one-block jackknife,
    /// Künsch 1989, at the final robust weights): the spread of whatever
    /// is derived from them is that quantity's σ. Blocks, not scans: a
    /// stretch of road is seen by many scans of both sensors, and their
    /// samples' errors go together.
    pub replicates: Vec<[GroundSummary; 2]>,
}

/// The 4 field columns a point is interpolated from, with their weights.
type Corners = [(usize, f64); 4];
/// Grid nodes of the height field: (stretch, i, j) → column.
type Nodes = FxHashMap<(u32, i64, i64), usize>;
/// A sparse row (column, coefficient) and its measured height; single
/// precision (the daemon holds up to 2048 ground fits a sensor),
/// accumulated in double.
type Row = (heapless::Vec<(u32, f32), ROW_TERMS>, f32);
/// Upper triangle of a symmetric sparse matrix, (row ≥ col) → value.
type Normal = FxHashMap<(usize, usize), f64>;

/// Solves the road model for two sensors (reference first) along the
/// reference's trajectory, with the vehicle's body point `body` in the
/// reference's levelled frame. None when a sensor left too few samples on
/// the path, or the two saw too little of the same road.
pub fn solve(traj: &[TrajSample], sensors: [RoadSensor<'_>; 2], body: Vector2<f64>) -> Option<RoadSolution> {
    let stretch = stretches(traj);
    let nodes = corridor_nodes(traj, &stretch, body);
    let knots = traj.len();
    let n = MOUNT_COLS + 3 * knots + nodes.len();
    let field = |seg: u32, w: &Vector2<f64>| field_corners(&nodes, MOUNT_COLS + 3 * knots, seg, w);
    if !long_enough(traj, &sensors) {
        return None;
    }
    let obs = observe(traj, &stretch, &sensors, body, &field)?;
    if obs.shared_cells < MIN_SHARED_CELLS {
        return None;
    }
    let prior = priors(traj, &stretch, &nodes, body, n);
    let (x, replicates) = robust_solve(n, &obs.rows, &obs.block_of, &prior)?;
    let mounts = |x: &[f64]| {
        let target = plane_to_mount(x[0], x[1], x[2], sensors[1].level);
        [*sensors[0].level, target]
    };
    Some(RoadSolution {
        mounts: mounts(&x),
        replicates: replicates.iter().map(|xk| mounts(xk)).collect(),
    })
}

/// Whether the drive is at least twice the ground samples' median range:
/// the tilt between the sensors is pinned by the road the vehicle drove
/// over after (or before) seeing it, over a baseline of that range; on a
/// shorter drive most samples lie beyond its ends (the 17 m KITTI split:
/// the model put the pitch 0.6° off at a σ of 0.13°).
fn long_enough(traj: &[TrajSample], sensors: &[RoadSensor<'_>; 2]) -> bool {
    let mut ranges: Vec<f32> = sensors
        .iter()
        .flat_map(|s| s.grounds.iter().flat_map(|(_, g)| g.samples().iter().map(|p| p[0].hypot(p[1]))))
        .collect();
    if ranges.is_empty() {
        return false;
    }
    let mid = ranges.len() / 2;
    let (_, median_range, _) = ranges.select_nth_unstable_by(mid, f32::total_cmp);
    travelled(traj) >= 2.0 * *median_range as f64
}

/// Every grid corner within the corridor of the body's path, one field per
/// unbroken stretch of the track.
fn corridor_nodes(traj: &[TrajSample], stretch: &[Option<u32>], body: Vector2<f64>) -> Nodes {
    let mut nodes = Nodes::default();
    let reach = (CORRIDOR_M / CELL_M).ceil() as i64 + 1;
    for (s, seg) in traj.iter().zip(stretch) {
        let Some(seg) = *seg else { continue };
        let q = s.pose.apply(&body);
        let (ci, cj) = ((q.x / CELL_M).floor() as i64, (q.y / CELL_M).floor() as i64);
        for i in ci - reach..=ci + reach + 1 {
            for j in cj - reach..=cj + reach + 1 {
                let d = Vector2::new(i as f64 * CELL_M, j as f64 * CELL_M) - q;
                if d.norm() <= CORRIDOR_M + CELL_M * std::f64::consts::SQRT_2 {
                    let n = nodes.len();
                    nodes.entry((seg, i, j)).or_insert(n);
                }
            }
        }
    }
    nodes
}

/// Bilinear weights of the 4 corners of w's cell, as (column, weight),
/// columns from `first`; None off the corridor.
fn field_corners(nodes: &Nodes, first: usize, seg: u32, w: &Vector2<f64>) -> Option<Corners> {
    let (fx, fy) = (w.x / CELL_M, w.y / CELL_M);
    let (i, j) = (fx.floor() as i64, fy.floor() as i64);
    let (u, v) = (fx - i as f64, fy - j as f64);
    let mut out = [(0, 0.0); 4];
    for (k, (di, dj)) in [(0, 0), (1, 0), (0, 1), (1, 1)].into_iter().enumerate() {
        let idx = *nodes.get(&(seg, i + di, j + dj))?;
        let wu = if di == 1 { u } else { 1.0 - u };
        let wv = if dj == 1 { v } else { 1.0 - v };
        out[k] = (first + idx, wu * wv);
    }
    Some(out)
}

/// The observation rows, the jackknife block of each, and how many field
/// cells both sensors saw.
struct Observations {
    rows: Vec<Row>,
    block_of: Vec<u8>,
    shared_cells: usize,
}

/// One row per ground sample placed on the corridor (step 4 of the module
/// doc). None when a sensor left fewer than `MIN_SAMPLES`.
fn observe(
    traj: &[TrajSample],
    stretch: &[Option<u32>],
    sensors: &[RoadSensor<'_>; 2],
    body: Vector2<f64>,
    field: &dyn Fn(u32, &Vector2<f64>) -> Option<Corners>,
) -> Option<Observations> {
    // A ground estimate places samples only where the vehicle's pose is
    // known: both knots around its stamp in one stretch.
    let placed: Vec<Vec<_>> = sensors
        .iter()
        .map(|s| {
            s.grounds
                .iter()
                .filter_map(|(t, g)| {
                    let (pose, seg) = (pose_at(traj, *t)?, stretch_at(traj, stretch, *t)?);
                    let i = traj.partition_point(|k| k.stamp_ns <= *t);
                    let (a, b) = (traj[i - 1].stamp_ns, traj[i].stamp_ns);
                    let u = (*t - a) as f64 / (b - a) as f64;
                    Some((*t, g, pose, seg, [(i - 1, 1.0 - u), (i, u)]))
                })
                .collect()
        })
        .collect();
    // The blocks divide the time the placed samples span, not the
    // estimates': fits from before the trajectory's first pose (the
    // daemon's window keeps them by count) would leave blocks empty.
    let (t_first, t_last) = placed.iter().flatten().fold((u64::MAX, 0), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let span = (t_last.saturating_sub(t_first)).max(1) as f64;
    let block = |t: u64| (((t.saturating_sub(t_first)) as f64 / span * JACKKNIFE_BLOCKS as f64) as usize).min(JACKKNIFE_BLOCKS - 1) as u8;
    let mut rows: Vec<Row> = Vec::new();
    let mut block_of = Vec::new();
    let mut seen_by: FxHashMap<usize, u8> = FxHashMap::default();
    for (si, (s, ps)) in sensors.iter().zip(&placed).enumerate() {
        let level = tilt_rotation(s.level.roll, s.level.pitch);
        let first = rows.len();
        for &(t, g, pose, seg, knots) in ps {
            let q = pose.apply(&body);
            let sensor_pose = pose.compose(&s.mount);
            for p in g.samples() {
                let p = level * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let w = sensor_pose.apply(&Vector2::new(p.x, p.y));
                let Some(cw) = field(seg, &w) else { continue };
                let mut row: heapless::Vec<(u32, f32), ROW_TERMS> = heapless::Vec::new();
                let mut h = p.z;
                if si == 0 {
                    h += s.level.height;
                } else {
                    let _ = row.extend_from_slice(&[(0, p.x as f32), (1, p.y as f32), (2, 1.0)]);
                }
                for (c, a) in cw {
                    let _ = row.push((c as u32, a as f32));
                    if a >= 0.25 {
                        *seen_by.entry(c).or_insert(0) |= 1 << si;
                    }
                }
                let d = w - q;
                for (k, lam) in knots {
                    let c = (MOUNT_COLS + 3 * k) as u32;
                    let _ = row.extend_from_slice(&[(c, -lam as f32), (c + 1, (-lam * d.x) as f32), (c + 2, (-lam * d.y) as f32)]);
                }
                rows.push((row, h as f32));
                block_of.push(block(t));
            }
        }
        if rows.len() - first < MIN_SAMPLES {
            return None;
        }
    }
    let shared_cells = seen_by.values().filter(|&&m| m == 3).count();
    Some(Observations {
        rows,
        block_of,
        shared_cells,
    })
}

/// The prior's terms, common to every solve: smoothness of H, of the body
/// from knot to knot within a stretch, and the gauge (a plane added to H
/// and the body), a ridge far below any data weight.
fn priors(traj: &[TrajSample], stretch: &[Option<u32>], nodes: &Nodes, body: Vector2<f64>, n: usize) -> Normal {
    let mut prior = Normal::default();
    let mut add_term = |terms: &[(usize, f64)], weight: f64| {
        for (a, &(ca, va)) in terms.iter().enumerate() {
            for &(cb, vb) in &terms[..=a] {
                *prior.entry((ca.max(cb), ca.min(cb))).or_insert(0.0) += weight * va * vb;
            }
        }
    };
    let first_node = MOUNT_COLS + 3 * traj.len();
    let bend_w = (SIGMA_SAMPLE_M / SIGMA_BEND_M).powi(2);
    for (&(seg, i, j), &k) in nodes {
        for (di, dj) in [(1, 0), (0, 1)] {
            if let (Some(&a), Some(&b)) = (nodes.get(&(seg, i - di, j - dj)), nodes.get(&(seg, i + di, j + dj))) {
                add_term(&[(first_node + a, 1.0), (first_node + k, -2.0), (first_node + b, 1.0)], bend_w);
            }
        }
    }
    let (step_w, tilt_w) = (
        (SIGMA_SAMPLE_M / SIGMA_BODY_STEP_M).powi(2),
        (SIGMA_SAMPLE_M / SIGMA_BODY_TILT).powi(2),
    );
    for k in 1..traj.len() {
        if stretch[k].is_none() || stretch[k] != stretch[k - 1] {
            continue;
        }
        let (a, b) = (MOUNT_COLS + 3 * (k - 1), MOUNT_COLS + 3 * k);
        let dq = traj[k].pose.apply(&body) - traj[k - 1].pose.apply(&body);
        add_term(&[(b, 1.0), (a, -1.0), (a + 1, -dq.x), (a + 2, -dq.y)], step_w);
        add_term(&[(b + 1, 1.0), (a + 1, -1.0)], tilt_w);
        add_term(&[(b + 2, 1.0), (a + 2, -1.0)], tilt_w);
    }
    for k in MOUNT_COLS..n {
        *prior.entry((k, k)).or_insert(0.0) += 1e-6;
    }
    prior
}

/// The normal matrix's structure, which every reweighting pass and
/// jackknife replicate shares: its lower-triangle entries in column-major
/// order, each row's term pairs as positions in them, and the symbolic
/// Cholesky factorization (the fill-reducing ordering, a third of a solve),
/// made once. Accumulating into positions, not a map, keeps each entry's
/// sum in the order it had.
struct Pattern {
    matrix: SymbolicSparseColMat<usize>,
    /// Per row, for a in 0..len and b in 0..=a, the entry of (a, b).
    pairs: Vec<u32>,
    llt: SymbolicLlt<usize>,
}

impl Pattern {
    fn new(n: usize, rows: &[Row], prior: &Normal) -> Option<Pattern> {
        let key = |ca: usize, cb: usize| (ca.max(cb), ca.min(cb));
        let mut keys: Vec<(usize, usize)> = prior.keys().copied().collect();
        for (row, _) in rows {
            for (a, &(ca, _)) in row.iter().enumerate() {
                keys.extend(row[..=a].iter().map(|&(cb, _)| key(ca as usize, cb as usize)));
            }
        }
        // Column-major: by column (the smaller index), then row.
        keys.sort_unstable_by_key(|&(r, c)| (c, r));
        keys.dedup();
        let index: FxHashMap<(usize, usize), u32> = keys.iter().enumerate().map(|(i, &k)| (k, i as u32)).collect();
        let mut pairs = Vec::new();
        for (row, _) in rows {
            for (a, &(ca, _)) in row.iter().enumerate() {
                pairs.extend(row[..=a].iter().map(|&(cb, _)| index[&key(ca as usize, cb as usize)]));
            }
        }
        let mut col_ptr = vec![0usize; n + 1];
        for &(_, c) in &keys {
            col_ptr[c + 1] += 1;
        }
        for c in 0..n {
            col_ptr[c + 1] += col_ptr[c];
        }
        let row_idx = keys.iter().map(|&(r, _)| r).collect();
        let matrix = SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx);
        let llt = SymbolicLlt::try_new(matrix.as_ref(), Side::Lower).ok()?;
        Some(Pattern { matrix, pairs, llt })
    }

    /// The prior's values at the pattern's entries.
    fn values_of(&self, prior: &Normal) -> Vec<f64> {
        let (cols, rows) = (self.matrix.col_ptr(), self.matrix.row_idx());
        let mut v = vec![0.0; rows.len()];
        for c in 0..cols.len() - 1 {
            for i in cols[c]..cols[c + 1] {
                v[i] = prior.get(&(rows[i], c)).copied().unwrap_or(0.0);
            }
        }
        v
    }

    /// Solves (the matrix with `values`) x = `atb` by sparse Cholesky.
    fn solve(&self, values: &[f64], atb: &[f64]) -> Option<Vec<f64>> {
        let m = SparseColMatRef::new(self.matrix.as_ref(), values);
        let llt = Llt::try_new_with_symbolic(self.llt.clone(), m, Side::Lower).ok()?;
        let n = atb.len();
        let rhs = faer::Mat::<f64>::from_fn(n, 1, |i, _| atb[i]);
        let sol = faer::linalg::solvers::Solve::solve(&llt, &rhs);
        Some((0..n).map(|i| sol[(i, 0)]).collect())
    }
}

/// Iteratively reweighted least squares (Cauchy at 2 σ of the residuals'
/// robust spread), then the delete-one-block jackknife at the final
/// weights. Returns the solution and the replicates.
fn robust_solve(n: usize, rows: &[Row], block_of: &[u8], prior: &Normal) -> Option<(Vec<f64>, Vec<Vec<f64>>)> {
    let pattern = Pattern::new(n, rows, prior)?;
    let prior_values = pattern.values_of(prior);
    let nnz = prior_values.len();
    let mut weights = vec![1.0; rows.len()];
    for pass in 0..PASSES {
        // Normal equations per block; the whole is their sum plus the prior.
        let mut ata_b = vec![vec![0.0; nnz]; JACKKNIFE_BLOCKS];
        let mut atb_b = vec![vec![0.0; n]; JACKKNIFE_BLOCKS];
        let mut used = [false; JACKKNIFE_BLOCKS];
        let mut at = 0;
        for (((row, h), w), &bk) in rows.iter().zip(&weights).zip(block_of) {
            let (ata, atb) = (&mut ata_b[bk as usize], &mut atb_b[bk as usize]);
            used[bk as usize] = true;
            for (a, &(ca, va)) in row.iter().enumerate() {
                let va = va as f64;
                atb[ca as usize] += w * va * *h as f64;
                for &(_, vb) in &row[..=a] {
                    ata[pattern.pairs[at] as usize] += w * va * vb as f64;
                    at += 1;
                }
            }
        }
        let mut ata = prior_values.clone();
        let mut atb = vec![0.0; n];
        for (m, v) in ata_b.iter().zip(&atb_b) {
            for (a, e) in ata.iter_mut().zip(m) {
                *a += e;
            }
            for (a, b) in atb.iter_mut().zip(v) {
                *a += b;
            }
        }
        let x = pattern.solve(&ata, &atb)?;
        if x.iter().any(|v| !v.is_finite()) {
            return None;
        }
        if pass + 1 == PASSES {
            let mut replicates = Vec::new();
            for ((m, v), _) in ata_b.iter().zip(&atb_b).zip(used).filter(|(_, u)| *u) {
                let ata_k: Vec<f64> = ata.iter().zip(m).map(|(a, e)| a - e).collect();
                let atb_k: Vec<f64> = atb.iter().zip(v).map(|(a, b)| a - b).collect();
                if let Some(xk) = pattern
                    .solve(&ata_k, &atb_k)
                    .filter(|xk| xk[..MOUNT_COLS].iter().all(|v| v.is_finite()))
                {
                    replicates.push(xk);
                }
            }
            return Some((x, replicates));
        }
        let res: Vec<f64> = rows
            .iter()
            .map(|(row, h)| *h as f64 - row.iter().map(|&(c, v)| v as f64 * x[c as usize]).sum::<f64>())
            .collect();
        let mut a: Vec<f64> = res.iter().map(|r| r.abs()).collect();
        a.sort_unstable_by(f64::total_cmp);
        let k = 2.0 * (1.4826 * a[a.len() / 2]).max(1e-3);
        weights = res.iter().map(|r| 1.0 / (1.0 + (r / k).powi(2))).collect();
    }
    None
}

/// A sensor's height, roll and pitch from its plane h = a x + b y + c in
/// its levelled frame `level`.
fn plane_to_mount(a: f64, b: f64, c: f64, level: &GroundSummary) -> GroundSummary {
    let v = Vector3::new(-a, -b, 1.0);
    let up = tilt_rotation(level.roll, level.pitch).transpose() * (v / v.norm());
    let (roll, pitch) = tilt_from_up(&up);
    GroundSummary {
        height: -c / v.norm(),
        roll,
        pitch,
        ..*level
    }
}

/// Longest gap between two poses of one stretch (ns).
const MAX_GAP_NS: u64 = 500_000_000;

/// The unbroken stretch each pose belongs to: a predicted pose (None)
/// or a gap in the track ends one. The model ties the road a sensor saw to
/// the road under the wheels through the odometry between the two
/// moments; across a lost track that link is whatever the prediction
/// guessed, and the same road is laid down twice, metres apart.
fn stretches(traj: &[TrajSample]) -> Vec<Option<u32>> {
    let mut id = 0u32;
    let mut prev: Option<&TrajSample> = None;
    traj.iter()
        .map(|s| {
            let cont = prev.is_some_and(|p| p.ok && s.stamp_ns.saturating_sub(p.stamp_ns) <= MAX_GAP_NS);
            prev = Some(s);
            if !s.ok {
                return None;
            }
            if !cont {
                id += 1;
            }
            Some(id)
        })
        .collect()
}

/// The stretch at `t`: both poses around it in the same one.
fn stretch_at(traj: &[TrajSample], stretch: &[Option<u32>], t: u64) -> Option<u32> {
    let i = traj.partition_point(|s| s.stamp_ns <= t);
    if i == 0 || i >= traj.len() {
        return None;
    }
    stretch[i - 1].filter(|a| stretch[i] == Some(*a))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::iso_from_xyzrpy;
    use crate::sim::ground::Ground;
    use nalgebra::{Isometry3, Point3};

    /// A predicted pose, or a gap in the track, ends a stretch; the samples
    /// around a predicted pose belong to none.
    #[test]
    fn stretches_end_at_lost_poses_and_gaps() {
        let s = |t_ms: u64, ok: bool| TrajSample {
            stamp_ns: t_ms * 1_000_000,
            pose: Se2::IDENTITY,
            cov: nalgebra::Matrix3::identity(),
            ok,
        };
        let traj = [
            s(0, true),
            s(100, true),
            s(200, false),
            s(300, true),
            s(400, true),
            s(1000, true),
            s(1100, true),
        ];
        let st = stretches(&traj);
        assert_eq!(st, [Some(1), Some(1), None, Some(2), Some(2), Some(3), Some(3)]);
        assert_eq!(stretch_at(&traj, &st, 50_000_000), Some(1));
        assert_eq!(stretch_at(&traj, &st, 150_000_000), None);
        assert_eq!(stretch_at(&traj, &st, 350_000_000), Some(2));
        assert_eq!(stretch_at(&traj, &st, 700_000_000), None);
        assert_eq!(stretch_at(&traj, &st, 2_000_000_000), None);
    }

    /// A front and a rear sensor (seeing the ground only 27–60 m away) on a
    /// vehicle that circles over an undulating road, its body rolled out
    /// of the turn on its springs and pitching at 2 Hz: the road model must
    /// give the rear's height and tilt relative to the front, where each
    /// scan's own view of the ground is tilted by up to 0.7°, and with a
    /// seventh of the samples raised 5 cm. A body taken as riding the road
    /// rigidly reads the springs' roll as the mounts'.
    #[test]
    fn recovers_the_relative_mount_of_a_body_on_its_springs() {
        let road = Ground::classic(0.01, -0.005, 0.15, 120.0);
        let deg = f64::to_radians;
        let mounts = [
            iso_from_xyzrpy(1.6, 0.0, 1.9, 0.0, deg(0.3), 0.0),
            iso_from_xyzrpy(-1.2, 0.05, 1.88, deg(0.3), deg(-0.2), deg(179.2)),
        ];
        // The vehicle on the road at time t: a 60 m circle at 10 m/s, the
        // body rolled 0.5° out of the turn and pitching ±0.1° at 2 Hz.
        let vehicle = |t: f64| -> Isometry3<f64> {
            let a = t * 10.0 / 60.0;
            let (x, y, yaw) = (60.0 * a.cos(), 60.0 * a.sin(), a + std::f64::consts::FRAC_PI_2);
            let (gx, gy) = road.grad(x, y);
            let (along, left) = (gx * yaw.cos() + gy * yaw.sin(), -gx * yaw.sin() + gy * yaw.cos());
            let springs = iso_from_xyzrpy(0.0, 0.0, 0.0, deg(0.5), deg(0.1) * (std::f64::consts::TAU * 2.0 * t).sin(), 0.0);
            iso_from_xyzrpy(x, y, road.z(x, y), left.atan(), -along.atan(), yaw) * springs
        };
        let mut traj = Vec::new();
        let mut grounds: [Vec<(u64, GroundEstimate)>; 2] = [Vec::new(), Vec::new()];
        for k in 0..600i32 {
            let t = k as f64 * 0.1;
            let stamp = (t * 1e9) as u64;
            let v = vehicle(t);
            let front = v * mounts[0];
            let (_, _, yaw_f) = front.rotation.euler_angles();
            traj.push(TrajSample {
                stamp_ns: stamp,
                pose: Se2::new(front.translation.x, front.translation.y, yaw_f),
                cov: nalgebra::Matrix3::identity() * 1e-6,
                ok: true,
            });
            for (si, m) in mounts.iter().enumerate() {
                // The rear scans 50 ms after the front.
                let ts = t + 0.05 * si as f64;
                let s = vehicle(ts) * m;
                let (_, _, yaw) = s.rotation.euler_angles();
                let mut g = GroundEstimate::prior(0.0, 0.0, 0.0);
                for r in (27..=60i32).step_by(3) {
                    for az in (-60..=60i32).step_by(10) {
                        let a = yaw + deg(az as f64);
                        let (x, y) = (s.translation.x + r as f64 * a.cos(), s.translation.y + r as f64 * a.sin());
                        // One bin in seven is a car's sill or a kerb, 5 cm up.
                        let clutter = if (k + r + az) % 7 == 0 { 0.05 } else { 0.0 };
                        let p = s.inverse() * Point3::new(x, y, road.z(x, y) + clutter);
                        if (g.n_samples as usize) < g.samples.len() {
                            g.samples[g.n_samples as usize] = [p.x as f32, p.y as f32, p.z as f32];
                            g.n_samples += 1;
                        }
                    }
                }
                grounds[si].push(((ts * 1e9) as u64, g));
            }
        }
        // Levelling a little off the truth (as a drive's median would be).
        let level = |h: f64, r: f64, p: f64| GroundSummary {
            height: h,
            roll: deg(r),
            pitch: deg(p),
            std_height: 0.01,
            std_roll: 1e-3,
            std_pitch: 1e-3,
            n: 600,
            centroid: [40.0, 0.0],
        };
        let (lf, lr) = (level(1.92, 0.1, 0.2), level(1.86, 0.4, -0.35));
        let rel = mounts[0].inverse() * mounts[1];
        let x = crate::calibrate::planar_of(&rel, &lf, &lr);
        let body = Vector2::new(-1.6, 0.0);
        let run = |traj: &[TrajSample], rear: &[(u64, GroundEstimate)]| {
            let front = RoadSensor {
                grounds: &grounds[0],
                level: &lf,
                mount: Se2::new(0.0, 0.0, 0.0),
            };
            let rear = RoadSensor {
                grounds: rear,
                level: &lr,
                mount: x,
            };
            solve(traj, [front, rear], body)
        };
        let vertical = |m: &[GroundSummary; 2]| {
            let x = crate::calibrate::planar_of(&rel, &m[0], &m[1]);
            let p = crate::geometry::PoseDeg::from_iso(&crate::calibrate::compose(&x, &m[0], &m[1]));
            [p.z, p.roll_deg, p.pitch_deg]
        };
        let truth = crate::geometry::PoseDeg::from_iso(&rel);
        let sol = run(&traj, &grounds[1]).expect("enough samples on the path");
        // One replicate per left-out stretch; they move (the data differ)
        // and each is still an answer about the same mounts.
        assert_eq!(sol.replicates.len(), JACKKNIFE_BLOCKS);
        let pitches: Vec<f64> = sol.replicates.iter().map(|r| vertical(r)[2]).collect();
        let spread = pitches.iter().cloned().fold(f64::MIN, f64::max) - pitches.iter().cloned().fold(f64::MAX, f64::min);
        assert!(spread > 1e-6 && spread < 0.05, "replicate pitches {pitches:?}");
        let [z, roll, pitch] = vertical(&sol.mounts);
        assert!((z - truth.z).abs() < 0.003, "z {z} vs {}", truth.z);
        assert!(
            (roll - truth.roll_deg).abs() < 0.01 && (pitch - truth.pitch_deg).abs() < 0.01,
            "{roll} {pitch} vs {truth:?}"
        );
        // Ground fits from before the trajectory's first pose (the daemon's
        // window keeps them by count, not time) place nothing and leave no
        // stretch of the jackknife empty.
        let late = run(&traj[200..], &grounds[1]).expect("40 s of the drive");
        assert_eq!(late.replicates.len(), JACKKNIFE_BLOCKS);
        // Without its samples a sensor gives no answer.
        assert!(run(&traj, &[]).is_none());
        // Nor does a drive on which the rear never sees the road the front
        // saw (5 s at 10 m/s against ground 27–60 m away).
        assert!(run(&traj[..50], &grounds[1]).is_none());
    }
}
