//! End-to-end planning and field queries: `cargo bench --bench plan`.
//!
//! Targets (issue: planner core): `plan` of case1 ≤ 1 s end to end on the 2-core
//! machine; one field query ≤ 200 ns.

use criterion::{criterion_group, criterion_main, Criterion};
use groundstation::field::NavigationField;
use groundstation::plan::{plan, PlanOptions};
use groundstation::scene::Scene;

fn case(name: &str) -> Scene {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenes")
        .join(format!("{name}.toml"));
    Scene::load(&path).expect("shipped scene")
}

fn bench_plan(c: &mut Criterion) {
    let s = case("case1");
    let mut g = c.benchmark_group("plan");
    g.sample_size(10);
    g.bench_function("case1_default", |b| {
        b.iter(|| plan(&s, &PlanOptions::default()).expect("plans"))
    });
    g.finish();
}

fn bench_query(c: &mut Criterion) {
    let s = case("case1");
    let field = plan(&s, &PlanOptions::default()).expect("plans");
    let starts = s.random_starts(1024, 3, 0.0);
    let mut i = 0usize;
    c.bench_function("field_query_case1", |b| {
        b.iter(|| {
            i = (i + 1) & 1023;
            std::hint::black_box(field.query(starts[i]))
        })
    });
}

criterion_group!(benches, bench_plan, bench_query);
criterion_main!(benches);
