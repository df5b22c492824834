//! Reproduces the shipped `models/flight.safetensors` (ignored by default: it is a long
//! run, not a check). Builds the `flight` train and test datasets, trains on the train
//! split, then scores the model on the held-out test split and zero-shot on
//! `scenes/case1.toml` and `scenes/case2.toml` (eikonal, exact geodesic targets), next to
//! the unlearned PDE (k = 1, c = 4), and writes `models/flight.report.json`.
//!
//! ```text
//! LEARN_STEPS=2000 cargo test --test main learn_ship_flight:: -- --ignored --nocapture
//! ```
//!
//! Environment: `LEARN_STEPS` (default 10000), `LEARN_GEOMETRIES` (default 32),
//! `LEARN_LR` (Adam learning rate, default 1e-4, the paper's),
//! `LEARN_RESUME=1` to continue from the checkpoint, `LEARN_EVAL_ONLY=1` to skip training.

use std::path::Path;

use groundstation::features::FeatureOptions;
use groundstation::fem::Variant;
use groundstation::learn::{
    build_dataset, evaluate, evaluate_scenes, train, Dataset, DatasetOptions, Family, NeuralModel,
    Split, TrainOptions,
};
use groundstation::model::UnlearnedPde;
use groundstation::scene::Scene;
use groundstation::targets::Objective;

fn env_usize(key: &str, default: usize) -> usize {
    std::env::var(key)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

#[test]
#[ignore = "long: trains the shipped flight model"]
fn reproduces_the_shipped_flight_model() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let steps = env_usize("LEARN_STEPS", 10_000);
    let geometries = env_usize("LEARN_GEOMETRIES", 32);
    let learning_rate: f64 = std::env::var("LEARN_LR")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(groundstation::learn::DEFAULT_LEARNING_RATE);
    let data = |split: Split, geometries: usize| {
        build_dataset(&DatasetOptions {
            family: Family::Flight,
            split,
            out: Some(root.join(format!("target/datasets/flight-{split}"))),
            geometries,
            goals_per_geometry: 4,
            ..DatasetOptions::default()
        })
        .expect("dataset")
    };
    let train_data = data(Split::Train, geometries);
    let test_data = data(Split::Test, 8);
    eprintln!(
        "train {}: {} samples, nodes {}..{} (mean {:.0}); test {}: {} samples",
        train_data.manifest.id,
        train_data.manifest.samples,
        train_data.manifest.nodes_min,
        train_data.manifest.nodes_max,
        train_data.manifest.nodes_mean,
        test_data.manifest.id,
        test_data.manifest.samples
    );
    let out = root.join("models/flight.safetensors");
    if std::env::var("LEARN_EVAL_ONLY").is_err() {
        let report = train(&TrainOptions {
            dataset: train_data.dir.clone(),
            objective: Objective::Eikonal,
            variant: Variant::Diagonal,
            steps,
            learning_rate,
            resume: std::env::var("LEARN_RESUME").is_ok(),
            out: out.clone(),
            name: Some("flight".into()),
            command: format!(
                "LEARN_STEPS={steps} LEARN_GEOMETRIES={geometries} LEARN_LR={learning_rate} cargo test --test main learn_ship_flight:: -- --ignored --nocapture"
            ),
            ..TrainOptions::default()
        })
        .expect("train");
        eprintln!(
            "trained {}: {} steps, loss {:.5} -> {:.5}, {:.0} ms/step, {} failed solves",
            report.model_id,
            report.steps,
            report.initial_loss,
            report.final_loss,
            report.step_ms,
            report.failed_solves
        );
    }
    let model = NeuralModel::load(&out).expect("model");
    let unlearned = UnlearnedPde::default();
    let test = Dataset::load(&test_data.dir).expect("test set");
    let scenes: Vec<Scene> = ["case1", "case2"]
        .iter()
        .map(|n| Scene::load(&root.join(format!("scenes/{n}.toml"))).expect("scene"))
        .collect();
    let features = FeatureOptions::default();
    let mut rows = Vec::new();
    for (name, m, variant) in [
        (
            "neural",
            &model as &dyn groundstation::model::CoefficientModel,
            model.metadata().variant,
        ),
        ("unlearned", &unlearned, Variant::Diagonal),
    ] {
        let held_out = evaluate(m, &test, variant);
        let zero_shot = evaluate_scenes(m, &scenes, None, variant, &features).expect("scenes");
        eprintln!(
            "{name} ({}): held-out flight L2 {} %, cos {} (failed {}); ",
            m.id(),
            held_out.relative_l2_pct,
            held_out.policy_cosine,
            held_out.failed.len()
        );
        for s in &zero_shot.samples {
            eprintln!(
                "  {}: {} nodes, L2 {:.2} %, cos {:.4}",
                s.label, s.nodes, s.relative_l2_pct, s.policy_cosine
            );
        }
        rows.push(serde_json::json!({
            "model": m.id(),
            "held_out": held_out,
            "zero_shot": zero_shot,
        }));
    }
    let text = serde_json::to_string_pretty(&rows).expect("json");
    std::fs::write(root.join("models/flight.report.json"), text).expect("write report");
}
