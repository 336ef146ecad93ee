//! z, roll and pitch of a pair: the per-sensor ground summaries, the
//! road model where both saw the same road, and the frames they compose.

use super::*;
use crate::geometry::{iso_from_xyzrpy, se2_of_iso, tilt_rotation, PoseDeg, Se2};
use crate::handeye::TrajSample;
use crate::preprocess::ground::GroundEstimate;
use crate::vertical::{elevation_response, GroundSummary};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};

/// Whether a track's ground lock is trusted: the lock (the median of the
/// fits it accepted) must be where the fits as a whole are, within the
/// levelling gate of the median of every fit, accepted or not. A lock on a
/// wrong plane has most fits on one side of it, away from it. On a rolling
/// road most far-seen fits can miss the gate, on both sides of a right lock
/// (a 0.4 m / 120 m undulation: two in three), and "most fits disagree"
/// was no test: it flagged a vertical the road model gets to a millimetre.
pub(super) fn lock_trusted(d: &SensorData) -> bool {
    if d.ground_rejected.is_empty() {
        return true;
    }
    let median = |mut v: Vec<f64>| {
        v.sort_unstable_by(f64::total_cmp);
        v.get(v.len() / 2).copied()
    };
    let accepted = |i: usize| d.grounds.iter().map(move |(_, g)| [g.height, g.roll, g.pitch][i]);
    let mut lock = [0.0; 3];
    let mut all = [0.0; 3];
    for i in 0..3 {
        let Some(l) = median(accepted(i).collect()) else { return false };
        lock[i] = l;
        all[i] = median(accepted(i).chain(d.ground_rejected.iter().map(|g| g[i])).collect()).unwrap_or(l);
    }
    crate::track::agrees_with_level(&all, &GroundEstimate::prior(lock[0], lock[1], lock[2]))
}

/// The σ of a ground the track's lock is not trusted on: at least its
/// distance from the nominal mount. Most fits disagreed with the lock, so
/// the data cannot say whether the lock or the nominal is the ground; the
/// vertical is flagged, and its σ says by how much it may be off (seed 8
/// at 0.1 m range noise: a front lock 1.88 m and 3.5° off, σ 8 cm and
/// 0.23° before).
pub(super) fn undecided_spread(d: &SensorData, g: GroundSummary, nominal: &PoseDeg) -> GroundSummary {
    if lock_trusted(d) {
        return g;
    }
    let [dh, dr, dp] = off_nominal(&g, nominal);
    GroundSummary {
        std_height: g.std_height.max(dh),
        std_roll: g.std_roll.max(dr),
        std_pitch: g.std_pitch.max(dp),
        ..g
    }
}

/// How far a ground summary is from the nominal mount's: |height (m)|,
/// |roll (rad)|, |pitch (rad)|.
pub(super) fn off_nominal(g: &GroundSummary, nominal: &PoseDeg) -> [f64; 3] {
    let n = nominal_ground(nominal);
    [(g.height - n.height).abs(), (g.roll - n.roll).abs(), (g.pitch - n.pitch).abs()]
}

/// The road model's answer, and how far it is from the same model laid
/// along the other sensor's track.
pub(super) struct RoadVertical {
    /// Solved along the reference's trajectory.
    pub(super) solution: crate::road::RoadSolution,
    /// σ of T_ref_target's z (m), roll, pitch (°): the solution's own
    /// (`road_sigma`, else the fits' spread), at least what the two tracks'
    /// solutions differ by where they differ beyond their σ: the least an
    /// answer that rests on one track's odometry can claim.
    pub(super) sigma: [f64; 3],
}

