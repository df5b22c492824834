//! The planner's guarantees, checked on the planned fields of the shipped rooms.
//!
//! The paper's claims (section "Planner properties") are properties of the whole
//! pipeline, not of one stage: positivity of z and the absence of spurious minima
//! follow from the M-matrix structure of the `diagonal` system on a Delaunay mesh;
//! following −∇V must reach the goal without leaving free space; the features and
//! the solve are intrinsic, so planning a rigidly moved copy of a room on the moved
//! mesh gives the same V node by node and a policy that rotates with the room;
//! and the natural Neumann condition makes the policy tangent to walls, more so as
//! the mesh is refined.

use groundstation::field::{follow_policy, StreamlineOptions};
use groundstation::field::{Field, FieldQuery, NavigationField};
use groundstation::model::UnlearnedPde;
use groundstation::plan::{plan_on_mesh, plan_with, PlanOptions, Planner};
use groundstation::scene::{ClearanceMap, Goal, Scene};

fn scene(name: &str) -> Scene {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenes")
        .join(format!("{name}.toml"));
    Scene::load(&path).expect("shipped scene loads")
}

fn planned(scene: &Scene, opts: &PlanOptions) -> Field {
    plan_with(scene, opts, &UnlearnedPde::default(), &mut |_| {})
        .expect("plan succeeds")
        .0
}

/// Neighbour lists of a mesh, from its edges.
fn neighbours(field: &Field) -> Vec<Vec<usize>> {
    let mesh = field.mesh();
    let mut nb = vec![Vec::new(); mesh.node_count()];
    for e in &mesh.edges {
        nb[e[0] as usize].push(e[1] as usize);
        nb[e[1] as usize].push(e[0] as usize);
    }
    nb
}

#[test]
fn planned_rooms_have_no_spurious_minima() {
    for name in ["case1", "case2"] {
        let s = scene(name);
        let field = planned(&s, &PlanOptions::default());
        let v = field.value();
        let nb = neighbours(&field);
        let mut spurious = 0;
        for i in 0..v.len() {
            assert!(v[i].is_finite(), "{name}: V not finite at node {i}");
            if field.goal_node()[i] {
                continue;
            }
            if !nb[i].iter().any(|&j| v[j] < v[i]) {
                spurious += 1;
            }
        }
        assert_eq!(
            spurious, 0,
            "{name}: {spurious} non-goal nodes are local minima of V"
        );
    }
}

#[test]
fn following_the_policy_from_200_random_starts_reaches_the_goal_inside_free_space() {
    for name in ["case1", "case2"] {
        let s = scene(name);
        let field = planned(&s, &PlanOptions::default());
        let starts = s.random_starts(200, 7, 0.3);
        assert_eq!(starts.len(), 200);
        let mut worst_clearance = f64::INFINITY;
        let mut longest = 0usize;
        for (k, &start) in starts.iter().enumerate() {
            let path = follow_policy(
                &field,
                start,
                &StreamlineOptions {
                    step_m: 0.005,
                    goal: s.goal.position,
                    goal_radius_m: s.goal.radius_m,
                    max_length_m: 100.0,
                },
            )
            .points;
            let end = *path.last().expect("path has its start");
            let d = (end[0] - s.goal.position[0]).hypot(end[1] - s.goal.position[1]);
            assert!(
                d <= s.goal.radius_m + 1e-9,
                "{name}: start {k} {start:?} stopped at {end:?}, {d:.3} m from the goal"
            );
            for p in &path {
                assert!(
                    matches!(field.query(*p), FieldQuery::Inside { .. }),
                    "{name}: start {k} left the planned free space at {p:?}"
                );
                worst_clearance = worst_clearance.min(s.clearance_m(*p));
            }
            longest = longest.max(path.len());
        }
        // The inflated free space keeps robot radius + margin from every true wall;
        // allow the polygonal approximation of curved obstacles (≤ 1 mm).
        let inflation = s.flight.robot_radius_m + s.flight.margin_m;
        println!(
            "{name}: min clearance {worst_clearance:.4} m over 200 starts, longest {longest} steps"
        );
        assert!(
            worst_clearance >= inflation - 2e-3,
            "{name}: clearance {worst_clearance}"
        );
    }
}

#[test]
fn planning_a_rigidly_moved_room_moves_the_field_with_it() {
    let s = scene("case2");
    let opts = PlanOptions::default();
    let mesh = s.mesh().expect("meshes");
    let (angle, shift) = (0.7_f64, [3.0, -1.5]);
    let moved_scene = s.transformed(angle, shift);
    let moved_mesh = mesh.transformed(angle, shift);
    let model = UnlearnedPde::default();
    let (a, _) = plan_on_mesh(&s, mesh, &opts, &model, &mut |_| {}).expect("plan");
    let (b, _) = plan_on_mesh(&moved_scene, moved_mesh, &opts, &model, &mut |_| {}).expect("plan");
    let (sin, cos) = angle.sin_cos();
    let vmax = a.value().iter().copied().fold(0.0, f64::max);
    for i in 0..a.value().len() {
        let (va, vb) = (a.value()[i], b.value()[i]);
        assert!(
            (va - vb).abs() <= 1e-9 * vmax.max(1.0),
            "node {i}: V {va} vs {vb}"
        );
        let ua = a.policy_node(i);
        let ub = b.policy_node(i);
        let rotated = [cos * ua[0] - sin * ua[1], sin * ua[0] + cos * ua[1]];
        let scale = ua[0].hypot(ua[1]).max(1e-12);
        assert!(
            (rotated[0] - ub[0]).hypot(rotated[1] - ub[1]) <= 1e-7 * scale.max(1.0),
            "node {i}: policy does not rotate with the room"
        );
    }
}

