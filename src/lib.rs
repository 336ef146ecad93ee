//! selfcal: always-on extrinsic calibration of non-overlapping LiDARs.
pub mod calibrate;
pub mod config;
pub mod error;
pub mod eval;
pub mod geometry;
pub mod gpis;
pub mod handeye;
pub mod icp;
pub mod monitor;
pub mod odometry;
pub mod preprocess;
pub mod recording;
pub mod refine;
pub mod scan;
pub mod sim;
pub mod track;
pub mod vertical;
