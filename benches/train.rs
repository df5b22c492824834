//! Training step time: one batch of 8 flight-family samples (meshes of ~2–3k nodes at the
//! 0.07 m dataset edge): network forward, 8 parallel solves + adjoints, backward, and
//! inference (network + solve) of one sample. `step_batch8_flight` builds the solvers
//! for the call (as `batch_loss_and_gradients` does); `step_batch8_flight_warm` is a
//! step of `train`: warm solvers and buffers in a `TrainingSet`, plus the Adam-free
//! gradient. The dataset is generated once into `target/bench-data/flight-bench` and
//! reused.

use candle_core::DType;
use criterion::{criterion_group, criterion_main, Criterion};
use groundstation::fem::Variant;
use groundstation::learn::{
    batch_loss_and_gradients, build_dataset, score_coefficients, CoefficientNet, Dataset,
    DatasetOptions, Family, Normalisation, Split, TrainingNet, TrainingSet,
};

fn bench_training_step(c: &mut Criterion) {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench-data/flight-bench");
    let summary = build_dataset(&DatasetOptions {
        family: Family::Flight,
        split: Split::Train,
        out: Some(dir.clone()),
        geometries: 2,
        goals_per_geometry: 4,
        ..DatasetOptions::default()
    })
    .expect("dataset");
    let dataset = Dataset::load(&summary.dir).expect("load");
    let cols = dataset.feature_names().len();
    let norm = Normalisation::measure(cols, dataset.samples.iter().map(|s| s.features.as_slice()));
    let net = CoefficientNet::new(norm, 0, DType::F32).expect("net");
    let mut group = c.benchmark_group("train");
    group.sample_size(10);
    group.bench_function("step_batch8_flight", |b| {
        b.iter(|| {
            batch_loss_and_gradients(&net, &dataset.samples, Variant::Diagonal).expect("step")
        })
    });
    let fused = TrainingNet::<f32>::from_net(&net).expect("fused net");
    let mut set = TrainingSet::<f32>::new(&dataset.samples, Variant::Diagonal).expect("set");
    let batch: Vec<usize> = (0..set.len()).collect();
    group.bench_function("step_batch8_flight_warm", |b| {
        b.iter(|| set.step(&fused, &batch).expect("step"))
    });
    let s = &dataset.samples[0];
    group.bench_function("inference_network_and_solve", |b| {
        b.iter(|| {
            let (k, cc) = net.coefficients(&s.features, s.rows()).expect("forward");
            score_coefficients(s, Variant::Diagonal, 1.0, &k, &cc).expect("solve")
        })
    });
    group.finish();
}

criterion_group!(benches, bench_training_step);
criterion_main!(benches);
