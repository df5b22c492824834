//! Datasets on disk: the [`Manifest`] and the [`Sample`] files, and reading them back.
//!
//! Takes a dataset directory; hands on a [`Dataset`] (manifest + samples) to training and
//! evaluation. A directory holds `manifest.json` ([`Manifest`]) and one file per sample,
//! `sample-NNNNN.postcard` (a postcard-encoded [`Sample`]: mesh, goal, feature names and
//! row-major features, target V*). `generate` builds them.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::LearnError;
use crate::mesh::Mesh;
use crate::scene::Goal;
use crate::targets::Objective;

/// The value of [`Manifest::format`] this build reads and writes.
pub const DATASET_FORMAT: &str = "groundstation-dataset/1";

/// A geometry family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Family {
    /// One circle and one rectangle in a 3 m flight arena (the physical experiment's).
    Flight,
    /// Flight rooms with interior walls: bars from the arena walls, free L and U pieces,
    /// a circle and a rectangle, in arenas 3–4.5 m wide (corners, pockets and doors,
    /// which the `flight` family never makes).
    Rooms,
    /// Square obstacles.
    Square,
    /// Disk obstacles.
    Disk,
    /// Grid mazes.
    Maze,
    /// Crops of the Moving AI city street maps (the paper's City Streets).
    Streets,
}

impl crate::Choice for Family {
    const ALL: &'static [Self] = &[
        Self::Flight,
        Self::Rooms,
        Self::Square,
        Self::Disk,
        Self::Maze,
        Self::Streets,
    ];

    fn name(self) -> &'static str {
        match self {
            Self::Flight => "flight",
            Self::Rooms => "rooms",
            Self::Square => "square",
            Self::Disk => "disk",
            Self::Maze => "maze",
            Self::Streets => "streets",
        }
    }

    fn help(self) -> &'static str {
        match self {
            Self::Flight => "a circle and a rectangle in a 3 m arena",
            Self::Rooms => "rooms with interior walls, corners and doors",
            Self::Square => "square obstacles",
            Self::Disk => "disk obstacles",
            Self::Maze => "grid mazes",
            Self::Streets => "crops of the Moving AI city street maps",
        }
    }
}

impl std::fmt::Display for Family {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(crate::Choice::name(*self))
    }
}

/// Which part of a family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// In-distribution training geometries.
    Train,
    /// In-distribution held-out geometries (another seed).
    Test,
    /// Out-of-distribution held-out geometries.
    Ood,
}

impl crate::Choice for Split {
    const ALL: &'static [Self] = &[Self::Train, Self::Test, Self::Ood];

    fn name(self) -> &'static str {
        match self {
            Self::Train => "train",
            Self::Test => "test",
            Self::Ood => "ood",
        }
    }

    fn help(self) -> &'static str {
        match self {
            Self::Train => "in-distribution training geometries",
            Self::Test => "in-distribution held-out geometries",
            Self::Ood => "out-of-distribution held-out geometries",
        }
    }
}

impl Split {
    /// The default seed of the split, so that train and test never share geometries.
    pub fn default_seed(self) -> u64 {
        match self {
            Self::Train => 1,
            Self::Test => 2,
            Self::Ood => 3,
        }
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(crate::Choice::name(*self))
    }
}

/// `manifest.json` of a dataset directory.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always [`DATASET_FORMAT`].
    pub format: String,
    /// `<family>-<split>-<first 12 hex digits of the SHA-256 of the build options>`.
    pub id: String,
    /// Family.
    pub family: Family,
    /// Split.
    pub split: Split,
    /// Seed used.
    pub seed: u64,
    /// Geometries.
    pub geometries: usize,
    /// Goals per geometry.
    pub goals_per_geometry: usize,
    /// Samples (files).
    pub samples: usize,
    /// Target mesh edge, metres.
    pub max_edge_m: f64,
    /// Objective of the targets.
    pub objective: Objective,
    /// Feature options used (`features::FeatureOptions` as JSON).
    pub features: serde_json::Value,
    /// Feature column names.
    pub feature_names: Vec<String>,
    /// The sample files, in order.
    pub files: Vec<String>,
    /// Smallest, mean and largest node count.
    pub nodes_min: usize,
    /// Mean node count.
    pub nodes_mean: f64,
    /// Largest node count.
    pub nodes_max: usize,
    /// Seconds the build took.
    pub build_seconds: f64,
    /// `streets` only: the map window each geometry was cut from (empty otherwise).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub crops: Vec<StreetCrop>,
}

