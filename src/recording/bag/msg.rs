//! The two ROS messages the bag import reads, `sensor_msgs/PointCloud2` and
//! `tf2_msgs/TFMessage`, in ROS 2 CDR (XCDR1, either byte order: primitives
//! aligned to their size from the end of the 4-byte encapsulation header)
//! and in ROS 1 serialization (little-endian, packed, strings without NUL).

use crate::error::{Error, Result};
use crate::scan::{Point, FLAG_HAS_T};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

/// How a message's bytes are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wire {
    /// ROS 2: OMG CDR with its encapsulation header.
    Cdr,
    /// ROS 1 serialization.
    Ros1,
}

/// A cursor over one serialized message.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    /// Where alignment counts from (after CDR's encapsulation header).
    origin: usize,
    big_endian: bool,
    aligned: bool,
}

fn short(what: &str) -> Error {
    Error::Input(format!("message ends inside its {what}"))
}

impl<'a> Reader<'a> {
    fn new(buf: &'a [u8], wire: Wire) -> Result<Self> {
        match wire {
            Wire::Ros1 => Ok(Reader {
                buf,
                pos: 0,
                origin: 0,
                big_endian: false,
                aligned: false,
            }),
            Wire::Cdr => {
                let big_endian = match buf.get(..2) {
                    Some([0, 0]) => true,
                    Some([0, 1]) => false,
                    Some(h) => return Err(Error::Input(format!("CDR encapsulation {h:02x?} is not plain CDR (XCDR1)"))),
                    None => return Err(short("CDR header")),
                };
                if buf.len() < 4 {
                    return Err(short("CDR header"));
                }
                Ok(Reader {
                    buf,
                    pos: 4,
                    origin: 4,
                    big_endian,
                    aligned: true,
                })
            }
        }
    }

    /// A primitive of `n` bytes, aligned to its size in CDR.
    fn primitive(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.aligned {
            let rel = self.pos - self.origin;
            self.pos += (n - rel % n) % n;
        }
        self.take(n, what)
    }

    /// `n` bytes as they are (string and byte-sequence payloads).
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| short(what))?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.primitive(1, what)?[0])
    }

    fn u32(&mut self, what: &str) -> Result<u32> {
        let b: [u8; 4] = self.primitive(4, what)?.try_into().expect("4 bytes");
        Ok(if self.big_endian {
            u32::from_be_bytes(b)
        } else {
            u32::from_le_bytes(b)
        })
    }

    fn f64(&mut self, what: &str) -> Result<f64> {
        let b: [u8; 8] = self.primitive(8, what)?.try_into().expect("8 bytes");
        Ok(if self.big_endian {
            f64::from_be_bytes(b)
        } else {
            f64::from_le_bytes(b)
        })
    }

    /// A length prefix, refused when it claims more than the message holds.
    fn len(&mut self, what: &str, unit: usize) -> Result<usize> {
        let n = self.u32(what)? as usize;
        if n.saturating_mul(unit) > self.buf.len() - self.pos {
            return Err(short(what));
        }
        Ok(n)
    }

    fn string(&mut self, what: &str) -> Result<String> {
        let n = self.len(what, 1)?;
        let mut b = self.take(n, what)?;
        // CDR counts and writes the terminating NUL; ROS 1 does neither.
        if let [head @ .., 0] = b {
            b = head;
        }
        String::from_utf8(b.to_vec()).map_err(|_| Error::Input(format!("{what} is not UTF-8")))
    }

    fn bytes(&mut self, what: &str) -> Result<&'a [u8]> {
        let n = self.len(what, 1)?;
        self.take(n, what)
    }

    /// std_msgs/Header: (stamp in ns, frame_id).
    fn header(&mut self) -> Result<(u64, String)> {
        if !self.aligned {
            self.u32("header seq")?;
        }
        let sec = self.u32("header stamp")?;
        let nsec = self.u32("header stamp")?;
        // ROS 2's sec is an int32; a negative stamp is no sensor time.
        if self.aligned && (sec as i32) < 0 {
            return Err(Error::Input("header stamp is negative".into()));
        }
        let frame = self.string("header frame_id")?;
        Ok((sec as u64 * 1_000_000_000 + nsec as u64, frame))
    }
}

