//! What survives a restart: `state.json` in the store.

use super::*;

/// Monitor state that survives a restart (`state.json` in the store).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct PairState {
    /// Drift decisions made.
    pub decisions: u64,
    /// Decisions whose window agreed with the deployed extrinsic (conclusive
    /// negatives: see `DriftTest::conclusive`).
    pub agreements: u64,
    /// Refinements run.
    pub refinements: u64,
    /// Drift alerts published.
    pub alerts: u64,
    /// Shadow mode: confirmed estimates that would have been applied.
    pub would_apply: u64,
    /// A drift was suspected at the last save.
    pub suspect: bool,
    /// The last confirmed (alerted) estimate of T_ref_target.
    pub last_alert_pose: Option<PoseDeg>,
    /// The latest window estimate.
    pub estimate: Option<SavedEstimate>,
    /// The target's clock offset as last resolved. Kept across restarts:
    /// what makes a clock run late (a driver stamping the end of the sweep,
    /// a fixed transport delay) is in the setup, not in the drive.
    pub clock: Option<ClockOffset>,
}

/// A window estimate of T_ref_target as `state.json` keeps it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SavedEstimate {
    pub pose: PoseDeg,
    /// 1-σ per DoF.
    pub std: PoseDeg,
    pub status: crate::calibrate::Status,
}

/// `state.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct DaemonState {
    /// Per pair name.
    pub pairs: BTreeMap<String, PairState>,
}

pub(super) const STATE_FILE: &str = "state.json";

/// Reads the daemon's saved state from a store directory (for `selfcal status`).
pub fn read_state(dir: &std::path::Path) -> Result<Option<DaemonState>> {
    Store::open(dir)?.read_json(STATE_FILE)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_saved_estimate_reads_back_typed_and_from_the_older_tuple() {
        use super::{PairState, SavedEstimate};
        use crate::calibrate::Status;
        let pose = crate::geometry::PoseDeg {
            x: 1.0,
            y: 2.0,
            z: 0.1,
            roll_deg: 0.2,
            pitch_deg: -0.3,
            yaw_deg: 179.0,
        };
        let st = PairState {
            estimate: Some(SavedEstimate {
                pose,
                std: pose,
                status: Status::InsufficientExcitation,
            }),
            ..PairState::default()
        };
        let json = serde_json::to_string(&st).unwrap();
        assert!(json.contains(r#""status":"insufficient_excitation""#), "{json}");
        let back: PairState = serde_json::from_str(&json).unwrap();
        assert_eq!(back.estimate, st.estimate);
        // Saved before the status was typed: [pose, σ, Debug text].
        let p = serde_json::to_string(&pose).unwrap();
        let older = format!(r#"{{"estimate": [{p}, {p}, "Converged"]}}"#);
        let back: PairState = serde_json::from_str(&older).unwrap();
        assert_eq!(back.estimate.map(|e| e.status), Some(Status::Converged));
    }
}
