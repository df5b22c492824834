//! Scenes: one flight room (arena walls, obstacles, goal, flight parameters), loaded
//! from the TOML format of `scene-format.md` and turned into planar geometry.
//!
//! Takes a file path or TOML text; hands on a validated [`Scene`] and its free space
//! (true and inflated by `robot_radius + margin`) as `geo` polygons, the exact
//! clearance to the true walls ([`ClearanceMap`]) and seeded random start positions.
//!
//! Curved boundaries (circles, the rounded corners of inflated polygons) become
//! polygons whose vertices lie on or outside the true curve, at most
//! [`CHORD_TOLERANCE_M`] from it: an obstacle polygon always covers the obstacle, so the
//! configuration space is never larger than the true one.

mod geometry;
pub(crate) mod loader;

use std::path::Path;

use geo::{BoundingRect, Contains};
use rand::{Rng, SeedableRng};
use thiserror::Error;

pub(crate) use geometry::segment_parameter;
pub use geometry::CHORD_TOLERANCE_M;
pub use loader::toml_error_position;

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

/// Default goal radius, metres (`goal.radius`).
pub const DEFAULT_GOAL_RADIUS_M: f64 = 0.1;
/// Default flight height, metres (`flight.height`).
pub const DEFAULT_HEIGHT_M: f64 = 1.0;
/// Default speed limit, m/s (`flight.max_speed`).
pub const DEFAULT_MAX_SPEED_M_S: f64 = 0.5;
/// Default robot radius, metres (`flight.robot_radius`): a Crazyflie 2.x, rotor tip
/// to centre, as `scene-format.md` gives it.
pub const DEFAULT_ROBOT_RADIUS_M: f64 = 0.05;
/// Default extra clearance kept from every wall, metres (`flight.margin`).
pub const DEFAULT_MARGIN_M: f64 = 0.05;
/// The scenes shipped in `scenes/` (`--scene NAME` finds them by these names): the
/// paper's two flight rooms, three rooms of its training distribution, and four rooms
/// for zero-shot evaluation that no shipped model was trained on.
pub const SHIPPED_SCENES: [&str; 9] = [
    "case1",
    "case2",
    "train-circle-rect-1",
    "train-circle-rect-2",
    "train-circle-rect-3",
    "forest",
    "u-trap",
    "door",
    "slalom",
];

/// The source name of a file the binary carries (a shipped scene or swarm): `NAME
/// (shipped)`, as records and errors show it.
pub fn shipped_source(name: &str) -> String {
    format!("{name}{SHIPPED_SUFFIX}")
}

/// The name in a [`shipped_source`], or `None` for a file's path.
pub fn shipped_name(source: &str) -> Option<&str> {
    source.strip_suffix(SHIPPED_SUFFIX)
}

const SHIPPED_SUFFIX: &str = " (shipped)";

/// The text of each of [`SHIPPED_SCENES`], compiled into the binary so that a copy of it
/// away from its source tree still finds them by name.
pub fn shipped_scene_text(name: &str) -> Option<&'static str> {
    Some(match name {
        "case1" => include_str!("../../../scenes/case1.toml"),
        "case2" => include_str!("../../../scenes/case2.toml"),
        "train-circle-rect-1" => include_str!("../../../scenes/train-circle-rect-1.toml"),
        "train-circle-rect-2" => include_str!("../../../scenes/train-circle-rect-2.toml"),
        "train-circle-rect-3" => include_str!("../../../scenes/train-circle-rect-3.toml"),
        "forest" => include_str!("../../../scenes/forest.toml"),
        "u-trap" => include_str!("../../../scenes/u-trap.toml"),
        "door" => include_str!("../../../scenes/door.toml"),
        "slalom" => include_str!("../../../scenes/slalom.toml"),
        _ => return None,
    })
}

/// One flight room, validated: every rule of `scene-format.md` holds.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Scene {
    /// Scene name, `[a-z0-9_-]+`.
    pub name: String,
    /// Free text.
    pub description: Option<String>,
    /// The outer wall, a simple polygon of either winding, metres.
    pub arena: Vec<Point2>,
    /// True (uninflated) obstacles; they may overlap each other and the wall.
    pub obstacles: Vec<Obstacle>,
    /// The goal disk.
    pub goal: Goal,
    /// How to fly.
    pub flight: FlightParams,
    /// Meshing parameters.
    pub mesh: MeshParams,
    /// Where the scene came from: a file path or a label.
    pub source: String,
    /// SHA-256 of the scene file's bytes, lower-case hex.
    pub sha256: String,
}

