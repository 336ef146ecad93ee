//! Importers for public dataset layouts (KITTI velodyne `.bin`, nuScenes
//! `.pcd.bin`, PCD v0.7) and the front/rear split that turns one 360° sensor
//! into a non-overlapping dual recording with a known extrinsic.

use super::format::{decode_points, Field, GroundTruth, RecordingMeta, RecordingWriter, SensorMeta};
use crate::error::{Error, Result};
use crate::geometry::PoseDeg;
use crate::scan::Point;
use nalgebra::{Isometry3, Point3};
use std::path::{Path, PathBuf};

/// Source layouts understood by `selfcal import`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SourceKind {
    /// KITTI velodyne: `x y z intensity` f32 records, `.bin`.
    Kitti,
    /// nuScenes LiDAR: `x y z intensity ring` f32 records, `.pcd.bin`.
    Nuscenes,
    /// PCD v0.7 files (ascii or binary), `.pcd`.
    Pcd,
}

/// Reads one source file into points.
pub fn read_source_file(kind: SourceKind, path: &Path, out: &mut Vec<Point>) -> Result<()> {
    let bytes = super::format::read_scan_file(path)?;
    match kind {
        SourceKind::Kitti => decode_points(&bytes, &[Field::X, Field::Y, Field::Z, Field::Intensity], path, out),
        SourceKind::Nuscenes => decode_points(&bytes, &[Field::X, Field::Y, Field::Z, Field::Intensity, Field::Ring], path, out),
        SourceKind::Pcd => read_pcd(&bytes, path, out),
    }
}

/// Lists a source folder's scan files in name order.
pub fn list_source(kind: SourceKind, dir: &Path) -> Result<Vec<PathBuf>> {
    let suffix = match kind {
        SourceKind::Kitti => ".bin",
        SourceKind::Nuscenes => ".pcd.bin",
        SourceKind::Pcd => ".pcd",
    };
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.ends_with(suffix)))
        .collect();
    v.sort();
    if v.is_empty() {
        return Err(Error::format(dir, format!("no *{suffix} files")));
    }
    Ok(v)
}

#[derive(Clone, Copy)]
enum PcdType {
    F32,
    F64,
    U8,
    U16,
    U32,
    I8,
    I16,
    I32,
}

impl PcdType {
    fn read(self, b: &[u8]) -> f64 {
        match self {
            PcdType::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            PcdType::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
            PcdType::U8 => b[0] as f64,
            PcdType::I8 => b[0] as i8 as f64,
            PcdType::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            PcdType::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            PcdType::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            PcdType::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        }
    }
}

/// Parses PCD v0.7 (`DATA ascii` or `DATA binary`). Exactly `POINTS`
/// records are read: files may carry trailing padding.
pub fn read_pcd(bytes: &[u8], path: &Path, out: &mut Vec<Point>) -> Result<()> {
    let err = |m: String| Error::format(path, m);
    let h = read_pcd_header(bytes, &err)?;
    let (cols, rec) = pcd_columns(&h, &err)?;
    let (pos, npts) = (h.data_at, h.points);
    let fill = pcd_fill;
    out.clear();
    match h.data_kind.as_str() {
        "binary" => {
            let body = &bytes[pos..];
            let need = npts.checked_mul(rec).ok_or_else(|| err("PCD: POINTS too large".into()))?;
            if body.len() < need {
                return Err(err(format!(
                    "truncated PCD: {} data bytes, POINTS {} needs {}",
                    body.len(),
                    npts,
                    need
                )));
            }
            out.reserve(npts);
            for r in body[..need].chunks_exact(rec) {
                let mut p = Point::default();
                for &(o, t, s) in &cols {
                    if let Some(s) = s {
                        fill(&mut p, s, t.read(&r[o..]));
                    }
                }
                out.push(p);
            }
        }
        "ascii" => {
            let text = std::str::from_utf8(&bytes[pos..]).map_err(|_| err("PCD ascii data is not text".into()))?;
            for line in text.lines().filter(|l| !l.trim().is_empty()).take(npts) {
                let vals: Vec<&str> = line.split_whitespace().collect();
                if vals.len() != cols.len() {
                    return Err(err(format!(
                        "PCD ascii record {}: {} values, header says {}",
                        out.len() + 1,
                        vals.len(),
                        cols.len()
                    )));
                }
                let mut p = Point::default();
                for (v, &(_, _, s)) in vals.iter().zip(&cols) {
                    if let Some(s) = s {
                        // "nan" parses; a non-number is an error.
                        let x: f64 = v.parse().map_err(|_| err(format!("PCD ascii: bad value {v:?}")))?;
                        fill(&mut p, s, x);
                    }
                }
                out.push(p);
            }
            if out.len() != npts {
                return Err(err(format!("truncated PCD: {} of {} ascii records", out.len(), npts)));
            }
        }
        other => return Err(err(format!("PCD DATA {other:?} is not supported (ascii, binary)"))),
    }
    Ok(())
}

