//! Ground plane per scan: RANSAC on candidates near the predicted plane, then
//! a least-squares refit on the inliers, giving the sensor's height, roll and
//! pitch over the ground with their uncertainty.

use crate::geometry::{tilt_from_up, tilt_rotation};
use crate::rng::Rng;
use nalgebra::{Matrix3, Vector3};

/// Ground seen from a sensor: its height over the plane and its tilt.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundEstimate {
    /// Sensor height over the ground plane (m).
    pub height: f64,
    /// Sensor roll relative to the ground (rad).
    pub roll: f64,
    /// Sensor pitch relative to the ground (rad).
    pub pitch: f64,
    /// 1-σ of height (m).
    pub std_height: f64,
    /// 1-σ of roll (rad).
    pub std_roll: f64,
    /// 1-σ of pitch (rad).
    pub std_pitch: f64,
    /// Inlier count of the final fit.
    pub inliers: u32,
    /// Mean horizontal position of the inliers in the levelled sensor
    /// frame (m): where the plane was seen, which says whether it is the
    /// road the vehicle drives on or the roadside.
    pub centroid: [f64; 2],
    /// Where the ground was: the mean of the inliers in each of up to
    /// `GROUND_SAMPLES` bins (range × azimuth) of the seen patch, in the
    /// sensor frame. The road model (`crate::road`) stitches them along the
    /// path; the plane above only summarises them.
    pub samples: [[f32; 3]; GROUND_SAMPLES],
    /// How many of `samples` are set.
    pub n_samples: u8,
}

/// Ground samples kept per estimate: azimuth sectors × range bins.
pub const GROUND_SAMPLES: usize = SAMPLE_SECTORS * SAMPLE_RINGS;
const SAMPLE_SECTORS: usize = 24;
const SAMPLE_RINGS: usize = 6;

impl GroundEstimate {
    /// The set ground samples (sensor frame).
    pub fn samples(&self) -> &[[f32; 3]] {
        &self.samples[..self.n_samples as usize]
    }

    /// A prior with the given pose and a loose uncertainty.
    pub fn prior(height: f64, roll: f64, pitch: f64) -> Self {
        GroundEstimate {
            height,
            roll,
            pitch,
            std_height: 0.1,
            std_roll: 0.05,
            std_pitch: 0.05,
            inliers: 0,
            centroid: [0.0; 2],
            samples: [[0.0; 3]; GROUND_SAMPLES],
            n_samples: 0,
        }
    }

    /// Unit ground normal ("up") in the sensor frame.
    pub fn up(&self) -> Vector3<f64> {
        tilt_rotation(self.roll, self.pitch).transpose() * Vector3::z()
    }

    /// Signed height of a sensor-frame point above the plane.
    #[inline]
    pub fn height_of(&self, up: &Vector3<f64>, p: &Vector3<f64>) -> f64 {
        up.dot(p) + self.height
    }
}

/// Ground-fit settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct GroundConfig {
    /// Candidate gate around the predicted plane at zero range (m).
    pub gate_m: f64,
    /// The same gate while the ground is not acquired yet (the prior is
    /// only the nominal mounting, whose z may not be the height over the
    /// ground if the vehicle frame's origin is not on it).
    pub acquire_gate_m: f64,
    /// Extra gate per metre of range (covers a tilt error of the prior).
    pub gate_per_m: f64,
    /// Ground points farther than this are not used (m): far ground bends.
    pub max_range_m: f64,
    /// Largest tilt of the ground away from the prior (deg).
    pub max_tilt_deg: f64,
    /// Fit a curvature term with the plane (see `fit`).
    pub curvature: bool,
    /// RANSAC inlier threshold (m).
    pub ransac_threshold_m: f64,
    /// RANSAC iterations.
    pub ransac_iterations: u32,
    /// Fewer inliers than this: no estimate.
    pub min_inliers: u32,
    /// At most this many candidates enter RANSAC (deterministic subsample).
    pub max_candidates: u32,
}