/// One field of a PointCloud2's point layout.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

impl PointField {
    /// Bytes of one element of the field's type; None for an unknown type.
    fn size(&self) -> Option<usize> {
        match self.datatype {
            1 | 2 => Some(1),
            3 | 4 => Some(2),
            5..=7 => Some(4),
            8 => Some(8),
            _ => None,
        }
    }

    fn is_float(&self) -> bool {
        matches!(self.datatype, 7 | 8)
    }
}

/// A decoded sensor_msgs/PointCloud2, its data borrowed.
#[derive(Debug)]
pub struct Cloud<'a> {
    pub stamp_ns: u64,
    pub frame_id: String,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub big_endian: bool,
    pub point_step: u32,
    pub row_step: u32,
    pub data: &'a [u8],
}

/// Decodes a sensor_msgs/PointCloud2.
pub fn decode_cloud(buf: &[u8], wire: Wire) -> Result<Cloud<'_>> {
    let mut r = Reader::new(buf, wire)?;
    let (stamp_ns, frame_id) = r.header()?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let n = r.len("fields", 9)?;
    let mut fields = Vec::with_capacity(n);
    for _ in 0..n {
        fields.push(PointField {
            name: r.string("field name")?,
            offset: r.u32("field offset")?,
            datatype: r.u8("field datatype")?,
            count: r.u32("field count")?,
        });
    }
    let big_endian = r.u8("is_bigendian")? != 0;
    let point_step = r.u32("point_step")?;
    let row_step = r.u32("row_step")?;
    let data = r.bytes("data")?;
    Ok(Cloud {
        stamp_ns,
        frame_id,
        height,
        width,
        fields,
        big_endian,
        point_step,
        row_step,
        data,
    })
}

/// One parent → child transform of a tf2_msgs/TFMessage.
#[derive(Debug, Clone)]
pub struct Transform {
    pub parent: String,
    pub child: String,
    /// The child frame in the parent frame.
    pub pose: Isometry3<f64>,
}

/// Decodes a tf2_msgs/TFMessage.
pub fn decode_tf(buf: &[u8], wire: Wire) -> Result<Vec<Transform>> {
    let mut r = Reader::new(buf, wire)?;
    let n = r.len("transforms", 8)?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let (_, parent) = r.header()?;
        let child = r.string("child_frame_id")?;
        let mut v = [0.0; 7];
        for x in v.iter_mut() {
            *x = r.f64("transform")?;
        }
        let q = Quaternion::new(v[6], v[3], v[4], v[5]);
        if !(v.iter().all(|x| x.is_finite()) && q.norm() > 1e-6) {
            return Err(Error::Input(format!("transform {parent} → {child} is not a pose")));
        }
        out.push(Transform {
            parent,
            child,
            pose: Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), UnitQuaternion::from_quaternion(q)),
        });
    }
    Ok(out)
}

/// Per-point time as drivers name it, in order of preference: `t` (Ouster,
/// u32 ns), `time` (Velodyne, f32 s), `timestamp` (Hesai, f64 s, absolute),
/// `offset_time` (Livox, u32 ns), `time_stamp`.
pub const TIME_FIELDS: [&str; 5] = ["t", "time", "timestamp", "offset_time", "time_stamp"];

/// Where a cloud's x, y, z and optional intensity, ring and time sit.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    xyz: [PointField; 3],
    intensity: Option<PointField>,
    ring: Option<PointField>,
    time: Option<PointField>,
}

impl Layout {
    /// The layout of a cloud; an error when x, y or z is missing, a field
    /// has an unknown type or lies outside the point.
    pub fn of(cloud: &Cloud) -> Result<Layout> {
        let find = |name: &str| cloud.fields.iter().find(|f| f.name == name && f.count >= 1).cloned();
        let [x, y, z] = ["x", "y", "z"].map(find);
        let (Some(x), Some(y), Some(z)) = (x, y, z) else {
            return Err(Error::Input("the cloud has no x, y and z fields".into()));
        };
        let layout = Layout {
            xyz: [x, y, z],
            intensity: find("intensity"),
            ring: find("ring"),
            time: TIME_FIELDS.iter().find_map(|n| find(n)),
        };
        for f in layout.fields() {
            let size = f
                .size()
                .ok_or_else(|| Error::Input(format!("field {:?} has unknown datatype {}", f.name, f.datatype)))?;
            if f.offset as usize + size > cloud.point_step as usize {
                return Err(Error::Input(format!(
                    "field {:?} lies beyond the point_step of {}",
                    f.name, cloud.point_step
                )));
            }
        }
        Ok(layout)
    }

