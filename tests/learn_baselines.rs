//! The direct-predictor baselines and the result tables, on a tiny generated dataset.
//!
//! Each baseline is trained by the loss Neural-NF is trained by, so a few dozen Adam steps
//! on four samples must lower it; a model file must predict exactly what the model in
//! memory predicts; the mesh GNN only ever combines node states through mean aggregation
//! over mesh edges, so renumbering the nodes must permute its prediction and change
//! nothing else; a training cut off and continued from its checkpoint must take the
//! steps the uninterrupted one takes, and a training on several threads the steps of
//! one on a single thread; and the tables must run end to end, name every
//! row, and continue the models of a cut-off run.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use groundstation::learn::{
    build_dataset, run_tables, train_baseline, BaselineConfig, BaselineKind, BaselineModel,
    BaselineOptions, Dataset, DatasetOptions, Family, NeuralModel, Sample, Split, TableModel,
    TablesOptions, ValueModel,
};
use groundstation::mesh::Mesh;

/// Small networks, so a step takes milliseconds.
fn small() -> BaselineConfig {
    BaselineConfig {
        hidden_width: 32,
        hidden_layers: 2,
        latent_width: 16,
        message_rounds: 2,
        sdf_grid: 8,
    }
}

/// The tiny disk splits, built once per test binary (and cached across runs) under
/// cargo's per-target temporary directory.
fn splits() -> &'static [PathBuf; 3] {
    static SPLITS: OnceLock<[PathBuf; 3]> = OnceLock::new();
    SPLITS.get_or_init(|| {
        let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("learn-baselines");
        [(Split::Train, 2), (Split::Test, 1), (Split::Ood, 1)].map(|(split, geometries)| {
            build_dataset(&DatasetOptions {
                family: Family::Disk,
                split,
                out: Some(root.join(format!("disk-{split}"))),
                geometries,
                goals_per_geometry: 2,
                max_edge_m: 0.16,
                ..DatasetOptions::default()
            })
            .expect("dataset")
            .dir
        })
    })
}

