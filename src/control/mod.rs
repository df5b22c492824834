//! Flight control: everything between a mocap pose and a setpoint, synchronous and free of
//! I/O so the tokio daemon and the lock-step SITL runner share it unchanged.
//!
//! Takes in mocap poses ([`crate::mocap::MocapPose`], stamped with their time of
//! validity), the navigation field (`&dyn NavigationField`) and the room's true clearance
//! (`&dyn ClearanceMap`) per tick; hands on one CRTP [`crate::link::crtp::Setpoint`] per
//! tick plus everything a recorder wants to see. Inside: the [`Estimator`] (mocap →
//! position, velocity, attitude), the reference generators ([`Trajectory`],
//! [`Reactive`]), the feedback-linearizing [`Controller`] (→ thrust + body rates) and the
//! flight state machine [`Pilot`] with its failsafes.

mod config;
mod controller;
mod descent;
mod estimator;
mod flight;
#[cfg(test)]
mod flight_tests;
mod reference;

pub use config::{
    BlindFlight, ControlConfig, ControllerConfig, EstimatorConfig, FailsafeConfig, MocapConfig,
    PhaseConfig, ReferenceConfig,
};
pub use controller::{thrust_n_to_command, ControlOutput, Controller};
pub use estimator::{Estimator, PoseRejection, StateEstimate};
pub use flight::{
    EventCause, FailsafeReason, FlightEvent, FlightPhase, Mission, OperatorRequest, Pilot,
    TickInput, TickOutput,
};
pub use reference::{
    arrived_at_goal, policy_path, policy_stalls_at, Reactive, RefPoint, ReferenceMode, Trajectory,
    VelocityFilter,
};

use crate::scene::Point2;

/// What can go wrong in flight control.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlError {
    /// The configuration is invalid; the message names the key.
    #[error("control config: {0}")]
    Config(String),
    /// The reference left the planned free space.
    #[error("the field is undefined at ({:.3}, {:.3}): {distance_m:.3} m outside the planned free space", at[0], at[1])]
    LeftField {
        /// Where, m.
        at: Point2,
        /// Distance outside, m.
        distance_m: f64,
    },
    /// The policy vanishes (a critical point of the field) away from the goal.
    #[error("the policy vanishes at ({:.3}, {:.3})", at[0], at[1])]
    CriticalPoint {
        /// Where, m.
        at: Point2,
    },
    /// The integrated policy did not reach the goal.
    #[error("the policy did not reach the goal within {length_m} m (stopped at ({:.3}, {:.3}))", at[0], at[1])]
    NoConvergence {
        /// Path length tried, m.
        length_m: f64,
        /// Last point, m.
        at: Point2,
    },
}