/// An obstacle as seen from above (a vertical prism through the flight height).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Obstacle {
    /// A vertical cylinder.
    Circle {
        /// Centre, metres.
        center: Point2,
        /// Radius, metres (> 0).
        radius_m: f64,
    },
    /// A rectangle rotated counter-clockwise about its centre.
    Rectangle {
        /// Centre, metres.
        center: Point2,
        /// Width along x and height along y before rotation, metres (> 0).
        size_m: [f64; 2],
        /// Counter-clockwise rotation, degrees (default 0).
        angle_deg: f64,
    },
    /// A simple polygon of either winding.
    Polygon {
        /// Corners, metres (>= 3).
        points: Vec<Point2>,
    },
}

/// How to fly a scene (`[flight]`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FlightParams {
    /// Start position, metres; default none (then `fly` needs `--start` or the mocap pose).
    pub start: Option<Point2>,
    /// Flight height, metres; default [`DEFAULT_HEIGHT_M`] (1.0).
    pub height_m: f64,
    /// Speed limit, m/s; default [`DEFAULT_MAX_SPEED_M_S`] (0.5).
    pub max_speed_m_s: f64,
    /// Robot radius, metres; default [`DEFAULT_ROBOT_RADIUS_M`] (0.05).
    pub robot_radius_m: f64,
    /// Extra clearance kept from every wall, metres; default [`DEFAULT_MARGIN_M`] (0.05).
    pub margin_m: f64,
}

impl Default for FlightParams {
    fn default() -> Self {
        Self {
            start: None,
            height_m: DEFAULT_HEIGHT_M,
            max_speed_m_s: DEFAULT_MAX_SPEED_M_S,
            robot_radius_m: DEFAULT_ROBOT_RADIUS_M,
            margin_m: DEFAULT_MARGIN_M,
        }
    }
}

/// Meshing parameters (`[mesh]`).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MeshParams {
    /// Target longest edge, metres; default none: [`Scene::default_max_edge_m`] decides.
    pub max_edge_m: Option<f64>,
}

/// A scene that could not be read or breaks a rule of `scene-format.md`.
///
/// Every variant displays as one line that starts with the file (or label).
#[derive(Debug, Error)]
pub enum SceneError {
    /// The file could not be read.
    #[error("{file}: cannot read: {source}")]
    Io {
        /// The path.
        file: String,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The text is not TOML.
    #[error("{file}: line {line}, column {column}: {reason}")]
    Syntax {
        /// The path or label.
        file: String,
        /// 1-based line of the fault.
        line: usize,
        /// 1-based column of the fault.
        column: usize,
        /// What the TOML parser said.
        reason: String,
    },
    /// A key breaks a rule.
    #[error("{file}: {key}: {reason}")]
    Invalid {
        /// The path or label.
        file: String,
        /// The key, as a path such as `obstacles[2].radius` or `goal.position`.
        key: String,
        /// Why it is rejected.
        reason: String,
    },
}

impl SceneError {
    /// The key path of an [`SceneError::Invalid`] error.
    pub fn key(&self) -> Option<&str> {
        match self {
            Self::Invalid { key, .. } => Some(key),
            _ => None,
        }
    }
}

/// Shortest edge default for [`Scene::default_max_edge_m`], metres.
pub const MIN_DEFAULT_MAX_EDGE_M: f64 = 0.01;
/// Longest edge default for [`Scene::default_max_edge_m`], metres.
pub const MAX_DEFAULT_MAX_EDGE_M: f64 = 0.25;
/// [`Scene::default_max_edge_m`] is the arena's bounding-box diagonal over this.
pub const DEFAULT_EDGES_PER_DIAGONAL: f64 = 100.0;

impl Scene {
    /// Reads and validates a scene file.
    pub fn load(path: &Path) -> Result<Scene, SceneError> {
        let file = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| SceneError::Io {
            file: file.clone(),
            source,
        })?;
        let text = String::from_utf8(bytes).map_err(|e| SceneError::Syntax {
            file: file.clone(),
            line: 1,
            column: 1,
            reason: format!("not UTF-8: {e}"),
        })?;
        Self::from_toml_str(&text, &file)
    }

