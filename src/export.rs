//! `selfcal export`: a calibration result in the file a perception stack
//! already reads. Every file states its frames and conventions.
//!
//! - Autoware's `sensor_kit_calibration.yaml`: parent frame → child frame →
//!   x, y, z (m) and roll, pitch, yaw (rad);
//! - Apollo's `*_extrinsics.yaml`: a TransformStamped (translation and a
//!   unit quaternion x, y, z, w) of the child in the parent's frame;
//! - a URDF fixed joint, `<origin xyz rpy>` (rad, fixed axes: roll about x,
//!   then pitch about y, then yaw about z, i.e. R = Rz·Ry·Rx);
//! - JSON: the result with its quaternion, its 4×4 matrix and its
//!   difference from the deployed value.
//!
//! The transform is T_parent_child = T_ref_target: a point in the child
//! (target) sensor's frame maps into the parent (reference) sensor's frame.

use crate::error::{Error, Result};
use crate::geometry::PoseDeg;
use std::fmt::Write as _;
use std::path::Path;

/// The stack file formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// Autoware's sensor_kit_calibration.yaml.
    Autoware,
    /// Apollo's extrinsics YAML (TransformStamped).
    Apollo,
    /// A URDF fixed joint.
    Urdf,
    /// JSON with quaternion, matrix and the difference from the deployed value.
    Json,
}

/// One pair of a result file, as exported.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    /// Parent frame (the reference sensor).
    pub parent: String,
    /// Child frame (the target sensor).
    pub child: String,
    /// T_parent_child.
    pub extrinsic: PoseDeg,
    /// Its 1-σ.
    pub std: PoseDeg,
    /// The deployed value it was tested against, when the result has it.
    pub deployed: Option<PoseDeg>,
    /// The result's status.
    pub status: String,
    /// Which of x y z roll pitch yaw the data determined.
    pub determined: [bool; 6],
}

/// The pairs of a `calibrate` result file (one object or an array).
pub fn read_result(path: &Path) -> Result<Vec<Pair>> {
    Ok(read_result_details(path)?.into_iter().map(|(p, _)| p).collect())
}

/// The pairs of a result file, each with its `details` object (null where
/// there is none): what a reader of more than the pose needs, in one read.
pub fn read_result_details(path: &Path) -> Result<Vec<(Pair, serde_json::Value)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::format(path, e.to_string()))?;
    let items = match v {
        serde_json::Value::Array(a) => a,
        o => vec![o],
    };
    let pose = |o: &serde_json::Value, what: &str| -> Result<PoseDeg> {
        let p: PoseDeg = serde_json::from_value(o.clone()).map_err(|e| Error::format(path, format!("{what}: {e}")))?;
        if p.is_plausible_mount() {
            Ok(p)
        } else {
            Err(Error::format(path, format!("{what}: not a plausible pose: {p:?}")))
        }
    };
    let field = |o: &serde_json::Value, k: &str| -> Result<serde_json::Value> {
        o.get(k).cloned().ok_or_else(|| Error::format(path, format!("no {k:?}")))
    };
    let text_of = |o: &serde_json::Value, k: &str| -> Result<String> {
        field(o, k)?
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| Error::format(path, format!("{k:?} is not a string")))
    };
    items
        .iter()
        .map(|o| {
            let details = o.get("details");
            let obs = details.and_then(|d| d.get("observable"));
            let flag = |k: &str| obs.and_then(|ob| ob.get(k)).and_then(|b| b.as_bool()).unwrap_or(false);
            let pair = Pair {
                parent: text_of(o, "reference")?,
                child: text_of(o, "target")?,
                extrinsic: pose(&field(o, "extrinsic")?, "extrinsic")?,
                std: pose(&field(o, "std")?, "std")?,
                deployed: match details.and_then(|d| d.get("deployed")) {
                    Some(d) => Some(pose(d, "details.deployed")?),
                    None => None,
                },
                status: text_of(o, "status")?,
                determined: ["x", "y", "z", "roll", "pitch", "yaw"].map(flag),
            };
            Ok((pair, details.cloned().unwrap_or_default()))
        })
        .collect()
}

/// (qx, qy, qz, qw) of the pose's rotation.
fn quaternion(p: &PoseDeg) -> [f64; 4] {
    let q = p.to_iso().rotation;
    [q.i, q.j, q.k, q.w]
}

