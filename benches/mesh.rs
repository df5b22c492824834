//! Meshing speed: `mesh::generate` on case1's configuration space at edge lengths
//! giving about 5k, 20k and 80k nodes, and the configuration-space construction itself.

use std::hint::black_box;
use std::path::Path;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use groundstation::mesh::{generate, MeshOptions};
use groundstation::scene::Scene;

/// Edge lengths (metres) that give case1 about 5k, 20k and 80k nodes.
const MAX_EDGES_M: [f64; 3] = [0.059, 0.0296, 0.0148];

fn case1() -> Scene {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/case1.toml");
    match Scene::load(&path) {
        Ok(scene) => scene,
        Err(e) => panic!("{e}"),
    }
}

fn bench_generate(c: &mut Criterion) {
    let scene = case1();
    let space = scene.config_space();
    let mut group = c.benchmark_group("mesh_generate_case1");
    group.sample_size(10);
    for max_edge_m in MAX_EDGES_M {
        let opts = MeshOptions {
            max_edge_m,
            ..MeshOptions::default()
        };
        let nodes = generate(&space, &opts).map_or(0, |m| m.node_count());
        let id = BenchmarkId::new(format!("max_edge_{max_edge_m}m"), format!("{nodes}_nodes"));
        group.bench_with_input(id, &opts, |b, opts| {
            b.iter(|| generate(black_box(&space), opts))
        });
    }
    group.finish();
}

fn bench_config_space(c: &mut Criterion) {
    let scene = case1();
    c.bench_function("config_space_case1", |b| {
        b.iter(|| black_box(&scene).config_space())
    });
}

criterion_group!(benches, bench_generate, bench_config_space);
criterion_main!(benches);
