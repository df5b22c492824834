//! The flown field has no sink but the goal: the policy a drone follows (the wall-projected,
//! area-averaged nodal gradient, interpolated per triangle) is affine in each triangle, so
//! `Field::policy_equilibria` finds its zeros exactly and classifies them. Checked on every
//! shipped room with the shipped model and the unlearned PDE, and on random rooms from
//! the mesher with the network's coefficients.

use groundstation::field::{EquilibriumKind, Field};
use groundstation::model::{CoefficientModel, UnlearnedPde};
use groundstation::plan::{plan_with, ModelChoice, PlanOptions};
use groundstation::scene::{ClearanceMap, Goal, Obstacle, Scene};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The sinks of `field` outside its goal disk, as positions, and the counts by kind.
fn stray_sinks(field: &Field) -> (Vec<[f64; 2]>, [usize; 4]) {
    let mut counts = [0; 4];
    let mut stray = Vec::new();
    for e in field.policy_equilibria() {
        counts[e.kind as usize] += 1;
        if e.kind == EquilibriumKind::Sink && !e.in_goal {
            stray.push(e.position_m);
        }
    }
    (stray, counts)
}

fn shipped_scenes() -> Vec<Scene> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes");
    let mut paths: Vec<_> = std::fs::read_dir(&dir)
        .expect("scenes/")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    paths.sort();
    paths
        .iter()
        .map(|p| Scene::load(p).expect("shipped scene"))
        .collect()
}

fn check(scene: &Scene, model: &dyn CoefficientModel) -> String {
    let (field, _) = plan_with(scene, &PlanOptions::default(), model, &mut |_| {}).expect("plans");
    check_field(scene, model, &field)
}

fn check_field(scene: &Scene, model: &dyn CoefficientModel, field: &Field) -> String {
    let (stray, [sinks, saddles, sources, degenerate]) = stray_sinks(field);
    assert!(
        stray.is_empty(),
        "{} ({}): sinks of the flown policy outside the goal at {stray:?}",
        scene.name,
        model.id()
    );
    // The flow ends in the goal: finding that sink shows the search sees sinks at all.
    assert!(sinks >= 1, "{}: no sink in the goal", scene.name);
    format!(
        "{}: {sinks} sink(s) in the goal, {saddles} saddle(s), {sources} source(s), {degenerate} degenerate",
        scene.name
    )
}

#[test]
fn every_shipped_room_flies_a_policy_whose_only_sinks_are_in_the_goal() {
    let model = ModelChoice::default().load().expect("the shipped model");
    for scene in shipped_scenes() {
        eprintln!("{} (shipped model)", check(&scene, model.as_ref()));
        eprintln!("{} (unlearned)", check(&scene, &UnlearnedPde::default()));
    }
}

#[test]
fn random_rooms_with_the_networks_coefficients_have_no_sink_outside_the_goal() {
    let model = ModelChoice::default().load().expect("the shipped model");
    let mut rng = ChaCha8Rng::seed_from_u64(20261220);
    let mut planned = 0;
    for room in 0..12 {
        let obstacles = (0..rng.random_range(2..6))
            .map(|_| {
                let center = [rng.random_range(-1.1..1.1), rng.random_range(-1.1..1.1)];
                if rng.random_bool(0.5) {
                    Obstacle::Circle {
                        center,
                        radius_m: rng.random_range(0.05..0.3),
                    }
                } else {
                    Obstacle::Rectangle {
                        center,
                        size_m: [rng.random_range(0.05..0.6), rng.random_range(0.05..0.6)],
                        angle_deg: rng.random_range(-90.0..90.0),
                    }
                }
            })
            .collect();
        let goal = Goal {
            position: [rng.random_range(-1.2..1.2), rng.random_range(-1.2..1.2)],
            radius_m: 0.1,
        };
        let scene = Scene {
            name: format!("random-{room}"),
            arena: vec![[-1.5, -1.5], [1.5, -1.5], [1.5, 1.5], [-1.5, 1.5]],
            obstacles,
            goal,
            ..shipped_scenes().remove(0)
        };
        // A goal inside an inflated obstacle, or obstacles that cut the room in two, are
        // refused by the planner: another room.
        if scene.clearance_m(goal.position) < scene.inflation_m() + 0.05 {
            continue;
        }
        match plan_with(&scene, &PlanOptions::default(), model.as_ref(), &mut |_| {}) {
            Ok((field, _)) => eprintln!("{}", check_field(&scene, model.as_ref(), &field)),
            Err(e) => {
                eprintln!("{}: not planned: {e}", scene.name);
                continue;
            }
        }
        planned += 1;
    }
    assert!(
        planned >= 6,
        "only {planned} random rooms had a reachable goal"
    );
}
