//! `selfcal export`: every format is parsed back by an independent reader
//! (Python's `yaml` and `xml.etree`, serde_json) and equals the result to
//! 1e-9; a broken result is bad input.

mod common;

use selfcal::geometry::PoseDeg;
use std::process::Command;

const EXE: &str = env!("CARGO_BIN_EXE_selfcal");

/// A two-target result file as `calibrate` writes it (the fields export reads).
fn result_file(dir: &std::path::Path) -> (std::path::PathBuf, [PoseDeg; 2]) {
    let poses = [
        PoseDeg::from_array([
            -2.796804763667,
            0.049325054073,
            -0.020162917372,
            0.331914738394,
            -0.221122486437,
            179.199789430948,
        ]),
        PoseDeg::from_array([-1.3, 0.9, -0.2, 0.2, 0.3, 90.7]),
    ];
    let item = |target: &str, p: &PoseDeg, status: &str, z: bool| {
        serde_json::json!({
            "reference": "front",
            "target": target,
            "extrinsic": p,
            "std": PoseDeg::from_array([0.005, 0.005, 0.005, 0.02, 0.02, 0.01]),
            "status": status,
            "details": {
                "observable": { "x": true, "y": true, "z": z, "roll": true, "pitch": true, "yaw": true },
                "deployed": PoseDeg::from_array([p.x + 0.1, p.y, p.z, p.roll_deg, p.pitch_deg, p.yaw_deg - 2.0]),
            },
        })
    };
    let v = serde_json::json!([
        item("rear", &poses[0], "converged", true),
        item("left", &poses[1], "insufficient_excitation", false)
    ]);
    let path = dir.join("result.json");
    std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    (path, poses)
}

fn export(result: &std::path::Path, format: &str, out: &std::path::Path) -> std::process::Output {
    Command::new(EXE)
        .args([
            "export",
            result.to_str().unwrap(),
            "--format",
            format,
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap()
}

/// The Python reader's output, or None where python3 or PyYAML is missing.
fn python(script: &str, file: &std::path::Path) -> Option<String> {
    common::python(&["-c", script, file.to_str().unwrap()], "PyYAML")
}

/// x y z roll pitch yaw (m, rad) per line, from the reader's output.
fn rows(text: &str) -> Vec<[f64; 6]> {
    text.lines()
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|t| t.parse().unwrap()).collect();
            [v[0], v[1], v[2], v[3], v[4], v[5]]
        })
        .collect()
}

fn assert_same(got: &[f64; 6], want: &PoseDeg) {
    let w = [
        want.x,
        want.y,
        want.z,
        want.roll_deg.to_radians(),
        want.pitch_deg.to_radians(),
        want.yaw_deg.to_radians(),
    ];
    for i in 0..6 {
        let d = if i >= 3 {
            selfcal::geometry::wrap_angle(got[i] - w[i])
        } else {
            got[i] - w[i]
        };
        assert!(d.abs() < 1e-9, "DoF {i}: {} vs {}", got[i], w[i]);
    }
}

