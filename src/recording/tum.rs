//! TUM trajectories: `stamp_s tx ty tz qx qy qz qw` per line.

use crate::error::{Error, Result};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use std::fmt::Write as _;
use std::path::Path;

/// A timed pose.
pub type TimedPose = (f64, Isometry3<f64>);

/// Parses TUM text; stamps must increase strictly.
pub fn parse(text: &str, path: &Path) -> Result<Vec<TimedPose>> {
    let mut out: Vec<TimedPose> = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|t| t.parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| Error::format(path, format!("line {}: {e}", ln + 1)))?;
        if v.len() != 8 || v.iter().any(|x| !x.is_finite()) {
            return Err(Error::format(path, format!("line {}: expected 8 finite numbers", ln + 1)));
        }
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        if (q.norm() - 1.0).abs() > 1e-3 {
            return Err(Error::format(path, format!("line {}: quaternion is not unit", ln + 1)));
        }
        if let Some((prev, _)) = out.last() {
            if v[0] <= *prev {
                return Err(Error::format(
                    path,
                    format!("line {}: stamp {} is not after {}", ln + 1, v[0], prev),
                ));
            }
        }
        out.push((
            v[0],
            Isometry3::from_parts(Translation3::new(v[1], v[2], v[3]), UnitQuaternion::from_quaternion(q)),
        ));
    }
    Ok(out)
}

/// Reads a TUM file.
pub fn read(path: &Path) -> Result<Vec<TimedPose>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse(&text, path)
}

/// Formats poses as TUM text.
pub fn format(poses: &[TimedPose]) -> String {
    let mut s = String::with_capacity(poses.len() * 96);
    for (t, p) in poses {
        let q = p.rotation.quaternion();
        let v = p.translation.vector;
        let _ = writeln!(
            s,
            "{t:.9} {:.6} {:.6} {:.6} {:.9} {:.9} {:.9} {:.9}",
            v.x, v.y, v.z, q.i, q.j, q.k, q.w
        );
    }
    s
}

/// Writes a TUM file.
pub fn write(path: &Path, poses: &[TimedPose]) -> Result<()> {
    std::fs::write(path, format(poses)).map_err(|e| Error::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::iso_from_xyzrpy;

    #[test]
    fn roundtrip_and_order() {
        let poses: Vec<TimedPose> = (0..10)
            .map(|i| {
                (
                    1.0 + i as f64 * 0.1,
                    iso_from_xyzrpy(i as f64, 2.0, 0.1, 0.01, -0.02, 0.3 * i as f64),
                )
            })
            .collect();
        let back = parse(&format(&poses), Path::new("t.tum")).unwrap();
        for ((t0, p0), (t1, p1)) in poses.iter().zip(&back) {
            assert!((t0 - t1).abs() < 1e-9);
            assert!((p0.inverse() * p1).translation.vector.norm() < 1e-5);
            assert!((p0.inverse() * p1).rotation.angle() < 1e-7);
        }
        let bad = "2.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n";
        assert!(parse(bad, Path::new("t.tum")).unwrap_err().to_string().contains("line 2"));
    }
}
