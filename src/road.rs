//! The road under the wheels: z, roll and pitch of both sensors relative to
//! the ground the vehicle stands on, from a height field stitched along the
//! path out of both sensors' ground samples.
//!
//! A sensor aimed level sees the ground only tens of metres away (27–60 m
//! for a 32-beam unit at −4°), and one scan's fit, extrapolated to the
//! sensor, bends with the road's profile out there: per 10 s the tilt swings
//! by tenths of a degree, and a front and a rear sensor see different
//! stretches of road at any instant. But the front sees the road the
//! vehicle will stand on, and the rear the road it stood on. So:
//!
//! 1. place every ground sample (bin means of a scan's ground inliers, in
//!    the sensor's levelled frame) in the reference's odometry frame with
//!    the planar poses and the planar extrinsic X;
//! 2. model the road as a height field H, bilinear on a grid along the
//!    vehicle's path (the samples off the path are left out: the roadside
//!    is not the road);
//! 3. a sample (x, y, h) of sensor i, seen at world position w while the
//!    vehicle's body point was at q, is linear in the unknowns:
//!    h = Aᵢ x + Bᵢ y + Cᵢ + H(w) − H(q) − ∇H(q)·(w − q),
//!    the sensor's plane relative to the body (A, B, C, as in
//!    `preprocess::ground::fit`) plus the road's height above the tangent
//!    plane under the vehicle;
//! 4. solve (H, A₀, B₀, C₀, A₁, B₁, C₁) by sparse least squares with a weak
//!    smoothness prior on H, reweighted with a Cauchy loss.
//!
//! Adding a plane to H leaves every equation unchanged (that is the road's
//! own slope, which no mount sees): a tiny ridge fixes it. What pins the
//! mounts is that the road under the wheels must be the road both sensors
//! saw ahead and behind.

use crate::calibrate::pose_at;
use crate::geometry::{tilt_from_up, tilt_rotation, Se2};
use crate::handeye::pairs::{travelled, TrajSample};
use crate::preprocess::ground::GroundEstimate;
use crate::vertical::GroundSummary;
use faer::sparse::{SparseColMat, Triplet};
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
/// Least-squares passes: the first unweighted, then reweighted (Cauchy).
/// A redescending loss, not Huber: bins of a car's sill or a kerb sit
/// centimetres above the road on one side of the path, and even at Huber's
/// linear weight they bend the whole field into a bowl, which reads as
/// both sensors pitched towards their view (measured: one 0.1 m-noise
/// drive 0.12° off with Huber, 0.006° with Cauchy; the weights settle in
/// about five passes).
const PASSES: usize = 6;
/// Samples needed per sensor for an answer.
const MIN_SAMPLES: usize = 200;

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
    /// Each sensor's height, roll and pitch over the road under the
    /// vehicle (the summaries' σ kept).
    pub mounts: [GroundSummary; 2],
    /// The same, solved again without each of `JACKKNIFE_BLOCKS`
    /// contiguous stretches of the drive (delete-one-block jackknife,
    /// Künsch 1989, at the final robust weights): the spread of whatever
    /// is derived from them is that quantity's σ. Blocks, not scans: a
    /// stretch of road is seen by many scans of both sensors, and their
    /// samples' errors go together.
    pub replicates: Vec<[GroundSummary; 2]>,
}

