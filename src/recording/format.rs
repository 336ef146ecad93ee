//! Reading and writing recording format v1.

use crate::error::{Error, Result};
use crate::geometry::PoseDeg;
use crate::scan::{Point, FLAG_HAS_T};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

/// One f32 field of a stored point record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Field {
    /// x (m)
    X,
    /// y (m)
    Y,
    /// z (m)
    Z,
    /// intensity
    Intensity,
    /// laser ring, stored as f32
    Ring,
    /// time offset from the scan stamp (s)
    T,
}

impl Field {
    fn parse(s: &str) -> Option<Field> {
        Some(match s {
            "x" => Field::X,
            "y" => Field::Y,
            "z" => Field::Z,
            "intensity" => Field::Intensity,
            "ring" => Field::Ring,
            "t" => Field::T,
            _ => return None,
        })
    }

    /// The name used in `recording.toml`.
    pub fn name(&self) -> &'static str {
        match self {
            Field::X => "x",
            Field::Y => "y",
            Field::Z => "z",
            Field::Intensity => "intensity",
            Field::Ring => "ring",
            Field::T => "t",
        }
    }
}

/// One sensor of a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorMeta {
    /// Sensor name, also its folder name.
    pub name: String,
    /// The stored record layout.
    pub fields: Vec<Field>,
    /// Nominal (deployed) extrinsic: pose of the sensor in the vehicle frame.
    pub nominal: PoseDeg,
}

/// Contents of `recording.toml`.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingMeta {
    /// Format version (1).
    pub format: u32,
    /// The reference sensor's name.
    pub reference: String,
    /// All sensors.
    pub sensors: Vec<SensorMeta>,
}

#[derive(Serialize, Deserialize)]
struct RawMeta {
    format: u32,
    reference: String,
    sensor: Vec<RawSensor>,
}

#[derive(Serialize, Deserialize)]
struct RawSensor {
    name: String,
    fields: Vec<String>,
    nominal: PoseDeg,
}

impl RecordingMeta {
    /// Parses `recording.toml` text; `path` is only used in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let raw: RawMeta = toml::from_str(text).map_err(|e| Error::format(path, e.to_string()))?;
        if raw.format != 1 {
            return Err(Error::format(
                path,
                format!("unsupported format {} (this build reads 1)", raw.format),
            ));
        }
        let mut sensors = Vec::new();
        for s in raw.sensor {
            if s.name.is_empty() || s.name.contains(['/', '\\']) || s.name.starts_with('.') {
                return Err(Error::format(path, format!("sensor name {:?} is not a valid folder name", s.name)));
            }
            if sensors.iter().any(|o: &SensorMeta| o.name == s.name) {
                return Err(Error::format(path, format!("sensor {:?} listed twice", s.name)));
            }
            let mut fields = Vec::new();
            for f in &s.fields {
                let fld = Field::parse(f).ok_or_else(|| {
                    Error::format(
                        path,
                        format!("sensor {:?}: unknown field name {:?} (known: x y z intensity ring t)", s.name, f),
                    )
                })?;
                if fields.contains(&fld) {
                    return Err(Error::format(path, format!("sensor {:?}: field {:?} listed twice", s.name, f)));
                }
                fields.push(fld);
            }
            for need in [Field::X, Field::Y, Field::Z] {
                if !fields.contains(&need) {
                    return Err(Error::format(path, format!("sensor {:?}: fields lack {:?}", s.name, need.name())));
                }
            }
            if !s.nominal.is_plausible_mount() {
                return Err(Error::format(
                    path,
                    format!("sensor {:?}: nominal extrinsic is not finite, or beyond 1 km or ±360°", s.name),
                ));
            }
            sensors.push(SensorMeta {
                name: s.name,
                fields,
                nominal: s.nominal,
            });
        }
        if sensors.is_empty() {
            return Err(Error::format(path, "no [[sensor]] entries"));
        }
        if !sensors.iter().any(|s| s.name == raw.reference) {
            return Err(Error::format(
                path,
                format!("reference {:?} is not one of the sensors", raw.reference),
            ));
        }
        Ok(RecordingMeta {
            format: 1,
            reference: raw.reference,
            sensors,
        })
    }

    /// Serialises to TOML text.
    pub fn to_toml(&self) -> String {
        let raw = RawMeta {
            format: self.format,
            reference: self.reference.clone(),
            sensor: self
                .sensors
                .iter()
                .map(|s| RawSensor {
                    name: s.name.clone(),
                    fields: s.fields.iter().map(|f| f.name().to_string()).collect(),
                    nominal: s.nominal,
                })
                .collect(),
        };
        toml::to_string(&raw).expect("recording meta serialises")
    }

    /// Index of a sensor by name.
    pub fn sensor_index(&self, name: &str) -> Option<usize> {
        self.sensors.iter().position(|s| s.name == name)
    }
}