/// Numbers are written as the shortest decimal that reads back exactly,
/// without an exponent (YAML 1.1 readers take `1e0` for a string).
fn num(v: f64) -> String {
    format!("{v}")
}

/// A YAML scalar for a frame name: quoted (a JSON string is valid YAML).
fn yaml_str(s: &str) -> String {
    serde_json::to_string(s).unwrap_or_default()
}

/// The comment every file carries: what made it, the frames, the status.
fn header(p: &Pair, comment: &str) -> String {
    let dof = ["x", "y", "z", "roll", "pitch", "yaw"];
    let undetermined: Vec<&str> = dof.iter().zip(p.determined).filter(|(_, d)| !d).map(|(n, _)| *n).collect();
    let mut h = String::new();
    let _ = writeln!(
        h,
        "{comment} selfcal export: T_{}_{} (a point in {}'s frame into {}'s).",
        p.parent, p.child, p.child, p.parent
    );
    let _ = writeln!(
        h,
        "{comment} status: {}; undetermined (the deployed value kept): {}",
        p.status,
        if undetermined.is_empty() {
            "none".to_string()
        } else {
            undetermined.join(", ")
        }
    );
    h
}

/// The file of `format` for `pairs`.
pub fn render(pairs: &[Pair], format: Format) -> String {
    match format {
        Format::Autoware => autoware(pairs),
        Format::Apollo => apollo(pairs),
        Format::Urdf => urdf(pairs),
        Format::Json => json(pairs),
    }
}

fn autoware(pairs: &[Pair]) -> String {
    let mut s = String::new();
    for p in pairs {
        s += &header(p, "#");
    }
    s += "# Autoware sensor_kit_calibration.yaml: parent frame, child frame, x y z (m), roll pitch yaw (rad, R = Rz(yaw) Ry(pitch) Rx(roll)).\n";
    let mut parents: Vec<&str> = pairs.iter().map(|p| p.parent.as_str()).collect();
    parents.dedup();
    for parent in parents {
        let _ = writeln!(s, "{}:", yaml_str(parent));
        for p in pairs.iter().filter(|p| p.parent == parent) {
            let e = &p.extrinsic;
            let _ = writeln!(s, "  {}:", yaml_str(&p.child));
            for (k, v) in [
                ("x", e.x),
                ("y", e.y),
                ("z", e.z),
                ("roll", e.roll_deg.to_radians()),
                ("pitch", e.pitch_deg.to_radians()),
                ("yaw", e.yaw_deg.to_radians()),
            ] {
                let _ = writeln!(s, "    {k}: {}", num(v));
            }
        }
    }
    s
}

fn apollo(pairs: &[Pair]) -> String {
    let docs: Vec<String> = pairs
        .iter()
        .map(|p| {
            let e = &p.extrinsic;
            let q = quaternion(e);
            let mut s = header(p, "#");
            s += "# Apollo extrinsics: the child frame's pose in the parent frame (translation m, rotation a unit quaternion).\n";
            s += "header:\n  seq: 0\n  stamp:\n    secs: 0\n    nsecs: 0\n";
            let _ = writeln!(s, "  frame_id: {}", yaml_str(&p.parent));
            let _ = writeln!(s, "child_frame_id: {}", yaml_str(&p.child));
            s += "transform:\n  translation:\n";
            for (k, v) in [("x", e.x), ("y", e.y), ("z", e.z)] {
                let _ = writeln!(s, "    {k}: {}", num(v));
            }
            s += "  rotation:\n";
            for (k, v) in ["x", "y", "z", "w"].iter().zip(q) {
                let _ = writeln!(s, "    {k}: {}", num(v));
            }
            s
        })
        .collect();
    docs.join("---\n")
}