impl GroundConfig {
    /// The height gate for `prior`: three of its σ, between `gate_m` and
    /// `acquire_gate_m` (a prior that keeps finding no ground widens).
    pub fn gate(&self, prior: &GroundEstimate) -> f64 {
        (3.0 * prior.std_height).clamp(self.gate_m, self.acquire_gate_m)
    }
}

impl Default for GroundConfig {
    fn default() -> Self {
        GroundConfig {
            gate_m: 0.4,
            acquire_gate_m: 1.5,
            gate_per_m: 0.04,
            max_tilt_deg: 2.5,
            curvature: true,
            max_range_m: 60.0,
            ransac_threshold_m: 0.1,
            ransac_iterations: 100,
            min_inliers: 40,
            max_candidates: 3000,
        }
    }
}

/// Smallest spread of elevation angles (rad) that a ground sample and its
/// inliers must show: a bit more than one ring spacing of dense sensors.
const MIN_ELEVATION_SPREAD: f64 = 0.15 * std::f64::consts::PI / 180.0;

fn elevation(p: &Vector3<f64>) -> f64 {
    p.z.atan2((p.x * p.x + p.y * p.y).sqrt())
}

/// Fits the ground to `cands` (sensor-frame points already gated near the
/// prior). `level` is the prior's tilt rotation, used to parametrise the
/// plane as z = a·x + b·y + c in a nearly level frame.
pub fn fit(cands: &[Vector3<f64>], prior: &GroundEstimate, cfg: &GroundConfig, seed: u64) -> Option<GroundEstimate> {
    if cands.len() < cfg.min_inliers as usize {
        return None;
    }
    let level = tilt_rotation(prior.roll, prior.pitch);
    let pts: Vec<Vector3<f64>> = cands.iter().map(|p| level * p).collect();
    let (nrm, d, inliers) = ransac_plane(&pts, prior, cfg, seed)?;
    if inliers < cfg.min_inliers as i64 {
        return None;
    }
    let Refit {
        model,
        cov,
        used,
        centroid,
    } = refit_surface(&pts, &nrm, d, cfg)?;
    let predict = surface_height;
    let v = Vector3::new(-model[0], -model[1], 1.0);
    let nl = v.norm();
    let nrm = v / nl;
    let c = model[2];
    // The same test on the inliers: a surface explained by one ring is not ground.
    let mut els: Vec<f64> = pts
        .iter()
        .filter(|p| (p.z - predict(&model, p)).abs() < cfg.ransac_threshold_m * 0.6)
        .map(elevation)
        .collect();
    els.sort_unstable_by(f64::total_cmp);
    if els.len() < 10 || els[els.len() * 9 / 10] - els[els.len() / 10] < MIN_ELEVATION_SPREAD {
        return None;
    }
    let inl: Vec<(Vector3<f64>, f64)> = pts
        .iter()
        .map(|p| (*p, p.z - predict(&model, p)))
        .filter(|(_, r)| r.abs() < cfg.ransac_threshold_m * 0.6)
        .collect();
    let (samples, n_samples) = bin_samples(&inl, &level);
    let up_level = nrm;
    let up_sensor = level.transpose() * up_level;
    let (roll, pitch) = tilt_from_up(&up_sensor);
    let height = -c / nl;
    if !(height.is_finite() && roll.is_finite() && pitch.is_finite()) {
        return None;
    }
    Some(GroundEstimate {
        height,
        roll,
        pitch,
        std_height: cov[(2, 2)].sqrt(),
        std_roll: cov[(1, 1)].sqrt(),
        std_pitch: cov[(0, 0)].sqrt(),
        inliers: used as u32,
        centroid: centroid.map(|c| c / used as f64),
        samples,
        n_samples,
    })
}