/// Both sensors' attitude over the road under the vehicle (`road::solve`),
/// when both saw ground: the vehicle's body point is the vehicle frame's
/// origin, placed by the reference's nominal mount (a metre off changes
/// nothing: the road bends over tens).
///
/// The model places the road each sensor saw with one track's odometry, so
/// a track that went wrong while still registering (a sensor in open land,
/// on a few dozen points) lays the road down wrong, and the jackknife
/// cannot tell: every block is laid down by the same track. The target's
/// track is independent odometry of the same drive. So the model is solved
/// along both; solved from the same samples, the two agree to a millimetre
/// and hundredths of a degree at most on every drive whose tracks hold (15
/// seeded drives), and a disagreement beyond their σ means one of them
/// does not (a slow figure-eight whose front lost its way: pitch 0.46–0.72°
/// off along the front's track at a σ of 0.14–0.26°, 0.01° off along the
/// rear's). Which one is not known, so the answer stays the reference's
/// and its σ covers the difference.
pub(super) fn road_vertical(
    rs: &SensorInfo,
    r: &SensorData,
    t: &SensorData,
    x: &Se2,
    gr: &Option<GroundSummary>,
    gt: &Option<GroundSummary>,
    fits_sigma: &[f64; 3],
) -> Option<RoadVertical> {
    use crate::road::{solve, RoadSensor};
    // An untrusted lock levelled the samples by a wrong plane; the
    // summaries stand (and the vertical is flagged).
    if !(lock_trusted(r) && lock_trusted(t)) {
        return None;
    }
    let (gr, gt) = (gr.as_ref()?, gt.as_ref()?);
    let origin = level_iso(gr) * rs.nominal.to_iso().inverse() * nalgebra::Point3::origin();
    let body = nalgebra::Vector2::new(origin.x, origin.y);
    let sensors = |mount_r: Se2, mount_t: Se2| {
        [
            RoadSensor {
                grounds: &r.grounds,
                level: gr,
                mount: mount_r,
            },
            RoadSensor {
                grounds: &t.grounds,
                level: gt,
                mount: mount_t,
            },
        ]
    };
    let xi = x.inverse();
    // Side by side: the daemon's refit waits for both, and a second core
    // is usually idle (the sensor threads need a fraction of one).
    let (solution, other) = std::thread::scope(|sc| {
        let other = sc.spawn(|| solve(&t.traj, sensors(xi, Se2::IDENTITY), xi.apply(&body)));
        (solve(&r.traj, sensors(Se2::IDENTITY, *x), body), other.join().ok().flatten())
    });
    let solution = solution?;
    let v = |s: &crate::road::RoadSolution| {
        let p = PoseDeg::from_iso(&compose(x, &s.mounts[0], &s.mounts[1]));
        ([p.z, p.roll_deg, p.pitch_deg], road_sigma(x, s).unwrap_or(*fits_sigma))
    };
    let (va, sa) = v(&solution);
    let mut sigma = sa;
    if let Some((vb, sb)) = other.as_ref().map(v) {
        for i in 0..3 {
            let d = (va[i] - vb[i]).abs();
            if d > 3.0 * sa[i].hypot(sb[i]) {
                sigma[i] = sigma[i].max(d);
            }
        }
    }
    Some(RoadVertical { solution, sigma })
}

/// Floor of the road model's σ (m, °). The jackknife sees how the answer
/// moves with the data, not what the model leaves out (a bias common to
/// the ground samples of one range, the body's roll and pitch on its
/// springs): over 15 simulated drives at up to 0.1 m range noise, its
/// z-scores reached 3.7 (pitch 0.0035° at σ 0.0009°). The floor is what
/// the model is trusted to, well inside the 5 cm / 0.2° that count a
/// vertical DoF as determined.
pub(super) const ROAD_SIGMA_FLOOR: [f64; 3] = [0.005, 0.02, 0.02];

/// σ of T_ref_target's z (m), roll and pitch (°) from the road model's
/// jackknife replicates: (B − 1)/B · Σ (θ_k − θ̄)², on the composed
/// extrinsic, so that what the two sensors' errors share cancels as it
/// does in the answer; at least `ROAD_SIGMA_FLOOR`. None with too few
/// replicates to say.
pub(super) fn road_sigma(x: &Se2, s: &crate::road::RoadSolution) -> Option<[f64; 3]> {
    let reps: Vec<[f64; 3]> = s
        .replicates
        .iter()
        .map(|[a, b]| {
            let p = PoseDeg::from_iso(&compose(x, a, b));
            [p.z, p.roll_deg, p.pitch_deg]
        })
        .collect();
    let b = reps.len();
    if b + 1 < crate::road::JACKKNIFE_BLOCKS {
        return None;
    }
    Some([0, 1, 2].map(|i| {
        let mean = reps.iter().map(|r| r[i]).sum::<f64>() / b as f64;
        let ss: f64 = reps.iter().map(|r| (r[i] - mean).powi(2)).sum();
        ((b as f64 - 1.0) / b as f64 * ss).sqrt().max(ROAD_SIGMA_FLOOR[i])
    }))
}

