//! `groundstation`: flies Crazyflie quadrotors through cluttered rooms with Neural
//! Navigation Functions (Neural-NF).
//!
//! A value travels scene → mesh → fem → features → model → solve → field at planning
//! time, and mocap → control → link at flight time, with `sim` standing in for the
//! outside world. Each stage is a module named after it; see the README ("Where the code is") and docs/architecture.md for the map.

// The planning stages live in `groundstation-core` (crates/core, compiled at opt-level 3
// in every profile); they are re-exported here under their own names.
pub use groundstation_core::{
    eigen, factor, features, fem, field, grid, mesh, model, plan, scene, solve, targets, Choice,
};

pub mod bus;
pub mod cli;
pub mod control;
pub mod daemon;
#[cfg(feature = "learn")]
pub mod learn;
pub mod link;
pub mod mocap;
pub mod plot;
pub mod record;
pub mod sim;
pub mod swarm;
