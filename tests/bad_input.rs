//! Malformed recordings and scans: clear errors that name the file, counted
//! drops, never a panic.

mod common;

use selfcal::geometry::PoseDeg;
use selfcal::recording::{Field, Recording, RecordingMeta, RecordingWriter, SensorMeta};
use selfcal::scan::Point;
use selfcal::track::{ScanDropped, SensorTrack, TrackConfig};
use std::process::Command;

fn small_recording(dir: &std::path::Path) {
    let meta = RecordingMeta {
        format: 1,
        reference: "front".into(),
        sensors: vec![SensorMeta {
            name: "front".into(),
            fields: vec![Field::X, Field::Y, Field::Z, Field::Intensity],
            nominal: PoseDeg::default(),
        }],
    };
    let mut w = RecordingWriter::create(dir, meta).unwrap();
    let pts: Vec<Point> = (0..100)
        .map(|i| Point {
            x: 5.0 + i as f32 * 0.1,
            y: 1.0,
            z: 0.2,
            ..Default::default()
        })
        .collect();
    for k in 0..3 {
        w.write_scan(0, 1_000_000_000 + k * 100_000_000, &pts).unwrap();
    }
}

fn selfcal(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_selfcal")).args(args).output().unwrap();
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn writer_reader_roundtrip_is_lossless() {
    let d = common::TempDir::new("rt");
    small_recording(d.path());
    let rec = Recording::open(d.path()).unwrap();
    assert_eq!(rec.scans[0].len(), 3);
    let pts = rec.read_scan(0, &rec.scans[0][1]).unwrap();
    assert_eq!(pts.len(), 100);
    assert_eq!(pts[7].x, 5.0 + 7.0 * 0.1);
}

#[test]
fn truncated_scan_names_the_file_and_exits_3() {
    let d = common::TempDir::new("trunc");
    small_recording(d.path());
    let f = d.path().join("front/1100000000.bin");
    let b = std::fs::read(&f).unwrap();
    std::fs::write(&f, &b[..b.len() - 5]).unwrap();
    let rec = Recording::open(d.path()).unwrap();
    let e = rec.read_scan(0, &rec.scans[0][1]).unwrap_err().to_string();
    assert!(e.contains("1100000000.bin") && e.contains("truncated"), "{e}");
    let (code, err) = selfcal(&[
        "odometry",
        d.path().to_str().unwrap(),
        "--out",
        d.path().join("t.tum").to_str().unwrap(),
    ]);
    assert_eq!(code, 3, "{err}");
    assert!(err.contains("1100000000.bin"), "{err}");
}

/// A scan file far past any scan (300 MB, sparse on disk) is refused by its
/// size before it is read, naming the file; a PCD source file too.
#[test]
fn an_oversized_scan_file_is_refused_before_it_is_read() {
    let d = common::TempDir::new("huge");
    small_recording(d.path());
    let f = d.path().join("front/1100000000.bin");
    std::fs::File::options().write(true).open(&f).unwrap().set_len(300 << 20).unwrap();
    let rec = Recording::open(d.path()).unwrap();
    let e = rec.read_scan(0, &rec.scans[0][1]).unwrap_err().to_string();
    assert!(e.contains("1100000000.bin") && e.contains("limit"), "{e}");
    let pcd = d.path().join("huge.pcd");
    std::fs::File::create(&pcd).unwrap().set_len(300 << 20).unwrap();
    let mut out = Vec::new();
    let e = selfcal::recording::import::read_source_file(selfcal::recording::import::SourceKind::Pcd, &pcd, &mut out)
        .unwrap_err()
        .to_string();
    assert!(e.contains("huge.pcd") && e.contains("limit"), "{e}");
}

/// A path the user gave that is not there is bad input (3), named in the
/// message: a recording, a config (before: runtime failure, 1).
#[test]
fn a_missing_file_names_it_and_exits_3() {
    let d = common::TempDir::new("missing");
    small_recording(d.path());
    let rec = d.path().to_str().unwrap();
    let gone = d.path().join("not-here");
    let gone = gone.to_str().unwrap();
    let out = d.path().join("r.json");
    for args in [
        vec!["calibrate", gone, "--out", out.to_str().unwrap()],
        vec!["eval", gone, out.to_str().unwrap()],
        vec!["odometry", rec, "--config", gone, "--out", out.to_str().unwrap()],
        vec!["config", gone],
    ] {
        let (code, err) = selfcal(&args);
        assert_eq!(code, 3, "{args:?}: {err}");
        assert!(err.contains("not-here"), "{args:?}: {err}");
    }
}

#[test]
fn bad_toml_and_unknown_field_are_errors() {
    let d = common::TempDir::new("toml");
    small_recording(d.path());
    let p = d.path().join("recording.toml");
    let good = std::fs::read_to_string(&p).unwrap();
    std::fs::write(&p, "format = 1\nreference = \n").unwrap();
    let e = Recording::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("recording.toml"), "{e}");
    std::fs::write(&p, good.replace("\"intensity\"", "\"intensty\"")).unwrap();
    let e = Recording::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("intensty") && e.contains("recording.toml"), "{e}");
    let (code, _) = selfcal(&["odometry", d.path().to_str().unwrap(), "--out", "/dev/null"]);
    assert_eq!(code, 3);
}