/// RANSAC for the ground plane in the levelled frame, minimal samples of 3,
/// scored by inliers less twice what lies below: (normal, offset, inliers).
fn ransac_plane(pts: &[Vector3<f64>], prior: &GroundEstimate, cfg: &GroundConfig, seed: u64) -> Option<(Vector3<f64>, f64, i64)> {
    let mut rng = Rng::new(seed ^ 0x6A09_E667);
    let mut best: Option<(Vector3<f64>, f64, i64, i64)> = None; // normal, offset, score, inliers
    let n = pts.len();
    for _ in 0..cfg.ransac_iterations {
        let i = (rng.next_u64() % n as u64) as usize;
        let j = (rng.next_u64() % n as u64) as usize;
        let k = (rng.next_u64() % n as u64) as usize;
        let (a, b, c) = (pts[i], pts[j], pts[k]);
        // Three returns of one ring lie on a cone that is nearly a plane
        // through the sensor; a sample must span elevations to be ground.
        let (ea, eb, ec) = (elevation(&a), elevation(&b), elevation(&c));
        if ea.max(eb).max(ec) - ea.min(eb).min(ec) < MIN_ELEVATION_SPREAD {
            continue;
        }
        let nrm = (b - a).cross(&(c - a));
        let len = nrm.norm();
        // Degenerate or nearly collinear samples, and planes far from level.
        if len < 1e-3 {
            continue;
        }
        let mut nrm = nrm / len;
        if nrm.z < 0.0 {
            nrm = -nrm;
        }
        // The plane must stay near the prior: within `max_tilt` of level in
        // the prior's frame and `gate_m` of its height. Without this a single
        // ring of a narrow-FoV sensor (a cone, nearly a plane through the
        // sensor) outvotes a ground seen only far away.
        if nrm.z < cfg.max_tilt_deg.to_radians().cos() {
            continue;
        }
        let d = -nrm.dot(&a);
        if (d - prior.height).abs() > cfg.gate(prior) {
            continue;
        }
        // Ground is the lowest surface: candidates well below a plane are
        // evidence against it (car roofs, kerbs and bonnets are planes too).
        // The score ranks hypotheses; the inlier count decides acceptance.
        let (mut inl, mut below) = (0i64, 0i64);
        for p in pts {
            let e = nrm.dot(p) + d;
            if e.abs() < cfg.ransac_threshold_m {
                inl += 1;
            } else if e < -2.5 * cfg.ransac_threshold_m {
                below += 1;
            }
        }
        let score = inl - 2 * below;
        if best.is_none_or(|(_, _, bs, _)| score > bs) {
            best = Some((nrm, d, score, inl));
        }
    }
    best.map(|(nrm, d, _, inl)| (nrm, d, inl))
}

/// The surface z = a x + b y + c + ½ (κx x² + κy y²) (levelled frame).
type V5 = nalgebra::SVector<f64, 5>;

fn surface_height(m: &V5, p: &Vector3<f64>) -> f64 {
    m[0] * p.x + m[1] * p.y + m[2] + 0.5 * (m[3] * p.x * p.x + m[4] * p.y * p.y)
}

/// The least-squares surface about a RANSAC plane.
struct Refit {
    model: V5,
    /// Covariance of (a, b, c).
    cov: Matrix3<f64>,
    /// Points within the final gate, and their mean (x, y).
    used: usize,
    centroid: [f64; 2],
}

