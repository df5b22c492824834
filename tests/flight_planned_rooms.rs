//! The product's main job: flying the paper's two rooms and the four zero-shot rooms on
//! the fields `fly` plans for them (the shipped default model, `plan::shipped_model`),
//! from 50 random collision-free starts each, in both reference modes, under the issue's
//! fault model (mocap noise 1 mm, 10 ms latency, 5 % radio loss). Every flight must reach
//! the goal within 0.1 m, keep the drone centre at least one robot radius from every true
//! wall and obstacle, and fire no failsafe.

use crate::flight_support;

use flight_support::{faulty_sim, fly_starts, report_and_check};
use groundstation::control::ReferenceMode;
use groundstation::daemon::FlightPlan;
use groundstation::plan::{plan_with, ModelChoice, PlanOptions};
use groundstation::scene::Scene;

const STARTS: usize = 50;

fn fly_room(name: &str, seed: u64) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenes")
        .join(format!("{name}.toml"));
    let scene = Scene::load(&path).expect("shipped scene");
    let model = ModelChoice::default().load().expect("the shipped model");
    let (field, _) =
        plan_with(&scene, &PlanOptions::default(), model.as_ref(), &mut |_| {}).expect("plans");
    assert!(field.provenance().model_id.starts_with("neural-nf:"));
    // Starts at least 0.05 m clear of the inflated obstacles, 0.4 m from the goal.
    let starts: Vec<[f64; 2]> = scene
        .random_starts(4 * STARTS, seed, 0.4)
        .into_iter()
        .filter(|&p| field.distance_to_boundary_m(p) >= 0.05)
        .take(STARTS)
        .collect();
    assert_eq!(starts.len(), STARTS);
    for mode in [ReferenceMode::Trajectory, ReferenceMode::Reactive] {
        let mission = flight_support::scene_mission(&scene, mode);
        let flights = fly_starts(&field, &scene, &starts, |start, i| {
            let mut plan = FlightPlan::new(mission, start);
            plan.sim = faulty_sim(start, seed * 1000 + i as u64);
            plan.max_duration_s = 90.0;
            plan
        });
        report_and_check(&format!("{name}, {mode}"), &flights);
    }
}

#[test]
fn flies_case1_from_50_random_starts_in_both_modes() {
    fly_room("case1", 11);
}

#[test]
fn flies_case2_from_50_random_starts_in_both_modes() {
    fly_room("case2", 12);
}

#[test]
fn flies_the_forest_from_50_random_starts_in_both_modes() {
    fly_room("forest", 13);
}

#[test]
fn flies_the_u_trap_from_50_random_starts_in_both_modes() {
    fly_room("u-trap", 14);
}

#[test]
fn flies_through_the_door_from_50_random_starts_in_both_modes() {
    fly_room("door", 15);
}

#[test]
fn flies_the_slalom_from_50_random_starts_in_both_modes() {
    fly_room("slalom", 16);
}
