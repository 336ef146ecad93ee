//! The incremental GPIS map: TPS kernel, local GPs per cell, the bounded
//! hashed cell pool, and zero-level surface extraction.

pub mod cell;
pub mod kernel;
pub mod map;
