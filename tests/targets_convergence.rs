//! Fast marching converges to the exact geodesic distance as the mesh is refined.
//!
//! First-order FMM has error O(h) away from shadow boundaries, so halving h should roughly
//! halve the max and L2 errors; we assert a fitted order above 0.5 over three refinements,
//! on right-triangle meshes and on jittered meshes full of obtuse triangles (where a missing
//! or wrong obtuse-angle split shows up as an error that stops falling). The exact distance
//! is checked against hand-computed paths around a pillar corner, and the targets against
//! the properties any travel time has: no local minima off the goal, Lipschitz along edges
//! with constant 1 / min speed, and slower speed meaning later arrival.

use crate::targets_support;

use groundstation::mesh::Mesh;
use groundstation::scene::Goal;
use groundstation::targets::{
    corridor_speed, exact_geodesic, fast_marching, relative_l2, target_value, CorridorConfig,
    Objective, Shift,
};
use targets_support::{obtuse_angles, Room};

const REFINEMENTS: [usize; 4] = [12, 24, 48, 96];

/// (max error, relative L2 error) of unit-speed FMM against `exact` on one mesh.
fn fmm_errors(mesh: &Mesh, goal: &Goal, exact: &[f64]) -> (f64, f64) {
    let fmm = fast_marching(mesh, &vec![1.0; mesh.node_count()], goal).expect("fmm");
    let max = fmm
        .iter()
        .zip(exact)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    let l2 = relative_l2(mesh, &fmm, exact, Shift::None).expect("l2");
    (max, l2)
}

/// Least-squares slope of log(error) against log(1 / n).
fn fitted_order(errors: &[f64]) -> f64 {
    let xs: Vec<f64> = REFINEMENTS.iter().map(|&n| -(n as f64).ln()).collect();
    let ys: Vec<f64> = errors.iter().map(|e| e.ln()).collect();
    let mx = xs.iter().sum::<f64>() / xs.len() as f64;
    let my = ys.iter().sum::<f64>() / ys.len() as f64;
    let sxy: f64 = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum();
    let sxx: f64 = xs.iter().map(|x| (x - mx) * (x - mx)).sum();
    sxy / sxx
}

fn assert_converges(room: Room, goal: Goal, jitter: f64, reference: impl Fn(&Mesh) -> Vec<f64>) {
    let mut max_errors = Vec::new();
    let mut l2_errors = Vec::new();
    for &n in &REFINEMENTS {
        let mesh = room.mesh(n, jitter, 7 + n as u64);
        if jitter > 0.0 {
            assert!(
                obtuse_angles(&mesh) > mesh.triangles.len() / 10,
                "too few obtuse angles"
            );
        }
        let (max, l2) = fmm_errors(&mesh, &goal, &reference(&mesh));
        max_errors.push(max);
        l2_errors.push(l2);
    }
    let (max_order, l2_order) = (fitted_order(&max_errors), fitted_order(&l2_errors));
    eprintln!(
        "max errors {max_errors:?} order {max_order:.2}; L2 {l2_errors:?} order {l2_order:.2}"
    );
    assert!(
        max_order > 0.5,
        "max error order {max_order:.2}: {max_errors:?}"
    );
    assert!(
        l2_order > 0.5,
        "L2 error order {l2_order:.2}: {l2_errors:?}"
    );
    assert!(max_errors.windows(2).all(|w| w[1] < w[0]), "{max_errors:?}");
    assert!(l2_errors.windows(2).all(|w| w[1] < w[0]), "{l2_errors:?}");
}

const EMPTY: Room = Room {
    side_m: 2.0,
    pillar: None,
};
const PILLAR: Room = Room {
    side_m: 3.0,
    pillar: Some((1.0, 2.0)),
};
const EMPTY_GOAL: Goal = Goal {
    position: [0.55, 0.7],
    radius_m: 0.2,
};
const PILLAR_GOAL: Goal = Goal {
    position: [0.5, 1.4],
    radius_m: 0.15,
};

fn disk_distance(mesh: &Mesh) -> Vec<f64> {
    let c = EMPTY_GOAL.position;
    mesh.nodes
        .iter()
        .map(|p| ((p[0] - c[0]).hypot(p[1] - c[1]) - EMPTY_GOAL.radius_m).max(0.0))
        .collect()
}

#[test]
fn exact_geodesic_in_an_empty_room_is_the_distance_to_the_disk() {
    let mesh = EMPTY.mesh(10, 0.2, 3);
    let exact = exact_geodesic(&EMPTY.space(), &EMPTY_GOAL, &mesh.nodes).expect("geodesic");
    for (got, want) in exact.iter().zip(disk_distance(&mesh)) {
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
    }
}