/// A change of one sensor's true extrinsic during the drive (simulator
/// extension of `ground_truth.toml`; other readers ignore it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExtrinsicChange {
    /// From this time on (ns) the new extrinsic holds.
    pub at_ns: u64,
    /// The new true pose of the sensor in the vehicle frame.
    pub extrinsic: PoseDeg,
}

/// Contents of `ground_truth.toml`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    /// True extrinsic per sensor (pose in the vehicle frame).
    pub extrinsic: BTreeMap<String, PoseDeg>,
    /// Optional mid-drive changes per sensor.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub change: BTreeMap<String, Vec<ExtrinsicChange>>,
}

impl GroundTruth {
    /// The true extrinsic of `sensor` at time `stamp_ns`.
    pub fn extrinsic_at(&self, sensor: &str, stamp_ns: u64) -> Option<PoseDeg> {
        let mut e = *self.extrinsic.get(sensor)?;
        if let Some(ch) = self.change.get(sensor) {
            for c in ch {
                if stamp_ns >= c.at_ns {
                    e = c.extrinsic;
                }
            }
        }
        Some(e)
    }
}

/// One stored scan file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ScanRef {
    /// Scan stamp (ns since epoch).
    pub stamp_ns: u64,
    /// The file.
    pub path: PathBuf,
}

/// An opened recording: its metadata and the sorted scan lists.
#[derive(Debug, Clone)]
pub struct Recording {
    /// The directory.
    pub dir: PathBuf,
    /// `recording.toml`.
    pub meta: RecordingMeta,
    /// Scans per sensor (same order as `meta.sensors`), sorted by stamp.
    pub scans: Vec<Vec<ScanRef>>,
}

impl Recording {
    /// Opens a recording directory and lists its scans.
    pub fn open(dir: &Path) -> Result<Self> {
        let mpath = dir.join("recording.toml");
        let text = fs::read_to_string(&mpath).map_err(|e| Error::io(&mpath, e))?;
        let meta = RecordingMeta::parse(&text, &mpath)?;
        let mut scans = Vec::new();
        for s in &meta.sensors {
            let sdir = dir.join(&s.name);
            let rd = fs::read_dir(&sdir).map_err(|e| Error::io(&sdir, e))?;
            let mut list = Vec::new();
            for ent in rd {
                let ent = ent.map_err(|e| Error::io(&sdir, e))?;
                let path = ent.path();
                let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
                    continue;
                };
                let Some(stem) = name.strip_suffix(".bin") else { continue };
                let stamp: u64 = stem
                    .parse()
                    .map_err(|_| Error::format(&path, "scan file name is not <stamp_ns>.bin with a decimal u64"))?;
                list.push(ScanRef { stamp_ns: stamp, path });
            }
            list.sort_by_key(|r| r.stamp_ns);
            if let Some(w) = list.windows(2).find(|w| w[0].stamp_ns == w[1].stamp_ns) {
                return Err(Error::format(
                    &w[1].path,
                    format!("duplicate stamp {} (also {})", w[1].stamp_ns, w[0].path.display()),
                ));
            }
            scans.push(list);
        }
        Ok(Recording {
            dir: dir.to_path_buf(),
            meta,
            scans,
        })
    }

    /// Reads `ground_truth.toml` when present.
    pub fn ground_truth(&self) -> Result<Option<GroundTruth>> {
        let p = self.dir.join("ground_truth.toml");
        match fs::read_to_string(&p) {
            Ok(t) => Ok(Some(toml::from_str(&t).map_err(|e| Error::format(&p, e.to_string()))?)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::io(&p, e)),
        }
    }

    /// Reads one scan of sensor `si` into `out` (cleared first).
    pub fn read_scan_into(&self, si: usize, scan: &ScanRef, out: &mut Vec<Point>) -> Result<()> {
        let bytes = read_scan_file(&scan.path)?;
        decode_points(&bytes, &self.meta.sensors[si].fields, &scan.path, out)
    }

    /// Reads one scan of sensor `si`.
    pub fn read_scan(&self, si: usize, scan: &ScanRef) -> Result<Vec<Point>> {
        let mut v = Vec::new();
        self.read_scan_into(si, scan, &mut v)?;
        Ok(v)
    }
}

/// The largest scan file read (bytes): several times what the
/// preprocessor's point gate lets through in any format here, so an
/// oversized scan is its counted drop, while a file far past any scan (a
/// stray log, a corrupt size) is refused before it is read.
pub const MAX_SCAN_BYTES: u64 = 128 << 20;

