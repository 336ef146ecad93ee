//! One local GP: value and gradient observations of the implicit surface
//! around a cell, solved once by Cholesky (faer), queried many times.
//!
//! Observations at each surface point x_i (gpis-digest §2): f(x_i) = 0 with
//! noise σ²_pos, and ∇f(x_i) = n_i (unit normal, pointing to free space)
//! with noise σ²_grad when the normal is trusted. The joint covariance uses
//! `Tps::terms`; prediction follows the standard GP equations
//! μ = k*ᵀα, ∇μ = (∂k*/∂x)ᵀα, σ² = k** − ‖L⁻¹k*‖².

use super::kernel::Tps;
use faer::{Mat, Side};
use nalgebra::Vector2;

/// A fused surface point, the map's unit of storage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    /// Position in the map frame (m).
    pub p: Vector2<f64>,
    /// Unit normal, pointing to free space.
    pub n: Vector2<f64>,
    /// Variance of the position along the normal (m²).
    pub var_pos: f64,
    /// Variance of the normal (per component, unitless).
    pub var_grad: f64,
    /// Number of fused observations.
    pub hits: u32,
    /// Map update index when last observed.
    pub last_seen: u32,
}

/// Result of a query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldSample {
    /// Signed distance estimate (m): positive in free space.
    pub f: f64,
    /// Gradient of the field.
    pub grad: Vector2<f64>,
    /// Predictive variance normalised by the prior (0 = certain, 1 = prior).
    pub var: f64,
}

/// Most training points one GP takes.
pub const MAX_TRAIN: usize = 16;

/// Gradient noise above which a normal is not used as an observation.
pub const GRAD_TRUST_VAR: f64 = 0.1;

/// A trained local GP.
#[derive(Debug, Clone)]
pub struct LocalGp {
    xs: heapless::Vec<Vector2<f64>, MAX_TRAIN>,
    has_grad: heapless::Vec<bool, MAX_TRAIN>,
    alpha: heapless::Vec<f64, { 3 * MAX_TRAIN }>,
    /// Packed lower Cholesky factor, row-major: row i holds L[i][0..=i].
    /// f32 is plenty for the variance, the only thing it serves; the mean
    /// uses α, solved in f64.
    l: heapless::Vec<f32, { 3 * MAX_TRAIN * (3 * MAX_TRAIN + 1) / 2 }>,
    kern: Tps,
}

impl LocalGp {
    /// An untrained GP (no field) with `kern`.
    pub fn new(kern: Tps) -> LocalGp {
        LocalGp {
            xs: heapless::Vec::new(),
            has_grad: heapless::Vec::new(),
            alpha: heapless::Vec::new(),
            l: heapless::Vec::new(),
            kern,
        }
    }

    /// Trains on `pts`. Returns `None` when there is nothing to train on or
    /// the covariance is not positive definite (then the cell has no field).
    pub fn train(pts: &[SurfacePoint], kern: Tps) -> Option<LocalGp> {
        let mut gp = LocalGp::new(kern);
        gp.fit(pts).then_some(gp)
    }

