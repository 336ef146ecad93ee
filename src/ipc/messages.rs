//! The shared-memory message types. Plain `#[repr(C)]` structs of fixed
//! size with no pointers and no implicit padding, each with an explicit
//! iceoryx2 type name, so a C, C++ or Python peer declares the same bytes
//! (offsets in `docs/ipc.md`; the layout tests below pin them).

use crate::geometry::PoseDeg;
use iceoryx2::prelude::ZeroCopySend;

/// Version of every message layout; bumped on any change.
pub const IPC_VERSION: u32 = 1;

/// Bytes of a sensor name in `ScanHeader` (UTF-8, zero-padded).
pub const SENSOR_NAME_LEN: usize = 32;

/// Bytes of a pair name (`"<reference>-<target>"`, UTF-8, zero-padded).
pub const PAIR_NAME_LEN: usize = 64;

/// The user header of one scan (payload: `[Point]`, `point_count` long).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("selfcal::ScanHeader")]
pub struct ScanHeader {
    /// `IPC_VERSION`.
    pub version: u32,
    /// Points in the payload (the Python binding cannot report a slice's
    /// element count reliably, so the header carries it).
    pub point_count: u32,
    /// Per-publisher sequence number; gaps count as dropped scans.
    pub seq: u64,
    /// Acquisition time of the scan (ns, the sensors' common clock).
    pub stamp_ns: u64,
    /// Sensor name, zero-padded.
    pub sensor: [u8; SENSOR_NAME_LEN],
}

/// `ExtrinsicEstimate::status`: nothing better than the deployed value yet.
pub const STATUS_DEPLOYED: u32 = 0;
/// Every DoF determined.
pub const STATUS_CONVERGED: u32 = 1;
/// Some DoF not determined by the motion (see `observable`).
pub const STATUS_INSUFFICIENT_EXCITATION: u32 = 2;
/// Too little structure for odometry or ground.
pub const STATUS_DEGENERATE_SCENE: u32 = 3;
/// The estimate is inconsistent with the data.
pub const STATUS_DIVERGED: u32 = 4;

/// `mode` fields: shadow (validate, never apply).
pub const MODE_SHADOW: u32 = 0;
/// `mode` fields: active (confirmed estimates are applied).
pub const MODE_ACTIVE: u32 = 1;

/// `ExtrinsicEstimate::source`: the deployed extrinsic.
pub const SOURCE_DEPLOYED: u32 = 0;
/// Hand-eye on the window's motion.
pub const SOURCE_HANDEYE: u32 = 1;
/// Hand-eye fused with the map-level refinement.
pub const SOURCE_REFINED: u32 = 2;

/// Counters of one sensor, carried in every estimate.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("selfcal::SensorCounters")]
pub struct SensorCounters {
    /// Scans received.
    pub scans: u64,
    /// Scans dropped: sequence gaps (the subscriber fell behind), rejected
    /// scans (empty, oversized, out of order), and track updates the pair
    /// thread had no room for.
    pub dropped_scans: u64,
    /// Invalid points dropped (NaN, origin, out of range).
    pub invalid_points: u64,
    /// Scans whose registration failed (pose predicted).
    pub predicted: u64,
}

/// The monitor's estimate of one pair, published at 1 Hz.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("selfcal::ExtrinsicEstimate")]
pub struct ExtrinsicEstimate {
    /// `IPC_VERSION`.
    pub version: u32,
    /// `STATUS_*`.
    pub status: u32,
    /// Newest sensor stamp the estimate has seen (ns).
    pub stamp_ns: u64,
    /// Pair name, zero-padded.
    pub pair: [u8; PAIR_NAME_LEN],
    /// T_ref_target: x, y, z (m), roll, pitch, yaw (deg).
    pub pose: [f64; 6],
    /// Row-major 6×6 covariance in the same units (m², m·deg, deg²).
    pub covariance: [f64; 36],
    /// Bit i set: DoF i (x, y, z, roll, pitch, yaw) determined.
    pub observable: u32,
    /// `SOURCE_*`.
    pub source: u32,
    /// `MODE_*`.
    pub mode: u32,
    /// Store version of the deployed extrinsic (0: from the config).
    pub deployed_version: u32,
    /// The deployed T_ref_target, same units as `pose`.
    pub deployed: [f64; 6],
    /// Latest drift statistic d² of the deployed extrinsic...
    pub statistic: f64,
    /// ...and its χ² threshold (0 when the window determined no DoF).
    pub threshold: f64,
    /// Reference sensor's counters.
    pub reference: SensorCounters,
    /// Target sensor's counters.
    pub target: SensorCounters,
    /// Drift decisions made.
    pub decisions: u64,
    /// Decisions whose window agreed with the deployed extrinsic (conclusive
    /// negatives: see `DriftTest::conclusive`).
    pub agreements: u64,
    /// Refinements run.
    pub refinements: u64,
    /// Drift alerts published.
    pub alerts: u64,
}

