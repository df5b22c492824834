//! One training step beside the paper's stack: a batch written for Python, and the same
//! step timed here.
//!
//! Takes a dataset ([`super::Dataset`]); hands on either a directory of NumPy `.npy`
//! files plus `batch.json` ([`export_batch`], `groundstation dataset export`), which
//! `benches/peer/train_step.py` reads to run the step with PyTorch and SciPy/CHOLMOD, or
//! the medians of this project's step on the same samples ([`time_steps`],
//! `groundstation dataset time-step --json`).
//!
//! The exported batch is the first `samples` samples of the dataset and holds, per sample
//! `i`: `sample{i}.features.npy` (raw features, `nodes × inputs`, f64),
//! `sample{i}.target.npy` (V*), `sample{i}.mass.npy` (lumped P1 mass),
//! `sample{i}.rhs.npy` (the goal forcing `b_G`, summing to 1), `sample{i}.edges.npy`
//! (`edges × 2`, i64, `[i, j]`) and `sample{i}.star1.npy` (the circumcentric `⋆1` per
//! edge), so `A(k, c) = d0ᵀ ⋆1 K d0 + diag(c m / ε²)` with `K_e = (k_i + k_j) / 2` (the
//! `diagonal` variant); and once: `norm.mean.npy`, `norm.std.npy` (the standardisation
//! [`train`](super::train) measures over the whole dataset), `layer{l}.weight.npy`
//! (`[in, out]`, f32) and `layer{l}.bias.npy` of the initial network of `seed`. The JSON
//! records the temperature, the learning rate, the coefficient floor and this project's
//! batch loss and per-tensor gradient norms at those weights, so the peer can check that
//! it computes the same step before it is timed.
//!
//! A timed step is what `train` does per step: [`TrainingSet::step`] (the network on the
//! stacked rows, the parallel refactors, solves with their trust bound, adjoints and
//! coefficient gradients, the backward pass) and one Adam update, on warm solvers.

use std::path::Path;
use std::time::Instant;

use super::dataset::Dataset;
use super::network::TrainingNet;
use super::train::{Adam, TrainingSet};
use super::{write_file, LearnError, DEFAULT_LEARNING_RATE};
use crate::fem::Variant;
use crate::model::neural::COEFFICIENT_FLOOR;
use crate::model::Normalisation;

/// The value of `batch.json`'s `format` this build writes.
pub const BATCH_FORMAT: &str = "groundstation-train-batch/1";

/// Alignment of a `.npy` header (magic, version, length and dict), bytes.
const NPY_ALIGN: usize = 64;

/// Bytes before a version-1 `.npy` header's dict: magic (6), version (2), length (2).
const NPY_PREAMBLE: usize = 10;

/// Steps run before timing, so the solvers' factors and the buffers are warm.
const WARMUP_STEPS: usize = 2;

/// What a batch is taken from and how it is solved.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchOptions {
    /// Samples in the batch: the first this many of the dataset.
    pub samples: usize,
    /// Temperature ε of the solve, metres.
    pub temperature_m: f64,
    /// Seed of the initial network.
    pub seed: u64,
}

impl Default for BatchOptions {
    fn default() -> Self {
        Self {
            samples: super::DEFAULT_BATCH_SIZE,
            temperature_m: 1.0,
            seed: 0,
        }
    }
}

/// The loss and gradient of this project's step at the exported weights.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ReferenceStep {
    /// Batch-mean loss.
    pub loss: f64,
    /// Euclidean norm of each parameter tensor's gradient (weight, bias per layer).
    pub gradient_norms: Vec<f64>,
    /// Solves that failed.
    pub failed: usize,
}

/// One exported sample's sizes.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ExportedSample {
    /// The sample's label in the dataset.
    pub label: String,
    /// Mesh nodes.
    pub nodes: usize,
    /// Mesh edges.
    pub edges: usize,
}

/// `batch.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BatchManifest {
    /// [`BATCH_FORMAT`].
    pub format: String,
    /// The dataset's id.
    pub dataset: String,
    /// Temperature ε, metres.
    pub temperature_m: f64,
    /// Adam's learning rate of `train`.
    pub learning_rate: f64,
    /// Added to both softplus heads.
    pub coefficient_floor: f64,
    /// Input features.
    pub inputs: usize,
    /// Layers of the network (hidden ones and the output one).
    pub layers: usize,
    /// The seed of the initial network.
    pub seed: u64,
    /// The samples, in batch order.
    pub samples: Vec<ExportedSample>,
    /// This project's step at the exported weights.
    pub reference: ReferenceStep,
}

/// Medians of this project's training step (`dataset time-step --json`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StepTiming {
    /// Nodes of each sample of the batch.
    pub nodes: Vec<usize>,
    /// Their sum (the rows the network runs on).
    pub rows: usize,
    /// Timed steps.
    pub repeats: usize,
    /// Median wall time of one step (network, solves, adjoints, backward, Adam), ms.
    pub step_ms: f64,
    /// Fastest step, ms.
    pub step_min_ms: f64,
    /// Slowest step, ms.
    pub step_max_ms: f64,
    /// Building the warm solvers once (assembly, symbolic analysis), ms.
    pub setup_ms: f64,
    /// Threads of the rayon pool the step ran on.
    pub threads: usize,
}

