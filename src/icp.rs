//! Point-to-plane ICP on SE(2) against a set of oriented points (a k-d tree
//! over them, from `kiddo`). Used as the wide-basin stage of odometry when
//! the GPIS registration loses track, and by the calibration refinement on
//! the maps' zero-level surface points (gpis-digest §8).
//!
//! Residual r = n_qᵀ (T p − q), Jacobian [n_qᵀ, (R p) × n_q] with
//! a × b = a_x b_y − a_y b_x; Huber-weighted normal equations.

use crate::geometry::Se2;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, Vector2, Vector3};

/// Oriented target points and their k-d tree.
pub struct Target {
    pts: Vec<Vector2<f64>>,
    normals: Vec<Vector2<f64>>,
    tree: Option<ImmutableKdTree<f64, 2>>,
}

impl std::fmt::Debug for Target {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Target({} points)", self.pts.len())
    }
}

/// One ICP run's outcome.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpResult {
    /// The pose found.
    pub pose: Se2,
    /// Information matrix Σ w JᵀJ of the last iteration.
    pub info: Matrix3<f64>,
    /// Pairs in the last iteration.
    pub pairs: usize,
    /// RMS point-to-plane residual of the last iteration (m).
    pub rmse: f64,
    /// Iterations run.
    pub iterations: u32,
}

impl Target {
    /// Builds the tree over `pts` with unit `normals`.
    pub fn new(pts: Vec<Vector2<f64>>, normals: Vec<Vector2<f64>>) -> Self {
        let arr: Vec<[f64; 2]> = pts.iter().map(|p| [p.x, p.y]).collect();
        let tree = if arr.is_empty() {
            None
        } else {
            ImmutableKdTree::new_from_slice(&arr).ok()
        };
        Target { pts, normals, tree }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.pts.len()
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    /// Nearest target point to `q`: (index, squared distance).
    #[inline]
    pub fn nearest(&self, q: &Vector2<f64>) -> Option<(usize, f64)> {
        let t = self.tree.as_ref()?;
        let nn = t.query(&[q.x, q.y]).nearest_one::<SquaredEuclidean<f64>>().execute();
        Some((nn.item as usize, nn.distance))
    }

    /// Point `i` and its normal.
    pub fn get(&self, i: usize) -> (Vector2<f64>, Vector2<f64>) {
        (self.pts[i], self.normals[i])
    }

    /// Aligns `src` (with optional source normals for the compatibility
    /// gate) to the target from `init`, once per gate in `gates` (m,
    /// shrinking: a wide basin first), up to `iters` iterations per gate.
    pub fn align(
        &self,
        src: &[Vector2<f64>],
        src_normals: Option<&[Vector2<f64>]>,
        init: Se2,
        gates: &[f64],
        iters: u32,
        huber_m: f64,
    ) -> Option<IcpResult> {
        let mut pose = init;
        let mut last = None;
        let mut total = 0;
        for &gate in gates {
            for _ in 0..iters {
                total += 1;
                let (r, t) = (pose.r(), pose.t());
                let mut h = Matrix3::zeros();
                let mut g = Vector3::zeros();
                let (mut n, mut ss) = (0usize, 0.0);
                for (k, p) in src.iter().enumerate() {
                    let rp = r * p;
                    let q = rp + t;
                    let Some((i, d2)) = self.nearest(&q) else { continue };
                    if d2 > gate * gate {
                        continue;
                    }
                    let (tp, tn) = self.get(i);
                    if let Some(sn) = src_normals {
                        // Opposite faces of a thin wall must not pair (cos 60°).
                        if (r * sn[k]).dot(&tn) < 0.5 {
                            continue;
                        }
                    }
                    let res = tn.dot(&(q - tp));
                    let j = Vector3::new(tn.x, tn.y, rp.x * tn.y - rp.y * tn.x);
                    let w = if res.abs() <= huber_m { 1.0 } else { huber_m / res.abs() };
                    h += j * j.transpose() * w;
                    g += j * (w * res);
                    ss += res * res;
                    n += 1;
                }
                if n < 10 {
                    return last;
                }
                let delta = -((h + Matrix3::identity() * (1e-9 * h.trace())).try_inverse()? * g);
                pose = Se2::new(pose.x + delta.x, pose.y + delta.y, pose.theta + delta.z);
                last = Some(IcpResult {
                    pose,
                    info: h,
                    pairs: n,
                    rmse: (ss / n as f64).sqrt(),
                    iterations: total,
                });
                if Vector3::new(delta.x, delta.y, 10.0 * delta.z).norm() < 1e-6 {
                    break;
                }
            }
        }
        last
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_a_large_offset_in_a_room() {
        // An L-shaped room with a pillar: fully constrained in x, y, yaw.
        let mut pts = Vec::new();
        let mut nrm = Vector2::new(0.0, 0.0);
        let mut normals = Vec::new();
        for i in 0..200 {
            let s = -10.0 + i as f64 * 0.1;
            for (p, n) in [
                (Vector2::new(s, 6.0), Vector2::new(0.0, -1.0)),
                (Vector2::new(s, -6.0), Vector2::new(0.0, 1.0)),
                (Vector2::new(10.0, s * 0.6), Vector2::new(-1.0, 0.0)),
            ] {
                pts.push(p);
                normals.push(n);
            }
        }
        for k in 0..40 {
            let a = k as f64 / 40.0 * std::f64::consts::TAU;
            nrm = Vector2::new(a.cos(), a.sin());
            pts.push(Vector2::new(3.0, 1.0) + nrm * 0.5);
            normals.push(nrm);
        }
        let _ = nrm;
        let target = Target::new(pts.clone(), normals.clone());
        let truth = Se2::new(0.8, -0.5, 6f64.to_radians());
        let src: Vec<Vector2<f64>> = pts.iter().map(|p| truth.inverse().apply(p)).collect();
        let r = target.align(&src, None, Se2::IDENTITY, &[2.0, 1.0, 0.5, 0.2], 10, 0.1).unwrap();
        let e = r.pose.compose(&truth.inverse());
        assert!(e.t().norm() < 1e-3 && e.theta.abs() < 1e-4, "{e:?}");
    }
}