#[test]
fn every_format_reads_back_to_the_result() {
    let dir = common::TempDir::new("export");
    let (result, poses) = result_file(dir.path());
    // Autoware: parent → child → x y z roll pitch yaw (rad).
    let f = dir.path().join("sensor_kit_calibration.yaml");
    assert!(export(&result, "autoware", &f).status.success());
    let script = "import sys, yaml\nd = yaml.safe_load(open(sys.argv[1]))\nfor c in ('rear', 'left'):\n    e = d['front'][c]\n    print(*[e[k] for k in ('x', 'y', 'z', 'roll', 'pitch', 'yaw')])";
    if let Some(out) = python(script, &f) {
        for (r, p) in rows(&out).iter().zip(&poses) {
            assert_same(r, p);
        }
    }
    // Apollo: one TransformStamped per target, a quaternion.
    let f = dir.path().join("extrinsics.yaml");
    assert!(export(&result, "apollo", &f).status.success());
    let script = "import sys, yaml, math\nfor d in yaml.safe_load_all(open(sys.argv[1])):\n    assert d['header']['frame_id'] == 'front'\n    t, q = d['transform']['translation'], d['transform']['rotation']\n    x, y, z, w = q['x'], q['y'], q['z'], q['w']\n    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))\n    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))\n    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))\n    print(t['x'], t['y'], t['z'], roll, pitch, yaw)";
    if let Some(out) = python(script, &f) {
        let r = rows(&out);
        assert_eq!(r.len(), 2);
        for (r, p) in r.iter().zip(&poses) {
            assert_same(r, p);
        }
    }
    // URDF: a fixed joint's origin.
    let f = dir.path().join("selfcal.urdf");
    assert!(export(&result, "urdf", &f).status.success());
    let script = "import sys, xml.etree.ElementTree as ET\nr = ET.parse(sys.argv[1]).getroot()\nfor c in ('rear', 'left'):\n    j = [j for j in r.findall('joint') if j.find('child').get('link') == c][0]\n    assert j.find('parent').get('link') == 'front' and j.get('type') == 'fixed'\n    o = j.find('origin')\n    print(o.get('xyz'), o.get('rpy'))";
    if let Some(out) = python(script, &f) {
        for (r, p) in rows(&out).iter().zip(&poses) {
            assert_same(r, p);
        }
    }
    // JSON: the matrix and the quaternion agree with the pose, the
    // difference from the deployed value is given, and the status.
    let f = dir.path().join("out.json");
    assert!(export(&result, "json", &f).status.success());
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&f).unwrap()).unwrap();
    for (item, p) in v.as_array().unwrap().iter().zip(&poses) {
        let m = &item["matrix"];
        let iso = p.to_iso().to_homogeneous();
        for r in 0..4 {
            for c in 0..4 {
                assert!((m[r][c].as_f64().unwrap() - iso[(r, c)]).abs() < 1e-9);
            }
        }
        let q = &item["quaternion"];
        let uq = p.to_iso().rotation;
        let dot = q["x"].as_f64().unwrap() * uq.i
            + q["y"].as_f64().unwrap() * uq.j
            + q["z"].as_f64().unwrap() * uq.k
            + q["w"].as_f64().unwrap() * uq.w;
        assert!((dot.abs() - 1.0).abs() < 1e-9);
        assert!((item["minus_deployed"]["x"].as_f64().unwrap() + 0.1).abs() < 1e-9);
        assert!((item["minus_deployed"]["yaw_deg"].as_f64().unwrap() - 2.0).abs() < 1e-9);
    }
    assert_eq!(v[1]["status"], "insufficient_excitation");
    assert_eq!(v[1]["determined"]["z"], false);
}

#[test]
fn a_broken_result_is_bad_input() {
    let dir = common::TempDir::new("exportbad");
    let f = dir.path().join("r.json");
    for text in ["{", "{\"reference\": \"front\"}", "[{\"reference\": \"a\", \"target\": \"b\", \"extrinsic\": {\"x\": 1e300, \"y\": 0, \"z\": 0, \"roll_deg\": 0, \"pitch_deg\": 0, \"yaw_deg\": 0}, \"std\": {\"x\": 0, \"y\": 0, \"z\": 0, \"roll_deg\": 0, \"pitch_deg\": 0, \"yaw_deg\": 0}, \"status\": \"converged\"}]"] {
        std::fs::write(&f, text).unwrap();
        let out = export(&f, "autoware", &dir.path().join("o.yaml"));
        assert_eq!(out.status.code(), Some(3), "{text}: {}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8_lossy(&out.stderr).contains("r.json"));
        assert!(!dir.path().join("o.yaml").exists(), "nothing written for {text}");
    }
    let out = export(&dir.path().join("missing.json"), "json", &dir.path().join("o.json"));
    assert_eq!(out.status.code(), Some(3));
}
