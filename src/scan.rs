//! The point type shared by recordings, shared memory and the pipeline, and
//! the rules that decide which returns are valid.

use iceoryx2::prelude::ZeroCopySend;

/// One LiDAR return, in the sensor's own frame.
///
/// The layout is fixed (`#[repr(C)]`, 24 bytes, no padding) because the same
/// type is the payload of the shared-memory scan service: see `docs/ipc.md`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("selfcal::Point")]
pub struct Point {
    /// x (m).
    pub x: f32,
    /// y (m).
    pub y: f32,
    /// z (m).
    pub z: f32,
    /// Intensity, sensor units.
    pub intensity: f32,
    /// Time offset from the scan stamp (s), for de-skewing; 0 when unknown.
    pub t: f32,
    /// Laser ring index; 0 when unknown.
    pub ring: u16,
    /// Bit flags; bit 0 (`FLAG_HAS_T`) says `t` is meaningful.
    pub flags: u16,
}

/// `Point::flags` bit: the point carries a per-point time.
pub const FLAG_HAS_T: u16 = 1;

/// Why a point was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Invalid {
    /// NaN or infinite coordinate.
    NonFinite,
    /// At (or extremely near) the origin: a "no return" placeholder.
    Origin,
    /// Closer than the minimum range (vehicle body, rain, the mount).
    TooClose,
    /// Farther than the maximum range.
    TooFar,
}

/// Range gate applied to every point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeGate {
    /// Minimum valid range (m).
    pub min: f32,
    /// Maximum valid range (m).
    pub max: f32,
}

impl Default for RangeGate {
    fn default() -> Self {
        RangeGate { min: 0.5, max: 120.0 }
    }
}

impl RangeGate {
    /// Classifies a point; `Ok(range²)` when it is valid.
    #[inline]
    pub fn check(&self, p: &Point) -> Result<f32, Invalid> {
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return Err(Invalid::NonFinite);
        }
        let r2 = p.x * p.x + p.y * p.y + p.z * p.z;
        if r2 < 1e-6 {
            return Err(Invalid::Origin);
        }
        if r2 < self.min * self.min {
            return Err(Invalid::TooClose);
        }
        if r2 > self.max * self.max {
            return Err(Invalid::TooFar);
        }
        Ok(r2)
    }
}

/// Counts of dropped points by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DropCounts {
    /// NaN / inf.
    pub non_finite: u64,
    /// At the origin.
    pub origin: u64,
    /// Below minimum range.
    pub too_close: u64,
    /// Beyond maximum range.
    pub too_far: u64,
}

impl DropCounts {
    /// Records one dropped point.
    pub fn add(&mut self, why: Invalid) {
        match why {
            Invalid::NonFinite => self.non_finite += 1,
            Invalid::Origin => self.origin += 1,
            Invalid::TooClose => self.too_close += 1,
            Invalid::TooFar => self.too_far += 1,
        }
    }

    /// Total dropped.
    pub fn total(&self) -> u64 {
        self.non_finite + self.origin + self.too_close + self.too_far
    }

    /// Adds another set of counts.
    pub fn merge(&mut self, o: &DropCounts) {
        self.non_finite += o.non_finite;
        self.origin += o.origin;
        self.too_close += o.too_close;
        self.too_far += o.too_far;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_fixed() {
        assert_eq!(std::mem::size_of::<Point>(), 24);
        assert_eq!(std::mem::align_of::<Point>(), 4);
    }

    #[test]
    fn gate_classifies() {
        let g = RangeGate { min: 0.5, max: 100.0 };
        let p = |x: f32| Point { x, ..Default::default() };
        assert_eq!(g.check(&p(f32::NAN)), Err(Invalid::NonFinite));
        assert_eq!(g.check(&p(f32::INFINITY)), Err(Invalid::NonFinite));
        assert_eq!(g.check(&p(0.0)), Err(Invalid::Origin));
        assert_eq!(g.check(&p(0.2)), Err(Invalid::TooClose));
        assert_eq!(g.check(&p(200.0)), Err(Invalid::TooFar));
        assert!(g.check(&p(10.0)).is_ok());
    }
}