/// Writes the batch of `opts` from `dataset` into `out` (module docs).
pub fn export_batch(
    dataset: &Dataset,
    opts: &BatchOptions,
    out: &Path,
) -> Result<BatchManifest, LearnError> {
    let samples = batch_samples(dataset, opts)?;
    let net = initial_net(dataset, opts)?;
    let mut set =
        TrainingSet::<f32>::at_temperature(samples, Variant::Diagonal, opts.temperature_m)?;
    let batch: Vec<usize> = (0..set.len()).collect();
    let step = set.step(&net, &batch)?;
    let gradient = set
        .gradient()
        .ok_or_else(|| LearnError::DegenerateSample("a training step left no gradient".into()))?;
    let gradient_norms = gradient
        .parameters()
        .map(|t| t.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>().sqrt())
        .collect();
    let file = |name: String| out.join(name);
    let mut exported = Vec::with_capacity(samples.len());
    for (i, s) in samples.iter().enumerate() {
        let system =
            crate::factor::MeshSystem::new(&s.mesh).map_err(crate::solve::SolveError::from)?;
        let ops = system.operators();
        let n = s.rows();
        let cols = s.feature_names.len();
        let rhs = s.goal_weights(&ops.mass0_lumped)?;
        let edges: Vec<i64> = s.mesh.edges.iter().flat_map(|e| e.map(i64::from)).collect();
        write_npy(
            &file(format!("sample{i}.features.npy")),
            &s.features,
            &[n, cols],
        )?;
        write_npy(&file(format!("sample{i}.target.npy")), &s.target, &[n])?;
        write_npy(
            &file(format!("sample{i}.mass.npy")),
            &ops.mass0_lumped,
            &[n],
        )?;
        write_npy(&file(format!("sample{i}.rhs.npy")), &rhs, &[n])?;
        write_npy(
            &file(format!("sample{i}.edges.npy")),
            &edges,
            &[s.mesh.edges.len(), 2],
        )?;
        write_npy(
            &file(format!("sample{i}.star1.npy")),
            &ops.star1,
            &[ops.star1.len()],
        )?;
        exported.push(ExportedSample {
            label: s.label.clone(),
            nodes: n,
            edges: s.mesh.edges.len(),
        });
    }
    let norm = net.normalisation();
    write_npy(
        &file("norm.mean.npy".into()),
        &norm.mean,
        &[norm.mean.len()],
    )?;
    write_npy(&file("norm.std.npy".into()), &norm.std, &[norm.std.len()])?;
    let layers = net.mlp().layers();
    for (l, layer) in layers.iter().enumerate() {
        write_npy(
            &file(format!("layer{l}.weight.npy")),
            &layer.weight,
            &[layer.fan_in, layer.fan_out],
        )?;
        write_npy(
            &file(format!("layer{l}.bias.npy")),
            &layer.bias,
            &[layer.fan_out],
        )?;
    }
    let manifest = BatchManifest {
        format: BATCH_FORMAT.into(),
        dataset: dataset.manifest.id.clone(),
        temperature_m: opts.temperature_m,
        learning_rate: DEFAULT_LEARNING_RATE,
        coefficient_floor: COEFFICIENT_FLOOR,
        inputs: net.inputs(),
        layers: layers.len(),
        seed: opts.seed,
        samples: exported,
        reference: ReferenceStep {
            loss: step.loss,
            gradient_norms,
            failed: step.failed,
        },
    };
    let text = serde_json::to_string_pretty(&manifest)
        .map_err(|e| LearnError::Model(format!("batch.json: {e}")))?;
    write_file(&file("batch.json".into()), text.as_bytes())?;
    Ok(manifest)
}

