//! End-to-end planning, goal-only re-plans and field queries:
//! `cargo bench --profile dev --bench plan`.
//!
//! Targets (issue 12, planner core): `plan` of case1 cold ≤ 200 ms on the 2-core machine;
//! a goal-only re-plan of a planned room (`plan::Planner`) ≤ 20 ms; one field query
//! ≤ 100 ns.

use criterion::{criterion_group, criterion_main, Criterion};
use groundstation::field::NavigationField;
use groundstation::model::UnlearnedPde;
use groundstation::plan::{plan, PlanOptions, Planner};
use groundstation::scene::Goal;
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
    // The same room, a new goal each time: goal embedding, model, refactor and solve.
    let mut planner = Planner::new(&s, &PlanOptions::default(), &mut |_| {}).expect("plans");
    let goals = s.random_starts(16, 5, 0.3);
    let model = UnlearnedPde::default();
    let mut i = 0usize;
    g.bench_function("case1_goal_only_replan", |b| {
        b.iter(|| {
            i = (i + 1) % goals.len();
            let goal = Goal {
                position: goals[i],
                radius_m: s.goal.radius_m,
            };
            planner.plan(&goal, &model, &mut |_| {}).expect("re-plans")
        })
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
