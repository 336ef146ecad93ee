//! A bag as one stream of messages: ROS 2 bags (a folder of `.mcap` or
//! `.db3` files, split bags included, or one such file) and ROS 1 `.bag`.
//! Files are memory-mapped or read row by row, never loaded whole.

use super::msg::Wire;
use crate::error::{Error, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// One message as the bag holds it.
pub struct Message<'a> {
    pub topic: &'a str,
    /// The message type, e.g. `sensor_msgs/msg/PointCloud2` (ROS 2) or
    /// `sensor_msgs/PointCloud2` (ROS 1).
    pub msg_type: &'a str,
    pub wire: Wire,
    /// When the recorder received it (ns).
    pub log_time_ns: u64,
    pub data: &'a [u8],
}

#[derive(Debug, Clone, PartialEq, Eq)]
enum Storage {
    Mcap,
    Db3,
    Ros1,
}

/// An opened bag: its files, in order.
#[derive(Debug, Clone)]
pub struct Bag {
    files: Vec<(Storage, PathBuf)>,
}

fn storage_of(p: &Path) -> Option<Storage> {
    match p.extension()?.to_str()? {
        "mcap" => Some(Storage::Mcap),
        "db3" => Some(Storage::Db3),
        "bag" => Some(Storage::Ros1),
        _ => None,
    }
}

/// The index rosbag2 gives a split file (`name_3.db3` → 3).
fn split_index(p: &Path) -> u64 {
    let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("");
    stem.rsplit('_').next().and_then(|n| n.parse().ok()).unwrap_or(0)
}

