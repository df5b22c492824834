//! Navigation fields: the planner's product that flight consumes.
//!
//! Holds V = −log z and the policy u on a mesh, answers point queries.

/// The answer to a field query at a point of the plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FieldQuery {
    /// The point lies in the meshed free space.
    Inside {
        /// Navigation function V (0 at the goal, grows away from it), dimensionless.
        value: f64,
        /// ∇V, per metre.
        grad_value: [f64; 2],
        /// Policy u = −K ∇V, m/s for unit gain; points towards the goal.
        policy: [f64; 2],
    },
    /// The point lies outside the meshed (inflated) free space.
    Outside {
        /// Euclidean distance to the meshed free space, metres.
        distance_m: f64,
    },
}

/// Anything that answers navigation queries in the plane: a planned [`crate::field`]
/// artifact in flight, or an analytic field in tests.
pub trait NavigationField: Send + Sync {
    /// Evaluates the field at `point` (metres, world frame).
    fn query(&self, point: [f64; 2]) -> FieldQuery;
}