    /// Re-trains in place. Storage is fixed-size (at most `MAX_TRAIN`
    /// points): a map retrains thousands of cells a minute, and the pool's
    /// memory must not depend on what it saw. Extra points are ignored.
    pub fn fit(&mut self, pts: &[SurfacePoint]) -> bool {
        self.xs.clear();
        self.has_grad.clear();
        self.alpha.clear();
        self.l.clear();
        if pts.is_empty() {
            return false;
        }
        let pts = &pts[..pts.len().min(MAX_TRAIN)];
        for p in pts {
            let _ = self.xs.push(p.p);
            let _ = self.has_grad.push(p.var_grad <= GRAD_TRUST_VAR);
        }
        let kern = self.kern;
        let xs = &self.xs;
        // Row index of each observation: (point, component 0 = value, 1/2 = gradient x/y).
        let mut rows: heapless::Vec<(u8, u8), { 3 * MAX_TRAIN }> = heapless::Vec::new();
        for (i, g) in self.has_grad.iter().enumerate().take(MAX_TRAIN) {
            let _ = rows.push((i as u8, 0));
            if *g {
                let _ = rows.push((i as u8, 1));
                let _ = rows.push((i as u8, 2));
            }
        }
        let n = rows.len();
        let mut y = [0.0f64; 3 * MAX_TRAIN];
        let mut k = Mat::<f64>::zeros(n, n);
        for a in 0..n {
            let (i, ca) = (rows[a].0 as usize, rows[a].1);
            y[a] = match ca {
                0 => 0.0,
                c => pts[i].n[c as usize - 1],
            };
            for b in 0..=a {
                let (j, cb) = (rows[b].0 as usize, rows[b].1);
                let t = kern.terms(xs[i] - xs[j]);
                let v = match (ca, cb) {
                    (0, 0) => t.k,
                    // cov(f(x_i), ∂f(x_j)/∂x_b) = ∂k/∂x′_b = −dk_b
                    (0, cb) => -t.dk[cb as usize - 1],
                    (ca, 0) => t.dk[ca as usize - 1],
                    (ca, cb) => t.ddk[(ca as usize - 1, cb as usize - 1)],
                };
                k[(a, b)] = v;
            }
            k[(a, a)] += match ca {
                0 => pts[i].var_pos.max(1e-6),
                _ => pts[i].var_grad.max(1e-4),
            };
        }
        let Ok(llt) = k.llt(Side::Lower) else {
            self.xs.clear();
            return false;
        };
        let lm = llt.L();
        for i in 0..n {
            for j in 0..=i {
                let _ = self.l.push(lm[(i, j)] as f32);
            }
        }
        // α = L⁻ᵀ L⁻¹ y, in f64 on faer's factor.
        let y = &mut y[..n];
        solve_llt(lm, y);
        if y.iter().any(|a| !a.is_finite()) {
            self.xs.clear();
            self.l.clear();
            return false;
        }
        let _ = self.alpha.extend_from_slice(y);
        true
    }

    /// Number of training points.
    pub fn len(&self) -> usize {
        self.xs.len()
    }

    /// True when the GP has no field (untrained, or its training failed).
    pub fn is_empty(&self) -> bool {
        self.xs.is_empty()
    }

    fn forward(&self, v: &mut [f64]) {
        let mut off = 0;
        for i in 0..v.len() {
            let row = &self.l[off..off + i + 1];
            let mut s = v[i];
            for j in 0..i {
                s -= row[j] as f64 * v[j];
            }
            v[i] = s / row[i] as f64;
            off += i + 1;
        }
    }

    /// Mean and its gradient at `x` (no variance: the cheap query).
    #[inline]
    pub fn mean_grad(&self, x: &Vector2<f64>) -> (f64, Vector2<f64>) {
        let mut f = 0.0;
        let mut g = Vector2::zeros();
        let mut a = 0;
        for (i, xi) in self.xs.iter().enumerate() {
            let t = self.kern.terms(x - xi);
            let av = self.alpha[a];
            f += av * t.k;
            g += t.dk * av;
            a += 1;
            if self.has_grad[i] {
                let ag = Vector2::new(self.alpha[a], self.alpha[a + 1]);
                f -= t.dk.dot(&ag);
                g += t.ddk * ag;
                a += 2;
            }
        }
        (f, g)
    }

    /// Mean, gradient and normalised variance at `x`.
    pub fn query(&self, x: &Vector2<f64>, scratch: &mut Vec<f64>) -> FieldSample {
        scratch.clear();
        for (i, xi) in self.xs.iter().enumerate() {
            let t = self.kern.terms(x - xi);
            scratch.push(t.k);
            if self.has_grad[i] {
                scratch.push(-t.dk.x);
                scratch.push(-t.dk.y);
            }
        }
        let (f, grad) = self.mean_grad(x);
        self.forward(scratch);
        let prior = self.kern.prior_value_var();
        let var = ((prior - scratch.iter().map(|v| v * v).sum::<f64>()) / prior).clamp(0.0, 1.0);
        FieldSample { f, grad, var }
    }
}

