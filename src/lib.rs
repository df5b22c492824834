//! `groundstation`: flies Crazyflie quadrotors through cluttered rooms with Neural
//! Navigation Functions (Neural-NF).
//!
//! A value travels scene → mesh → fem → features → model → solve → field at planning
//! time, and mocap → control → link at flight time, with `sim` standing in for the
//! outside world. Each stage is a module named after it; see the README for the map.

pub mod cli;
pub mod control;
pub mod daemon;
pub mod eigen;
pub mod features;
pub mod fem;
pub mod field;
pub mod grid;
#[cfg(feature = "learn")]
pub mod learn;
pub mod link;
pub mod mesh;
pub mod mocap;
pub mod model;
pub mod plan;
pub mod plot;
pub mod record;
pub mod scene;
pub mod sim;
pub mod solve;
pub mod targets;