    /// Parses and validates scene text; `source` names it in errors and in [`Scene::source`].
    pub fn from_toml_str(text: &str, source: &str) -> Result<Scene, SceneError> {
        let scene = loader::parse(text, source)?;
        scene.validate()?;
        Ok(scene)
    }

    /// The shipped scene `name` ([`SHIPPED_SCENES`]) from the text compiled into the
    /// binary; `None` for any other name. Its [`Scene::source`] is `NAME (shipped)`.
    pub fn shipped(name: &str) -> Option<Result<Scene, SceneError>> {
        shipped_scene_text(name).map(|text| Self::from_toml_str(text, &shipped_source(name)))
    }

    /// Checks every rule of `scene-format.md` that is not about the TOML keys
    /// themselves; errors name [`Scene::source`] and the TOML key.
    pub fn validate(&self) -> Result<(), SceneError> {
        loader::validate(self)
    }

    /// How far walls and obstacles are grown for planning: `robot_radius + margin`, metres.
    pub fn inflation_m(&self) -> f64 {
        self.flight.robot_radius_m + self.flight.margin_m
    }

    /// The true free space: the arena minus the union of the obstacles.
    pub fn free_space(&self) -> geo::MultiPolygon<f64> {
        geometry::free_space(self)
    }

    /// The configuration space the planner meshes: the arena shrunk and every obstacle
    /// grown by [`Scene::inflation_m`] (curves within [`CHORD_TOLERANCE_M`], never
    /// under-covering an obstacle).
    pub fn config_space(&self) -> geo::MultiPolygon<f64> {
        geometry::config_space(self)
    }

    /// The default target edge length, metres: `mesh.max_edge` when the file gives it,
    /// else the arena's bounding-box diagonal / [`DEFAULT_EDGES_PER_DIAGONAL`], clamped
    /// to [[`MIN_DEFAULT_MAX_EDGE_M`], [`MAX_DEFAULT_MAX_EDGE_M`]] (0.05 m for a 4 m × 3 m arena).
    pub fn default_max_edge_m(&self) -> f64 {
        if let Some(h) = self.mesh.max_edge_m {
            return h;
        }
        let (lo, hi) = geometry::bounds(&self.arena);
        let diagonal = (hi[0] - lo[0]).hypot(hi[1] - lo[1]);
        (diagonal / DEFAULT_EDGES_PER_DIAGONAL)
            .clamp(MIN_DEFAULT_MAX_EDGE_M, MAX_DEFAULT_MAX_EDGE_M)
    }

    /// Meshes the configuration space at [`Scene::default_max_edge_m`] with the default
    /// angle bound of [`crate::mesh::MeshOptions`].
    pub fn mesh(&self) -> Result<crate::mesh::Mesh, crate::mesh::MeshError> {
        let opts = crate::mesh::MeshOptions {
            max_edge_m: self.default_max_edge_m(),
            ..crate::mesh::MeshOptions::default()
        };
        crate::mesh::generate(&self.config_space(), &opts)
    }

    /// `count` start positions drawn uniformly (seeded, ChaCha8) from the part of the
    /// configuration space that holds the goal, each with clearance >= [`Scene::inflation_m`]
    /// and at least `min_goal_distance_m` from the goal centre.
    ///
    /// Returns fewer than `count` only when 1000 draws per start find nothing (a region
    /// too small or too close to the goal).
    pub fn random_starts(&self, count: usize, seed: u64, min_goal_distance_m: f64) -> Vec<Point2> {
        let space = self.config_space();
        let goal = geo::Point::new(self.goal.position[0], self.goal.position[1]);
        let Some(part) = space.0.iter().find(|p| p.contains(&goal)) else {
            return Vec::new();
        };
        let Some(rect) = part.bounding_rect() else {
            return Vec::new();
        };
        let inflation = self.inflation_m();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut starts = Vec::with_capacity(count);
        let max_draws = count.saturating_mul(1000);
        for _ in 0..max_draws {
            if starts.len() == count {
                break;
            }
            let p = [
                rng.random_range(rect.min().x..=rect.max().x),
                rng.random_range(rect.min().y..=rect.max().y),
            ];
            let far = (p[0] - goal.x()).hypot(p[1] - goal.y()) >= min_goal_distance_m;
            if far
                && part.contains(&geo::Point::new(p[0], p[1]))
                && self.clearance_m(p) >= inflation
            {
                starts.push(p);
            }
        }
        starts
    }

