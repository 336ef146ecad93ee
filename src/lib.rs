//! selfcal: always-on extrinsic calibration of non-overlapping LiDARs.
pub mod error;
pub mod geometry;
pub mod odometry;
pub mod recording;
pub mod scan;
pub mod sim;
pub mod gpis;
pub mod preprocess;