impl Bag {
    /// A `.mcap`, `.db3` or `.bag` file, or a ROS 2 bag folder of `.mcap`
    /// or `.db3` files (in rosbag2's split order).
    pub fn open(path: &Path) -> Result<Bag> {
        if path.is_dir() {
            let mut files: Vec<(Storage, PathBuf)> = std::fs::read_dir(path)
                .map_err(|e| Error::io(path, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter_map(|p| match storage_of(&p) {
                    Some(s @ (Storage::Mcap | Storage::Db3)) => Some((s, p)),
                    _ => None,
                })
                .collect();
            files.sort_by(|a, b| split_index(&a.1).cmp(&split_index(&b.1)).then(a.1.cmp(&b.1)));
            if files.is_empty() {
                return Err(Error::Input(format!("{}: no .mcap or .db3 files: not a ROS 2 bag", path.display())));
            }
            return Ok(Bag { files });
        }
        match storage_of(path) {
            Some(s) if path.is_file() => Ok(Bag {
                files: vec![(s, path.to_path_buf())],
            }),
            Some(_) => Err(Error::Input(format!("{}: no such file", path.display()))),
            None => Err(Error::Input(format!(
                "{}: not a bag (a .mcap, .db3 or .bag file, or a ROS 2 bag folder)",
                path.display()
            ))),
        }
    }

    /// Calls `f` on every message of a topic `wanted(topic, type)` accepts,
    /// file by file in order.
    pub fn for_each(&self, wanted: &dyn Fn(&str, &str) -> bool, f: &mut dyn FnMut(Message) -> Result<()>) -> Result<()> {
        for (s, p) in &self.files {
            match s {
                Storage::Mcap => read_mcap(p, wanted, f)?,
                Storage::Db3 => read_db3(p, wanted, f)?,
                Storage::Ros1 => read_ros1(p, wanted, f)?,
            }
        }
        Ok(())
    }
}

fn bad(p: &Path, e: impl std::fmt::Display) -> Error {
    Error::format(p, e.to_string())
}

fn read_mcap(p: &Path, wanted: &dyn Fn(&str, &str) -> bool, f: &mut dyn FnMut(Message) -> Result<()>) -> Result<()> {
    let file = std::fs::File::open(p).map_err(|e| Error::io(p, e))?;
    // SAFETY: the map is read only; a bag rewritten under a running import
    // is outside what any reader can promise.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(p, e))?;
    for m in mcap::MessageStream::new(&map).map_err(|e| bad(p, e))? {
        let m = m.map_err(|e| bad(p, e))?;
        let ch = &m.channel;
        let ty = ch.schema.as_ref().map_or("", |s| s.name.as_str());
        let wire = match ch.message_encoding.as_str() {
            "cdr" => Wire::Cdr,
            "ros1" => Wire::Ros1,
            _ => continue,
        };
        if wanted(&ch.topic, ty) {
            f(Message {
                topic: &ch.topic,
                msg_type: ty,
                wire,
                log_time_ns: m.log_time,
                data: &m.data,
            })?;
        }
    }
    Ok(())
}

fn read_db3(p: &Path, wanted: &dyn Fn(&str, &str) -> bool, f: &mut dyn FnMut(Message) -> Result<()>) -> Result<()> {
    use rusqlite::{Connection, OpenFlags};
    let sql = |e: rusqlite::Error| bad(p, e);
    let conn = Connection::open_with_flags(p, OpenFlags::SQLITE_OPEN_READ_ONLY).map_err(sql)?;
    let mut topics: HashMap<i64, (String, String)> = HashMap::new();
    {
        let mut st = conn
            .prepare("SELECT id, name, type, serialization_format FROM topics")
            .map_err(sql)?;
        let mut rows = st.query([]).map_err(sql)?;
        while let Some(r) = rows.next().map_err(sql)? {
            let (id, name, ty, format): (i64, String, String, String) = (
                r.get(0).map_err(sql)?,
                r.get(1).map_err(sql)?,
                r.get(2).map_err(sql)?,
                r.get(3).map_err(sql)?,
            );
            if format == "cdr" && wanted(&name, &ty) {
                topics.insert(id, (name, ty));
            }
        }
    }
    // In insertion order: rosbag2 writes as messages arrive, and a sort of
    // a 10 GB table would spill to disk.
    let mut st = conn.prepare("SELECT topic_id, timestamp, data FROM messages").map_err(sql)?;
    let mut rows = st.query([]).map_err(sql)?;
    while let Some(r) = rows.next().map_err(sql)? {
        let id: i64 = r.get(0).map_err(sql)?;
        let Some((topic, ty)) = topics.get(&id) else { continue };
        let stamp: i64 = r.get(1).map_err(sql)?;
        let data = r.get_ref(2).map_err(sql)?.as_blob().map_err(|e| bad(p, e))?;
        f(Message {
            topic,
            msg_type: ty,
            wire: Wire::Cdr,
            log_time_ns: stamp.max(0) as u64,
            data,
        })?;
    }
    Ok(())
}

/// Where a ROS 1 bag's index section starts, from its header record
/// (`#ROSBAG V2.0\n`, then a u32-length header of u32-length `name=value`
/// fields). The rosbag crate slices the file up to it unchecked.
fn ros1_index_pos(p: &Path) -> Result<u64> {
    use std::io::Read;
    let mut head = vec![0u8; 4096];
    let n = std::fs::File::open(p)
        .and_then(|mut f| f.read(&mut head))
        .map_err(|e| Error::io(p, e))?;
    let head = &head[..n];
    let u32_at = |o: usize| {
        head.get(o..o + 4)
            .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize)
    };
    let magic = b"#ROSBAG V2.0\n";
    let not_bag = || bad(p, "not a ROS 1 bag (v2.0)");
    if !head.starts_with(magic) {
        return Err(not_bag());
    }
    let len = u32_at(magic.len()).ok_or_else(not_bag)?;
    let (mut o, end) = (magic.len() + 4, magic.len() + 4 + len);
    while o + 4 <= end.min(head.len()) {
        let flen = u32_at(o).ok_or_else(not_bag)?;
        let field = head.get(o + 4..o + 4 + flen).ok_or_else(not_bag)?;
        if let Some(v) = field.strip_prefix(b"index_pos=") {
            let v: [u8; 8] = v.try_into().map_err(|_| not_bag())?;
            return Ok(u64::from_le_bytes(v));
        }
        o += 4 + flen;
    }
    Err(not_bag())
}

fn read_ros1(p: &Path, wanted: &dyn Fn(&str, &str) -> bool, f: &mut dyn FnMut(Message) -> Result<()>) -> Result<()> {
    use rosbag::{ChunkRecord, MessageRecord, RosBag};
    let size = std::fs::metadata(p).map_err(|e| Error::io(p, e))?.len();
    let index_pos = ros1_index_pos(p)?;
    if index_pos == 0 || index_pos > size {
        return Err(bad(
            p,
            format!("the bag's index starts at {index_pos} of {size} bytes: truncated or never closed (`rosbag reindex` mends one)"),
        ));
    }
    let bag = RosBag::new(p).map_err(|e| Error::io(p, e))?;
    let mut conns: HashMap<u32, (String, String, bool)> = HashMap::new();
    for rec in bag.chunk_records() {
        let ChunkRecord::Chunk(chunk) = rec.map_err(|e| bad(p, e))? else {
            continue;
        };
        for m in chunk.messages() {
            match m.map_err(|e| bad(p, e))? {
                MessageRecord::Connection(c) => {
                    let keep = wanted(c.topic, c.tp);
                    conns.insert(c.id, (c.topic.to_string(), c.tp.to_string(), keep));
                }
                MessageRecord::MessageData(d) => {
                    let Some((topic, ty, true)) = conns.get(&d.conn_id) else { continue };
                    f(Message {
                        topic,
                        msg_type: ty,
                        wire: Wire::Ros1,
                        log_time_ns: d.time,
                        data: d.data,
                    })?;
                }
            }
        }
    }
    Ok(())
}
