//! Speed of the goal-independent spectral work on a room-sized mesh: the lowest 64
//! eigenpairs of the Neumann Laplacian (target ≤ 0.4 s on a 16–20k-node mesh) and the
//! full feature construction around it.

#[path = "../tests/common/mod.rs"]
mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use groundstation::eigen::{lowest_eigenpairs_on, EigenOptions};
use groundstation::factor::MeshSystem;
use groundstation::features::{FeatureOptions, GeometryFeatures};
use groundstation::scene::Goal;
use std::hint::black_box;

fn eigenpairs(c: &mut Criterion) {
    // The U-shaped 3 m room with 2 cm cells: about 17.5k nodes.
    let mesh = common::u_room(0.02);
    let system = MeshSystem::new(&mesh).expect("analysis");
    let opts = EigenOptions::default();
    let mut group = c.benchmark_group("eigen");
    group.sample_size(10);
    group.bench_function(format!("lowest_64_of_{}_nodes", mesh.node_count()), |b| {
        b.iter(|| lowest_eigenpairs_on(black_box(&system), 64, &opts).expect("eigen solve"))
    });
    group.finish();
}

fn features(c: &mut Criterion) {
    let mesh = common::u_room(0.02);
    let opts = FeatureOptions::default();
    let mut group = c.benchmark_group("features");
    group.sample_size(10);
    let n = mesh.node_count();
    // Cold: assembly, the one symbolic analysis, eigenpairs, depth, goal factor.
    group.bench_function(format!("geometry_of_{n}_nodes"), |b| {
        b.iter(|| GeometryFeatures::compute(&mesh, &opts).expect("features"))
    });
    let geometry = GeometryFeatures::compute(&mesh, &opts).expect("features");
    let goal = Goal {
        position: [2.5, 2.5],
        radius_m: 0.1,
    };
    group.bench_function(format!("with_goal_on_{n}_nodes"), |b| {
        b.iter(|| {
            geometry
                .with_goal(&mesh, black_box(&goal))
                .expect("features")
        })
    });
    group.finish();
}

criterion_group!(benches, eigenpairs, features);
criterion_main!(benches);
