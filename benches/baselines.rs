//! Direct predictors: one training step (batch 8 of flight-family samples, meshes of
//! ~2–3k nodes, default architectures: forward, loss, backward, Adam) and one prediction
//! of V for one sample, per baseline. Shares the dataset of the `train` bench
//! (`target/bench-data/flight-bench`).

use criterion::{criterion_group, criterion_main, Criterion};
use groundstation::learn::{
    build_dataset, train_baseline, BaselineKind, BaselineModel, BaselineOptions, Dataset,
    DatasetOptions, Family, Split, ValueModel,
};

fn bench_baselines(c: &mut Criterion) {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench-data/flight-bench");
    let summary = build_dataset(&DatasetOptions {
        family: Family::Flight,
        split: Split::Train,
        out: Some(dir),
        geometries: 2,
        goals_per_geometry: 4,
        ..DatasetOptions::default()
    })
    .expect("dataset");
    let dataset = Dataset::load(&summary.dir).expect("load");
    let mut group = c.benchmark_group("baselines");
    group.sample_size(10);
    for kind in BaselineKind::ALL {
        let opts = BaselineOptions {
            kind,
            steps: 1,
            ..BaselineOptions::default()
        };
        // Preparation (wall distances, SDF grid, graphs) plus one step of batch 8.
        group.bench_function(format!("{kind}_prepare_and_step_batch8_flight"), |b| {
            b.iter(|| train_baseline(&opts, &dataset).expect("step"))
        });
        let model: BaselineModel = train_baseline(&opts, &dataset).expect("model").model;
        let sample = &dataset.samples[0];
        group.bench_function(format!("{kind}_predict_one_sample"), |b| {
            b.iter(|| model.values(sample).expect("predict"))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_baselines);
criterion_main!(benches);
