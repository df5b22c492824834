//! Mesh quality on every shipped scene and on random circle/rectangle rooms.
//!
//! The FEM Laplacian built on these meshes is an M-matrix (discrete maximum principle,
//! which the navigation function's monotone descent rests on) exactly when every
//! cotangent weight is nonnegative: interior edges locally Delaunay, boundary edges
//! with opposite angle <= 90°. The mesh must also cover the configuration space
//! exactly (area, Euler characteristic) and stay inside it (node clearance).

use std::path::PathBuf;

use geo::{Area, Euclidean, Length};
use groundstation::mesh::{generate, generate_with_space, Mesh, MeshOptions};
use groundstation::scene::{
    ClearanceMap, FlightParams, Goal, MeshParams, Obstacle, Scene, CHORD_TOLERANCE_M,
};
use proptest::prelude::*;

fn shipped_scenes() -> Vec<Scene> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenes");
    let mut paths: Vec<PathBuf> = std::fs::read_dir(&dir)
        .expect("scenes/ exists")
        .map(|e| e.expect("readable entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    paths.sort();
    assert!(paths.len() >= 5, "expected the five shipped scenes");
    paths
        .iter()
        .map(|p| Scene::load(p).unwrap_or_else(|e| panic!("{e}")))
        .collect()
}

/// Every invariant a generated mesh of `scene`'s configuration space must satisfy.
fn check_mesh(scene: &Scene, mesh: &Mesh, max_edge_m: f64, min_angle_bound_deg: f64) {
    check_mesh_of(
        scene,
        &scene.config_space(),
        mesh,
        max_edge_m,
        min_angle_bound_deg,
    );
}

/// [`check_mesh`] for a mesh that covers `space`, which the mesher may have cut down from
/// the configuration space (boundary stubs merged, hair-thin passages closed) by at most
/// 0.1 % of its area, never beyond it.
fn check_mesh_of(
    scene: &Scene,
    space: &geo::MultiPolygon<f64>,
    mesh: &Mesh,
    max_edge_m: f64,
    min_angle_bound_deg: f64,
) {
    let label = &scene.source;
    let q = mesh.quality();
    assert_eq!(q.negative_cot_edges, 0, "{label}: {q:?}");
    assert_eq!(q.encroached_boundary_edges, 0, "{label}: {q:?}");
    assert!(q.min_angle_deg >= min_angle_bound_deg, "{label}: {q:?}");
    assert!(
        q.max_angle_deg <= 180.0 - min_angle_bound_deg,
        "{label}: {q:?}"
    );

    let area: f64 = (0..mesh.triangles.len()).map(|t| mesh.area(t)).sum();
    let geo_area = space.unsigned_area();
    assert!(
        (area - geo_area).abs() <= 1e-9 * geo_area,
        "{label}: mesh area {area} vs meshed space {geo_area}"
    );
    let config_area = scene.config_space().unsigned_area();
    assert!(
        geo_area <= config_area * (1.0 + 1e-9) && geo_area >= config_area * (1.0 - 1e-3),
        "{label}: meshed space {geo_area} vs config space {config_area}"
    );

    // Euler characteristic V - E + F = sum over components of (1 - holes).
    let chi: i64 = space.0.iter().map(|p| 1 - p.interiors().len() as i64).sum();
    let v = mesh.nodes.len() as i64;
    let e = mesh.edges.len() as i64;
    let f = mesh.triangles.len() as i64;
    assert_eq!(v - e + f, chi, "{label}: wrong topology");

    let inflation = scene.inflation_m();
    for p in &mesh.nodes {
        let c = scene.clearance_m(*p);
        // Merging the bevels of an opened space may move its boundary by up to 9 µm into
        // the inflation margin (`mesh::generate`'s `Bevels`).
        assert!(
            c >= inflation - 1e-5,
            "{label}: node {p:?} has clearance {c}, below the inflation {inflation}"
        );
    }

    // Boundary: every boundary edge at most max_edge long; boundary node count between
    // perimeter / max_edge and a small multiple of it (refinement splits some).
    let perimeter: f64 = space
        .0
        .iter()
        .flat_map(|p| std::iter::once(p.exterior()).chain(p.interiors()))
        .map(|r| Euclidean.length(r))
        .sum();
    let boundary_nodes = mesh.boundary_node.iter().filter(|&&b| b).count() as f64;
    assert!(
        boundary_nodes >= perimeter / max_edge_m,
        "{label}: too few boundary nodes"
    );
    // An acute input corner (no angle floor asked for: overlapping obstacles) is a
    // wedge that refinement resolves towards its tip, splitting its sides as often as
    // the wedge is thin (an 8° wedge between a tilted box and a wall takes 9.5 nodes per
    // edge length); there only the mesher's own vertex budget bounds the count.
    assert!(
        min_angle_bound_deg == 0.0 || boundary_nodes <= 4.0 * perimeter / max_edge_m + 100.0,
        "{label}: {boundary_nodes} boundary nodes for perimeter {perimeter}"
    );
    for (edge, &b) in mesh.edges.iter().zip(&mesh.boundary_edge) {
        if b {
            let (a, c) = (mesh.nodes[edge[0] as usize], mesh.nodes[edge[1] as usize]);
            let len = (a[0] - c[0]).hypot(a[1] - c[1]);
            assert!(
                len <= max_edge_m * (1.0 + 1e-9),
                "{label}: boundary edge {len} m"
            );
        }
    }
}

#[test]
fn every_shipped_scene_meshes_with_nonnegative_cotangent_weights() {
    for scene in shipped_scenes() {
        let mesh = scene
            .mesh()
            .unwrap_or_else(|e| panic!("{}: {e}", scene.source));
        let q = mesh.quality();
        eprintln!("{}: {q:?}", scene.name);
        check_mesh(&scene, &mesh, scene.default_max_edge_m(), 20.0);
    }
}

#[test]
fn config_space_area_is_within_the_chord_tolerance_of_the_exact_area() {
    // case1: a rectangle shrunk by r, minus disjoint disks of radius 0.1524 + r.
    let case1 = shipped_scenes()
        .into_iter()
        .find(|s| s.name == "case1")
        .expect("case1 ships");
    let r = case1.inflation_m();
    let mut exact = (4.0 - 2.0 * r) * (3.0 - 2.0 * r);
    let mut perimeter = 2.0 * (4.0 - 2.0 * r + 3.0 - 2.0 * r);
    for o in &case1.obstacles {
        let Obstacle::Circle { radius_m, .. } = o else {
            panic!("case1 holds cylinders only");
        };
        exact -= std::f64::consts::PI * (radius_m + r).powi(2);
        perimeter += std::f64::consts::TAU * (radius_m + r);
    }
    let area = case1.config_space().unsigned_area();
    assert!(
        area <= exact + 1e-9,
        "config space larger than the exact one"
    );
    assert!(
        exact - area <= perimeter * CHORD_TOLERANCE_M,
        "area {area} vs exact {exact}"
    );
}

#[test]
fn refines_to_the_requested_edge_length() {
    let case1 = &shipped_scenes()[0];
    let coarse = generate(
        &case1.config_space(),
        &MeshOptions {
            max_edge_m: 0.1,
            ..MeshOptions::default()
        },
    )
    .expect("meshes");
    let fine = generate(
        &case1.config_space(),
        &MeshOptions {
            max_edge_m: 0.05,
            ..MeshOptions::default()
        },
    )
    .expect("meshes");
    // Halving the edge length roughly quadruples the node count (less where the
    // polygonized circles already force short edges).
    let ratio = fine.node_count() as f64 / coarse.node_count() as f64;
    assert!((2.5..=5.5).contains(&ratio), "node ratio {ratio}");
    check_mesh(case1, &fine, 0.05, 20.0);
}

fn random_scene(obstacles: Vec<Obstacle>) -> Scene {
    Scene {
        name: "random".into(),
        description: None,
        arena: vec![[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]],
        obstacles,
        goal: Goal {
            position: [0.0, 0.0],
            radius_m: 0.1,
        },
        flight: FlightParams::default(),
        mesh: MeshParams::default(),
        source: "random".into(),
        sha256: String::new(),
    }
}

fn obstacle() -> impl Strategy<Value = Obstacle> {
    prop_oneof![
        ((-1.1..1.1f64, -1.1..1.1f64), 0.03..0.4f64).prop_map(|((x, y), r)| Obstacle::Circle {
            center: [x, y],
            radius_m: r
        }),
        (
            (-1.1..1.1f64, -1.1..1.1f64),
            (0.05..0.8f64, 0.05..0.8f64),
            -90.0..90.0f64
        )
            .prop_map(|((x, y), (w, h), a)| Obstacle::Rectangle {
                center: [x, y],
                size_m: [w, h],
                angle_deg: a
            }),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    #[test]
    fn random_rooms_mesh_with_nonnegative_cotangent_weights(
        obstacles in prop::collection::vec(obstacle(), 1..5),
    ) {
        let scene = random_scene(obstacles);
        let space = scene.config_space();
        prop_assume!(!space.0.is_empty());
        let max_edge_m = 0.1;
        let opts = MeshOptions { max_edge_m, ..MeshOptions::default() };
        let (mesh, meshed) = generate_with_space(&space, &opts)
            .unwrap_or_else(|e| panic!("{scene:?}: {e}"));
        // Overlapping obstacles leave acute input corners, so no angle floor here.
        check_mesh_of(&scene, &meshed, &mesh, max_edge_m, 0.0);
    }
}

/// Meshes `scene` at 0.1 m and runs every mesh check (no angle floor: the rooms the
/// property found have acute input corners); true when the space had to be opened.
fn mesh_and_check_at_a_tenth(scene: &Scene) -> bool {
    let space = scene.config_space();
    let max_edge_m = 0.1;
    let opts = MeshOptions {
        max_edge_m,
        ..MeshOptions::default()
    };
    let (mesh, meshed) = generate_with_space(&space, &opts).unwrap_or_else(|e| panic!("{e}"));
    check_mesh_of(scene, &meshed, &mesh, max_edge_m, 0.0);
    matches!(meshed, std::borrow::Cow::Owned(_))
}

#[test]
fn a_corner_that_almost_touches_a_wall_is_parted_and_the_room_meshes() {
    // Found by the property above (2026-12-18): near (0.89975, −0.27228) an inflated
    // rectangle's corner comes within 2e-9 m of the inflated wall, and the boundary edges
    // there stay encroached however often they are split, also after a mitred opening
    // (which grows the corner back into the pinch); the round opening parts them.
    let scene = random_scene(vec![
        Obstacle::Circle {
            center: [0.7342567343861928, 0.828617602417662],
            radius_m: 0.18318240504762234,
        },
        Obstacle::Rectangle {
            center: [0.4561331090050717, -0.20889090623095757],
            size_m: [0.6754398290963485, 0.5408533112590727],
            angle_deg: 4.0877064278762285,
        },
        Obstacle::Rectangle {
            center: [0.27625997812473, -0.8000339614503341],
            size_m: [0.4974179317021381, 0.07549630112297032],
            angle_deg: -50.773381003175146,
        },
    ]);
    mesh_and_check_at_a_tenth(&scene);
}

#[test]
fn a_thin_wedge_between_a_tilted_box_and_a_wall_is_resolved_along_its_sides() {
    // Found by the property above (2026-12-20): the box's long side runs at 8° to the
    // inflated floor, leaving a wedge of free space that refinement splits towards its tip.
    let scene = random_scene(vec![Obstacle::Rectangle {
        center: [0.0, -0.6862837926070101],
        size_m: [0.1420270960371911, 0.6292783105984829],
        angle_deg: 82.15557350546298,
    }]);
    mesh_and_check_at_a_tenth(&scene);
}

#[test]
fn a_circle_a_millimetre_above_the_floor_is_meshed_with_the_gap_closed() {
    // Found by the property above (2026-12-20): the inflated circle passes 1.3 mm above
    // the inflated floor, and merging the floor's stubs cut a segment across the gap.
    let scene = random_scene(vec![
        Obstacle::Circle {
            center: [0.0, -0.40386809985383504],
            radius_m: 0.39512457197955025,
        },
        Obstacle::Rectangle {
            center: [-0.6223337600019315, -0.9128557415654218],
            size_m: [0.1723887884428067, 0.2090561939240647],
            angle_deg: -49.53149418785735,
        },
    ]);
    assert!(mesh_and_check_at_a_tenth(&scene), "the gap was closed");
}
