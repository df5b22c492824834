//! A short training run on a tiny generated dataset must lower the loss (the gradient
//! through the solve points downhill and Adam follows it), must write a model that
//! loads back and scores the data better than the untrained start, and a run resumed
//! from its checkpoint must take the same steps as the uninterrupted one (and one with
//! other settings must be refused).

use groundstation::fem::Variant;
use groundstation::learn::{
    build_dataset, evaluate, train, Dataset, DatasetOptions, Family, NeuralModel, Split,
    TrainOptions,
};
use groundstation::targets::Objective;

fn tiny_dataset(dir: &std::path::Path) -> std::path::PathBuf {
    let out = dir.join("disk-train");
    let options = DatasetOptions {
        family: Family::Disk,
        split: Split::Train,
        out: Some(out.clone()),
        geometries: 2,
        goals_per_geometry: 2,
        max_edge_m: 0.16,
        ..DatasetOptions::default()
    };
    let summary = build_dataset(&options).expect("dataset");
    assert_eq!(summary.manifest.samples, 4);
    assert!(!summary.cached);
    // Building again with the same options finds it on disk.
    let again = build_dataset(&options).expect("dataset");
    assert!(again.cached);
    out
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn short_training_lowers_the_loss_and_resumes_exactly() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = tiny_dataset(dir.path());
    let opts = TrainOptions {
        dataset: data.clone(),
        objective: Objective::Eikonal,
        variant: Variant::Diagonal,
        steps: 100,
        batch_size: 4,
        learning_rate: 2e-3,
        seed: 3,
        checkpoint_every: 20,
        out: dir.path().join("full.safetensors"),
        progress: false,
        ..TrainOptions::default()
    };
    let report = train(&opts).expect("train");
    assert_eq!(report.losses.len(), 100);
    let (first, last) = (mean(&report.losses[..10]), mean(&report.losses[90..]));
    assert!(last < 0.5 * first, "loss went from {first} to {last}");

    // The model file scores the dataset better than an untrained net would.
    let dataset = Dataset::load(&data).expect("load");
    let model = NeuralModel::load(&opts.out).expect("model");
    assert_eq!(model.metadata().steps, 100);
    let trained = evaluate(&model, &dataset, Variant::Diagonal);
    assert!(trained.failed.is_empty(), "{:?}", trained.failed);
    let untrained = evaluate(
        &groundstation::model::UnlearnedPde {
            c: 1.0,
            ..Default::default()
        },
        &dataset,
        Variant::Diagonal,
    );
    assert!(
        trained.relative_l2_pct.mean < untrained.relative_l2_pct.mean,
        "trained {} vs untrained {}",
        trained.relative_l2_pct,
        untrained.relative_l2_pct
    );

    // Stop at 40, resume to 60: the same losses step for step as the full run.
    let half = TrainOptions {
        steps: 40,
        out: dir.path().join("half.safetensors"),
        ..opts.clone()
    };
    train(&half).expect("first half");
    let resumed = train(&TrainOptions {
        steps: 60,
        resume: true,
        ..half.clone()
    })
    .expect("second half");
    assert_eq!(resumed.steps_this_run, 20);
    assert_eq!(resumed.losses.len(), 60);
    for (a, b) in resumed.losses.iter().zip(&report.losses) {
        assert!((a - b).abs() <= 1e-4 * b.abs(), "resumed {a} vs {b}");
    }

    // A checkpoint made with other settings is refused, naming the setting.
    for (other, word) in [
        (
            TrainOptions {
                learning_rate: 1e-3,
                ..resumed_options(&half)
            },
            "learning rate",
        ),
        (
            TrainOptions {
                temperature_m: 0.05,
                ..resumed_options(&half)
            },
            "temperature",
        ),
        (
            TrainOptions {
                steps: 50,
                ..resumed_options(&half)
            },
            "past the 50",
        ),
    ] {
        let err = train(&other).expect_err("other settings");
        assert!(err.to_string().contains(word), "{err} should name {word}");
    }
}

/// `half` continued to 80 steps from its checkpoint.
fn resumed_options(half: &TrainOptions) -> TrainOptions {
    TrainOptions {
        steps: 80,
        resume: true,
        ..half.clone()
    }
}

#[test]
fn training_with_the_goal_anchor_lowers_the_raw_error_the_best_constant_leaves() {
    use groundstation::learn::{Anchor, LossWeights};
    let dir = tempfile::tempdir().expect("tmp");
    let data = tiny_dataset(dir.path());
    let dataset = Dataset::load(&data).expect("load");
    let trained = |anchor: Anchor, file: &str| {
        let opts = TrainOptions {
            dataset: data.clone(),
            objective: Objective::Eikonal,
            variant: Variant::Diagonal,
            temperature_m: 0.05,
            loss: LossWeights {
                anchor,
                ..LossWeights::default()
            },
            steps: 60,
            batch_size: 4,
            learning_rate: 2e-3,
            seed: 3,
            out: dir.path().join(file),
            progress: false,
            ..TrainOptions::default()
        };
        train(&opts).expect("train");
        let model = NeuralModel::load(&opts.out).expect("model");
        let report = evaluate(&model, &dataset, Variant::Diagonal);
        assert!(report.failed.is_empty(), "{:?}", report.failed);
        (model.metadata().loss.clone(), report)
    };
    let (best_loss, best) = trained(Anchor::BestConstant, "best.safetensors");
    let (goal_loss, goal) = trained(Anchor::Goal, "goal.safetensors");
    assert_eq!(
        best_loss, "",
        "the paper's loss is recorded as nothing extra"
    );
    assert_eq!(goal_loss, "anchor=goal");
    // Each measure is at least the shifted one (the best constant is the least error).
    for r in [&best, &goal] {
        assert!(r.relative_l2_raw_pct.mean >= r.relative_l2_pct.mean - 1e-9);
    }
    assert!(
        goal.relative_l2_raw_pct.mean < best.relative_l2_raw_pct.mean,
        "raw error: goal anchor {} vs best constant {}",
        goal.relative_l2_raw_pct,
        best.relative_l2_raw_pct
    );
}