/// XML attribute text: the frame names come from the user.
fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn urdf(pairs: &[Pair]) -> String {
    let mut s = String::from("<?xml version=\"1.0\"?>\n");
    for p in pairs {
        s += &format!("<!--{}-->\n", header(p, "").replace("--", "-").trim_end().replace('\n', "\n    "));
    }
    s += "<!-- URDF: origin xyz (m) and rpy (rad, fixed axes x then y then z: R = Rz Ry Rx) of the child in the parent. -->\n";
    s += "<robot name=\"selfcal\">\n";
    let mut links: Vec<&str> = pairs.iter().flat_map(|p| [p.parent.as_str(), p.child.as_str()]).collect();
    links.sort_unstable();
    links.dedup();
    for l in links {
        let _ = writeln!(s, "  <link name=\"{}\"/>", xml_escape(l));
    }
    for p in pairs {
        let e = &p.extrinsic;
        let _ = writeln!(
            s,
            "  <joint name=\"{}_to_{}\" type=\"fixed\">",
            xml_escape(&p.parent),
            xml_escape(&p.child)
        );
        let _ = writeln!(s, "    <parent link=\"{}\"/>", xml_escape(&p.parent));
        let _ = writeln!(s, "    <child link=\"{}\"/>", xml_escape(&p.child));
        let _ = writeln!(
            s,
            "    <origin xyz=\"{} {} {}\" rpy=\"{} {} {}\"/>",
            num(e.x),
            num(e.y),
            num(e.z),
            num(e.roll_deg.to_radians()),
            num(e.pitch_deg.to_radians()),
            num(e.yaw_deg.to_radians())
        );
        s += "  </joint>\n";
    }
    s += "</robot>\n";
    s
}

fn json(pairs: &[Pair]) -> String {
    let items: Vec<serde_json::Value> = pairs
        .iter()
        .map(|p| {
            let m = p.extrinsic.to_iso().to_homogeneous();
            let matrix: Vec<Vec<f64>> = (0..4).map(|r| (0..4).map(|c| m[(r, c)]).collect()).collect();
            let q = quaternion(&p.extrinsic);
            let delta = p.deployed.map(|d| {
                let a = p.extrinsic.to_array();
                let b = d.to_array();
                let wrap = |v: f64| crate::geometry::wrap_angle(v.to_radians()).to_degrees();
                PoseDeg::from_array(std::array::from_fn(|i| if i >= 3 { wrap(a[i] - b[i]) } else { a[i] - b[i] }))
            });
            serde_json::json!({
                "parent_frame": p.parent,
                "child_frame": p.child,
                "convention": "T_parent_child: a point in the child frame maps into the parent frame; metres, degrees; R = Rz(yaw) Ry(pitch) Rx(roll); quaternion (x, y, z, w); matrix row-major",
                "status": p.status,
                "determined": {
                    "x": p.determined[0], "y": p.determined[1], "z": p.determined[2],
                    "roll": p.determined[3], "pitch": p.determined[4], "yaw": p.determined[5],
                },
                "extrinsic": p.extrinsic,
                "std": p.std,
                "quaternion": { "x": q[0], "y": q[1], "z": q[2], "w": q[3] },
                "matrix": matrix,
                "deployed": p.deployed,
                "minus_deployed": delta,
            })
        })
        .collect();
    serde_json::to_string_pretty(&items).unwrap_or_default() + "\n"
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair() -> Pair {
        Pair {
            parent: "front".into(),
            child: "rear".into(),
            extrinsic: PoseDeg::from_array([-2.8, 0.05, -0.02, 0.3, -0.2, 179.2]),
            std: PoseDeg::from_array([0.005, 0.005, 0.005, 0.02, 0.02, 0.01]),
            deployed: Some(PoseDeg::from_array([-2.7, 0.0, 0.0, 0.3, -0.2, -179.5])),
            status: "converged".into(),
            determined: [true; 6],
        }
    }

    /// The quaternion is the rotation's, and the numbers read back exactly.
    #[test]
    fn quaternion_and_numbers_round_trip() {
        let p = pair();
        let q = quaternion(&p.extrinsic);
        let back = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]));
        let (r, pi, y) = back.euler_angles();
        assert!((r.to_degrees() - 0.3).abs() < 1e-12 && (pi.to_degrees() + 0.2).abs() < 1e-12 && (y.to_degrees() - 179.2).abs() < 1e-12);
        for v in [0.1, -2.8, 1e-17, 179.2f64.to_radians()] {
            assert_eq!(num(v).parse::<f64>().unwrap(), v);
        }
        // The difference from the deployed value wraps the yaw.
        let j: serde_json::Value = serde_json::from_str(&json(&[p])).unwrap();
        let d = j[0]["minus_deployed"]["yaw_deg"].as_f64().unwrap();
        assert!((d + 1.3).abs() < 1e-9, "{d}");
    }
}