/// The vertical's σ with the sensors' intrinsic elevation uncertainty
/// added: a bias common to a sensor's beam elevations tilts its ground by
/// `elevation_response` per radian, which no amount of road averages out
/// (the road both saw is seen through the same bias), so each sensor's
/// share, composed into T_ref_target, adds in quadrature to what the data
/// say. The two sensors' biases are taken as independent.
pub(super) fn with_elevation_sigma(sigma: [f64; 3], x: &Se2, grounds: [(&SensorData, &GroundSummary); 2], bias_rad: f64) -> [f64; 3] {
    let [(r, gr), (t, gt)] = grounds;
    let vertical = |g: &Isometry3<f64>| {
        let p = PoseDeg::from_iso(g);
        [p.z, p.roll_deg, p.pitch_deg]
    };
    let base = vertical(&compose(x, gr, gt));
    let biased = |d: &SensorData, g: &GroundSummary| {
        elevation_response(&d.grounds).map(|k| GroundSummary {
            height: g.height + k[0] * bias_rad,
            roll: g.roll + k[1] * bias_rad,
            pitch: g.pitch + k[2] * bias_rad,
            ..*g
        })
    };
    let share = |v: Option<[f64; 3]>| v.map_or([0.0; 3], |v| [0, 1, 2].map(|i| (v[i] - base[i]).abs()));
    let sr = share(biased(r, gr).map(|g| vertical(&compose(x, &g, gt))));
    let st = share(biased(t, gt).map(|g| vertical(&compose(x, gr, &g))));
    [0, 1, 2].map(|i| sigma[i].hypot(sr[i].hypot(st[i])))
}

/// The levelling rotation of a ground summary as an isometry (levelled ← sensor).
pub(super) fn level_iso(g: &GroundSummary) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_rotation_matrix(&tilt_rotation(g.roll, g.pitch)),
    )
}

/// Without a ground estimate, the nominal extrinsic's vertical part stands
/// in for the sensor's attitude over the ground (loosely).
pub fn nominal_ground(p: &PoseDeg) -> GroundSummary {
    GroundSummary {
        height: p.z,
        roll: p.roll_deg.to_radians(),
        pitch: p.pitch_deg.to_radians(),
        std_height: 0.5,
        std_roll: 0.05,
        std_pitch: 0.05,
        n: 0,
        centroid: [0.0; 2],
    }
}

/// The sensor's axis of travel in its own levelled frame (unit, sign-free):
/// the principal direction of its per-scan translations. None when it
/// hardly moved.
pub fn motion_axis(traj: &[TrajSample]) -> Option<nalgebra::Vector2<f64>> {
    // Σ of the doubled-angle vectors: forward and reverse agree, as an axis should.
    let (mut a, mut b, mut d) = (0.0, 0.0, 0.0);
    for w in traj.windows(2).filter(|w| w[0].ok && w[1].ok) {
        let t = w[0].pose.inverse().compose(&w[1].pose).t();
        a += t.x * t.x - t.y * t.y;
        b += 2.0 * t.x * t.y;
        d += t.norm();
    }
    if d < 1.0 {
        return None;
    }
    let phi = 0.5 * b.atan2(a);
    Some(nalgebra::Vector2::new(phi.cos(), phi.sin()))
}

/// Planar X between levelled frames + vertical → T_ref_target.
pub fn compose(x: &Se2, gr: &GroundSummary, gt: &GroundSummary) -> Isometry3<f64> {
    let planar = iso_from_xyzrpy(x.x, x.y, gt.height - gr.height, 0.0, 0.0, x.theta);
    level_iso(gr).inverse() * planar * level_iso(gt)
}

/// The planar X between levelled frames implied by a 6-DoF T_ref_target.
pub fn planar_of(t: &Isometry3<f64>, gr: &GroundSummary, gt: &GroundSummary) -> Se2 {
    se2_of_iso(&(level_iso(gr) * t * level_iso(gt).inverse()))
}