#[test]
fn fmm_converges_in_an_empty_room_on_right_triangles() {
    assert_converges(EMPTY, EMPTY_GOAL, 0.0, disk_distance);
}

#[test]
fn fmm_converges_in_an_empty_room_on_obtuse_triangles() {
    assert_converges(EMPTY, EMPTY_GOAL, 0.2, disk_distance);
}

fn pillar_geodesic(mesh: &Mesh) -> Vec<f64> {
    exact_geodesic(&PILLAR.space(), &PILLAR_GOAL, &mesh.nodes).expect("geodesic")
}

#[test]
fn fmm_converges_behind_a_pillar_on_right_triangles() {
    assert_converges(PILLAR, PILLAR_GOAL, 0.0, pillar_geodesic);
}

#[test]
fn fmm_converges_behind_a_pillar_on_obtuse_triangles() {
    assert_converges(PILLAR, PILLAR_GOAL, 0.2, pillar_geodesic);
}

#[test]
fn exact_geodesic_wraps_around_a_pillar_corner() {
    // Room [0, 4]², pillar [1, 2]², goal disk at (0.5, 0.5) radius 0.1.
    let room = Room {
        side_m: 4.0,
        pillar: Some((1.0, 2.0)),
    };
    let goal = Goal {
        position: [0.5, 0.5],
        radius_m: 0.1,
    };
    let s = |dx: f64, dy: f64| dx.hypot(dy);
    let cases: [([f64; 2], f64); 6] = [
        // Seen directly.
        ([3.5, 0.5], 3.0),
        // Grazes the corner (1, 2) on the way: still a straight line.
        ([1.5, 3.5], s(1.0, 3.0)),
        // Behind the pillar's diagonal: around (2, 1) (or (1, 2), the same length).
        ([2.5, 2.5], s(1.5, 0.5) + s(0.5, 1.5)),
        // Right of the pillar: around (2, 1).
        ([3.0, 1.5], s(1.5, 0.5) + s(1.0, 0.5)),
        // On the pillar's top face: around (1, 2), then along the face.
        ([1.5, 2.0], s(0.5, 1.5) + 0.5),
        // Inside the goal disk.
        ([0.55, 0.5], 0.1),
    ];
    let points: Vec<[f64; 2]> = cases.iter().map(|c| c.0).collect();
    let got = exact_geodesic(&room.space(), &goal, &points).expect("geodesic");
    for ((p, centre_distance), g) in cases.iter().zip(&got) {
        let want = (centre_distance - goal.radius_m).max(0.0);
        assert!((g - want).abs() < 1e-12, "at {p:?}: got {g}, want {want}");
    }
}

#[test]
fn fmm_has_no_local_minima_and_is_lipschitz_along_edges() {
    for (room, goal) in [(EMPTY, EMPTY_GOAL), (PILLAR, PILLAR_GOAL)] {
        for seed in 0..3 {
            let mesh = room.mesh(20, 0.2, seed);
            let speed =
                corridor_speed(&mesh, &room.space(), &CorridorConfig::default()).expect("speed");
            let t = fast_marching(&mesh, &speed, &goal).expect("fmm");
            let slowest = speed.iter().copied().fold(f64::INFINITY, f64::min);
            let mut has_lower = vec![false; mesh.node_count()];
            for e in &mesh.edges {
                let (a, b) = (e[0] as usize, e[1] as usize);
                let len = (mesh.nodes[a][0] - mesh.nodes[b][0])
                    .hypot(mesh.nodes[a][1] - mesh.nodes[b][1]);
                assert!((t[a] - t[b]).abs() <= len / slowest + 1e-12, "edge {e:?}");
                has_lower[a] |= t[b] < t[a];
                has_lower[b] |= t[a] < t[b];
            }
            for (i, lower) in has_lower.iter().enumerate() {
                assert!(
                    *lower || t[i] == 0.0,
                    "node {i} is a local minimum at {}",
                    t[i]
                );
            }
        }
    }
}