    fn fields(&self) -> impl Iterator<Item = &PointField> {
        self.xyz.iter().chain(&self.intensity).chain(&self.ring).chain(&self.time)
    }

    pub fn has_intensity(&self) -> bool {
        self.intensity.is_some()
    }

    pub fn has_ring(&self) -> bool {
        self.ring.is_some()
    }

    /// The time field's name, if any.
    pub fn time_field(&self) -> Option<&str> {
        self.time.as_ref().map(|f| f.name.as_str())
    }
}

fn number(p: &[u8], f: &PointField, big: bool) -> f64 {
    let o = f.offset as usize;
    macro_rules! get {
        ($t:ty, $n:expr) => {{
            let b: [u8; $n] = p[o..o + $n].try_into().expect("bounds checked by Layout::of");
            (if big { <$t>::from_be_bytes(b) } else { <$t>::from_le_bytes(b) }) as f64
        }};
    }
    match f.datatype {
        1 => p[o] as i8 as f64,
        2 => p[o] as f64,
        3 => get!(i16, 2),
        4 => get!(u16, 2),
        5 => get!(i32, 4),
        6 => get!(u32, 4),
        7 => get!(f32, 4),
        _ => get!(f64, 8),
    }
}

/// What decoding one cloud dropped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CloudDrops {
    /// Points with a non-finite coordinate.
    pub non_finite: u64,
}