/// y ← L⁻ᵀ L⁻¹ y for a lower-triangular L: forward, then back substitution.
fn solve_llt(lm: faer::MatRef<'_, f64>, y: &mut [f64]) {
    let n = y.len();
    for i in 0..n {
        let mut s = y[i];
        for j in 0..i {
            s -= lm[(i, j)] * y[j];
        }
        y[i] = s / lm[(i, i)];
    }
    for i in (0..n).rev() {
        let mut s = y[i];
        for j in i + 1..n {
            s -= lm[(j, i)] * y[j];
        }
        y[i] = s / lm[(i, i)];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sp(p: Vector2<f64>, n: Vector2<f64>) -> SurfacePoint {
        SurfacePoint {
            p,
            n,
            var_pos: 1e-4,
            var_grad: 1e-3,
            hits: 1,
            last_seen: 0,
        }
    }

    /// Zero level of the GP along a ray from `from` in direction `dir`.
    fn zero_along(gp: &LocalGp, from: Vector2<f64>, dir: Vector2<f64>) -> Vector2<f64> {
        // Newton on f(from + s·dir).
        let mut s = 0.0;
        for _ in 0..30 {
            let x = from + dir * s;
            let (f, g) = gp.mean_grad(&x);
            s -= f / g.dot(&dir);
        }
        from + dir * s
    }

    #[test]
    fn circle_zero_level_and_normals() {
        let (c, r) = (Vector2::new(0.3, -0.2), 0.6);
        let pts: Vec<SurfacePoint> = (0..16)
            .map(|i| {
                let a = i as f64 / 16.0 * std::f64::consts::TAU;
                let n = Vector2::new(a.cos(), a.sin());
                sp(c + n * r, n)
            })
            .collect();
        let gp = LocalGp::train(&pts, Tps::new(8.0)).unwrap();
        let mut worst_pos: f64 = 0.0;
        let mut worst_ang: f64 = 0.0;
        for i in 0..40 {
            // Between the training points.
            let a = (i as f64 + 0.37) / 40.0 * std::f64::consts::TAU;
            let n = Vector2::new(a.cos(), a.sin());
            let z = zero_along(&gp, c + n * (r * 0.9), n);
            worst_pos = worst_pos.max(((z - c).norm() - r).abs());
            let (_, g) = gp.mean_grad(&z);
            worst_ang = worst_ang.max(g.normalize().dot(&n).clamp(-1.0, 1.0).acos().to_degrees());
        }
        assert!(worst_pos < 0.01, "zero level off by {worst_pos} m");
        assert!(worst_ang < 1.0, "normal off by {worst_ang} deg");
        // Free space outside is positive, inside negative.
        let mut s = Vec::new();
        assert!(gp.query(&(c + Vector2::new(r + 0.2, 0.0)), &mut s).f > 0.0);
        assert!(gp.query(&c, &mut s).f < 0.0);
    }

    #[test]
    fn wall_zero_level_normals_and_variance() {
        // Wall y = 1 seen from below: normals point to −y.
        let pts: Vec<SurfacePoint> = (0..13)
            .map(|i| sp(Vector2::new(-0.75 + i as f64 * 0.125, 1.0), Vector2::new(0.0, -1.0)))
            .collect();
        let gp = LocalGp::train(&pts, Tps::new(8.0)).unwrap();
        let mut s = Vec::new();
        for x in [-0.5, -0.2, 0.0, 0.31, 0.5] {
            let z = zero_along(&gp, Vector2::new(x, 0.5), Vector2::new(0.0, 1.0));
            assert!((z.y - 1.0).abs() < 0.01, "x={x}: zero at {}", z.y);
            let q = gp.query(&z, &mut s);
            let ang = q.grad.normalize().dot(&Vector2::new(0.0, -1.0)).acos().to_degrees();
            assert!(ang < 1.0, "x={x}: normal off {ang}");
            assert!(q.var < 0.01, "var on the surface {}", q.var);
        }
        // Metric near the wall: f ≈ distance.
        let q = gp.query(&Vector2::new(0.0, 0.7), &mut s);
        assert!((q.f - 0.3).abs() < 0.04, "f={}", q.f);
        // Far from the data the variance rises.
        let far = gp.query(&Vector2::new(3.0, -2.0), &mut s);
        assert!(far.var > q.var * 5.0);
    }
}
