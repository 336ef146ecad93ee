//! A sensor's height and attitude in its odometry frame, scan by scan: the
//! vertical half of the 6-DoF track. The planar odometry gives x, y and
//! yaw; a car on its springs and on a rolling road changes its sensors'
//! roll, pitch and height all the time, and a ground plane fitted per scan
//! says only how the sensor sits over the road tens of metres away.
//!
//! So each sensor keeps a local map of the ground it saw, a height grid in
//! its odometry frame, and registers each scan's ground samples on it in
//! the three vertical DoF (height, roll and pitch about the levelled axes),
//! with a Cauchy loss, before fusing them in. A scan sees its stretch of
//! ground at many ranges, and the next scan sees most of it again: the
//! overlap carries the height and tilt forward.

use crate::geometry::{tilt_from_up, tilt_rotation, Se2};
use crate::preprocess::ground::GroundEstimate;
use nalgebra::{Matrix3, Rotation3, Vector2, Vector3};

/// Cell of the ground map (m): a sample is a bin mean a few metres across.
const CELL_M: f64 = 2.0;
/// Cells per side of the scrolling grid (covers ±128 m about any point).
const SIDE: usize = 128;
/// Weight a cell's mean saturates at: later scans keep refreshing it, so
/// the map follows the track's own slow drift rather than fighting it.
const MAX_WEIGHT: f64 = 20.0;
/// Samples a cell needs before scans register on it.
const MIN_CELL_WEIGHT: f64 = 3.0;
/// Scale of the Cauchy loss (m): kerbs, sills and low vegetation sit
/// centimetres to decimetres above the road.
const LOSS_SCALE_M: f64 = 0.08;
/// Samples on mapped cells needed to register a scan.
const MIN_MATCHED: usize = 20;
/// Reweighting passes of the registration.
const PASSES: usize = 4;

/// The vertical pose of one scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VerticalPose {
    /// Height in the odometry frame (m).
    pub z: f64,
    /// Roll in the odometry frame (rad), about the sensor's levelled x.
    pub roll: f64,
    /// Pitch in the odometry frame (rad).
    pub pitch: f64,
    /// The scan's ground samples were registered on the map (else predicted).
    pub registered: bool,
    /// Samples that found mapped ground.
    pub matched: u32,
}

impl VerticalPose {
    /// The attitude as a rotation: world-levelled (yaw-aligned) ← sensor.
    pub fn tilt(&self) -> Rotation3<f64> {
        tilt_rotation(self.roll, self.pitch)
    }
}

/// A cell's ground as the weighted sums of a local plane fit (coordinates
/// relative to the cell's corner): a road on a grade rises by centimetres
/// across a cell, and the cell's mean height, compared with a sample at its
/// far edge, read as a tilt that the next scan carried forward.
#[derive(Debug, Clone, Copy)]
struct Cell {
    key: (i32, i32),
    /// w, Σx, Σy, Σz, Σxx, Σxy, Σyy, Σxz, Σyz (weighted).
    s: [f64; 9],
}

/// Ridge on a cell's slope (m²): a cell seen along one line only keeps
/// the slope the other direction's samples gave, near zero.
const SLOPE_RIDGE_M2: f64 = 1e-3;

impl Cell {
    fn height(&self, u: f64, v: f64) -> f64 {
        let [w, sx, sy, sz, sxx, sxy, syy, sxz, syz] = self.s;
        let (mx, my, mz) = (sx / w, sy / w, sz / w);
        let (cxx, cxy, cyy) = (
            sxx / w - mx * mx + SLOPE_RIDGE_M2,
            sxy / w - mx * my,
            syy / w - my * my + SLOPE_RIDGE_M2,
        );
        let (cxz, cyz) = (sxz / w - mx * mz, syz / w - my * mz);
        let det = cxx * cyy - cxy * cxy;
        let (gx, gy) = ((cyy * cxz - cxy * cyz) / det, (cxx * cyz - cxy * cxz) / det);
        mz + gx * (u - mx) + gy * (v - my)
    }
}

/// The scrolling height grid of ground seen.
#[derive(Debug, Clone)]
struct GroundGrid {
    cells: Vec<Cell>,
}

impl GroundGrid {
    fn new() -> Self {
        GroundGrid {
            cells: vec![
                Cell {
                    key: (i32::MIN, i32::MIN),
                    s: [0.0; 9]
                };
                SIDE * SIDE
            ],
        }
    }

    /// The cell of `p`, and `p` relative to its corner.
    fn key(p: &Vector2<f64>) -> ((i32, i32), f64, f64) {
        let (i, j) = ((p.x / CELL_M).floor(), (p.y / CELL_M).floor());
        ((i as i32, j as i32), p.x - i * CELL_M, p.y - j * CELL_M)
    }