/// Solves the road model for two sensors (reference first) along the
/// reference's trajectory, with the vehicle's body point `body` in the
/// reference's levelled frame. None when a sensor left too few samples on
/// the path or the drive was too short.
pub fn solve(traj: &[TrajSample], sensors: [RoadSensor<'_>; 2], body: Vector2<f64>) -> Option<RoadSolution> {
    let stretch = stretches(traj);
    // Nodes: every grid corner within the corridor of the body's path, one
    // field per unbroken stretch of the track.
    let mut nodes: FxHashMap<(u32, i64, i64), usize> = FxHashMap::default();
    let reach = (CORRIDOR_M / CELL_M).ceil() as i64 + 1;
    for (s, seg) in traj.iter().zip(&stretch) {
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
    // The model stands on the road the vehicle drove over after (or
    // before) seeing it: a drive shorter than twice the typical ground
    // range leaves most samples beyond its ends, and the bowl direction
    // unpinned (the 17 m KITTI split: 0.6° in pitch, against 0.16° for the
    // medians). Then the summaries stand.
    let driven = travelled(traj);
    let mut ranges: Vec<f32> = sensors
        .iter()
        .flat_map(|s| s.grounds.iter().flat_map(|(_, g)| g.samples().iter().map(|p| p[0].hypot(p[1]))))
        .collect();
    if ranges.is_empty() {
        return None;
    }
    let mid = ranges.len() / 2;
    let (_, median_range, _) = ranges.select_nth_unstable_by(mid, f32::total_cmp);
    if driven < 2.0 * *median_range as f64 {
        return None;
    }
    let nh = nodes.len();
    let n = 6 + nh;
    // Bilinear weights of the 4 corners of w's cell (columns of H).
    let corners = |seg: u32, w: &Vector2<f64>| -> Option<[(usize, f64); 4]> {
        let (fx, fy) = (w.x / CELL_M, w.y / CELL_M);
        let (i, j) = (fx.floor() as i64, fy.floor() as i64);
        let (u, v) = (fx - i as f64, fy - j as f64);
        let mut out = [(0, 0.0); 4];
        for (k, (di, dj)) in [(0, 0), (1, 0), (0, 1), (1, 1)].into_iter().enumerate() {
            let idx = *nodes.get(&(seg, i + di, j + dj))?;
            let wu = if di == 1 { u } else { 1.0 - u };
            let wv = if dj == 1 { v } else { 1.0 - v };
            out[k] = (6 + idx, wu * wv);
        }
        Some(out)
    };
    // Rows: (column, coefficient) lists and the measured height; single
    // precision (≤ 27 terms, 224 bytes a row: the daemon's window holds up
    // to 512 scans a sensor), accumulated in double.
    let mut rows: Vec<(heapless::Vec<(u32, f32), 27>, f32)> = Vec::new();
    let mut block_of: Vec<u8> = Vec::new();
    // A ground estimate places samples only where the vehicle's pose is
    // known: the body point, its stretch and its cell.
    let placed: Vec<Vec<_>> = sensors
        .iter()
        .map(|s| {
            s.grounds
                .iter()
                .filter_map(|(t, g)| {
                    let (pose, seg) = (pose_at(traj, *t)?, stretch_at(traj, &stretch, *t)?);
                    let q = pose.apply(&body);
                    Some((*t, g, pose, seg, q, corners(seg, &q)?))
                })
                .collect()
        })
        .collect();
    // The blocks divide the time the placed samples span, not the
    // estimates': fits from before the trajectory's first pose (the
    // daemon's window kept them, by count) left those blocks empty (a 51 s
    // window: 6–8 replicates of 10, so no jackknife, and the vertical's σ
    // fell back to the fits' spread, 5 cm / 0.2°: undetermined).
    let (t_first, t_last) = placed.iter().flatten().fold((u64::MAX, 0), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let span = (t_last.saturating_sub(t_first)).max(1) as f64;
    let block = |t: u64| (((t.saturating_sub(t_first)) as f64 / span * JACKKNIFE_BLOCKS as f64) as usize).min(JACKKNIFE_BLOCKS - 1) as u8;
    for (si, (s, ps)) in sensors.iter().zip(&placed).enumerate() {
        let level = tilt_rotation(s.level.roll, s.level.pitch);
        let first = rows.len();
        for &(t, g, pose, seg, q, cq) in ps {
            // ∇H(q) by central differences one cell apart: exact on a
            // quadratic road, where the bilinear cell's own slope is off by
            // up to curvature × half a cell (measured on the clean loop: the
            // relative pitch 0.087° → 0.062° off, with 48 samples a scan).
            let mut grad_q: heapless::Vec<(usize, Vector2<f64>), 16> = heapless::Vec::new();
            let mut all = true;
            for (e, sgn) in [(Vector2::x(), 1.0), (Vector2::x(), -1.0), (Vector2::y(), 1.0), (Vector2::y(), -1.0)] {
                let Some(c) = corners(seg, &(q + sgn * CELL_M * e)) else {
                    all = false;
                    break;
                };
                for (col, a) in c {
                    let _ = grad_q.push((col, e * (sgn * a / (2.0 * CELL_M))));
                }
            }
            if !all {
                continue;
            }
            let sensor_pose = pose.compose(&s.mount);
            for p in g.samples() {
                let p = level * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let w = sensor_pose.apply(&Vector2::new(p.x, p.y));
                let Some(cw) = corners(seg, &w) else { continue };
                let mut row: heapless::Vec<(u32, f32), 27> = heapless::Vec::new();
                let (c0, x0, y0) = (3 * si as u32, p.x as f32, p.y as f32);
                let _ = row.extend_from_slice(&[(c0, x0), (c0 + 1, y0), (c0 + 2, 1.0)]);
                let mut add = |c: usize, a: f64| match row.iter_mut().find(|(k, _)| *k as usize == c) {
                    Some(e) => e.1 += a as f32,
                    None => {
                        let _ = row.push((c as u32, a as f32));
                    }
                };
                for (c, a) in cw {
                    add(c, a);
                }
                for (c, a) in cq {
                    add(c, -a);
                }
                for (c, g) in &grad_q {
                    add(*c, -g.dot(&(w - q)));
                }
                rows.push((row, p.z as f32));
                block_of.push(block(t));
            }
        }
        if rows.len() - first < MIN_SAMPLES {
            return None;
        }
    }
    // Smoothness of H: second differences along both grid axes.
    let bend_w = (SIGMA_SAMPLE_M / SIGMA_BEND_M).powi(2);
    let mut bends: Vec<[usize; 3]> = Vec::new();
    for (&(seg, i, j), &k) in &nodes {
        for (di, dj) in [(1, 0), (0, 1)] {
            if let (Some(&a), Some(&b)) = (nodes.get(&(seg, i - di, j - dj)), nodes.get(&(seg, i + di, j + dj))) {
                bends.push([6 + a, 6 + k, 6 + b]);
            }
        }
    }
    // The prior's terms, common to every solve: smoothness of H and the
    // gauge (a plane added to H), a ridge far below any data weight.
    let mut prior: FxHashMap<(usize, usize), f64> = FxHashMap::default();
    for b in &bends {
        let c = [1.0, -2.0, 1.0];
        for a in 0..3 {
            for d in 0..=a {
                *prior.entry((b[a].max(b[d]), b[a].min(b[d]))).or_insert(0.0) += bend_w * c[a] * c[d];
            }
        }
    }
    for k in 6..n {
        *prior.entry((k, k)).or_insert(0.0) += 1e-6;
    }
    let factor_solve = |ata: &FxHashMap<(usize, usize), f64>, atb: &[f64]| -> Option<Vec<f64>> {
        let trips: Vec<Triplet<usize, usize, f64>> = ata.iter().map(|(&(r, c), &v)| Triplet::new(r, c, v)).collect();
        let m = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &trips).ok()?;
        let llt = m.sp_cholesky(Side::Lower).ok()?;
        let rhs = faer::Mat::<f64>::from_fn(n, 1, |i, _| atb[i]);
        let sol = faer::linalg::solvers::Solve::solve(&llt, &rhs);
        Some((0..n).map(|i| sol[(i, 0)]).collect())
    };
    let mut weights = vec![1.0; rows.len()];
    let mut x = vec![0.0; n];
    let mut replicates = Vec::new();
    for pass in 0..PASSES {
        // Normal equations per block; the whole is their sum plus the prior.
        let mut ata_b: Vec<FxHashMap<(usize, usize), f64>> = vec![FxHashMap::default(); JACKKNIFE_BLOCKS];
        let mut atb_b = vec![vec![0.0; n]; JACKKNIFE_BLOCKS];
        for (((row, h), w), &bk) in rows.iter().zip(&weights).zip(&block_of) {
            let (ata, atb) = (&mut ata_b[bk as usize], &mut atb_b[bk as usize]);
            for (a, &(ca, va)) in row.iter().enumerate() {
                let (ca, va) = (ca as usize, va as f64);
                atb[ca] += w * va * *h as f64;
                for &(cb, vb) in &row[..=a] {
                    let cb = cb as usize;
                    *ata.entry((ca.max(cb), ca.min(cb))).or_insert(0.0) += w * va * vb as f64;
                }
            }
        }
        let mut ata = prior.clone();
        let mut atb = vec![0.0; n];
        for (m, v) in ata_b.iter().zip(&atb_b) {
            for (&k, &e) in m {
                *ata.entry(k).or_insert(0.0) += e;
            }
            for (a, b) in atb.iter_mut().zip(v) {
                *a += b;
            }
        }
        x = factor_solve(&ata, &atb)?;
        if pass + 1 == PASSES {
            for (m, v) in ata_b.iter().zip(&atb_b) {
                if m.is_empty() {
                    continue;
                }
                let mut ata_k = ata.clone();
                for (&k, &e) in m {
                    *ata_k.entry(k).or_insert(0.0) -= e;
                }
                let atb_k: Vec<f64> = atb.iter().zip(v).map(|(a, b)| a - b).collect();
                if let Some(xk) = factor_solve(&ata_k, &atb_k).filter(|xk| xk[..6].iter().all(|v| v.is_finite())) {
                    replicates.push(xk);
                }
            }
            break;
        }
        // Cauchy weights at 2 σ of the residuals' robust spread.
        let res: Vec<f64> = rows
            .iter()
            .map(|(row, h)| *h as f64 - row.iter().map(|&(c, v)| v as f64 * x[c as usize]).sum::<f64>())
            .collect();
        let mut a: Vec<f64> = res.iter().map(|r| r.abs()).collect();
        a.sort_unstable_by(f64::total_cmp);
        let k = 2.0 * (1.4826 * a[a.len() / 2]).max(1e-3);
        weights = res.iter().map(|r| 1.0 / (1.0 + (r / k).powi(2))).collect();
    }
    if x.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let mounts = |x: &[f64]| {
        [0, 1].map(|si| {
            let (a, b, c) = (x[3 * si], x[3 * si + 1], x[3 * si + 2]);
            let l = &sensors[si].level;
            let v = Vector3::new(-a, -b, 1.0);
            let up = tilt_rotation(l.roll, l.pitch).transpose() * (v / v.norm());
            let (roll, pitch) = tilt_from_up(&up);
            GroundSummary {
                height: -c / v.norm(),
                roll,
                pitch,
                ..**l
            }
        })
    };
    Some(RoadSolution {
        mounts: mounts(&x),
        replicates: replicates.iter().map(|xk| mounts(xk)).collect(),
    })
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
    /// vehicle that circles over an undulating road: the road model must
    /// give both mounts' height and tilt over the road under the wheels,
    /// where each scan's own view of the ground is tilted by up to 0.4°, and
    /// with a seventh of the samples raised 5 cm (plain least squares, one
    /// pass, fails this: 0.3° in pitch).
    #[test]
    fn recovers_both_mounts_over_an_undulating_road() {
        let road = Ground::classic(0.01, -0.005, 0.15, 120.0);
        let deg = f64::to_radians;
        let mounts = [
            iso_from_xyzrpy(1.6, 0.0, 1.9, 0.0, deg(0.3), 0.0),
            iso_from_xyzrpy(-1.2, 0.05, 1.88, deg(0.3), deg(-0.2), deg(179.2)),
        ];
        // The vehicle on the road at time t: a 60 m circle at 10 m/s.
        let vehicle = |t: f64| -> Isometry3<f64> {
            let a = t * 10.0 / 60.0;
            let (x, y, yaw) = (60.0 * a.cos(), 60.0 * a.sin(), a + std::f64::consts::FRAC_PI_2);
            let (gx, gy) = road.grad(x, y);
            let (along, left) = (gx * yaw.cos() + gy * yaw.sin(), -gx * yaw.sin() + gy * yaw.cos());
            iso_from_xyzrpy(x, y, road.z(x, y), left.atan(), -along.atan(), yaw)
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
                let s = v * m;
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
                grounds[si].push((stamp, g));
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
        let (_, _, yaw) = rel.rotation.euler_angles();
        let x = Se2::new(rel.translation.x, rel.translation.y, yaw);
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
        let sol = run(&traj, &grounds[1]).expect("enough samples on the path");
        // One replicate per left-out stretch; they move (the data differ)
        // and each is still an answer about the same mounts.
        assert_eq!(sol.replicates.len(), JACKKNIFE_BLOCKS);
        let pitches: Vec<f64> = sol.replicates.iter().map(|r| r[1].pitch.to_degrees()).collect();
        let spread = pitches.iter().cloned().fold(f64::MIN, f64::max) - pitches.iter().cloned().fold(f64::MAX, f64::min);
        assert!(spread > 1e-6 && spread < 0.05, "replicate pitches {pitches:?}");
        let out = sol.mounts;
        for (g, (h, r, p)) in out.iter().zip([(1.9, 0.0, 0.3), (1.88, 0.3, -0.2)]) {
            assert!((g.height - h).abs() < 0.003, "{g:?}");
            assert!(
                (g.roll.to_degrees() - r).abs() < 0.01 && (g.pitch.to_degrees() - p).abs() < 0.01,
                "{g:?}"
            );
        }
        // Ground fits from before the trajectory's first pose (the daemon's
        // window keeps them by count, not time) place nothing and leave no
        // stretch of the jackknife empty (7 replicates of 10 when the
        // blocks divided the fits' span).
        let late = run(&traj[200..], &grounds[1]).expect("40 s of the drive");
        assert_eq!(late.replicates.len(), JACKKNIFE_BLOCKS);
        // Without its samples a sensor gives no answer.
        assert!(run(&traj, &[]).is_none());
        // Nor does a drive shorter than twice the ground's range (50 m).
        assert!(run(&traj[..50], &grounds[1]).is_none());
    }
}
