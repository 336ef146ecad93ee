//! `selfcal import bag` against bags from an independent writer (PyPI
//! rosbags, `python/make_bag.py`): ROS 2 MCAP and SQLite, ROS 1, unlike
//! point layouts, per-point time relative and absolute, /tf_static chains.

mod common;

use selfcal::recording::bag::{import_bag, BagJob, BagReport};
use selfcal::recording::Recording;
use std::path::Path;

/// Writes a bag of `kind` (mcap, db3, ros1) at `out`; false where
/// python3 or rosbags is missing (`common::python`).
fn make_bag(kind: &str, out: &Path) -> bool {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/python/make_bag.py");
    common::python(&[script, kind, out.to_str().unwrap()], "rosbags").is_some()
}

fn job() -> BagJob {
    BagJob {
        base_frame: "base_link".into(),
        ..BagJob::default()
    }
}

/// The bag written as `kind` and imported, or None where it cannot be written.
fn imported(kind: &str, tmp: &common::TempDir) -> Option<(Recording, BagReport)> {
    let src = tmp.path().join(if kind == "ros1" { "in.bag" } else { "in" });
    if !make_bag(kind, &src) {
        return None;
    }
    let out = tmp.path().join("rec");
    let report = import_bag(&job(), &src, &out, &|_, _| {}).unwrap();
    Some((Recording::open(&out).unwrap(), report))
}

#[test]
fn every_bag_format_gives_the_scans_layouts_and_extrinsics_written() {
    for kind in ["mcap", "db3", "ros1"] {
        let tmp = common::TempDir::new(&format!("bag{kind}"));
        let Some((rec, report)) = imported(kind, &tmp) else { return };
        let names: Vec<&str> = rec.meta.sensors.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["lidar_front", "lidar_rear"], "{kind}");
        assert_eq!(rec.meta.reference, "lidar_front");
        // base_link → roof → front_lidar, and base_link → rear_lidar.
        let (f, r) = (rec.meta.sensors[0].nominal, rec.meta.sensors[1].nominal);
        let near = |a: f64, b: f64| (a - b).abs() < 1e-9;
        assert!(
            near(f.x, 1.1) && near(f.y, 0.0) && near(f.z, 1.7) && near(f.yaw_deg, 5.0),
            "{kind}: {f:?}"
        );
        assert!(
            near(r.x, -1.5) && near(r.y, 0.1) && near(r.pitch_deg, 2.0) && near(r.yaw_deg.abs(), 180.0),
            "{kind}: {r:?}"
        );
        // Five clouds each; the rear's fourth is stamped before its third.
        assert_eq!(rec.scans[0].len(), 5, "{kind}");
        assert_eq!(rec.scans[1].len(), 4, "{kind}");
        let (rf, rr) = (&report.sensors[0], &report.sensors[1]);
        assert_eq!((rf.dropped_points, rf.dropped_out_of_order), (5, 0), "{kind}: {rf:?}");
        assert_eq!((rr.dropped_points, rr.dropped_out_of_order), (0, 1), "{kind}: {rr:?}");
        assert_eq!(rf.time_field.as_deref(), Some("t"));
        assert_eq!(rr.time_field.as_deref(), Some("timestamp"));
        assert_eq!(rec.scans[0][0].stamp_ns, 1_700_000_000_500_000_000);
        // Front, Ouster-like: organized, padded, t in u32 ns from the
        // stamp; point 7 was NaN.
        let front = rec.read_scan(0, &rec.scans[0][2]).unwrap();
        assert_eq!(front.len(), 39, "{kind}");
        let p = front[8]; // k = 9
        assert!(
            (p.x - 10.9).abs() < 1e-5 && (p.y - 0.02).abs() < 1e-6 && (p.z + 1.491).abs() < 1e-6,
            "{kind}: {p:?}"
        );
        assert!((p.t - 9e-5).abs() < 1e-9 && p.ring == 9 && p.intensity == 9.0, "{kind}: {p:?}");
        // Rear, Hesai-like: absolute f64 seconds, made relative to the stamp.
        let rear = rec.read_scan(1, &rec.scans[1][1]).unwrap();
        assert_eq!(rear.len(), 40);
        let p = rear[17];
        assert!(
            (p.x + 11.7).abs() < 1e-5 && (p.t - 17e-4).abs() < 1e-6 && p.ring == 1,
            "{kind}: {p:?}"
        );
    }
}

#[test]
fn topics_can_be_named_and_chosen_and_a_missing_frame_is_an_error() {
    let tmp = common::TempDir::new("bagpick");
    let src = tmp.path().join("in.mcap.d");
    if !make_bag("mcap", &src) {
        return;
    }
    let pick = BagJob {
        topics: vec![("rear".into(), "/lidar/rear/points".into())],
        ..job()
    };
    let out = tmp.path().join("one");
    let rep = import_bag(&pick, &src, &out, &|_, _| {}).unwrap();
    assert_eq!(rep.sensors.len(), 1);
    let rec = Recording::open(&out).unwrap();
    assert_eq!((rec.meta.reference.as_str(), rec.scans[0].len()), ("rear", 4));

    let unknown = BagJob {
        topics: vec![("x".into(), "/no/such/points".into())],
        ..job()
    };
    let e = import_bag(&unknown, &src, &tmp.path().join("none"), &|_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("/no/such/points") && e.contains("/lidar/front/points"), "{e}");
    let elsewhere = BagJob {
        base_frame: "map".into(),
        ..job()
    };
    let e = import_bag(&elsewhere, &src, &tmp.path().join("none2"), &|_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("\"map\"") && e.contains("front_lidar"), "{e}");
    assert!(!tmp.path().join("none2").exists());
}

#[test]
fn a_truncated_bag_is_an_error_and_leaves_no_recording() {
    let tmp = common::TempDir::new("bagcut");
    for (kind, name) in [("ros1", "in.bag"), ("mcap", "in")] {
        let src = tmp.path().join(name);
        if !make_bag(kind, &src) {
            return;
        }
        let file = if kind == "ros1" { src.clone() } else { src.join("in.mcap") };
        let bytes = std::fs::read(&file).unwrap();
        let cut = tmp.path().join(format!("cut.{}", if kind == "ros1" { "bag" } else { "mcap" }));
        std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
        let out = tmp.path().join(format!("rec{kind}"));
        let r = import_bag(&job(), &cut, &out, &|_, _| {});
        assert!(r.is_err(), "{kind}: {r:?}");
        assert!(!out.exists(), "{kind}: a half recording was left");
    }
}