/// A PCD header: the fields, the point count, the data's kind and offset.
struct PcdHeader {
    names: Vec<String>,
    sizes: Vec<usize>,
    types: Vec<char>,
    counts: Vec<usize>,
    points: usize,
    data_kind: String,
    data_at: usize,
}

fn read_pcd_header(bytes: &[u8], err: &dyn Fn(String) -> Error) -> Result<PcdHeader> {
    let mut pos = 0usize;
    let mut names: Vec<String> = Vec::new();
    let mut sizes: Vec<usize> = Vec::new();
    let mut types: Vec<char> = Vec::new();
    let mut counts: Vec<usize> = Vec::new();
    let mut points: Option<usize> = None;
    let mut width_height = (None::<usize>, None::<usize>);
    let (data_kind, data_at) = loop {
        let end = bytes[pos..]
            .iter()
            .position(|&c| c == b'\n')
            .ok_or_else(|| err("PCD header ends before DATA".into()))?;
        let line = std::str::from_utf8(&bytes[pos..pos + end]).map_err(|_| err("PCD header is not text".into()))?;
        pos += end + 1;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut it = line.split_whitespace();
        let key = it.next().unwrap_or("");
        let rest: Vec<&str> = it.collect();
        let nums = |rest: &[&str]| -> Result<Vec<usize>> {
            rest.iter()
                .map(|t| t.parse::<usize>().map_err(|_| err(format!("PCD {key}: bad number {t:?}"))))
                .collect()
        };
        match key {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" => names = rest.iter().map(|s| s.to_string()).collect(),
            "SIZE" => sizes = nums(&rest)?,
            "TYPE" => types = rest.iter().map(|s| s.chars().next().unwrap_or('?')).collect(),
            "COUNT" => counts = nums(&rest)?,
            "WIDTH" => width_height.0 = nums(&rest)?.first().copied(),
            "HEIGHT" => width_height.1 = nums(&rest)?.first().copied(),
            "POINTS" => points = nums(&rest)?.first().copied(),
            "DATA" => break (rest.first().map(|s| s.to_string()).unwrap_or_default(), pos),
            other => return Err(err(format!("PCD header: unknown line {other:?}"))),
        }
    };
    let n = names.len();
    if n == 0 || sizes.len() != n || types.len() != n {
        return Err(err("PCD header: FIELDS, SIZE and TYPE disagree".into()));
    }
    if counts.is_empty() {
        counts = vec![1; n];
    }
    if counts.len() != n {
        return Err(err("PCD header: COUNT disagrees with FIELDS".into()));
    }
    let points = match (points, width_height) {
        (Some(p), _) => p,
        (None, (Some(w), Some(h))) => w.checked_mul(h).ok_or_else(|| err("PCD: WIDTH × HEIGHT too large".into()))?,
        _ => return Err(err("PCD header: no POINTS".into())),
    };
    Ok(PcdHeader {
        names,
        sizes,
        types,
        counts,
        points,
        data_kind,
        data_at,
    })
}