fn train_set() -> Dataset {
    Dataset::load(&splits()[0]).expect("load")
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

fn mean_loss(model: &BaselineModel, samples: &[Sample]) -> f64 {
    mean(
        &samples
            .iter()
            .map(|s| model.loss(s).expect("loss"))
            .collect::<Vec<_>>(),
    )
}

#[test]
fn every_baseline_lowers_its_loss_in_a_few_dozen_steps() {
    let data = train_set();
    for kind in BaselineKind::ALL {
        let opts = BaselineOptions {
            kind,
            config: small(),
            steps: 40,
            batch_size: 4,
            learning_rate: 3e-3,
            seed: 5,
            ..BaselineOptions::default()
        };
        let untrained = BaselineModel::untrained(kind, &small(), &data.samples, 5).expect("net");
        let before = mean_loss(&untrained, &data.samples);
        let trained = train_baseline(&opts, &data).expect("train");
        assert_eq!(trained.losses.len(), 40);
        let after = mean_loss(&trained.model, &data.samples);
        eprintln!("{kind}: {before} -> {after}");
        assert!(
            after < 0.5 * before,
            "{kind}: loss on the training set went from {before} to {after}"
        );
        // The loss recorded at the first step is the untrained loss of its batch.
        assert!(
            (trained.losses[0] - before).abs() < 1e-3 * before,
            "{kind}: first step {} vs untrained {before}",
            trained.losses[0]
        );
        assert_eq!(trained.model.metadata().steps, 40);
    }
}

#[test]
fn a_saved_baseline_predicts_exactly_what_it_predicted_in_memory() {
    let data = train_set();
    let dir = tempfile::tempdir().expect("tmp");
    for kind in BaselineKind::ALL {
        let opts = BaselineOptions {
            kind,
            config: small(),
            steps: 3,
            batch_size: 2,
            ..BaselineOptions::default()
        };
        let model = train_baseline(&opts, &data).expect("train").model;
        let path = dir.path().join(format!("{kind}.safetensors"));
        model.save(&path).expect("save");
        let loaded = BaselineModel::load(&path).expect("load");
        assert_eq!(loaded.model_id(), model.model_id());
        assert_eq!(loaded.metadata(), model.metadata());
        for s in &data.samples {
            assert_eq!(
                loaded.values(s).expect("loaded"),
                model.values(s).expect("memory"),
                "{kind}"
            );
        }
        // A baseline file is not a Neural-NF file.
        let err = NeuralModel::load(&path).expect_err("foreign");
        assert!(
            err.to_string()
                .contains("not a groundstation Neural-NF model"),
            "{err}"
        );
    }
}

#[test]
fn a_neural_nf_file_is_not_taken_for_a_baseline() {
    let data = train_set();
    let dir = tempfile::tempdir().expect("tmp");
    let cols = data.feature_names().len();
    let norm = groundstation::learn::Normalisation::measure(
        cols,
        data.samples.iter().map(|s| s.features.as_slice()),
    );
    let net =
        groundstation::learn::CoefficientNet::new(norm, 0, candle_core::DType::F32).expect("net");
    let metadata = groundstation::learn::ModelMetadata {
        format: String::new(),
        name: "disk".into(),
        features: data.feature_names().to_vec(),
        variant: groundstation::fem::Variant::Diagonal,
        temperature_m: 1.0,
        objective: groundstation::targets::Objective::Eikonal,
        training_data: data.manifest.id.clone(),
        steps: 0,
        git_revision: "test".into(),
        normalisation: groundstation::learn::Normalisation::identity(cols),
        hidden_width: 0,
        hidden_layers: 0,
        coefficient_floor: 0.0,
        command: String::new(),
        loss: String::new(),
        schedule: String::new(),
    };
    let path = dir.path().join("nnf.safetensors");
    net.to_model(metadata)
        .expect("model")
        .save(&path)
        .expect("save");
    let err = BaselineModel::load(&path).expect_err("foreign");
    assert!(
        err.to_string().contains("groundstation-baseline/1"),
        "{err}"
    );
}

/// `sample` with its nodes renumbered: new node `i` is old node `order[i]`.
fn renumbered(sample: &Sample, order: &[usize]) -> Sample {
    let mut new_of_old = vec![0u32; order.len()];
    for (new, &old) in order.iter().enumerate() {
        new_of_old[old] = new as u32;
    }
    let nodes = order.iter().map(|&o| sample.mesh.nodes[o]).collect();
    let triangles = sample
        .mesh
        .triangles
        .iter()
        .map(|t| t.map(|v| new_of_old[v as usize]))
        .collect();
    let cols = sample.feature_names.len();
    Sample {
        mesh: Mesh::from_triangles(nodes, triangles).expect("mesh"),
        features: order
            .iter()
            .flat_map(|&o| sample.features[o * cols..(o + 1) * cols].to_vec())
            .collect(),
        target: order.iter().map(|&o| sample.target[o]).collect(),
        ..sample.clone()
    }
}

#[test]
fn the_gnn_permutes_its_prediction_when_the_nodes_are_renumbered() {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    let data = train_set();
    let opts = BaselineOptions {
        kind: BaselineKind::Gnn,
        config: small(),
        steps: 10,
        batch_size: 4,
        learning_rate: 3e-3,
        ..BaselineOptions::default()
    };
    let model = train_baseline(&opts, &data).expect("train").model;
    let sample = &data.samples[1];
    let mut order: Vec<usize> = (0..sample.rows()).collect();
    order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(11));
    assert_ne!(order, (0..sample.rows()).collect::<Vec<_>>());
    let before = model.values(sample).expect("original");
    let after = model
        .values(&renumbered(sample, &order))
        .expect("renumbered");
    let spread = before.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let (lo, hi) = before
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    assert!(
        hi - lo > 1e-3 * spread,
        "a constant prediction proves nothing"
    );
    for (new, &old) in order.iter().enumerate() {
        assert!(
            (after[new] - before[old]).abs() <= 1e-5 * (1.0 + spread),
            "node {old} → {new}: {} vs {}",
            before[old],
            after[new]
        );
    }
}

#[test]
fn a_baseline_trains_the_same_on_one_thread_and_on_several() {
    let data = train_set();
    for kind in BaselineKind::ALL {
        let opts = BaselineOptions {
            kind,
            config: small(),
            steps: 6,
            batch_size: 4,
            learning_rate: 3e-3,
            seed: 3,
            ..BaselineOptions::default()
        };
        let on = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool")
                .install(|| train_baseline(&opts, &data).expect("train"))
        };
        let (one, several) = (on(1), on(3));
        assert_eq!(one.losses, several.losses, "{kind}");
        for s in &data.samples {
            assert_eq!(
                one.model.values(s).expect("one"),
                several.model.values(s).expect("several"),
                "{kind}"
            );
        }
    }
}

