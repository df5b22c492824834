//! Scenes: one flight room (arena walls, obstacles, goal, flight parameters), loaded
//! from the TOML format of `scene-format.md` and turned into planar geometry.
//!
//! Takes a file path or TOML text; hands on a validated [`Scene`] and its free space
//! (true and inflated by `robot_radius + margin`) as `geo` polygons.

/// A point in the horizontal plane, metres in the world frame.
pub type Point2 = [f64; 2];

/// The goal region G: a disk.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Goal {
    /// Centre of the goal disk, metres.
    pub position: Point2,
    /// Radius of the goal disk, metres (default 0.1).
    pub radius_m: f64,
}

/// Distance to the true (uninflated) walls and obstacles of a room.
pub trait ClearanceMap: Send + Sync {
    /// Signed distance from `point` to the nearest true wall or obstacle, metres:
    /// positive in free space, negative inside an obstacle or outside the arena.
    fn clearance_m(&self, point: Point2) -> f64;
}
