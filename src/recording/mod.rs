//! Recording format v1 (`shared/docs/recording-format.md`): a directory with
//! `recording.toml`, one folder of `<stamp_ns>.bin` scans per sensor, an
//! optional `ground_truth.toml` and optional `<sensor>.tum` trajectories.

pub mod bag;
pub mod format;
pub mod import;
pub mod tum;

pub use format::{Field, GroundTruth, Recording, RecordingMeta, RecordingWriter, ScanRef, SensorMeta};