#[test]
fn a_baseline_continued_from_its_checkpoint_takes_the_steps_of_the_uninterrupted_run() {
    let data = train_set();
    let dir = tempfile::tempdir().expect("tmp");
    for kind in BaselineKind::ALL {
        let opts = |steps, checkpoint: &str, resume| BaselineOptions {
            kind,
            config: small(),
            steps,
            batch_size: 2,
            learning_rate: 3e-3,
            seed: 7,
            checkpoint: Some(dir.path().join(format!("{kind}-{checkpoint}"))),
            checkpoint_every: 5,
            resume,
            ..BaselineOptions::default()
        };
        let straight = train_baseline(&opts(24, "straight", false), &data).expect("straight");
        // Cut off after 12 steps (checkpoints at 5, 10 and the end), then continued.
        let first = train_baseline(&opts(12, "cut", false), &data).expect("first part");
        assert_eq!(first.resumed_at, 0);
        let rest = train_baseline(&opts(24, "cut", true), &data).expect("the rest");
        assert_eq!(rest.resumed_at, 12, "{kind}");
        assert_eq!(rest.losses.len(), 24);
        assert_eq!(rest.model.metadata().steps, 24);
        assert_eq!(rest.losses[..12], straight.losses[..12], "{kind}");
        // Adam's moments are kept in F32, so the continued steps agree to about that.
        for (step, (a, b)) in rest.losses.iter().zip(&straight.losses).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * b.abs(),
                "{kind} step {step}: continued {a} vs straight {b}"
            );
        }
        for s in &data.samples {
            let (a, b) = (
                rest.model.values(s).expect("continued"),
                straight.model.values(s).expect("straight"),
            );
            // The loss removes the best constant from V, so nothing holds the constant
            // (Adam walks it on rounding noise): compare the predictions up to it.
            let offset = a.iter().zip(&b).map(|(x, y)| x - y).sum::<f64>() / a.len() as f64;
            let spread = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (x, y) in a.iter().zip(&b) {
                assert!(
                    (x - offset - y).abs() <= 1e-3 * spread,
                    "{kind}: {x} − {offset} vs {y}"
                );
            }
        }
        // With nothing to continue from, `resume` starts from the beginning.
        let fresh = train_baseline(&opts(3, "none", true), &data).expect("fresh");
        assert_eq!(fresh.resumed_at, 0);
        // Another learning rate is another run: refused, naming the setting.
        let err = train_baseline(
            &BaselineOptions {
                learning_rate: 1e-3,
                ..opts(24, "cut", true)
            },
            &data,
        )
        .expect_err("another rate");
        assert!(err.to_string().contains("learning rate"), "{kind}: {err}");
    }
}

#[test]
fn tables_with_reuse_continue_the_models_of_a_shorter_run_from_their_checkpoints() {
    let [train, test, ood] = splits().clone();
    let dir = tempfile::tempdir().expect("tmp");
    let opts = |steps, out: &str, reuse_models| TablesOptions {
        train: train.clone(),
        test: test.clone(),
        ood: ood.clone(),
        models: vec![TableModel::NeuralNf, TableModel::PointNet],
        feature_ablation: false,
        steps,
        batch_size: 2,
        seed: 1,
        baseline: small(),
        out: dir.path().join(out),
        progress: false,
        reuse_models,
        ..TablesOptions::default()
    };
    let straight = run_tables(&opts(10, "straight", false)).expect("straight");
    run_tables(&opts(6, "cut", false)).expect("first part");
    let continued = run_tables(&opts(10, "cut", true)).expect("continued");
    for model in ["Neural-NF", "PointNet"] {
        let (a, b) = (
            continued.row(model).expect("continued row"),
            straight.row(model).expect("straight row"),
        );
        let (x, y) = (a.ood.relative_l2_pct.mean, b.ood.relative_l2_pct.mean);
        assert!(
            (x - y).abs() <= 1e-3 * y,
            "{model}: continued {x} % vs straight {y} %"
        );
    }
    let saved =
        BaselineModel::load(&dir.path().join("cut/models/pointnet.safetensors")).expect("pointnet");
    assert_eq!(saved.metadata().steps, 10);
    let saved =
        NeuralModel::load(&dir.path().join("cut/models/neural-nf.safetensors")).expect("neural-nf");
    assert_eq!(saved.metadata().steps, 10);
}