/// Times `repeats` training steps (each [`TrainingSet::step`] and an Adam update, after
/// [`WARMUP_STEPS`] untimed ones) on the batch of `opts` (module docs).
pub fn time_steps(
    dataset: &Dataset,
    opts: &BatchOptions,
    repeats: usize,
) -> Result<StepTiming, LearnError> {
    if repeats == 0 {
        return Err(LearnError::Config {
            key: "repeats",
            reason: "must be at least 1".into(),
        });
    }
    let samples = batch_samples(dataset, opts)?;
    let mut net = initial_net(dataset, opts)?;
    let started = Instant::now();
    let mut set =
        TrainingSet::<f32>::at_temperature(samples, Variant::Diagonal, opts.temperature_m)?;
    let setup_ms = started.elapsed().as_secs_f64() * 1e3;
    let batch: Vec<usize> = (0..set.len()).collect();
    let mut adam = Adam::new(net.mlp().parameter_shapes(), DEFAULT_LEARNING_RATE);
    let mut times = Vec::with_capacity(repeats);
    for step in 0..WARMUP_STEPS + repeats {
        let started = Instant::now();
        set.step_and_update(&mut net, &batch, &mut adam)?;
        if step >= WARMUP_STEPS {
            times.push(started.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(f64::total_cmp);
    let nodes: Vec<usize> = samples.iter().map(|s| s.rows()).collect();
    Ok(StepTiming {
        rows: nodes.iter().sum(),
        nodes,
        repeats,
        step_ms: median_of_sorted(&times),
        step_min_ms: times.first().copied().unwrap_or(0.0),
        step_max_ms: times.last().copied().unwrap_or(0.0),
        setup_ms,
        threads: rayon::current_num_threads(),
    })
}

/// The first `opts.samples` samples, or an error naming how many there are.
fn batch_samples<'d>(
    dataset: &'d Dataset,
    opts: &BatchOptions,
) -> Result<&'d [super::Sample], LearnError> {
    if opts.samples == 0 || opts.samples > dataset.samples.len() {
        return Err(LearnError::Config {
            key: "samples",
            reason: format!(
                "{} is not between 1 and the dataset's {} samples",
                opts.samples,
                dataset.samples.len()
            ),
        });
    }
    Ok(&dataset.samples[..opts.samples])
}

/// The initial network of `train` on `dataset` with `opts.seed`.
fn initial_net(dataset: &Dataset, opts: &BatchOptions) -> Result<TrainingNet<f32>, LearnError> {
    let cols = dataset.feature_names().len();
    let normalisation =
        Normalisation::measure(cols, dataset.samples.iter().map(|s| s.features.as_slice()));
    TrainingNet::<f32>::new(normalisation, opts.seed)
}

fn median_of_sorted(sorted: &[f64]) -> f64 {
    match sorted.len() {
        0 => 0.0,
        n if n % 2 == 1 => sorted[n / 2],
        n => 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]),
    }
}

/// A scalar that `.npy` stores little-endian.
pub trait NpyScalar: Copy {
    /// The `descr` of the header.
    const DESCR: &'static str;
    /// Little-endian bytes.
    fn put(self, out: &mut Vec<u8>);
}

impl NpyScalar for f64 {
    const DESCR: &'static str = "<f8";
    fn put(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl NpyScalar for f32 {
    const DESCR: &'static str = "<f4";
    fn put(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl NpyScalar for i64 {
    const DESCR: &'static str = "<i8";
    fn put(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

/// The bytes of a version-1 `.npy` file holding `values`, C order, of `shape`.
pub fn npy_bytes<T: NpyScalar>(values: &[T], shape: &[usize]) -> Result<Vec<u8>, LearnError> {
    let count: usize = shape.iter().product();
    if count != values.len() {
        return Err(LearnError::Length {
            what: "npy values",
            got: values.len(),
            expected: count,
        });
    }
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let dims = match dims.len() {
        1 => format!("{},", dims[0]),
        _ => dims.join(", "),
    };
    let mut header = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': ({dims}), }}",
        T::DESCR
    );
    // Pad with spaces so the data starts on an aligned offset; the dict ends in '\n'.
    let unpadded = NPY_PREAMBLE + header.len() + 1;
    header.push_str(&" ".repeat((NPY_ALIGN - unpadded % NPY_ALIGN) % NPY_ALIGN));
    header.push('\n');
    let header_len = u16::try_from(header.len()).map_err(|_| LearnError::Length {
        what: "npy header",
        got: header.len(),
        expected: usize::from(u16::MAX),
    })?;
    let mut out = Vec::with_capacity(NPY_PREAMBLE + header.len() + values.len() * 8);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&header_len.to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for &v in values {
        v.put(&mut out);
    }
    Ok(out)
}

fn write_npy<T: NpyScalar>(path: &Path, values: &[T], shape: &[usize]) -> Result<(), LearnError> {
    write_file(path, &npy_bytes(values, shape)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_header_is_aligned_and_describes_the_array() {
        let bytes = npy_bytes(&[1.0_f64, 2.0, 3.0, 4.0, 5.0, 6.0], &[2, 3]).expect("npy");
        let header_len = usize::from(u16::from_le_bytes([bytes[8], bytes[9]]));
        assert_eq!((NPY_PREAMBLE + header_len) % NPY_ALIGN, 0);
        let header = std::str::from_utf8(&bytes[NPY_PREAMBLE..NPY_PREAMBLE + header_len])
            .expect("ascii header");
        assert!(header.contains("'descr': '<f8'"));
        assert!(header.contains("'shape': (2, 3)"));
        assert!(header.ends_with('\n'));
        assert_eq!(bytes.len(), NPY_PREAMBLE + header_len + 6 * 8);
        let one = npy_bytes(&[7_i64], &[1]).expect("npy");
        assert!(String::from_utf8_lossy(&one).contains("'shape': (1,)"));
        assert!(npy_bytes(&[1.0_f32], &[2]).is_err());
    }
}