impl Manifest {
    /// Reads and checks `dir/manifest.json` alone (no sample files).
    pub fn read(dir: &Path) -> Result<Self, LearnError> {
        read_manifest(dir)
    }
}

/// Where one `streets` geometry comes from: a window of a street map and its scale.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreetCrop {
    /// Geometry index.
    pub geometry: usize,
    /// Map file name (e.g. `Berlin_0_512.map`).
    pub map: String,
    /// Left column of the window, cells.
    pub x: usize,
    /// Top row of the window, cells.
    pub y: usize,
    /// Window width, cells.
    pub width: usize,
    /// Window height, cells.
    pub height: usize,
    /// Side of one cell in the scene, metres.
    pub cell_m: f64,
}

/// One training or evaluation sample.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Sample {
    /// Index of its geometry in the dataset (samples of one geometry share a mesh).
    pub geometry: usize,
    /// A label: `<family>-<split>-g<geometry>-goal<j>` or the scene name.
    pub label: String,
    /// The mesh of the configuration space.
    pub mesh: Mesh,
    /// The goal disk.
    pub goal: Goal,
    /// Feature column names.
    pub feature_names: Vec<String>,
    /// Features, row-major, one row per node.
    pub features: Vec<f64>,
    /// Target V* at each node.
    pub target: Vec<f64>,
}

impl Sample {
    /// Rows of the feature matrix (nodes).
    pub fn rows(&self) -> usize {
        self.mesh.node_count()
    }

    /// The goal disk's nodes weighted by their lumped mass (`mass`, the mesh's), scaled
    /// to a unit sum, 0 elsewhere: the goal forcing's load, and the weights of V's
    /// goal-anchored mean (`Anchor::Goal`). All zero when no node has mass.
    pub fn goal_weights(&self, mass: &[f64]) -> Result<Vec<f64>, LearnError> {
        let mut weights = vec![0.0; self.rows()];
        for g in crate::solve::goal_nodes(&self.mesh.nodes, &self.goal)? {
            weights[g as usize] = mass[g as usize];
        }
        let total: f64 = weights.iter().sum();
        if total > 0.0 {
            weights.iter_mut().for_each(|w| *w /= total);
        }
        Ok(weights)
    }
}

/// What [`build_dataset`] made (or found).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DatasetSummary {
    /// The directory.
    pub dir: PathBuf,
    /// The manifest written (or found).
    pub manifest: Manifest,
    /// True when a matching dataset was already on disk and nothing was built.
    pub cached: bool,
}

/// A dataset read from disk.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// Its directory.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: Manifest,
    /// Its samples, in manifest order.
    pub samples: Vec<Sample>,
}

impl Dataset {
    /// Reads `dir/manifest.json` and every sample file it lists, checking each against it.
    pub fn load(dir: &Path) -> Result<Self, LearnError> {
        let manifest = read_manifest(dir)?;
        let samples = manifest
            .files
            .par_iter()
            .map(|f| read_sample(&dir.join(f), &manifest))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest,
            samples,
        })
    }

    /// The feature column names every sample has.
    pub fn feature_names(&self) -> &[String] {
        &self.manifest.feature_names
    }
}

pub(crate) fn read_manifest(dir: &Path) -> Result<Manifest, LearnError> {
    let path = dir.join("manifest.json");
    let text = std::fs::read_to_string(&path).map_err(|source| LearnError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let bad = |reason: String| LearnError::BadDataset {
        path: path.display().to_string(),
        reason,
    };
    let manifest: Manifest = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    if manifest.format != DATASET_FORMAT {
        return Err(bad(format!(
            "format {:?}, this build reads {DATASET_FORMAT:?}",
            manifest.format
        )));
    }
    if manifest.files.len() != manifest.samples {
        return Err(bad(format!(
            "lists {} files for {} samples",
            manifest.files.len(),
            manifest.samples
        )));
    }
    Ok(manifest)
}

pub(crate) fn read_sample(path: &Path, manifest: &Manifest) -> Result<Sample, LearnError> {
    let bytes = super::read_file(path)?;
    let bad = |reason: String| LearnError::BadDataset {
        path: path.display().to_string(),
        reason,
    };
    let sample: Sample = postcard::from_bytes(&bytes).map_err(|e| bad(e.to_string()))?;
    let n = sample.rows();
    if sample.feature_names != manifest.feature_names {
        return Err(bad("feature names differ from the manifest's".into()));
    }
    if sample.features.len() != n * sample.feature_names.len() || sample.target.len() != n {
        return Err(bad(format!(
            "{} feature values and {} targets for {n} nodes",
            sample.features.len(),
            sample.target.len()
        )));
    }
    Ok(sample)
}