fn refit_surface(pts: &[Vector3<f64>], nrm: &Vector3<f64>, d: f64, cfg: &GroundConfig) -> Option<Refit> {
    // Least-squares refit, twice, tightening the gate, of
    //   z = a x + b y + c + ½ (κx x² + κy y²):
    // a sensor that sees the ground only far away (27–60 m for a CH32) sees
    // the road bend; the curvature term absorbs it, and (a, b, c) is then
    // the tangent plane under the sensor, which is what the mount is
    // relative to. With κ fixed at 0 a 3 km vertical curve biases the pitch
    // by ~0.1°.
    // Curvature along and across the sensor's axis separately: a road
    // bends along its length far more than across it.
    let np = if cfg.curvature { 5 } else { 3 };
    let mut model = V5::from([-nrm.x / nrm.z, -nrm.y / nrm.z, -d / nrm.z, 0.0, 0.0]);
    let predict = surface_height;
    let mut cov = Matrix3::zeros();
    let mut used = 0usize;
    let mut centroid = [0.0; 2];
    for gate in [cfg.ransac_threshold_m, cfg.ransac_threshold_m * 0.6] {
        let mut ata = nalgebra::SMatrix::<f64, 5, 5>::zeros();
        let mut atb = V5::zeros();
        used = 0;
        centroid = [0.0; 2];
        for p in pts {
            if (p.z - predict(&model, p)).abs() < gate {
                centroid[0] += p.x;
                centroid[1] += p.y;
                let (kx, ky) = if cfg.curvature {
                    (0.5 * p.x * p.x, 0.5 * p.y * p.y)
                } else {
                    (0.0, 0.0)
                };
                let row = V5::from([p.x, p.y, 1.0, kx, ky]);
                ata += row * row.transpose();
                atb += row * p.z;
                used += 1;
            }
        }
        if used < cfg.min_inliers as usize {
            return None;
        }
        // Without curvature (or with too little spread to see it) the
        // curvature terms are pinned at zero by a unit prior.
        let w = ata.trace() * 1e-9;
        ata[(3, 3)] += if cfg.curvature { w } else { 1.0 };
        ata[(4, 4)] += if cfg.curvature { w } else { 1.0 };
        let inv = ata.try_inverse()?;
        let m = inv * atb;
        let mut ss = 0.0;
        for p in pts {
            if (p.z - predict(&model, p)).abs() < gate {
                ss += (p.z - predict(&m, p)).powi(2);
            }
        }
        let sigma2 = ss / (used as f64 - np as f64).max(1.0);
        model = m;
        cov = inv.fixed_view::<3, 3>(0, 0) * sigma2;
    }
    Some(Refit {
        model,
        cov,
        used,
        centroid,
    })
}

