//! Planar hand-eye calibration (gpis-digest §7): time-aligned motion pairs
//! of two sensors, a closed-form start, a robust weighted
//! Levenberg–Marquardt refinement of X = (x, y, yaw) in A X = X B, and the
//! excitation metrics that say which DoF the data determined.

pub mod clock;
pub mod drift;
pub mod pairs;
pub mod sequential;
pub mod solve;

pub use pairs::{motion_pairs, MotionPair, PairConfig, PairStats, TrajSample};
pub use solve::{inflated_to, solve, Excitation, HandEyeConfig, HandEyeSolution};
