//! The paper's two rooms as the fault-matrix tests fly them: the shipped scene, its
//! field planned with the default options, and seeded random starts.

use groundstation::control::{Mission, ReferenceMode};
use groundstation::field::Field;
use groundstation::plan::{plan, PlanOptions};
use groundstation::scene::{Point2, Scene};

/// A shipped room, planned.
pub struct ShippedRoom {
    pub scene: Scene,
    pub field: Field,
    /// Starts ≥ 1.2 m from the goal and ≥ 5 cm inside the meshed free space.
    pub starts: Vec<Point2>,
}

/// `scenes/<name>.toml`, planned, with `count` starts drawn with `seed`.
pub fn shipped_room(name: &str, seed: u64, count: usize) -> ShippedRoom {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenes")
        .join(format!("{name}.toml"));
    let scene = Scene::load(&path).expect("shipped scene");
    let field = plan(&scene, &PlanOptions::default()).expect("plans");
    let starts: Vec<Point2> = scene
        .random_starts(10 * count, seed, 1.2)
        .into_iter()
        .filter(|&p| field.distance_to_boundary_m(p) >= 0.05)
        .take(count)
        .collect();
    assert_eq!(starts.len(), count, "{name}: not enough starts");
    ShippedRoom {
        scene,
        field,
        starts,
    }
}

/// The scene's own mission, flown in trajectory mode.
pub fn trajectory_mission(scene: &Scene) -> Mission {
    crate::flight_support::scene_mission(scene, ReferenceMode::Trajectory)
}