/// Each element of a record: its byte offset, type, and the `Point`
/// member it fills (x, y, z, intensity, ring, t); and the record's length.
fn pcd_columns(h: &PcdHeader, err: &dyn Fn(String) -> Error) -> Result<(Vec<PcdColumn>, usize)> {
    let (names, sizes, types, counts) = (&h.names, &h.sizes, &h.types, &h.counts);
    let n = names.len();
    let mut ty = Vec::with_capacity(n);
    for k in 0..n {
        let t = match (types[k], sizes[k]) {
            ('F', 4) => PcdType::F32,
            ('F', 8) => PcdType::F64,
            ('U', 1) => PcdType::U8,
            ('U', 2) => PcdType::U16,
            ('U', 4) => PcdType::U32,
            ('I', 1) => PcdType::I8,
            ('I', 2) => PcdType::I16,
            ('I', 4) => PcdType::I32,
            (t, s) => return Err(err(format!("PCD field {}: unsupported TYPE {t} SIZE {s}", names[k]))),
        };
        ty.push(t);
    }
    // Column of each element in a record, and which Point member it fills.
    let slot = |name: &str| -> Option<usize> {
        match name {
            "x" => Some(0),
            "y" => Some(1),
            "z" => Some(2),
            "intensity" | "i" => Some(3),
            "ring" => Some(4),
            "t" | "time" | "timestamp" => Some(5),
            _ => None,
        }
    };
    for need in ["x", "y", "z"] {
        if !names.iter().any(|f| f == need) {
            return Err(err(format!("PCD has no field {need:?}")));
        }
    }
    let mut cols: Vec<PcdColumn> = Vec::new();
    let mut off = 0;
    for k in 0..n {
        for c in 0..counts[k] {
            cols.push((off, ty[k], if c == 0 { slot(&names[k]) } else { None }));
            off += sizes[k];
        }
    }
    Ok((cols, off))
}

/// (byte offset, type, the `Point` member it fills).
type PcdColumn = (usize, PcdType, Option<usize>);

/// Sets a `Point` member (`pcd_columns`' numbering) from a value.
fn pcd_fill(p: &mut Point, s: usize, v: f64) {
    match s {
        0 => p.x = v as f32,
        1 => p.y = v as f32,
        2 => p.z = v as f32,
        3 => p.intensity = v as f32,
        4 => p.ring = v as u16,
        _ => {
            p.t = v as f32;
            p.flags |= crate::scan::FLAG_HAS_T;
        }
    }
}

/// How to turn one 360° sensor into a dual recording.
#[derive(Debug, Clone, Copy)]
pub struct SplitOptions {
    /// Field of view of each half (deg), centred on +x (front) and −x (rear).
    pub fov_deg: f64,
    /// Pose of the source sensor in the vehicle frame (= the front sensor's).
    pub sensor_pose: PoseDeg,
    /// True pose of the virtual rear sensor in the front sensor's frame.
    pub front_rear: PoseDeg,
    /// Perturbation applied to the rear's true extrinsic to make the
    /// deployed (nominal) one: nominal = truth · perturbation.
    pub nominal_perturbation: PoseDeg,
    /// Time between scans (ns) when the files carry no stamps.
    pub period_ns: u64,
    /// First stamp (ns).
    pub start_ns: u64,
}

/// Import report.
#[derive(Debug, Clone, Copy, Default)]
pub struct ImportReport {
    /// Scans written per sensor.
    pub scans: usize,
    /// Points written (both halves).
    pub points: u64,
}

/// How a spinning sensor without per-point times swept its scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Spin {
    /// Leave points untimed (already motion-compensated, or unknown).
    #[default]
    None,
    /// Clockwise seen from above (azimuth decreasing), the cut behind the
    /// sensor: Velodyne HDL-64 as recorded in KITTI.
    Cw,
    /// Counter-clockwise, the cut behind the sensor.
    Ccw,
}

/// Gives untimed points of a spinning sensor their time within the sweep
/// from their azimuth: 0 straight ahead (the scan stamp), ±period/2 at the
/// cut behind. At 8 m/s one 0.1 s sweep moves the sensor 0.8 m, so the two
/// sides of the cut are 0.8 m apart unless de-skewed (measured on
/// `kitti-straight-22`: the rear half's heading bias drops from 0.57° to
/// 0.15°).
pub fn time_by_azimuth(pts: &mut [Point], spin: Spin, period_s: f64) {
    let sign = match spin {
        Spin::None => return,
        Spin::Cw => -1.0,
        Spin::Ccw => 1.0,
    };
    for p in pts.iter_mut().filter(|p| p.flags & crate::scan::FLAG_HAS_T == 0) {
        let az = (p.y as f64).atan2(p.x as f64);
        p.t = (sign * az / std::f64::consts::TAU * period_s) as f32;
        p.flags |= crate::scan::FLAG_HAS_T;
    }
}