/// The cloud's points, appended to `out` (cleared first). Times are made
/// relative to the cloud's stamp: float fields are seconds and integer
/// ones nanoseconds, and values beyond a day are taken as absolute.
pub fn points(cloud: &Cloud, layout: &Layout, out: &mut Vec<Point>) -> Result<CloudDrops> {
    out.clear();
    let (step, row) = (cloud.point_step as usize, cloud.row_step as usize);
    let (w, h) = (cloud.width as usize, cloud.height as usize);
    if w > 0
        && h > 0
        && (step == 0
            || row < w.saturating_mul(step)
            || (h - 1).saturating_mul(row).saturating_add(w.saturating_mul(step)) > cloud.data.len())
    {
        return Err(Error::Input(format!(
            "cloud of {w}×{h} points at point_step {step}, row_step {row} does not fit its {} bytes",
            cloud.data.len()
        )));
    }
    let stamp_s = cloud.stamp_ns as f64 * 1e-9;
    let mut drops = CloudDrops::default();
    out.reserve(w * h);
    for r in 0..h {
        for c in 0..w {
            let p = &cloud.data[r * row + c * step..r * row + (c + 1) * step];
            let [x, y, z] = layout.xyz.each_ref().map(|f| number(p, f, cloud.big_endian) as f32);
            if !(x.is_finite() && y.is_finite() && z.is_finite()) {
                drops.non_finite += 1;
                continue;
            }
            let mut pt = Point {
                x,
                y,
                z,
                intensity: layout.intensity.as_ref().map_or(0.0, |f| number(p, f, cloud.big_endian) as f32),
                t: 0.0,
                ring: layout
                    .ring
                    .as_ref()
                    .map_or(0, |f| number(p, f, cloud.big_endian).clamp(0.0, u16::MAX as f64) as u16),
                flags: 0,
            };
            if let Some(f) = &layout.time {
                let v = number(p, f, cloud.big_endian);
                let s = if f.is_float() { v } else { v * 1e-9 };
                let rel = if s.abs() > 86_400.0 { s - stamp_s } else { s };
                if rel.is_finite() {
                    pt.t = rel as f32;
                    pt.flags |= FLAG_HAS_T;
                }
            }
            out.push(pt);
        }
    }
    Ok(drops)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A big-endian CDR PointCloud2 written field by field, as a DDS
    /// vendor on a big-endian host would: x, y, z f32 and a u16 ring, the
    /// point data big-endian too.
    fn big_endian_cloud() -> Vec<u8> {
        let mut b = vec![0u8, 0, 0, 0];
        let align = |b: &mut Vec<u8>, n: usize| {
            while !(b.len() - 4).is_multiple_of(n) {
                b.push(0);
            }
        };
        let u32_ = |b: &mut Vec<u8>, v: u32| {
            align(b, 4);
            b.extend(v.to_be_bytes());
        };
        let string = |b: &mut Vec<u8>, s: &str| {
            u32_(b, s.len() as u32 + 1);
            b.extend(s.as_bytes());
            b.push(0);
        };
        u32_(&mut b, 7); // sec
        u32_(&mut b, 250); // nanosec
        string(&mut b, "lidar");
        u32_(&mut b, 1); // height
        u32_(&mut b, 2); // width
        u32_(&mut b, 4);
        for (name, offset, datatype) in [("x", 0, 7u8), ("y", 4, 7), ("z", 8, 7), ("ring", 12, 4)] {
            string(&mut b, name);
            u32_(&mut b, offset);
            b.push(datatype);
            u32_(&mut b, 1);
        }
        b.push(1); // is_bigendian
        u32_(&mut b, 14); // point_step
        u32_(&mut b, 28); // row_step
        u32_(&mut b, 28);
        for (x, ring) in [(1.5f32, 3u16), (f32::NAN, 4)] {
            for v in [x, -2.0, 0.25] {
                b.extend(v.to_be_bytes());
            }
            b.extend(ring.to_be_bytes());
        }
        b.push(1); // is_dense
        b
    }

    #[test]
    fn a_big_endian_cloud_decodes_and_drops_its_nan_point() {
        let buf = big_endian_cloud();
        let c = decode_cloud(&buf, Wire::Cdr).unwrap();
        assert_eq!(
            (c.stamp_ns, c.frame_id.as_str(), c.width, c.point_step),
            (7_000_000_250, "lidar", 2, 14)
        );
        let layout = Layout::of(&c).unwrap();
        let mut pts = Vec::new();
        let drops = points(&c, &layout, &mut pts).unwrap();
        assert_eq!((pts.len(), drops.non_finite), (1, 1));
        assert_eq!((pts[0].x, pts[0].y, pts[0].z, pts[0].ring, pts[0].flags), (1.5, -2.0, 0.25, 3, 0));
    }

    #[test]
    fn cut_or_lying_messages_are_errors() {
        let buf = big_endian_cloud();
        for n in [0, 3, 10, 40, buf.len() - 30] {
            assert!(decode_cloud(&buf[..n], Wire::Cdr).is_err(), "cut at {n}");
        }
        // A cloud that claims more points than its data holds.
        let mut c = decode_cloud(&buf, Wire::Cdr).unwrap();
        c.width = 3;
        let layout = Layout::of(&c).unwrap();
        assert!(points(&c, &layout, &mut Vec::new()).is_err());
        // A field beyond the point.
        c.point_step = 12;
        assert!(Layout::of(&c).is_err());
    }

    #[test]
    fn mutated_and_cut_messages_never_panic() {
        // Bytes flipped, lengths and offsets rewritten, tails cut: each
        // decodes, or is an error; none panics or reads out of bounds.
        let good = big_endian_cloud();
        let mut rng = crate::rng::Rng::new(7);
        let mut pts = Vec::new();
        for _ in 0..20_000 {
            let mut b = good.clone();
            for _ in 0..1 + rng.next_u64() % 4 {
                let at = (rng.next_u64() as usize) % b.len();
                b[at] = match rng.next_u64() % 3 {
                    0 => 0xff,
                    1 => 0,
                    _ => rng.next_u64() as u8,
                };
            }
            b.truncate(1 + (rng.next_u64() as usize) % b.len());
            for wire in [Wire::Cdr, Wire::Ros1] {
                if let Ok(c) = decode_cloud(&b, wire) {
                    if let Ok(layout) = Layout::of(&c) {
                        let _ = points(&c, &layout, &mut pts);
                    }
                }
                let _ = decode_tf(&b, wire);
            }
        }
    }
}