#[test]
fn missing_scan_folder_and_bad_names_are_errors() {
    let d = common::TempDir::new("missing");
    small_recording(d.path());
    std::fs::write(d.path().join("front/notastamp.bin"), b"").unwrap();
    let e = Recording::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("notastamp.bin"), "{e}");
    std::fs::remove_dir_all(d.path().join("front")).unwrap();
    let e = Recording::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("front"), "{e}");
}

#[test]
fn track_counts_bad_points_and_drops_bad_scans() {
    let mut tr = SensorTrack::new(
        "s",
        &PoseDeg {
            z: 1.9,
            ..Default::default()
        },
        TrackConfig::default(),
    );
    let mut pts: Vec<Point> = (0..2000)
        .map(|i| {
            let a = i as f32 * 0.003;
            Point {
                x: 10.0 * a.cos(),
                y: 10.0 * a.sin(),
                z: 0.5,
                ..Default::default()
            }
        })
        .collect();
    pts.push(Point {
        x: f32::NAN,
        ..Default::default()
    });
    pts.push(Point {
        x: f32::INFINITY,
        ..Default::default()
    });
    pts.push(Point::default());
    pts.push(Point {
        x: 500.0,
        ..Default::default()
    });
    tr.process(1_000, &pts).unwrap();
    let c = tr.counters();
    assert_eq!(c.invalid_points.non_finite, 2);
    assert_eq!(c.invalid_points.origin, 1);
    assert_eq!(c.invalid_points.too_far, 1);
    // Out of order and repeated stamps are dropped, not processed.
    assert!(matches!(tr.process(1_000, &pts), Err(ScanDropped::OutOfOrder { .. })));
    assert!(matches!(tr.process(500, &pts), Err(ScanDropped::OutOfOrder { .. })));
    // Empty and all-invalid scans are rejected.
    assert!(tr.process(2_000, &[]).is_err());
    assert!(tr
        .process(
            3_000,
            &[Point {
                x: f32::NAN,
                ..Default::default()
            }; 10]
        )
        .is_err());
    // Oversized scans are rejected before any work.
    let mut cfg = TrackConfig::default();
    cfg.preprocess.max_points = 100;
    let mut small = SensorTrack::new("s", &PoseDeg::default(), cfg);
    assert!(small.process(1, &pts).is_err());
    assert_eq!(tr.counters().dropped_scans, 4);
    // The track still works afterwards.
    assert!(tr.process(100_000_000, &pts).is_ok());
}

/// Every numeric key of the shipped config, set to zero, −1, a huge value
/// and (floats) NaN: the config is refused with an error naming the key, or
/// a sensor's track runs on it without a panic. (Found by trying it: an
/// `acquire_gate_m` of 0 or a `robust_start_m` below `robust_m` panicked in
/// `clamp`, a `bev_max_range_m` of 1e12 in an allocation, `max_cells` =
/// 2³² − 1 aborted, `pairs.step_s` = 1e12 never returned.)
#[test]
fn every_numeric_config_key_is_refused_by_name_or_harmless() {
    use selfcal::config::Config;
    use selfcal::sim::{render_scan, rng::Rng, SimOptions, World};
    let shipped = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/selfcal.toml")).unwrap();
    let lines: Vec<&str> = shipped.lines().collect();
    let o = SimOptions::default();
    let world = World::new(&o);
    let mut rng = Rng::new(1);
    let scans: Vec<Vec<Point>> = (0..4)
        .map(|k| {
            let mut v = Vec::new();
            render_scan(&o, &world, 0, k as f64 * 0.1, &mut rng, &mut v);
            v
        })
        .collect();
    let (mut section, mut tried, mut refused) = (String::new(), 0, 0);
    for (i, line) in lines.iter().enumerate() {
        let l = line.trim();
        if l.starts_with('[') {
            section = l.trim_matches(|c| c == '[' || c == ']').to_string();
            continue;
        }
        let Some((key, rest)) = l.split_once('=') else { continue };
        let (key, value) = (key.trim(), rest.split('#').next().unwrap().trim());
        if section == "sensors" || value.parse::<f64>().is_err() {
            continue;
        }
        let bad: &[&str] = if value.contains('.') || value.contains('e') {
            &["0.0", "-1.0", "1e12", "nan"]
        } else {
            &["0", "-1", "4294967295"]
        };
        for v in bad {
            let mut edited = lines.clone();
            let replaced = format!("{key} = {v}");
            edited[i] = &replaced;
            let full = format!("{section}.{key}");
            tried += 1;
            match Config::parse(&edited.join("\n"), std::path::Path::new("c.toml")) {
                Err(e) => {
                    refused += 1;
                    let e = e.to_string();
                    assert!(e.contains(key), "{full} = {v}: the error does not name the key: {e}");
                }
                Ok(cfg) => {
                    let run = std::panic::catch_unwind(|| {
                        let mut tr = SensorTrack::new("front", &o.sensors[0].nominal, cfg.calibration.track);
                        for (k, s) in scans.iter().enumerate() {
                            let _ = tr.process(1_000_000_000 + k as u64 * 100_000_000, s);
                        }
                    });
                    assert!(run.is_ok(), "{full} = {v}: accepted, and the track panicked");
                }
            }
        }
    }
    assert!(tried > 300 && refused > tried / 3, "{tried} tried, {refused} refused");
}
