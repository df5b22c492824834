//! The goal is the goal region, also where the policy's sink sits off the goal point:
//! rooms whose goal is off-centre in a narrow corridor between two long blocks (the
//! corridor 0.5–0.7 m wide, the goal 0.2–0.3 m from one wall, as in a city street) are
//! planned with the `rooms` model at the paper's temperature (`models/rooms-t1`: at 1 m
//! its sinks sit off the goal point; the default, at 0.05 m, puts them within the arrival
//! distance of it) and flown in the lock-step SITL in both reference modes from starts on
//! both sides of the corridor and inside it. Every flight must end with the summary saying
//! it reached the goal, its goal error within the goal disk, no crash and no failsafe. In
//! the narrowest corridor the sink sits about 6 cm off the goal point, inside the disk: a
//! reactive vehicle that waited to come within the 3 cm arrival distance of the goal point
//! hovered at the sink until the flight timed out.

use crate::flight_support;

use flight_support::{faulty_sim, fly_starts, report_and_check};
use groundstation::control::ReferenceMode;
use groundstation::daemon::{FlightPlan, FlightSummary};
use groundstation::field::{EquilibriumKind, Field};
use groundstation::plan::{plan_with, ModelChoice, PlanOptions};
use groundstation::scene::{ClearanceMap, FlightParams, Goal, MeshParams, Obstacle, Point2, Scene};

/// Half-extents of the arena, m: the corridor joins an open bay at each end.
const ARENA_M: [f64; 2] = [2.0, 1.2];
/// Length of the corridor (and of the two blocks that make it), m.
const CORRIDOR_LENGTH_M: f64 = 2.0;

/// A room whose corridor runs along x through the arena's middle, `width_m` wide between
/// two blocks that reach through the arena's top and bottom walls, with the goal at
/// `goal_x_m` along it and `from_bottom_m` above the corridor's bottom wall.
fn corridor_room(name: &str, width_m: f64, goal_x_m: f64, from_bottom_m: f64) -> Scene {
    let [ax, ay] = ARENA_M;
    let block_height_m = ay + 0.2 - 0.5 * width_m;
    let block = |sign: f64| Obstacle::Rectangle {
        center: [0.0, sign * (0.5 * width_m + 0.5 * block_height_m)],
        size_m: [CORRIDOR_LENGTH_M, block_height_m],
        angle_deg: 0.0,
    };
    Scene {
        name: name.into(),
        description: None,
        arena: vec![[-ax, -ay], [ax, -ay], [ax, ay], [-ax, ay]],
        obstacles: vec![block(-1.0), block(1.0)],
        goal: Goal {
            position: [goal_x_m, -0.5 * width_m + from_bottom_m],
            radius_m: 0.1,
        },
        flight: FlightParams::default(),
        mesh: MeshParams::default(),
        source: name.into(),
        sha256: String::new(),
    }
}

/// Starts in the two bays and inside the corridor, ≥ 0.05 m clear of the inflated
/// walls and ≥ 0.4 m from the goal.
fn starts(scene: &Scene, field: &Field) -> Vec<Point2> {
    let g = scene.goal.position;
    [
        [-1.6, 0.8],
        [-1.5, -0.7],
        [1.6, 0.6],
        [1.5, -0.8],
        [g[0] - 0.6, 0.0],
        [g[0] + 0.7, 0.05],
    ]
    .into_iter()
    .filter(|&p| {
        field.distance_to_boundary_m(p) >= 0.05
            && (p[0] - g[0]).hypot(p[1] - g[1]) >= 0.4
            && scene.clearance_m(p) >= scene.inflation_m() + 0.05
    })
    .collect()
}

/// How far the policy's sink in the goal disk sits from the goal point, m.
fn sink_offset_m(scene: &Scene, field: &Field) -> f64 {
    let g = scene.goal.position;
    field
        .policy_equilibria()
        .iter()
        .filter(|e| e.kind == EquilibriumKind::Sink && e.in_goal)
        .map(|e| (e.position_m[0] - g[0]).hypot(e.position_m[1] - g[1]))
        .fold(f64::NAN, f64::min)
}

/// Plans `scene` with the shipped model and flies it from every start in both modes;
/// returns the sink's offset from the goal point.
fn plan_and_fly(scene: &Scene, seed: u64) -> f64 {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/rooms-t1.safetensors");
    let model = ModelChoice::File(path).load().expect("the 1 m rooms model");
    let (field, _) =
        plan_with(scene, &PlanOptions::default(), model.as_ref(), &mut |_| {}).expect("plans");
    assert!(field.provenance().model_id.starts_with("neural-nf:"));
    let offset_m = sink_offset_m(scene, &field);
    let starts = starts(scene, &field);
    assert!(starts.len() >= 5, "{}: starts {starts:?}", scene.name);
    println!(
        "{}: the policy's sink sits {offset_m:.4} m from the goal point; {} starts",
        scene.name,
        starts.len()
    );
    for mode in [ReferenceMode::Trajectory, ReferenceMode::Reactive] {
        let mission = flight_support::scene_mission(scene, mode);
        let flights: Vec<FlightSummary> = fly_starts(&field, scene, &starts, |start, i| {
            let mut plan = FlightPlan::new(mission, start);
            plan.sim = faulty_sim(start, seed * 1000 + i as u64);
            plan.max_duration_s = 60.0;
            plan
        });
        let name = format!("{}, {mode}", scene.name);
        report_and_check(&name, &flights);
        for (i, f) in flights.iter().enumerate() {
            assert!(
                f.goal_error_m <= scene.goal.radius_m,
                "{name} flight {i} from {:?} ended outside the goal disk:\n{f}",
                starts[i]
            );
        }
    }
    offset_m
}

#[test]
fn flights_to_off_centre_goals_in_narrow_corridors_arrive_in_both_modes() {
    let rooms = [
        corridor_room("corridor-0.7", 0.7, 0.0, 0.3),
        corridor_room("corridor-0.6", 0.6, 0.6, 0.35),
        corridor_room("corridor-0.5", 0.5, -0.4, 0.2),
    ];
    let offsets: Vec<f64> = rooms
        .iter()
        .enumerate()
        .map(|(i, scene)| plan_and_fly(scene, 40 + i as u64))
        .collect();
    // The rooms are the case in point only where some sink sits off the goal point by
    // more than the reactive mode's arrival distance (it would hover there for ever).
    let arrival_m = groundstation::control::PhaseConfig::default().arrival_m;
    assert!(
        offsets.iter().any(|&d| d > arrival_m),
        "no room puts the sink off the goal point: {offsets:?}"
    );
}
