//! A model file must come back exactly as it was written (same coefficients, same id),
//! and every way a file can be wrong (missing, not safetensors, someone else's
//! safetensors, truncated, misshapen, another format version) must give one line that
//! names the file, never a panic or a silently wrong model.

use std::path::Path;

use candle_core::DType;
use groundstation::fem::Variant;
use groundstation::learn::{
    CoefficientNet, ModelMetadata, NeuralModel, Normalisation, MODEL_FORMAT,
};
use groundstation::targets::Objective;

fn model() -> NeuralModel {
    let norm = Normalisation {
        mean: vec![0.5, -1.0, 2.0],
        std: vec![1.0, 0.25, 3.0],
    };
    let net = CoefficientNet::new(norm.clone(), 3, DType::F32).expect("net");
    let meta = ModelMetadata {
        format: MODEL_FORMAT.into(),
        name: "unit".into(),
        features: vec!["a".into(), "b".into(), "c".into()],
        variant: Variant::Diagonal,
        temperature_m: 1.0,
        objective: Objective::Eikonal,
        training_data: "none".into(),
        steps: 0,
        git_revision: "test".into(),
        normalisation: norm,
        hidden_width: 0,
        hidden_layers: 0,
        coefficient_floor: 0.0,
        command: String::new(),
        loss: String::new(),
        schedule: String::new(),
    };
    net.to_model(meta).expect("model")
}

fn inputs() -> Vec<f64> {
    (0..30).map(|i| (i as f64 * 0.71).cos() * 2.0).collect()
}

#[test]
fn saved_model_loads_back_with_the_same_coefficients_and_id() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("m.safetensors");
    let m = model();
    m.save(&path).expect("save");
    let back = NeuralModel::load(&path).expect("load");
    assert_eq!(back.model_id(), m.model_id());
    assert!(m.model_id().starts_with("neural-nf:unit:"));
    assert_eq!(back.metadata(), m.metadata());
    let (k0, c0) = m.forward(&inputs(), 10).expect("fwd");
    let (k1, c1) = back.forward(&inputs(), 10).expect("fwd");
    assert_eq!(k0, k1);
    assert_eq!(c0, c1);
    let size = std::fs::metadata(&path).expect("stat").len();
    assert!(
        size < 300_000,
        "a 4 x 128 MLP should be ~200 KB, file is {size} B"
    );
}

fn load_error(path: &Path) -> String {
    let e = NeuralModel::load(path).expect_err("must fail");
    let text = e.to_string();
    assert!(!text.contains('\n'), "multi-line error: {text}");
    assert!(text.contains(&path.display().to_string()), "{text}");
    text
}

#[test]
fn bad_model_files_give_one_line_errors_naming_the_file() {
    let dir = tempfile::tempdir().expect("tmp");
    let missing = dir.path().join("missing.safetensors");
    assert!(load_error(&missing).contains("No such file"));

    let garbage = dir.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"not a model at all").expect("write");
    assert!(load_error(&garbage).contains("corrupted"));

    let good = model().to_bytes().expect("bytes");
    let truncated = dir.path().join("truncated.safetensors");
    std::fs::write(&truncated, &good[..good.len() - 100]).expect("write");
    assert!(load_error(&truncated).contains("corrupted"));

    let foreign = dir.path().join("foreign.safetensors");
    let data = vec![0u8; 16];
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![4], &data)
        .expect("view");
    let bytes = safetensors::serialize([("w", view)], None).expect("serialize");
    std::fs::write(&foreign, bytes).expect("write");
    assert!(load_error(&foreign).contains("not a groundstation Neural-NF model"));

    let future = dir.path().join("future.safetensors");
    let mut bytes = good.clone();
    let tag = MODEL_FORMAT.as_bytes();
    let at = bytes
        .windows(tag.len())
        .position(|w| w == tag)
        .expect("format tag in header");
    bytes[at + tag.len() - 1] = b'9';
    std::fs::write(&future, bytes).expect("write");
    assert!(load_error(&future).contains("not a groundstation Neural-NF model"));

    // A header that is ours but lacks a tensor.
    let (_, header) = safetensors::SafeTensors::read_metadata(&good).expect("header");
    let st = safetensors::SafeTensors::deserialize(&good).expect("tensors");
    let kept: Vec<(String, safetensors::tensor::TensorView<'_>)> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| n != "layer2.bias")
        .collect();
    let bytes = safetensors::serialize(kept, header.metadata().clone()).expect("serialize");
    let holed = dir.path().join("holed.safetensors");
    std::fs::write(&holed, bytes).expect("write");
    let e = load_error(&holed);
    assert!(e.contains("corrupted") && e.contains("layer2.bias"), "{e}");
}

#[test]
fn every_shipped_model_loads_and_names_its_family_training_set() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    for family in ["flight", "rooms", "square", "disk", "maze", "streets"] {
        let path = models.join(format!("{family}.safetensors"));
        let model = NeuralModel::load(&path).unwrap_or_else(|e| panic!("{e}"));
        let meta = model.metadata();
        assert!(
            meta.training_data.starts_with(&format!("{family}-train-")),
            "{family}: trained on {}",
            meta.training_data
        );
        assert!(meta.steps >= 1500, "{family}: {} steps", meta.steps);
        assert_eq!(meta.objective, Objective::Eikonal, "{family}");
    }
    // The networks on the local features read their columns, and say so: rooms, and
    // square on its 0.07 m meshes (`results/square-10k-local-fine/`).
    use groundstation::model::CoefficientModel;
    for (file, data) in [
        ("rooms-local", "rooms-train-dbce089ac40d"),
        ("square-local", "square-train-1cf1361f2eab"),
    ] {
        let local = NeuralModel::load(&models.join(format!("{file}.safetensors")))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(local.metadata().training_data, data, "{file}");
        assert_eq!(
            local.feature_variant(),
            groundstation::features::FeatureVariant::Local,
            "{file}"
        );
        assert_eq!(local.metadata().steps, 10_000, "{file}");
    }
}