/// Mean of |u·n|/|u| over boundary nodes away from corners, with n the outward
/// normal estimated from the two boundary edges at the node.
fn wall_normal_fraction(field: &Field) -> f64 {
    let mesh = field.mesh();
    let mut bnb = vec![Vec::new(); mesh.node_count()];
    for (e, &b) in mesh.edges.iter().zip(&mesh.boundary_edge) {
        if b {
            bnb[e[0] as usize].push(e[1] as usize);
            bnb[e[1] as usize].push(e[0] as usize);
        }
    }
    let (mut sum, mut count) = (0.0, 0usize);
    for (i, ring) in bnb.iter().enumerate() {
        if !mesh.boundary_node[i] || ring.len() != 2 || field.goal_node()[i] {
            continue;
        }
        let p = mesh.nodes[i];
        let (a, b) = (mesh.nodes[ring[0]], mesh.nodes[ring[1]]);
        let ta = [p[0] - a[0], p[1] - a[1]];
        let tb = [b[0] - p[0], b[1] - p[1]];
        let (la, lb) = (ta[0].hypot(ta[1]), tb[0].hypot(tb[1]));
        let cos_turn = (ta[0] * tb[0] + ta[1] * tb[1]) / (la * lb);
        if cos_turn < 0.98 {
            continue; // a corner: the normal is not defined there
        }
        let t = [ta[0] / la + tb[0] / lb, ta[1] / la + tb[1] / lb];
        let tn = t[0].hypot(t[1]);
        let n = [-t[1] / tn, t[0] / tn];
        // The discretisation's own gradient, before the wall projection flight uses.
        let g = field.grad_node()[i];
        let u = [-g[0], -g[1]];
        let un = u[0].hypot(u[1]);
        if un < 1e-12 {
            continue;
        }
        sum += (u[0] * n[0] + u[1] * n[1]).abs() / un;
        count += 1;
    }
    sum / count.max(1) as f64
}

#[test]
fn policy_is_tangent_to_walls_and_more_so_under_refinement() {
    let s = scene("case1");
    let mut fractions = Vec::new();
    for edge in [0.12, 0.06, 0.03] {
        let opts = PlanOptions {
            max_edge_m: Some(edge),
            ..PlanOptions::default()
        };
        let field = planned(&s, &opts);
        fractions.push(wall_normal_fraction(&field));
    }
    println!("mean |u·n|/|u| at walls for h = 0.12, 0.06, 0.03 m: {fractions:?}");
    assert!(fractions[2] < 0.15, "policy crosses walls: {fractions:?}");
    assert!(
        fractions[2] < fractions[0],
        "no improvement under refinement: {fractions:?}"
    );
}

#[test]
fn a_goal_only_replan_gives_the_field_a_fresh_plan_gives() {
    // The planner keeps the mesh, its factorization structure and the geometry features;
    // after plans for other goals, planning the scene's own goal again must give what a
    // plan from scratch gives, and the re-plan's report covers only its own stages.
    let s = scene("case1");
    let opts = PlanOptions::default();
    let model = UnlearnedPde::default();
    let fresh = planned(&s, &opts);
    let mut planner = Planner::new(&s, &opts, &mut |_| {}).expect("planner");
    let (first, first_report) = planner.plan(&s.goal, &model, &mut |_| {}).expect("plans");
    for position in s.random_starts(2, 11, 0.3) {
        let other = Goal {
            position,
            radius_m: s.goal.radius_m,
        };
        let (field, _) = planner.plan(&other, &model, &mut |_| {}).expect("re-plans");
        assert_eq!(field.goal().position, position);
    }
    let (again, report) = planner
        .plan(&s.goal, &model, &mut |_| {})
        .expect("re-plans");
    assert_eq!(report.mesh_ms, 0.0, "a re-plan does not mesh");
    assert!(first_report.mesh_ms > 0.0);
    for (name, f) in [("first plan", &first), ("re-plan", &again)] {
        assert_eq!(f.mesh().nodes, fresh.mesh().nodes, "{name}: same mesh");
        for (i, (a, b)) in f.value().iter().zip(fresh.value()).enumerate() {
            assert!(
                (a - b).abs() <= 1e-12 * b.abs().max(1.0),
                "{name}: V at node {i} is {a}, a fresh plan gives {b}"
            );
        }
    }
}

#[test]
fn the_model_compiled_into_the_binary_is_the_shipped_default_file() {
    let file = std::fs::read(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join(groundstation::plan::DEFAULT_MODEL_FILE),
    )
    .expect("models/rooms.safetensors");
    assert!(
        file == groundstation::plan::DEFAULT_MODEL_BYTES,
        "rebuild after retraining the default model"
    );
    let model = groundstation::plan::shipped_model().expect("parses");
    assert!(groundstation::model::CoefficientModel::id(&model).starts_with("neural-nf:rooms:"));
}
