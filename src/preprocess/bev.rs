//! Bird's-eye-view points: the non-ground points of a height band, levelled
//! by the ground estimate, flattened to 2-D and thinned by a voxel grid.

use nalgebra::Vector2;

/// One 2-D point with the information the map's noise model needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevPoint {
    /// Position in the levelled sensor frame (m).
    pub p: Vector2<f64>,
    /// Number of raw returns merged into this voxel.
    pub count: u32,
}

/// 2-D voxel grid: one centroid per occupied cell. Sorting keys is faster
/// than hashing at these sizes and needs no allocation after warm-up.
pub fn voxel_downsample(pts: &[Vector2<f64>], voxel: f64, keys: &mut Vec<(u64, u32)>, out: &mut Vec<BevPoint>) {
    out.clear();
    keys.clear();
    let inv = 1.0 / voxel;
    for (i, p) in pts.iter().enumerate() {
        let ix = (p.x * inv).floor() as i64 as i32 as u32 as u64;
        let iy = (p.y * inv).floor() as i64 as i32 as u32 as u64;
        keys.push(((ix << 32) | iy, i as u32));
    }
    keys.sort_unstable_by_key(|k| k.0);
    let mut i = 0;
    while i < keys.len() {
        let k = keys[i].0;
        let mut s = Vector2::zeros();
        let mut n = 0u32;
        while i < keys.len() && keys[i].0 == k {
            s += pts[keys[i].1 as usize];
            n += 1;
            i += 1;
        }
        out.push(BevPoint { p: s / n as f64, count: n });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_centroid_per_voxel() {
        let pts = vec![
            Vector2::new(0.01, 0.01),
            Vector2::new(0.03, 0.05),
            Vector2::new(-0.05, 0.02),
            Vector2::new(1.0, 1.0),
        ];
        let (mut k, mut out) = (Vec::new(), Vec::new());
        voxel_downsample(&pts, 0.1, &mut k, &mut out);
        assert_eq!(out.len(), 3);
        let c = out.iter().find(|b| b.count == 2).unwrap();
        assert!((c.p - Vector2::new(0.02, 0.03)).norm() < 1e-12);
    }
}