/// Imports a folder as a single-sensor recording (`split = None`) or as a
/// front/rear dual recording with a known extrinsic.
/// `sensor_pose` is the source sensor's pose in the vehicle frame (the
/// nominal of a single-sensor recording).
pub fn import(
    kind: SourceKind,
    src: &Path,
    out: &Path,
    split: Option<SplitOptions>,
    sensor_pose: PoseDeg,
    period_ns: u64,
    spin: Spin,
) -> Result<ImportReport> {
    let job = ImportJob {
        kind,
        split,
        sensor_pose,
        period_ns,
        spin,
    };
    import_reporting(&job, src, out, &|_, _| {})
}

/// What `import` does with a folder.
#[derive(Debug, Clone, Copy)]
pub struct ImportJob {
    pub kind: SourceKind,
    pub split: Option<SplitOptions>,
    pub sensor_pose: PoseDeg,
    pub period_ns: u64,
    pub spin: Spin,
}

/// `import`, telling `progress(files done, files)` before each file.
pub fn import_reporting(job: &ImportJob, src: &Path, out: &Path, progress: &dyn Fn(usize, usize)) -> Result<ImportReport> {
    let ImportJob {
        kind,
        split,
        sensor_pose,
        period_ns,
        spin,
    } = *job;
    let files = list_source(kind, src)?;
    let mut fields = vec![Field::X, Field::Y, Field::Z, Field::Intensity, Field::Ring];
    if spin != Spin::None {
        fields.push(Field::T);
    }
    let period_s = period_ns as f64 * 1e-9;
    let mut rep = ImportReport::default();
    let mut pts = Vec::new();
    match split {
        None => {
            let meta = RecordingMeta {
                format: 1,
                reference: "lidar".into(),
                sensors: vec![SensorMeta {
                    name: "lidar".into(),
                    fields,
                    nominal: sensor_pose,
                }],
            };
            let mut w = RecordingWriter::create(out, meta)?;
            for (i, f) in files.iter().enumerate() {
                progress(i, files.len());
                read_source_file(kind, f, &mut pts)?;
                time_by_azimuth(&mut pts, spin, period_s);
                w.write_scan(0, 1_000_000_000 + i as u64 * period_ns, &pts)?;
                rep.scans += 1;
                rep.points += pts.len() as u64;
            }
        }
        Some(o) => import_split(kind, &files, out, &o, (fields, period_s, spin), &mut rep, progress)?,
    }
    Ok(rep)
}

/// One 360° sensor's scans as a front/rear pair with the split's
/// transform as ground truth.
#[allow(clippy::too_many_arguments)]
fn import_split(
    kind: SourceKind,
    files: &[std::path::PathBuf],
    out: &Path,
    o: &SplitOptions,
    (fields, period_s, spin): (Vec<Field>, f64, Spin),
    rep: &mut ImportReport,
    progress: &dyn Fn(usize, usize),
) -> Result<()> {
    let mut pts = Vec::new();
    let v_front = o.sensor_pose.to_iso();
    let f_rear = o.front_rear.to_iso();
    let v_rear = v_front * f_rear;
    let rear_truth = PoseDeg::from_iso(&v_rear);
    let rear_nominal = PoseDeg::from_iso(&(v_rear * o.nominal_perturbation.to_iso()));
    let meta = RecordingMeta {
        format: 1,
        reference: "front".into(),
        sensors: vec![
            SensorMeta {
                name: "front".into(),
                fields: fields.clone(),
                nominal: o.sensor_pose,
            },
            SensorMeta {
                name: "rear".into(),
                fields,
                nominal: rear_nominal,
            },
        ],
    };
    let mut w = RecordingWriter::create(out, meta)?;
    let mut gt = GroundTruth::default();
    gt.extrinsic.insert("front".into(), o.sensor_pose);
    gt.extrinsic.insert("rear".into(), rear_truth);
    w.write_ground_truth(&gt)?;
    let rear_front: Isometry3<f64> = f_rear.inverse();
    let half = o.fov_deg.to_radians() / 2.0;
    let (mut front, mut rear) = (Vec::new(), Vec::new());
    for (i, f) in files.iter().enumerate() {
        progress(i, files.len());
        read_source_file(kind, f, &mut pts)?;
        // Times from the source sensor's azimuth, before the split.
        time_by_azimuth(&mut pts, spin, period_s);
        split_scan(&pts, half, &rear_front, &mut front, &mut rear);
        let stamp = o.start_ns + i as u64 * o.period_ns;
        w.write_scan(0, stamp, &front)?;
        w.write_scan(1, stamp, &rear)?;
        rep.scans += 1;
        rep.points += (front.len() + rear.len()) as u64;
    }
    Ok(())
}

