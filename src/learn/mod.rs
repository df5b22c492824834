//! Learning the coefficient model: datasets, the network Q_θ, training through the
//! elliptic solve, and evaluation against targets.
//!
//! Takes scenes (generated families or scene files), the `features` of their meshes and
//! the `targets` V*; hands on trained [`NeuralModel`] files (safetensors + JSON metadata)
//! that implement `model::CoefficientModel`, and [`EvalReport`]s. The pipeline of one
//! training sample is the planner's own: features → Q_θ → `(k, c)` → [`crate::solve`] →
//! `V = −ln z`; its gradient comes back by one adjoint solve ([`gradient`]) and the
//! network's autograd ([`network`]). Datasets live on disk as a directory with a
//! `manifest.json` and one postcard file per sample ([`dataset`]).

pub mod baselines;
mod checkpoint;
mod dataset;
mod eval;
mod generate;
mod gradient;
mod network;
pub mod peer;
mod plot;
pub mod single_shot;
pub mod tables;
mod train;

pub use crate::model::{
    ModelMetadata, NeuralModel, Normalisation, COEFFICIENT_FLOOR, HIDDEN_LAYERS, HIDDEN_WIDTH,
    METADATA_KEY, MODEL_FORMAT,
};
pub use baselines::{
    train_baseline, BaselineConfig, BaselineKind, BaselineMetadata, BaselineModel, BaselineOptions,
    BaselineTraining, BASELINE_FORMAT,
};
pub use dataset::{
    Dataset, DatasetSummary, Family, Manifest, Sample, Split, StreetCrop, DATASET_FORMAT,
};
pub use eval::{
    evaluate, evaluate_scenes, evaluate_values, evaluate_with, policy_smoothness,
    score_coefficients, score_values, EvalReport, SampleScore, SolvedValues, Summary, ValueModel,
};
pub use generate::{
    build_dataset, build_dataset_with, default_street_maps_dir, street_maps, DatasetOptions,
    STREET_MAPS_ENV,
};
pub use gradient::{add_h1_term, sample_gradient, value_loss, Anchor, LossWeights, SampleGradient};
pub use network::{CoefficientNet, TrainingNet};
pub use tables::{run_tables, TableModel, TableRow, Tables, TablesOptions};
pub use train::{
    batch_loss_and_gradients, train, train_on, LrSchedule, StepLoss, TrainOptions, TrainReport,
    TrainingSet, COSINE_FLOOR, DEFAULT_BATCH_SIZE, DEFAULT_LEARNING_RATE, DEFAULT_STEPS,
};

use std::path::Path;

use thiserror::Error;

/// Errors from building datasets, training, loading models and evaluating. Each displays
/// as one line.
#[derive(Debug, Error)]
pub enum LearnError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: String,
        /// What the OS said.
        source: std::io::Error,
    },
    /// A model or checkpoint file could not be read, written or used: missing,
    /// damaged, of another kind, or fed features that do not fit it.
    #[error(transparent)]
    ModelFile(#[from] crate::model::ModelError),
    /// A dataset directory is missing pieces or does not match its manifest.
    #[error("{path}: bad dataset: {reason}")]
    BadDataset {
        /// The directory or file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// A tensor operation failed (candle's message, on one line).
    #[error("tensor operation failed: {0}")]
    Tensor(String),
    /// An array does not have one entry per node.
    #[error("{what} has {got} entries, expected {expected}")]
    Length {
        /// Which array.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The expected length.
        expected: usize,
    },
    /// A sample with no usable loss (nothing trusted, or a zero target).
    #[error("degenerate sample: {0}")]
    DegenerateSample(String),
    /// An option is out of range.
    #[error("{key}: {reason}")]
    Config {
        /// The option.
        key: &'static str,
        /// Why it is rejected.
        reason: String,
    },
    /// The elliptic solve failed.
    #[error(transparent)]
    Solve(#[from] crate::solve::SolveError),
    /// A target could not be computed.
    #[error(transparent)]
    Target(#[from] crate::targets::TargetError),
    /// Meshing failed.
    #[error(transparent)]
    Mesh(#[from] crate::mesh::MeshError),
    /// A scene could not be loaded.
    #[error(transparent)]
    Scene(#[from] crate::scene::SceneError),
    /// Features could not be computed.
    #[error("features: {0}")]
    Features(String),
    /// A coefficient model failed.
    #[error("model: {0}")]
    Model(String),
}

/// Reads a whole file; a failure names the path.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>, LearnError> {
    std::fs::read(path).map_err(|source| LearnError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Writes `bytes` to `path` through a temporary file and a rename, creating parent
/// directories, so a reader never sees half a file.
pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<(), LearnError> {
    crate::model::neural::write_atomically(path, bytes).map_err(|source| LearnError::Io {
        path: path.display().to_string(),
        source,
    })
}