#[test]
fn tables_run_end_to_end_and_name_every_row() {
    let [train, test, ood] = splits().clone();
    let dir = tempfile::tempdir().expect("tmp");
    let opts = TablesOptions {
        train,
        test,
        ood,
        steps: 4,
        batch_size: 2,
        seed: 1,
        baseline: small(),
        out: dir.path().to_path_buf(),
        progress: false,
        ..TablesOptions::default()
    };
    let tables = run_tables(&opts).expect("tables");
    let md = tables.to_markdown();
    for model in TableModel::ALL {
        let line = format!("| {} | ", model.label());
        // Table 1 and Table 4 list every model; Table 3 three of them again.
        let expected = match model {
            TableModel::NeuralNf | TableModel::Unlearned | TableModel::Intrinsic => 3,
            _ => 2,
        };
        assert_eq!(md.matches(&line).count(), expected, "{model:?} in\n{md}");
    }
    for row in [
        "| depth | ",
        "| depth + HKS | ",
        "| full | ",
        "| target V* | ",
    ] {
        assert_eq!(md.matches(row).count(), 1, "{row} in\n{md}");
    }
    for row in &tables.rows {
        assert!(
            row.test.failed.is_empty() && row.ood.failed.is_empty(),
            "{row:?}"
        );
        assert_eq!(row.test.samples.len(), 2);
        assert!(row.test.relative_l2_pct.mean > 0.0);
    }
    // The full-feature ablation row is the Table 1 Neural-NF row.
    let full = tables.feature_ablation.last().expect("ablation");
    let nnf = tables.row("Neural-NF").expect("neural-nf");
    assert_eq!(full.model_id, nnf.model_id);
    assert_eq!(tables.feature_ablation[0].test.samples.len(), 2);
    for (file, rows) in [
        ("table1.csv", 6),
        ("table3.csv", 3),
        ("table4.csv", 7),
        ("feature_ablation.csv", 3),
    ] {
        let text = std::fs::read_to_string(dir.path().join(file)).expect("csv");
        assert_eq!(text.lines().count(), rows + 1, "{file}:\n{text}");
    }
    assert_eq!(
        std::fs::read_to_string(dir.path().join("tables.md")).expect("md"),
        md
    );
    for kind in BaselineKind::ALL {
        let path = dir
            .path()
            .join("models")
            .join(format!("{kind}.safetensors"));
        BaselineModel::load(&path).expect("saved baseline");
    }
}

/// The modest real measurement of the tables: maze, 16 training geometries, 8 ID test
/// and 8 OOD geometries (4 goals each), mesh edge 0.1 m, 300 steps per trained model,
/// batch 8, learning rate 1e-3, seed 0, default architectures. Takes minutes, so it is
/// ignored by default; run it with
///
/// ```text
/// nice -n 10 cargo test --test main learn_baselines::maze_tables -- --ignored --nocapture
/// ```
///
/// (`MAZE_TABLES_MODELS=neural-nf,unlearned,intrinsic,deeponet,pointnet` leaves out the
/// GNN, whose 300 steps at width 128 took over 20 minutes on a loaded 2-core machine.)
///
/// It prints the markdown and leaves the tables and the trained models in
/// `$CARGO_TARGET_TMPDIR/maze-tables/out`.
#[test]
#[ignore = "a measurement of minutes, run on demand"]
fn maze_tables_measurement() {
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("maze-tables");
    let [train, test, ood] =
        [(Split::Train, 16), (Split::Test, 8), (Split::Ood, 8)].map(|(split, geometries)| {
            build_dataset(&DatasetOptions {
                family: Family::Maze,
                split,
                out: Some(root.join(format!("maze-{split}"))),
                geometries,
                goals_per_geometry: 4,
                max_edge_m: 0.1,
                ..DatasetOptions::default()
            })
            .expect("dataset")
            .dir
        });
    let started = std::time::Instant::now();
    // MAZE_TABLES_MODELS narrows the rows (e.g. "neural-nf,unlearned,intrinsic"); models
    // already trained in `out/models` with these settings are reused.
    let models = std::env::var("MAZE_TABLES_MODELS").map_or(TableModel::ALL.to_vec(), |v| {
        v.split(',')
            .map(|m| groundstation::Choice::from_name(m).expect("model name"))
            .collect()
    });
    let tables = run_tables(&TablesOptions {
        train,
        test,
        ood,
        models,
        steps: 300,
        out: root.join("out"),
        reuse_models: true,
        ..TablesOptions::default()
    })
    .expect("tables");
    println!("{}", tables.to_markdown());
    println!("tables took {:.0} s", started.elapsed().as_secs_f64());
}