    fn slot(k: (i32, i32)) -> usize {
        (k.1.rem_euclid(SIDE as i32) as usize) * SIDE + k.0.rem_euclid(SIDE as i32) as usize
    }

    /// The height at `p` and the weight of its cell.
    fn height(&self, p: &Vector2<f64>) -> Option<(f64, f64)> {
        let (k, u, v) = Self::key(p);
        let c = &self.cells[Self::slot(k)];
        (c.key == k && c.s[0] > 0.0).then(|| (c.height(u, v), c.s[0]))
    }

    fn add(&mut self, p: &Vector3<f64>) {
        let (k, u, v) = Self::key(&p.xy());
        let c = &mut self.cells[Self::slot(k)];
        if c.key != k {
            *c = Cell { key: k, s: [0.0; 9] };
        }
        let z = p.z;
        for (acc, add) in c.s.iter_mut().zip([1.0, u, v, z, u * u, u * v, v * v, u * z, v * z]) {
            *acc += add;
        }
        if c.s[0] > MAX_WEIGHT {
            let f = MAX_WEIGHT / c.s[0];
            for acc in &mut c.s {
                *acc *= f;
            }
        }
    }

    fn clear(&mut self) {
        for c in &mut self.cells {
            c.s[0] = 0.0;
        }
    }
}

/// Height and attitude of one sensor over its drive.
#[derive(Debug, Clone)]
pub struct AttitudeTrack {
    map: GroundGrid,
    last: Option<(Se2, VerticalPose)>,
}

impl Default for AttitudeTrack {
    fn default() -> Self {
        Self::new()
    }
}

impl AttitudeTrack {
    /// A track with no ground seen yet.
    pub fn new() -> Self {
        AttitudeTrack {
            map: GroundGrid::new(),
            last: None,
        }
    }

    /// Forgets the ground seen (the planar track restarted: what it placed
    /// before is in another frame). The pose carries on.
    pub fn reset(&mut self) {
        self.map.clear();
    }

    /// The vertical pose of the scan at planar pose `pose` (levelled frame
    /// in the odometry frame), from its ground fit `ground` (sensor frame
    /// samples), if any. `level` is the fit-based attitude over the ground
    /// that the first scan starts from.
    pub fn update(&mut self, pose: &Se2, ground: Option<&GroundEstimate>, level: &GroundEstimate) -> VerticalPose {
        let predicted = match self.last {
            // The first scan defines the frame: at height 0, tilted as it
            // sits over the ground.
            None => VerticalPose {
                z: 0.0,
                roll: level.roll,
                pitch: level.pitch,
                registered: false,
                matched: 0,
            },
            Some((p0, v0)) => {
                // The planar step was made in the sensor's levelled frame,
                // which the sensor's attitude over the ground tilts against
                // the odometry frame's vertical: climbing a grade, the step
                // rises with it.
                let d = p0.inverse().compose(pose).t();
                let frame = v0.tilt() * tilt_rotation(level.roll, level.pitch).inverse();
                let rise = (frame * Vector3::new(d.x, d.y, 0.0)).z;
                VerticalPose {
                    z: v0.z + rise,
                    registered: false,
                    matched: 0,
                    ..v0
                }
            }
        };
        let mut v = predicted;
        if let Some(g) = ground {
            if self.last.is_some() {
                if let Some(r) = self.register(pose, g, &predicted) {
                    v = r;
                }
            }
            let (rot, yaw) = (v.tilt(), Se2::new(pose.x, pose.y, pose.theta));
            for s in g.samples() {
                let q = rot * Vector3::new(s[0] as f64, s[1] as f64, s[2] as f64);
                let w = yaw.apply(&q.xy());
                self.map.add(&Vector3::new(w.x, w.y, v.z + q.z));
            }
        }
        self.last = Some((*pose, v));
        v
    }