/// A scan file's bytes, refused by size before any is read.
pub fn read_scan_file(path: &Path) -> Result<Vec<u8>> {
    use std::io::Read;
    let f = fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    if len > MAX_SCAN_BYTES {
        return Err(Error::format(
            path,
            format!("a scan file of {len} bytes is over the {MAX_SCAN_BYTES}-byte limit"),
        ));
    }
    // Bounded by the limit even if the file grows while it is read.
    let mut bytes = Vec::with_capacity(len as usize);
    f.take(MAX_SCAN_BYTES + 1).read_to_end(&mut bytes).map_err(|e| Error::io(path, e))?;
    if bytes.len() as u64 > MAX_SCAN_BYTES {
        return Err(Error::format(
            path,
            format!("a scan file grew past the {MAX_SCAN_BYTES}-byte limit"),
        ));
    }
    Ok(bytes)
}

/// Decodes packed little-endian f32 records with the given layout.
pub fn decode_points(bytes: &[u8], fields: &[Field], path: &Path, out: &mut Vec<Point>) -> Result<()> {
    let rec = 4 * fields.len();
    if !bytes.len().is_multiple_of(rec) {
        return Err(Error::format(
            path,
            format!(
                "truncated scan: {} bytes is not a whole number of {}-byte records",
                bytes.len(),
                rec
            ),
        ));
    }
    out.clear();
    out.reserve(bytes.len() / rec);
    for r in bytes.chunks_exact(rec) {
        let mut p = Point::default();
        for (k, f) in fields.iter().enumerate() {
            let v = f32::from_le_bytes([r[4 * k], r[4 * k + 1], r[4 * k + 2], r[4 * k + 3]]);
            match f {
                Field::X => p.x = v,
                Field::Y => p.y = v,
                Field::Z => p.z = v,
                Field::Intensity => p.intensity = v,
                // Saturating float→int cast: NaN becomes 0, which is fine for a label.
                Field::Ring => p.ring = v as u16,
                Field::T => {
                    p.t = v;
                    p.flags |= FLAG_HAS_T;
                }
            }
        }
        out.push(p);
    }
    Ok(())
}