/// Splits a 360° scan by azimuth into a front and a rear half; the rear half
/// is expressed in the rear sensor's frame (`rear_front` maps front → rear).
pub fn split_scan(pts: &[Point], half_fov: f64, rear_front: &Isometry3<f64>, front: &mut Vec<Point>, rear: &mut Vec<Point>) {
    front.clear();
    rear.clear();
    for p in pts {
        let az = (p.y as f64).atan2(p.x as f64);
        if az.abs() <= half_fov {
            front.push(*p);
        } else if (std::f64::consts::PI - az.abs()) <= half_fov {
            let q = rear_front * Point3::new(p.x as f64, p.y as f64, p.z as f64);
            rear.push(Point {
                x: q.x as f32,
                y: q.y as f32,
                z: q.z as f32,
                ..*p
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pcd_header(data: &str, points: usize) -> String {
        format!(
            "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {points}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n"
        )
    }

    #[test]
    fn pcd_binary_with_padding_reads_exactly_points() {
        let mut b = pcd_header("binary", 2).into_bytes();
        for v in [1.0f32, 2.0, 3.0, 4.0, -1.0, -2.0, -3.0, 5.0] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&[0u8; 4000]);
        let mut out = Vec::new();
        read_pcd(&b, Path::new("a.pcd"), &mut out).unwrap();
        assert_eq!(out.len(), 2);
        assert_eq!((out[1].x, out[1].intensity), (-1.0, 5.0));
        let short = &b[..b.len() - 4000 - 4];
        assert!(read_pcd(short, Path::new("a.pcd"), &mut out)
            .unwrap_err()
            .to_string()
            .contains("truncated"));
    }

    #[test]
    fn pcd_ascii() {
        let b = pcd_header("ascii", 2) + "1 2 3 4\nnan 0 0 1\n";
        let mut out = Vec::new();
        read_pcd(b.as_bytes(), Path::new("a.pcd"), &mut out).unwrap();
        assert_eq!(out.len(), 2);
        assert!(out[1].x.is_nan());
    }

    #[test]
    fn split_puts_halves_in_their_frames() {
        let pts = vec![
            Point {
                x: 10.0,
                y: 1.0,
                z: 0.0,
                ..Default::default()
            },
            Point {
                x: -10.0,
                y: 1.0,
                z: 0.0,
                ..Default::default()
            },
            Point {
                x: 0.0,
                y: 10.0,
                z: 0.0,
                ..Default::default()
            },
        ];
        let f_rear = PoseDeg {
            x: -2.0,
            yaw_deg: 180.0,
            ..Default::default()
        }
        .to_iso();
        let (mut f, mut r) = (Vec::new(), Vec::new());
        split_scan(&pts, 60f64.to_radians(), &f_rear.inverse(), &mut f, &mut r);
        assert_eq!((f.len(), r.len()), (1, 1));
        // (-10, 1) in front frame is (8, -1) seen from a rear sensor at x=-2 facing back.
        assert!((r[0].x - 8.0).abs() < 1e-5 && (r[0].y + 1.0).abs() < 1e-5);
    }
}
