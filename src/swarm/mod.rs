//! Several drones in one room: the swarm file (who flies, from where to where, on which
//! link and mocap object) and the separation layer that keeps them apart.
//!
//! Takes in a swarm file ([`Swarm::load`], checked against its scene) and, per tick, the
//! drones' estimates; hands on one [`crate::plan`] field per drone ([`plan_fields`]: the
//! room's goal-independent work done once, one goal solve each) and, per drone and tick, a
//! [`SeparationFilter`] the drone's [`crate::control::Pilot`] applies to its velocity
//! reference. The runners that fly them are `crate::daemon::run_swarm_lockstep` (the SITL,
//! lock-step) and `crate::daemon::fly_swarm` (real links, paced).

mod file;
mod separation;

use thiserror::Error;

pub use file::{
    is_plain_name, shipped_swarm_text, DroneSpec, PoseDelivery, RadioConfig, Swarm, SHIPPED_SWARMS,
};
pub use separation::{
    neighbours_of, project_velocity, DroneState, HalfPlane, Neighbour, SeparationConfig,
    SeparationFilter,
};

use crate::field::Field;
use crate::model::CoefficientModel;
use crate::plan::{PlanError, PlanOptions, Planner, Stage};
use crate::scene::Scene;

/// A swarm file that could not be read or breaks a rule; every variant is one line that
/// starts with the file.
#[derive(Debug, Error)]
pub enum SwarmError {
    /// The file could not be read.
    #[error("{file}: cannot read: {reason}")]
    Io {
        /// The path.
        file: String,
        /// What the OS said.
        reason: String,
    },
    /// Not TOML, an unknown key or a badly typed value.
    #[error("{file}: line {line}, column {column}: {reason}")]
    Syntax {
        /// The path.
        file: String,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// What the parser said.
        reason: String,
    },
    /// A key breaks a rule.
    #[error("{file}: {key}: {reason}")]
    Invalid {
        /// The path.
        file: String,
        /// The key, e.g. `drone[2].start` or `drone[1].name`.
        key: String,
        /// Why.
        reason: String,
    },
    /// A separation setting out of range (names the key); [`Swarm::load`] adds the file.
    #[error("{0}")]
    Config(String),
}

impl SwarmError {
    /// The key of an [`SwarmError::Invalid`] error.
    pub fn key(&self) -> Option<&str> {
        match self {
            Self::Invalid { key, .. } => Some(key),
            _ => None,
        }
    }
}

/// One field per drone of `swarm` in `scene`, on one mesh: the mesh, its operators and
/// the geometry features are computed once ([`Planner`]), then one goal solve per drone.
pub fn plan_fields(
    scene: &Scene,
    swarm: &Swarm,
    opts: &PlanOptions,
    model: &dyn CoefficientModel,
    on_stage: &mut dyn FnMut(Stage),
) -> Result<Vec<Field>, PlanError> {
    let mut planner = Planner::new(scene, opts, on_stage)?;
    swarm
        .drones
        .iter()
        .map(|d| {
            planner
                .plan(&d.goal(scene), model, on_stage)
                .map(|(f, _)| f)
        })
        .collect()
}
