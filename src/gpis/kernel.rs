//! The 2-D thin-plate-spline covariance of Williams & Fitzgibbon (2007) and
//! the derivatives needed for a GP with value and gradient observations
//! (gpis-digest §1).
//!
//! With r = ‖x − x′‖, d = x − x′ and region radius R (r ≤ R):
//! - k(r) = 2r² ln r − (1 + 2 ln R) r² + R² = r² (2 ln(r/R) − 1) + R²
//! - ∂k/∂x = 4 ln(r/R) · d
//! - ∂²k/∂x_i ∂x′_j = −4 [ln(r/R) δ_ij + d_i d_j / r²]
//!
//! The gradient–gradient term diverges like −ln r as r → 0. We evaluate the
//! whole kernel on ρ = √(r² + ε²), ε = `eps_rel`·R: k = φ(ρ) with φ the TPS
//! profile above. Value and derivatives stay exactly consistent (φ′(ρ)/ρ =
//! 4 ln(ρ/R)), the gradient prior variance is capped at −4 ln(ε/R), and
//! k(0) = R² + ε²(2 ln(ε/R) − 1) differs from R² by less than 1e-3·R².

use nalgebra::{Matrix2, Vector2};

/// Default ε relative to R for the r → 0 treatment. The digest suggests
/// 1e-6·R; measured on straight walls and circles (see the tests in
/// `cell.rs`), so small an ε makes the gradient prior (−4 ln(ε/R)) so large
/// that the field loses its metric slope within 0.2 m of the surface, which
/// narrows the odometry's basin. 5e-3·R (4 cm at R = 8 m, below the 0.125 m
/// point spacing) keeps |∇f| ≈ 0.9 at 0.2 m and the zero level within 1 cm.
pub const DEFAULT_EPS_REL: f64 = 5e-3;

/// A TPS kernel with region radius `r_max` (the digest's R).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tps {
    /// Region radius R (m); every pair of inputs must be closer than this.
    pub r_max: f64,
    ln_r: f64,
    eps2: f64,
}

/// Kernel value and derivatives between two inputs.
#[derive(Debug, Clone, Copy)]
pub struct KernelTerms {
    /// k(x, x′).
    pub k: f64,
    /// ∂k/∂x (= −∂k/∂x′).
    pub dk: Vector2<f64>,
    /// ∂²k/∂x ∂x′ᵀ: the covariance between ∇f(x) and ∇f(x′).
    pub ddk: Matrix2<f64>,
}

impl Tps {
    /// A kernel with region radius `r_max` and the default ε.
    pub fn new(r_max: f64) -> Self {
        Self::with_eps(r_max, DEFAULT_EPS_REL)
    }

    /// A kernel with region radius `r_max` and ε = `eps_rel`·R.
    pub fn with_eps(r_max: f64, eps_rel: f64) -> Self {
        Tps {
            r_max,
            ln_r: r_max.ln(),
            eps2: (eps_rel * r_max).powi(2),
        }
    }

    /// k for a distance r (on ρ = √(r² + ε²)).
    #[inline]
    pub fn k(&self, r: f64) -> f64 {
        let rho2 = r * r + self.eps2;
        rho2 * (2.0 * (0.5 * rho2.ln() - self.ln_r) - 1.0) + self.r_max * self.r_max
    }

    /// Prior variance of a value, k(0) ≈ R².
    pub fn prior_value_var(&self) -> f64 {
        self.k(0.0)
    }

    /// Prior variance of one gradient component, −4 ln(ε/R).
    pub fn prior_grad_var(&self) -> f64 {
        -4.0 * (0.5 * self.eps2.ln() - self.ln_r)
    }

    /// Value, first and mixed second derivative for d = x − x′.
    #[inline]
    pub fn terms(&self, d: Vector2<f64>) -> KernelTerms {
        let r2 = d.norm_squared();
        let rho2 = r2 + self.eps2;
        // ln(ρ/R) = ½ ln ρ² − ln R
        let l = 0.5 * rho2.ln() - self.ln_r;
        let k = rho2 * (2.0 * l - 1.0) + self.r_max * self.r_max;
        let dk = d * (4.0 * l);
        let inv = 1.0 / rho2;
        let ddk = Matrix2::new(
            -4.0 * (l + d.x * d.x * inv),
            -4.0 * d.x * d.y * inv,
            -4.0 * d.x * d.y * inv,
            -4.0 * (l + d.y * d.y * inv),
        );
        KernelTerms { k, dk, ddk }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boundary_values() {
        // The exact TPS profile (ε → 0): k(0) = R², k(R) = 0, k′(R) = 0.
        let t = Tps::with_eps(3.0, 1e-9);
        assert!((t.k(0.0) - 9.0).abs() < 1e-12);
        assert!(t.k(3.0).abs() < 1e-12);
        let h = 1e-6;
        assert!(((t.k(3.0 + h) - t.k(3.0 - h)) / (2.0 * h)).abs() < 1e-6);
        assert!((t.k(1e-9) - 9.0).abs() < 1e-12);
        // With the default ε, k(0) moves by less than 1e-3·R².
        let t = Tps::new(3.0);
        assert!((t.k(0.0) - 9.0).abs() < 1e-3 * 9.0 && t.k(3.0).abs() < 1e-6);
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let t = Tps::new(4.0);
        let h = 1e-6;
        for d in [
            Vector2::new(0.3, -0.7),
            Vector2::new(1.5, 0.2),
            Vector2::new(-0.05, 0.01),
            Vector2::new(2.5, 2.0),
        ] {
            let kt = t.terms(d);
            // Value matches the scalar form.
            assert!((kt.k - t.k(d.norm())).abs() < 1e-12);
            // ∂k/∂x by central differences on the value.
            for i in 0..2 {
                let mut e = Vector2::zeros();
                e[i] = h;
                let fd = (t.terms(d + e).k - t.terms(d - e).k) / (2.0 * h);
                assert!((fd - kt.dk[i]).abs() < 1e-6 * (1.0 + fd.abs()), "dk {i}: {fd} vs {}", kt.dk[i]);
            }
            // ∂²k/∂x_i∂x′_j = −∂(∂k/∂x_i)/∂x_j (x′ enters through d with a minus sign).
            for i in 0..2 {
                for j in 0..2 {
                    let mut e = Vector2::zeros();
                    e[j] = h;
                    let fd = -(t.terms(d + e).dk[i] - t.terms(d - e).dk[i]) / (2.0 * h);
                    assert!(
                        (fd - kt.ddk[(i, j)]).abs() < 1e-5 * (1.0 + fd.abs()),
                        "ddk {i}{j}: {fd} vs {}",
                        kt.ddk[(i, j)]
                    );
                }
            }
        }
    }

    #[test]
    fn gradient_prior_is_finite_at_zero() {
        let t = Tps::new(4.0);
        let kt = t.terms(Vector2::zeros());
        assert!(kt.ddk[(0, 0)].is_finite() && kt.ddk[(0, 0)] > 0.0);
        assert!((kt.ddk[(0, 0)] - t.prior_grad_var()).abs() < 1e-9);
        assert_eq!(kt.ddk[(0, 1)], 0.0);
        assert_eq!(kt.dk, Vector2::zeros());
    }
}