    /// A copy moved rigidly: every coordinate p ↦ R(angle) p + translation, rectangles
    /// turned by the same angle. `source` gains a note; `sha256` still names the file
    /// this scene came from.
    pub fn transformed(&self, angle_rad: f64, translation: [f64; 2]) -> Scene {
        let (s, c) = angle_rad.sin_cos();
        let map = |p: Point2| -> Point2 {
            [
                c * p[0] - s * p[1] + translation[0],
                s * p[0] + c * p[1] + translation[1],
            ]
        };
        let mut out = self.clone();
        out.arena = self.arena.iter().map(|&p| map(p)).collect();
        for obstacle in &mut out.obstacles {
            match obstacle {
                Obstacle::Circle { center, .. } => *center = map(*center),
                Obstacle::Rectangle {
                    center, angle_deg, ..
                } => {
                    *center = map(*center);
                    *angle_deg += angle_rad.to_degrees();
                }
                Obstacle::Polygon { points } => {
                    for p in points.iter_mut() {
                        *p = map(*p);
                    }
                }
            }
        }
        out.goal.position = map(self.goal.position);
        out.flight.start = self.flight.start.map(map);
        out.source = format!(
            "{} (rotated {angle_rad} rad, moved by [{}, {}] m)",
            self.source, translation[0], translation[1]
        );
        out
    }
}

impl ClearanceMap for Scene {
    fn clearance_m(&self, point: Point2) -> f64 {
        geometry::clearance(self, point)
    }
}

#[cfg(test)]
mod tests {
    //! Seeded starts must be reproducible and obey their constraints; a rigid motion
    //! must carry the whole scene (clearance is invariant under it).

    use super::*;
    use geo::Area;

    fn case1() -> Scene {
        Scene::shipped("case1")
            .expect("case1 ships")
            .expect("valid")
    }

    #[test]
    fn random_starts_are_seeded_and_obey_their_constraints() {
        let scene = case1();
        let starts = scene.random_starts(40, 7, 1.0);
        assert_eq!(starts.len(), 40);
        assert_eq!(starts, scene.random_starts(40, 7, 1.0));
        assert_ne!(starts, scene.random_starts(40, 8, 1.0));
        let space = scene.config_space();
        let goal = geo::Point::new(scene.goal.position[0], scene.goal.position[1]);
        let part = space
            .0
            .iter()
            .find(|p| p.contains(&goal))
            .expect("goal part");
        for p in &starts {
            assert!(scene.clearance_m(*p) >= scene.inflation_m());
            assert!((p[0] - goal.x()).hypot(p[1] - goal.y()) >= 1.0);
            assert!(part.contains(&geo::Point::new(p[0], p[1])));
        }
    }

    #[test]
    fn random_starts_gives_up_when_nothing_is_far_enough() {
        assert!(case1().random_starts(3, 1, 100.0).is_empty());
    }

    #[test]
    fn default_edge_is_a_hundredth_of_the_arena_diagonal() {
        let scene = case1();
        assert!((scene.default_max_edge_m() - 0.05).abs() < 1e-12);
        let mut fixed = scene.clone();
        fixed.mesh.max_edge_m = Some(0.03);
        assert_eq!(fixed.default_max_edge_m(), 0.03);
    }

    #[test]
    fn transformed_scene_moves_every_coordinate_rigidly() {
        for name in ["case2", "train-circle-rect-1"] {
            let scene = Scene::shipped(name).expect("ships").expect("valid");
            let (angle, shift) = (0.7, [3.0, -1.5]);
            let moved = scene.transformed(angle, shift);
            moved.validate().expect("still valid");
            let (s, c) = f64::sin_cos(angle);
            for p in scene.random_starts(30, 3, 0.0) {
                let q = [
                    c * p[0] - s * p[1] + shift[0],
                    s * p[0] + c * p[1] + shift[1],
                ];
                assert!((scene.clearance_m(p) - moved.clearance_m(q)).abs() < 1e-12);
            }
            let (a, b) = (
                scene.config_space().unsigned_area(),
                moved.config_space().unsigned_area(),
            );
            assert!((a - b).abs() < 1e-3 * a, "{name}: area {a} vs {b}");
        }
    }
}
