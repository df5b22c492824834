//! Target speed: fast marching (unit speed and the corridor law) and the exact geodesic
//! distance on case1's configuration space, meshed at about 5k and 20k nodes.

use std::hint::black_box;
use std::path::Path;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use groundstation::mesh::{generate, Mesh, MeshOptions};
use groundstation::scene::Scene;
use groundstation::targets::{corridor_speed, exact_geodesic, fast_marching, CorridorConfig};

/// Edge lengths (metres) that give case1 about 5k and 20k nodes (as in `benches/mesh.rs`).
const MAX_EDGES_M: [f64; 2] = [0.059, 0.0296];

fn case1() -> Scene {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/case1.toml");
    match Scene::load(&path) {
        Ok(scene) => scene,
        Err(e) => panic!("{e}"),
    }
}

fn meshes(scene: &Scene) -> Vec<Mesh> {
    let space = scene.config_space();
    MAX_EDGES_M
        .iter()
        .map(|&max_edge_m| {
            let opts = MeshOptions {
                max_edge_m,
                ..MeshOptions::default()
            };
            match generate(&space, &opts) {
                Ok(mesh) => mesh,
                Err(e) => panic!("{e}"),
            }
        })
        .collect()
}

fn bench_targets(c: &mut Criterion) {
    let scene = case1();
    let space = scene.config_space();
    let mut group = c.benchmark_group("targets_case1");
    group.sample_size(10);
    for mesh in meshes(&scene) {
        let n = mesh.node_count();
        let unit = vec![1.0; n];
        let corridor = match corridor_speed(&mesh, &space, &CorridorConfig::default()) {
            Ok(s) => s,
            Err(e) => panic!("{e}"),
        };
        group.bench_with_input(BenchmarkId::new("fmm_unit", n), &mesh, |b, mesh| {
            b.iter(|| fast_marching(black_box(mesh), &unit, &scene.goal))
        });
        group.bench_with_input(BenchmarkId::new("fmm_corridor", n), &mesh, |b, mesh| {
            b.iter(|| fast_marching(black_box(mesh), &corridor, &scene.goal))
        });
        group.bench_with_input(BenchmarkId::new("exact_geodesic", n), &mesh, |b, mesh| {
            b.iter(|| exact_geodesic(black_box(&space), &scene.goal, &mesh.nodes))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_targets);
criterion_main!(benches);
