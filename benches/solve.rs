//! Speed of the elliptic solve on structured square meshes of about 5k, 20k and 80k
//! nodes: a cold start (assemble operators, symbolic analysis, refill, factor, solve:
//! what a new mesh costs) and a warm refactor + solve with new coefficients (what each
//! training step or replan costs), for both variants and, warm, sequential vs rayon.
//!
//! Run: `cargo bench --bench solve` (targets at 16–20k nodes: cold ≤ 20 ms,
//! warm ≤ 12 ms).

#[path = "../tests/common/mod.rs"]
mod common;

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use faer::Par;
use groundstation::fem::Variant;
use groundstation::mesh::Mesh;
use groundstation::scene::Goal;
use groundstation::solve::{GoalCondition, Solver};

fn square(nodes_per_side: usize) -> Mesh {
    let cells = nodes_per_side - 1;
    common::grid_mesh(cells, cells, 10.0 / cells as f64, true, |_| true, |p| p)
}

/// Smooth positive fields with a factor-of-e spread, shifted by `phase`.
fn fields(mesh: &Mesh, phase: f64) -> (Vec<f64>, Vec<f64>) {
    let k = mesh
        .nodes
        .iter()
        .map(|p| (0.2 + (p[0] + phase).sin() * (0.7 * p[1]).cos()).exp())
        .collect();
    let c = mesh
        .nodes
        .iter()
        .map(|p| (-0.5 + 0.5 * (0.3 * p[0] * p[1] + phase).cos()).exp())
        .collect();
    (k, c)
}

fn goal() -> GoalCondition {
    GoalCondition::Forcing {
        goal: Goal {
            position: [8.0, 8.0],
            radius_m: 0.3,
        },
    }
}

fn bench_solve(crit: &mut Criterion) {
    let mut group = crit.benchmark_group("solve");
    group.sample_size(10);
    for side in [71, 141, 283] {
        let mesh = square(side);
        let n = mesh.node_count();
        let (k0, c0) = fields(&mesh, 0.0);
        let (k1, c1) = fields(&mesh, 1.0);
        for variant in [Variant::Diagonal, Variant::Whitney] {
            group.bench_with_input(
                BenchmarkId::new(format!("cold_{variant:?}"), n),
                &mesh,
                |b, mesh| {
                    b.iter(|| {
                        let mut solver = Solver::new(mesh, variant).expect("solver");
                        black_box(solver.solve(&k0, &c0, &goal()).expect("solve"))
                    })
                },
            );
            for (par_name, par) in [("seq", Par::Seq), ("rayon", Par::rayon(0))] {
                let mut solver = Solver::new(&mesh, variant)
                    .expect("solver")
                    .with_parallelism(par);
                let mut flip = false;
                group.bench_function(
                    BenchmarkId::new(format!("warm_{variant:?}_{par_name}"), n),
                    |b| {
                        b.iter(|| {
                            flip = !flip;
                            let (k, c) = if flip { (&k0, &c0) } else { (&k1, &c1) };
                            black_box(solver.solve(k, c, &goal()).expect("solve"))
                        })
                    },
                );
            }
        }
    }
    group.finish();
}

criterion_group!(benches, bench_solve);
criterion_main!(benches);
