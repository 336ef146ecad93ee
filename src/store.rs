//! The calibration store: versioned, atomic files in one directory.
//!
//! Every version is its own file `v000001.json` …, written once; `current.json`
//! names the deployed one. Each write goes to a temporary file that is
//! fsynced, renamed over the target and followed by an fsync of the
//! directory, so a crash at any instant leaves either the old or the new
//! file, never a torn one. The version file is written before `current`:
//! a crash between the two leaves the previous version deployed.

use crate::error::{Error, Result};
use crate::geometry::PoseDeg;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// One version of the deployed calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationVersion {
    /// Version number, from 1, increasing.
    pub version: u32,
    /// Wall time of the write (s since the Unix epoch).
    pub created_unix_s: u64,
    /// Why this version exists ("initial", "drift confirmed on front-rear", "rollback to v2").
    pub reason: String,
    /// The reference sensor.
    pub reference: String,
    /// Every sensor's extrinsic in the vehicle frame.
    pub sensors: BTreeMap<String, PoseDeg>,
}

/// A store directory.
#[derive(Debug, Clone)]
pub struct Store {
    dir: PathBuf,
}

const CURRENT: &str = "current.json";

impl Store {
    /// Opens (creating if needed) the store in `dir`; leftovers of
    /// interrupted writes are removed.
    pub fn open(dir: &Path) -> Result<Store> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        for e in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.flatten() {
            if e.file_name().to_string_lossy().contains(".tmp") {
                let _ = std::fs::remove_file(e.path());
            }
        }
        Ok(Store { dir: dir.to_path_buf() })
    }

    /// The store's directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn version_path(&self, v: u32) -> PathBuf {
        self.dir.join(format!("v{v:06}.json"))
    }

    /// The deployed version, if any was written.
    pub fn current(&self) -> Result<Option<CalibrationVersion>> {
        let p = self.dir.join(CURRENT);
        match std::fs::read_to_string(&p) {
            Ok(t) => serde_json::from_str(&t).map(Some).map_err(|e| Error::format(&p, e.to_string())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::io(&p, e)),
        }
    }

    /// Every version written, oldest first.
    pub fn list(&self) -> Result<Vec<CalibrationVersion>> {
        let mut out = Vec::new();
        for e in std::fs::read_dir(&self.dir).map_err(|e| Error::io(&self.dir, e))?.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('v') && name.ends_with(".json") && name.len() == 12 {
                let t = std::fs::read_to_string(e.path()).map_err(|er| Error::io(&e.path(), er))?;
                out.push(serde_json::from_str(&t).map_err(|er| Error::format(&e.path(), er.to_string()))?);
            }
        }
        out.sort_by_key(|v: &CalibrationVersion| v.version);
        Ok(out)
    }

    /// Writes `sensors` as the next version and deploys it.
    pub fn commit(&self, reference: &str, sensors: BTreeMap<String, PoseDeg>, reason: &str) -> Result<CalibrationVersion> {
        let next = self.list()?.last().map_or(0, |v| v.version) + 1;
        let v = CalibrationVersion {
            version: next,
            created_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            reason: reason.into(),
            reference: reference.into(),
            sensors,
        };
        let text = serde_json::to_string_pretty(&v).map_err(|e| Error::Input(e.to_string()))?;
        write_atomic(&self.version_path(next), text.as_bytes())?;
        write_atomic(&self.dir.join(CURRENT), text.as_bytes())?;
        Ok(v)
    }

    /// Changes one sensor's extrinsic on top of the deployed version and
    /// commits the result: read-modify-write, so pairs applying their own
    /// target one after the other keep each other's changes (the caller
    /// serialises calls; the daemon holds the store behind one mutex).
    pub fn commit_sensor(&self, reference: &str, sensor: &str, pose: PoseDeg, reason: &str) -> Result<CalibrationVersion> {
        let mut sensors = self
            .current()?
            .ok_or_else(|| Error::Input(format!("store {}: nothing deployed to change", self.dir.display())))?
            .sensors;
        sensors.insert(sensor.to_string(), pose);
        self.commit(reference, sensors, reason)
    }

    /// Deploys the content of an earlier `version` again, as a new version
    /// (history stays append-only: a rollback is itself recorded).
    pub fn rollback(&self, version: u32) -> Result<CalibrationVersion> {
        let old = self
            .list()?
            .into_iter()
            .find(|v| v.version == version)
            .ok_or_else(|| Error::Input(format!("store {}: no version {version}", self.dir.display())))?;
        self.commit(&old.reference, old.sensors, &format!("rollback to v{version}"))
    }

    /// Writes an auxiliary JSON file (the daemon's monitor state) atomically.
    pub fn write_json<T: Serialize>(&self, name: &str, value: &T) -> Result<()> {
        let text = serde_json::to_string_pretty(value).map_err(|e| Error::Input(e.to_string()))?;
        write_atomic(&self.dir.join(name), text.as_bytes())
    }

    /// Reads an auxiliary JSON file; `None` when it does not exist.
    pub fn read_json<T: serde::de::DeserializeOwned>(&self, name: &str) -> Result<Option<T>> {
        let p = self.dir.join(name);
        match std::fs::read_to_string(&p) {
            Ok(t) => serde_json::from_str(&t).map(Some).map_err(|e| Error::format(&p, e.to_string())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::io(&p, e)),
        }
    }
}