#[test]
fn corridor_target_arrives_no_earlier_than_eikonal() {
    let mesh = PILLAR.mesh(40, 0.2, 11);
    let space = PILLAR.space();
    let unit = fast_marching(&mesh, &vec![1.0; mesh.node_count()], &PILLAR_GOAL).expect("fmm");
    let corridor = target_value(&mesh, &space, &PILLAR_GOAL, Objective::Corridor).expect("corr");
    let eikonal = target_value(&mesh, &space, &PILLAR_GOAL, Objective::Eikonal).expect("eik");
    for i in 0..mesh.node_count() {
        assert!(
            corridor[i] >= unit[i] - 1e-12,
            "node {i}: {} < {}",
            corridor[i],
            unit[i]
        );
        // FMM overestimates the exact distance by O(h) at most.
        assert!(
            corridor[i] >= eikonal[i] - 0.05,
            "node {i}: {} < {}",
            corridor[i],
            eikonal[i]
        );
    }
    // Walls are at speed 0.2, so a wall node far from the goal takes markedly longer.
    let far_wall = (0..mesh.node_count())
        .filter(|&i| mesh.boundary_node[i] && eikonal[i] > 2.0)
        .map(|i| corridor[i] / eikonal[i])
        .fold(f64::INFINITY, f64::min);
    eprintln!("far-wall ratio {far_wall}");
    assert!(
        far_wall > 1.05,
        "corridor / eikonal on far walls ≥ {far_wall}"
    );
}

#[test]
fn fmm_matches_the_exact_geodesic_in_case1() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/case1.toml");
    let scene = groundstation::scene::Scene::load(&path).expect("case1");
    let space = scene.config_space();
    let mesh = scene.mesh().expect("mesh");
    let exact = exact_geodesic(&space, &scene.goal, &mesh.nodes).expect("geodesic");
    let fmm = fast_marching(&mesh, &vec![1.0; mesh.node_count()], &scene.goal).expect("fmm");
    let l2 = relative_l2(&mesh, &fmm, &exact, Shift::None).expect("l2");
    let cos = groundstation::targets::policy_cosine_distance(&mesh, &fmm, &exact).expect("cos");
    eprintln!(
        "case1, {} nodes: relative L2 {l2:.4}, policy cosine distance {cos:.4}",
        mesh.node_count()
    );
    assert!(l2 < 0.03, "relative L2 {l2}");
    assert!(cos < 0.01, "policy cosine distance {cos}");
}

/// Whether the segment p–q passes through the open square (lo, hi)², by Liang–Barsky
/// clipping against the square shrunk by a hair (so grazing a face or a corner is not).
fn crosses_open_square(p: [f64; 2], q: [f64; 2], lo: f64, hi: f64) -> bool {
    let (lo, hi) = (lo + 1e-9, hi - 1e-9);
    let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
    for axis in 0..2 {
        let d = q[axis] - p[axis];
        for (num, den) in [(p[axis] - lo, -d), (hi - p[axis], d)] {
            if den == 0.0 {
                if num < 0.0 {
                    return false;
                }
            } else {
                let t = num / den;
                if den < 0.0 {
                    t0 = t0.max(t);
                } else {
                    t1 = t1.min(t);
                }
            }
        }
    }
    t0 < t1
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

    /// The geodesic distance is never below the straight-line distance to the disk, and
    /// equals it exactly where the straight line to the centre misses the pillar.
    #[test]
    fn exact_geodesic_is_euclidean_where_the_centre_is_seen_and_longer_elsewhere(
        lo in 0.5..1.5_f64,
        size in 0.2..1.2_f64,
        goal_x in 0.05..0.45_f64,
        goal_y in 0.05..2.95_f64,
        xs in proptest::collection::vec((0.0..3.0_f64, 0.0..3.0_f64), 50),
    ) {
        let hi = lo + size;
        let room = Room { side_m: 3.0, pillar: Some((lo, hi)) };
        let goal = Goal { position: [goal_x, goal_y], radius_m: 0.05 };
        let points: Vec<[f64; 2]> = xs
            .iter()
            .map(|&(x, y)| [x, y])
            .filter(|p| !(p[0] > lo && p[0] < hi && p[1] > lo && p[1] < hi))
            .collect();
        let d = exact_geodesic(&room.space(), &goal, &points).expect("geodesic");
        for (p, dp) in points.iter().zip(&d) {
            let euclid = ((p[0] - goal_x).hypot(p[1] - goal_y) - goal.radius_m).max(0.0);
            proptest::prop_assert!(*dp >= euclid - 1e-12, "{p:?}: {dp} < {euclid}");
            if !crosses_open_square(*p, goal.position, lo, hi) {
                proptest::prop_assert!((dp - euclid).abs() < 1e-9, "{p:?}: {dp} vs {euclid}");
            } else {
                proptest::prop_assert!(*dp > euclid, "{p:?}: shadowed but {dp} = {euclid}");
            }
        }
    }
}