/// Encodes points as packed little-endian f32 records.
pub fn encode_points(points: &[Point], fields: &[Field], out: &mut Vec<u8>) {
    out.clear();
    out.reserve(points.len() * 4 * fields.len());
    for p in points {
        for f in fields {
            let v = match f {
                Field::X => p.x,
                Field::Y => p.y,
                Field::Z => p.z,
                Field::Intensity => p.intensity,
                Field::Ring => p.ring as f32,
                Field::T => p.t,
            };
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
}

/// Removes `dir` if it holds a recording (has `recording.toml`), so that
/// it can be written anew; anything else is left alone and refused.
pub fn remove_recording(dir: &Path) -> Result<()> {
    if !dir.exists() {
        return Ok(());
    }
    if !dir.join("recording.toml").is_file() {
        return Err(Error::Input(format!(
            "{} is not a recording (no recording.toml): not removing it",
            dir.display()
        )));
    }
    fs::remove_dir_all(dir).map_err(|e| Error::io(dir, e))
}

/// Writes a recording directory.
pub struct RecordingWriter {
    dir: PathBuf,
    meta: RecordingMeta,
    buf: Vec<u8>,
}

impl RecordingWriter {
    /// Creates the directory and writes `recording.toml`. An existing
    /// non-empty directory is refused: scans of an older recording left in
    /// it would silently join the new one.
    pub fn create(dir: &Path, meta: RecordingMeta) -> Result<Self> {
        if fs::read_dir(dir).is_ok_and(|mut d| d.next().is_some()) {
            return Err(Error::Input(format!(
                "{} exists and is not empty (use --force to replace a recording)",
                dir.display()
            )));
        }
        fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        for s in &meta.sensors {
            let sd = dir.join(&s.name);
            fs::create_dir_all(&sd).map_err(|e| Error::io(&sd, e))?;
        }
        let p = dir.join("recording.toml");
        fs::write(&p, meta.to_toml()).map_err(|e| Error::io(&p, e))?;
        Ok(RecordingWriter {
            dir: dir.to_path_buf(),
            meta,
            buf: Vec::new(),
        })
    }

    /// Writes one scan of sensor index `si`.
    pub fn write_scan(&mut self, si: usize, stamp_ns: u64, points: &[Point]) -> Result<()> {
        let s = &self.meta.sensors[si];
        encode_points(points, &s.fields, &mut self.buf);
        let p = self.dir.join(&s.name).join(format!("{stamp_ns}.bin"));
        let mut f = fs::File::create(&p).map_err(|e| Error::io(&p, e))?;
        f.write_all(&self.buf).map_err(|e| Error::io(&p, e))
    }

    /// Writes `ground_truth.toml`.
    pub fn write_ground_truth(&self, gt: &GroundTruth) -> Result<()> {
        let p = self.dir.join("ground_truth.toml");
        let text = toml::to_string(gt).map_err(|e| Error::format(&p, e.to_string()))?;
        fs::write(&p, text).map_err(|e| Error::io(&p, e))
    }

    /// The recording's directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The metadata written.
    pub fn meta(&self) -> &RecordingMeta {
        &self.meta
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPEC_EXAMPLE: &str = r#"
format = 1
reference = "front"            # the sensor others are calibrated against

[[sensor]]
name = "front"
fields = ["x", "y", "z", "intensity"]
nominal = { x = 1.6, y = 0.0, z = 1.9, roll_deg = 0.0, pitch_deg = 0.0, yaw_deg = 0.0 }

[[sensor]]
nominal = { yaw_deg = 180.0, x = -1.2, y = 0.0, z = 1.9, roll_deg = 0.0, pitch_deg = 0.0 }
fields = ["x", "y", "z", "intensity", "ring"]
name = "rear"
future_key = "tolerated"
"#;

    #[test]
    fn parses_spec_example_any_order_unknown_keys() {
        let m = RecordingMeta::parse(SPEC_EXAMPLE, Path::new("r.toml")).unwrap();
        assert_eq!(m.reference, "front");
        assert_eq!(m.sensors.len(), 2);
        assert_eq!(
            m.sensors[1].fields,
            vec![Field::X, Field::Y, Field::Z, Field::Intensity, Field::Ring]
        );
        assert_eq!(m.sensors[1].nominal.yaw_deg, 180.0);
        let again = RecordingMeta::parse(&m.to_toml(), Path::new("r.toml")).unwrap();
        assert_eq!(again, m);
    }

    #[test]
    fn unknown_field_name_is_an_error_naming_the_file() {
        let bad = SPEC_EXAMPLE.replace("\"ring\"", "\"rang\"");
        let e = RecordingMeta::parse(&bad, Path::new("/x/recording.toml")).unwrap_err().to_string();
        assert!(e.contains("/x/recording.toml") && e.contains("rang"), "{e}");
    }

    #[test]
    fn bad_toml_is_an_error() {
        assert!(RecordingMeta::parse("format = [", Path::new("r.toml")).is_err());
        assert!(RecordingMeta::parse(
            "format = 2\nreference='a'\n[[sensor]]\nname='a'\nfields=['x','y','z']\nnominal={x=0,y=0,z=0,roll_deg=0,pitch_deg=0,yaw_deg=0}",
            Path::new("r.toml")
        )
        .is_err());
        let meta = |nominal: &str| format!("format = 1\nreference='a'\n[[sensor]]\nname='a'\nfields=['x','y','z']\nnominal={{{nominal}}}");
        let ok = "x=0,y=0,z=0,roll_deg=0,pitch_deg=0,yaw_deg=-180";
        assert!(RecordingMeta::parse(&meta(ok), Path::new("r.toml")).is_ok());
        for nominal in [ok.replace("-180", "1e300"), ok.replace("x=0", "x=nan"), ok.replace("z=0", "z=1e6")] {
            let e = RecordingMeta::parse(&meta(&nominal), Path::new("r.toml")).unwrap_err().to_string();
            assert!(e.contains("nominal extrinsic"), "{nominal}: {e}");
        }
    }

    #[test]
    fn points_roundtrip_and_truncation() {
        let fields = [Field::T, Field::X, Field::Ring, Field::Y, Field::Z, Field::Intensity];
        let pts: Vec<Point> = (0..50)
            .map(|i| Point {
                x: i as f32 * 0.5,
                y: -(i as f32),
                z: 0.25,
                intensity: 7.0,
                t: i as f32 * 1e-3,
                ring: i as u16 % 32,
                flags: FLAG_HAS_T,
            })
            .collect();
        let mut b = Vec::new();
        encode_points(&pts, &fields, &mut b);
        let mut back = Vec::new();
        decode_points(&b, &fields, Path::new("s.bin"), &mut back).unwrap();
        assert_eq!(back, pts);
        let e = decode_points(&b[..b.len() - 3], &fields, Path::new("s.bin"), &mut back).unwrap_err();
        assert!(e.to_string().contains("truncated"));
    }

    #[test]
    fn ground_truth_spec_example_parses() {
        let t = "[extrinsic.front]\nx = 1.6\ny = 0.0\nz = 1.9\nroll_deg = 0.0\npitch_deg = 0.0\nyaw_deg = 0.0\n\n[extrinsic.rear]\nx = -1.2\ny = 0.05\nz = 1.88\nroll_deg = 0.3\npitch_deg = -0.2\nyaw_deg = 179.2\n";
        let gt: GroundTruth = toml::from_str(t).unwrap();
        assert_eq!(gt.extrinsic["rear"].yaw_deg, 179.2);
        let back: GroundTruth = toml::from_str(&toml::to_string(&gt).unwrap()).unwrap();
        assert_eq!(back, gt);
    }
}