/// `DriftAlert::severity`: a confirmed drift within correction range.
pub const SEVERITY_DRIFT: u32 = 1;
/// A confirmed change of 0.1 m or 1° and more: fused clouds are unusable.
pub const SEVERITY_MAJOR: u32 = 2;

/// A confirmed drift of the deployed extrinsic.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("selfcal::DriftAlert")]
pub struct DriftAlert {
    /// `IPC_VERSION`.
    pub version: u32,
    /// `SEVERITY_*`.
    pub severity: u32,
    /// When the drift was confirmed (ns, sensor clock).
    pub stamp_ns: u64,
    /// Pair name, zero-padded.
    pub pair: [u8; PAIR_NAME_LEN],
    /// Estimate minus deployed, per DoF (m, deg).
    pub delta: [f64; 6],
    /// The confirmed T_ref_target (m, deg).
    pub pose: [f64; 6],
    /// Its 1-σ per DoF (m, deg).
    pub std: [f64; 6],
    /// d² of the deployed extrinsic against the confirmed estimate...
    pub statistic: f64,
    /// ...its χ² threshold at the configured false-alarm rate...
    pub threshold: f64,
    /// ...and the confidence 1 − p of the statistic.
    pub confidence: f64,
    /// Bit i set: DoF i (x, y, z, roll, pitch, yaw) determined.
    pub observable: u32,
    /// `MODE_*`.
    pub mode: u32,
    /// 1 when active mode applied the estimate.
    pub applied: u32,
    /// The store version written (0 in shadow mode).
    pub new_version: u32,
}

/// A zero-padded fixed-size name; longer names are refused (`None`).
pub fn encode_name<const N: usize>(s: &str) -> Option<[u8; N]> {
    let b = s.as_bytes();
    if b.len() > N {
        return None;
    }
    let mut out = [0u8; N];
    out[..b.len()].copy_from_slice(b);
    Some(out)
}

/// The text of a zero-padded name (up to the first zero; invalid UTF-8 lossy).
pub fn decode_name(b: &[u8]) -> String {
    let n = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..n]).into_owned()
}

/// A pose as the message array (x, y, z, roll, pitch, yaw).
pub fn pose_array(p: &PoseDeg) -> [f64; 6] {
    [p.x, p.y, p.z, p.roll_deg, p.pitch_deg, p.yaw_deg]
}

/// The message array as a pose.
pub fn array_pose(a: &[f64; 6]) -> PoseDeg {
    PoseDeg {
        x: a[0],
        y: a[1],
        z: a[2],
        roll_deg: a[3],
        pitch_deg: a[4],
        yaw_deg: a[5],
    }
}

/// Observability bits from per-DoF flags (x, y, z, roll, pitch, yaw).
pub fn observable_bits(flags: [bool; 6]) -> u32 {
    flags.iter().enumerate().map(|(i, &f)| (f as u32) << i).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scan::Point;
    use std::mem::{align_of, offset_of, size_of};

    /// The documented layouts (docs/ipc.md): a change here is a protocol change.
    #[test]
    fn layouts_are_pinned() {
        assert_eq!((size_of::<Point>(), align_of::<Point>()), (24, 4));
        assert_eq!(offset_of!(Point, t), 16);
        assert_eq!(offset_of!(Point, ring), 20);
        assert_eq!(offset_of!(Point, flags), 22);
        assert_eq!(size_of::<ScanHeader>(), 56);
        assert_eq!(offset_of!(ScanHeader, seq), 8);
        assert_eq!(offset_of!(ScanHeader, stamp_ns), 16);
        assert_eq!(offset_of!(ScanHeader, sensor), 24);
        assert_eq!(size_of::<SensorCounters>(), 32);
        assert_eq!(offset_of!(ExtrinsicEstimate, pair), 16);
        assert_eq!(offset_of!(ExtrinsicEstimate, pose), 80);
        assert_eq!(offset_of!(ExtrinsicEstimate, covariance), 128);
        assert_eq!(offset_of!(ExtrinsicEstimate, observable), 416);
        assert_eq!(offset_of!(ExtrinsicEstimate, deployed), 432);
        assert_eq!(offset_of!(ExtrinsicEstimate, statistic), 480);
        assert_eq!(offset_of!(ExtrinsicEstimate, reference), 496);
        assert_eq!(offset_of!(ExtrinsicEstimate, decisions), 560);
        assert_eq!(size_of::<ExtrinsicEstimate>(), 592);
        assert_eq!(offset_of!(DriftAlert, delta), 80);
        assert_eq!(offset_of!(DriftAlert, statistic), 224);
        assert_eq!(offset_of!(DriftAlert, observable), 248);
        assert_eq!(size_of::<DriftAlert>(), 264);
    }

    #[test]
    fn names_round_trip_and_overlong_names_are_refused() {
        let n: [u8; 32] = encode_name("front").unwrap();
        assert_eq!(decode_name(&n), "front");
        assert!(encode_name::<4>("front").is_none());
        assert_eq!(observable_bits([true, false, false, false, false, true]), 0b100001);
    }
}