/// temp file → fsync → rename → fsync(dir).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    // A bare file name's parent is "", which cannot be opened to sync.
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        path.file_name().map_or("f".into(), |n| n.to_string_lossy()),
        std::process::id()
    ));
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)?;
        std::fs::File::open(dir)?.sync_all()
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sensors(x: f64) -> BTreeMap<String, PoseDeg> {
        let mut m = BTreeMap::new();
        m.insert("front".into(), PoseDeg::default());
        m.insert("rear".into(), PoseDeg { x, ..PoseDeg::default() });
        m
    }

    #[test]
    fn versions_commit_list_and_roll_back() {
        let dir = std::env::temp_dir().join(format!("selfcal-store-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let s = Store::open(&dir).unwrap();
        assert!(s.current().unwrap().is_none());
        s.commit("front", sensors(-1.0), "initial").unwrap();
        s.commit("front", sensors(-1.1), "drift").unwrap();
        assert_eq!(s.current().unwrap().unwrap().version, 2);
        let r = s.rollback(1).unwrap();
        assert_eq!((r.version, r.sensors["rear"].x), (3, -1.0));
        assert_eq!(s.list().unwrap().len(), 3);
        assert!(s.rollback(9).is_err());
        // One sensor changed at a time: the other sensors stay as deployed.
        let mut m = sensors(-1.0);
        m.insert(
            "left".into(),
            PoseDeg {
                y: 0.9,
                ..PoseDeg::default()
            },
        );
        s.commit("front", m, "three").unwrap();
        s.commit_sensor(
            "front",
            "rear",
            PoseDeg {
                x: -1.2,
                ..PoseDeg::default()
            },
            "rear",
        )
        .unwrap();
        let c = s
            .commit_sensor(
                "front",
                "left",
                PoseDeg {
                    y: 0.95,
                    ..PoseDeg::default()
                },
                "left",
            )
            .unwrap();
        assert_eq!((c.sensors["rear"].x, c.sensors["left"].y, c.sensors.len()), (-1.2, 0.95, 3));
        // A torn temp file from a crash is ignored and cleaned.
        std::fs::write(dir.join(".current.json.tmp123"), b"{garbage").unwrap();
        let s = Store::open(&dir).unwrap();
        assert_eq!(s.current().unwrap().unwrap().version, 6);
        assert!(!dir.join(".current.json.tmp123").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