/// Ground samples from the inliers (levelled frame, with their residual
/// to the fitted surface): per bin of an even split of their azimuth and
/// range spans, the mean of the points within 2.5 σ (robust, over the
/// patch) of the bin's median residual, back in the sensor frame. Means, not points: a few
/// dozen numbers per scan carry the patch's shape (a bin is a few metres
/// across; the road bends over tens). Trimmed per bin, because what shares
/// the fit's ±6 cm band with the road (kerbs, low vegetation, a car's
/// sill) sits above it, and a bias common to the far bins reads as the
/// road bending (`crate::road`). Bins of fewer than three points are left
/// out.
fn bin_samples(inl: &[(Vector3<f64>, f64)], level: &nalgebra::Rotation3<f64>) -> ([[f32; 3]; GROUND_SAMPLES], u8) {
    let polar = |p: &Vector3<f64>| (p.y.atan2(p.x), p.x.hypot(p.y));
    let (mut a0, mut a1, mut r0, mut r1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (p, _) in inl {
        let (a, r) = polar(p);
        (a0, a1, r0, r1) = (a0.min(a), a1.max(a), r0.min(r), r1.max(r));
    }
    let bin = |v: f64, lo: f64, hi: f64, n: usize| (((v - lo) / (hi - lo).max(1e-9) * n as f64) as usize).min(n - 1);
    // (bin, residual, index), sorted: each bin's residuals are a run.
    let mut keyed: Vec<(usize, f64, usize)> = inl
        .iter()
        .enumerate()
        .map(|(i, (p, r))| {
            let (a, rr) = polar(p);
            (bin(a, a0, a1, SAMPLE_SECTORS) * SAMPLE_RINGS + bin(rr, r0, r1, SAMPLE_RINGS), *r, i)
        })
        .collect();
    keyed.sort_unstable_by(|x, y| x.0.cmp(&y.0).then(x.1.total_cmp(&y.1)));
    // The gate is the noise of the whole patch (most bins are only road), not
    // of the bin: a bin that is 40 % kerb has a MAD of centimetres.
    let mut dev: Vec<f64> = inl.iter().map(|(_, r)| *r).collect();
    dev.sort_unstable_by(f64::total_cmp);
    let med_all = dev.get(dev.len() / 2).copied().unwrap_or(0.0);
    for d in dev.iter_mut() {
        *d = (*d - med_all).abs();
    }
    dev.sort_unstable_by(f64::total_cmp);
    let gate = (2.5 * 1.4826 * dev.get(dev.len() / 2).copied().unwrap_or(0.0)).max(0.005);
    let mut out = [[0.0f32; 3]; GROUND_SAMPLES];
    let mut n = 0;
    for run in keyed.chunk_by(|x, y| x.0 == y.0).filter(|r| r.len() >= 3) {
        // Centre on the bin's median, then on the median of what the gate
        // kept (the residuals of a run are sorted).
        let mut c = run[run.len() / 2].1;
        for _ in 0..2 {
            let kept: Vec<f64> = run.iter().map(|x| x.1).filter(|r| (r - c).abs() <= gate).collect();
            if kept.is_empty() {
                break;
            }
            c = kept[kept.len() / 2];
        }
        let (mut sum, mut cnt) = (Vector3::zeros(), 0.0);
        for x in run.iter().filter(|x| (x.1 - c).abs() <= gate) {
            sum += inl[x.2].0;
            cnt += 1.0;
        }
        if cnt < 3.0 {
            continue;
        }
        let m = level.transpose() * sum / cnt;
        out[n] = [m.x as f32, m.y as f32, m.z as f32];
        n += 1;
    }
    (out, n as u8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_lie_on_the_ground_despite_a_kerb_in_the_band() {
        // Level ground 1.9 m below, seen 27–60 m out; in one sector a band
        // of returns 4 cm up (a kerb, a car's sill): inside the fit's ±6 cm
        // band, so a plain bin mean would sit ~1 cm up there.
        let mut rng = Rng::new(3);
        let mut pts = Vec::new();
        for _ in 0..4000 {
            let (r, a) = (rng.range(27.0, 60.0), rng.range(-1.0, 1.0));
            let up = if a > 0.6 && rng.uniform() < 0.3 { 0.04 } else { 0.0 };
            pts.push(Vector3::new(r * a.cos(), r * a.sin(), -1.9 + up + 0.005 * rng.normal()));
        }
        let g = fit(&pts, &GroundEstimate::prior(1.9, 0.0, 0.0), &GroundConfig::default(), 1).unwrap();
        assert!(g.n_samples as usize > GROUND_SAMPLES / 2, "{}", g.n_samples);
        // Each sample within noise (a bin of a few points: 8 mm), and those
        // beside the kerb on average within 2 mm.
        let mut side = Vec::new();
        for s in g.samples() {
            assert!((s[2] as f64 + 1.9).abs() < 0.008, "{s:?}");
            if (s[1] as f64).atan2(s[0] as f64) > 0.6 {
                side.push(s[2] as f64 + 1.9);
            }
        }
        let mean = side.iter().sum::<f64>() / side.len() as f64;
        assert!(side.len() > 10 && mean.abs() < 0.002, "{mean} over {}", side.len());
    }

    #[test]
    fn recovers_tilted_plane_with_clutter() {
        let truth = GroundEstimate::prior(1.9, 0.01, -0.02);
        let up = truth.up();
        let mut rng = Rng::new(9);
        let mut pts = Vec::new();
        // Points on the plane (with noise) beyond 25 m, plus wall clutter.
        let e1 = up.cross(&Vector3::x()).normalize();
        let e2 = up.cross(&e1);
        for _ in 0..2000 {
            let (u, v) = (rng.range(-60.0, 60.0), rng.range(-60.0, 60.0));
            if u * u + v * v < 625.0 {
                continue;
            }
            pts.push(e1 * u + e2 * v - up * 1.9 + up * 0.02 * rng.normal());
        }
        for _ in 0..300 {
            pts.push(Vector3::new(rng.range(5.0, 30.0), 8.0, rng.range(-1.5, 1.0)));
        }
        let g = fit(&pts, &GroundEstimate::prior(1.8, 0.0, 0.0), &GroundConfig::default(), 1).unwrap();
        assert!((g.height - 1.9).abs() < 0.01, "{g:?}");
        assert!((g.roll - 0.01).abs() < 5e-4 && (g.pitch + 0.02).abs() < 5e-4, "{g:?}");
        assert!(g.std_height < 0.01 && g.std_roll < 1e-3);
    }
}