    /// Registers the ground samples on the map from `start`: least squares
    /// on (δz, δθx, δθy), Cauchy-reweighted. None with too little overlap.
    fn register(&self, pose: &Se2, g: &GroundEstimate, start: &VerticalPose) -> Option<VerticalPose> {
        let rot = start.tilt();
        // (levelled vector to the sample, map height at it, cell weight).
        let mut matched: Vec<(Vector3<f64>, f64, f64)> = g
            .samples()
            .iter()
            .filter_map(|s| {
                let q = rot * Vector3::new(s[0] as f64, s[1] as f64, s[2] as f64);
                let (h, w) = self.map.height(&pose.apply(&q.xy()))?;
                Some((q, h, w))
            })
            .collect();
        // A cell seen once or twice knows its height at a point, not its
        // slope: at the leading edge of the view that reads as a tilt. They
        // count only while there is nothing better (the first scans).
        if matched.iter().filter(|m| m.2 >= MIN_CELL_WEIGHT).count() >= MIN_MATCHED {
            matched.retain(|m| m.2 >= MIN_CELL_WEIGHT);
        }
        if matched.len() < MIN_MATCHED {
            return None;
        }
        let mut x = Vector3::zeros();
        for _ in 0..PASSES {
            let (mut ata, mut atb) = (Matrix3::zeros(), Vector3::zeros());
            for (q, h, _) in &matched {
                // World height of the sample: z + q_z + δz + δθx·q_y − δθy·q_x.
                let a = Vector3::new(1.0, q.y, -q.x);
                let r = h - (start.z + q.z + a.dot(&x));
                let w = 1.0 / (1.0 + (r / LOSS_SCALE_M).powi(2));
                ata += w * a * a.transpose();
                atb += w * a * (h - start.z - q.z);
            }
            // Far below any data weight: keeps a strip of samples along one
            // line from turning the tilt about that line.
            ata += Matrix3::identity() * 1e-3;
            x = ata.try_inverse()? * atb;
        }
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
        let new_rot = Rotation3::from_euler_angles(x[1], x[2], 0.0) * rot;
        let (roll, pitch) = tilt_from_up(&(new_rot.inverse() * Vector3::z()));
        Some(VerticalPose {
            z: start.z + x[0],
            roll,
            pitch,
            registered: true,
            matched: matched.len() as u32,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sensor driving onto a 3 % grade (it sets in between 40 and 100 m)
    /// and rolling back and forth by 1°, seeing the ground 27–60 m ahead:
    /// its height and pitch follow the grade and its roll the rolling,
    /// scan by scan, where its fit's attitude over the ground sees neither.
    #[test]
    fn follows_a_grade_and_a_rolling_body() {
        let grade = 0.03;
        // A smoothstep of the slope from 40 to 100 m, and its integral.
        let slope = |x: f64| {
            grade * {
                let t = ((x - 40.0) / 60.0).clamp(0.0, 1.0);
                3.0 * t * t - 2.0 * t * t * t
            }
        };
        let height = |x: f64| {
            let t = ((x - 40.0) / 60.0).clamp(0.0, 1.0);
            grade * (60.0 * (t * t * t - 0.5 * t * t * t * t) + (x - 100.0).max(0.0))
        };
        let road = |x: f64, y: f64| height(x) + 0.002 * y;
        let mut track = AttitudeTrack::new();
        let level = GroundEstimate::prior(1.9, 0.0, 0.0);
        let mut worst = [0.0f64; 3];
        for k in 0..250 {
            let t = k as f64 * 0.1;
            let x = 8.0 * t;
            let roll = 1f64.to_radians() * (0.7 * t).sin();
            let pitch = -slope(x).atan();
            let z = road(x, 0.0) + 1.9;
            // World ← sensor, heading +x.
            let att = tilt_rotation(roll, pitch);
            let mut g = GroundEstimate::prior(1.9, 0.0, 0.0);
            for r in (27..=60).step_by(5) {
                for a in (-60..=60).step_by(10) {
                    let a = (a as f64).to_radians();
                    let (wx, wy) = (x + r as f64 * a.cos(), r as f64 * a.sin());
                    let p = att.inverse() * Vector3::new(wx - x, wy, road(wx, wy) - z);
                    let n = g.n_samples as usize;
                    if n < g.samples.len() {
                        g.samples[n] = [p.x as f32, p.y as f32, p.z as f32];
                        g.n_samples += 1;
                    }
                }
            }
            let v = track.update(&Se2::new(x, 0.0, 0.0), Some(&g), &level);
            if k == 0 {
                continue;
            }
            assert!(v.registered, "scan {k}");
            // The odometry frame's origin is the first scan's sensor.
            let e = [v.z - (z - 1.9), v.roll - roll, v.pitch - pitch];
            for (w, e) in worst.iter_mut().zip(e) {
                *w = w.max(e.abs());
            }
        }
        // 200 m of odometry climbing 4.5 m: the height within 0.1 % of the
        // distance (the pitch's error integrates into it).
        assert!(
            worst[0] < 0.2 && worst[1].to_degrees() < 0.02 && worst[2].to_degrees() < 0.1,
            "worst |dz| {} m, |droll| {}°, |dpitch| {}°",
            worst[0],
            worst[1].to_degrees(),
            worst[2].to_degrees()
        );
    }
}
