//! Model: maps intrinsic features to the nodal coefficient fields of the desirability
//! PDE, the conductivity `k` and the running cost `c` of the paper's
//! `−∇·(k∇z) + c z = 0`.
//!
//! Takes the [`Features`] of one mesh and goal; hands on [`Coefficients`] (one `k` and
//! one `c` per node, both positive and finite, as coercivity of the solve requires) to
//! `solve`. Models act pointwise on feature rows, so they inherit the rigid-motion
//! invariance of the features. [`UnlearnedPde`] is the paper's "unlearned PDE"
//! ablation: constant coefficients that ignore the features; the learned network
//! ([`NeuralModel`], read from its file in [`neural`]) implements the same
//! [`CoefficientModel`] trait. [`ModelChoice`] is what `--model` names.

pub mod mlp;
pub mod neural;

use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::features::Features;

pub use neural::{
    ModelMetadata, NamedTensor, NeuralModel, Normalisation, COEFFICIENT_FLOOR, HIDDEN_LAYERS,
    HIDDEN_WIDTH, METADATA_KEY, MODEL_FORMAT,
};

/// Errors from evaluating a coefficient model.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ModelError {
    /// A coefficient came out non-positive or not finite.
    #[error("coefficient {field} at node {node} is {value}, expected a positive finite value")]
    NotPositive {
        /// `"k"` or `"c"`.
        field: &'static str,
        /// Node index.
        node: usize,
        /// The offending value.
        value: f64,
    },
    /// The coefficient arrays do not have one entry per feature row.
    #[error("{field} has {got} entries but the features have {rows} rows")]
    Length {
        /// `"k"` or `"c"`.
        field: &'static str,
        /// Entries produced.
        got: usize,
        /// Feature rows (nodes).
        rows: usize,
    },
    /// A model parameter is out of range.
    #[error("model parameter `{key}` is invalid: {reason}")]
    InvalidParameter {
        /// Parameter name.
        key: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A model file could not be read or written.
    #[error("{path}: {reason}")]
    Io {
        /// The path.
        path: String,
        /// What the OS said.
        reason: String,
    },
    /// A model file is damaged: bad safetensors header, missing or misshapen tensors,
    /// unreadable metadata.
    #[error("{path}: corrupted model file: {reason}")]
    Corrupt {
        /// The path.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// A readable safetensors file that is not a groundstation Neural-NF model.
    #[error("{path}: not a groundstation Neural-NF model: {reason}")]
    Foreign {
        /// The path.
        path: String,
        /// Why not.
        reason: String,
    },
    /// The feature matrix does not have the model's shape.
    #[error("feature matrix of {len} values is not {rows} rows of {expected_cols} columns")]
    FeatureShape {
        /// Columns the model reads.
        expected_cols: usize,
        /// Rows given.
        rows: usize,
        /// Values given.
        len: usize,
    },
    /// Features named differently from the model's inputs.
    #[error("the model reads features [{model}] but was given [{given}]")]
    FeatureNames {
        /// The model's feature names.
        model: String,
        /// The names given.
        given: String,
    },
    /// A model could not be encoded as a file.
    #[error("encoding the model file: {reason}")]
    Encode {
        /// Why.
        reason: String,
    },
}

impl ModelError {
    /// Whether the error is about the input (a model file that is missing, unreadable,
    /// damaged or of another kind, or features that do not fit it) rather than a
    /// failure of a valid model.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            Self::Io { .. }
                | Self::Corrupt { .. }
                | Self::Foreign { .. }
                | Self::FeatureShape { .. }
                | Self::FeatureNames { .. }
        )
    }
}

/// Nodal coefficient fields of the desirability PDE.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Coefficients {
    /// Conductivity per node (dimensionless), > 0.
    pub k: Vec<f64>,
    /// Running cost per node, 1/m², > 0.
    pub c: Vec<f64>,
}

impl Coefficients {
    /// Checks one positive finite `k` and `c` per row of a `rows`-node mesh.
    pub fn validate(&self, rows: usize) -> Result<(), ModelError> {
        for (field, values) in [("k", &self.k), ("c", &self.c)] {
            if values.len() != rows {
                return Err(ModelError::Length {
                    field,
                    got: values.len(),
                    rows,
                });
            }
            if let Some((node, &value)) = values
                .iter()
                .enumerate()
                .find(|(_, v)| !(v.is_finite() && **v > 0.0))
            {
                return Err(ModelError::NotPositive { field, node, value });
            }
        }
        Ok(())
    }
}

/// A map from intrinsic features to PDE coefficients.
pub trait CoefficientModel: Send + Sync {
    /// A stable identifier of the model and its parameters, for logs and result tables.
    fn id(&self) -> String;
    /// One positive finite `k` and `c` per feature row.
    fn coefficients(&self, features: &Features) -> Result<Coefficients, ModelError>;
    /// The temperature ε the coefficients are meant for, metres: the solve carries
    /// `c / ε²` and reports `V = −ε ln z` ([`crate::solve::Solver::with_temperature`]).
    /// The paper's `V = −ln z` is 1 m.
    fn temperature_m(&self) -> f64 {
        1.0
    }
    /// The form of the geometry features it reads (the paper's unless its columns are
    /// the local ones).
    fn feature_variant(&self) -> crate::features::FeatureVariant {
        crate::features::FeatureVariant::Paper
    }
}

/// The "unlearned PDE" ablation: the same constant `k` and `c` at every node, solved at
/// temperature `temperature_m`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UnlearnedPde {
    /// Conductivity, dimensionless (default 1).
    pub k: f64,
    /// Running cost in units of 1/ε² (default 4).
    pub c: f64,
    /// Temperature ε, metres (default 1, the paper's `V = −ln z`).
    pub temperature_m: f64,
}

impl Default for UnlearnedPde {
    fn default() -> Self {
        Self {
            k: 1.0,
            c: 4.0,
            temperature_m: 1.0,
        }
    }
}

impl UnlearnedPde {
    /// Checks that `k`, `c` and the temperature are positive and finite, naming the bad one.
    pub fn validate(&self) -> Result<(), ModelError> {
        for (key, value) in [
            ("k", self.k),
            ("c", self.c),
            ("temperature_m", self.temperature_m),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(ModelError::InvalidParameter {
                    key,
                    reason: format!("{value} is not a positive finite number"),
                });
            }
        }
        Ok(())
    }

    /// The unlearned PDE re-baselined at temperature `temperature_m`: `k = c = 1`, so
    /// `z ≈ exp(−d / ε)` and `V = −ε ln z` approaches the distance `d` as ε shrinks.
    pub fn at_temperature(temperature_m: f64) -> Self {
        Self {
            k: 1.0,
            c: 1.0,
            temperature_m,
        }
    }
}

impl CoefficientModel for UnlearnedPde {
    fn id(&self) -> String {
        if self.temperature_m == 1.0 {
            format!("unlearned-pde(k={},c={})", self.k, self.c)
        } else {
            format!(
                "unlearned-pde(k={},c={},T={})",
                self.k, self.c, self.temperature_m
            )
        }
    }

    fn temperature_m(&self) -> f64 {
        self.temperature_m
    }

    fn coefficients(&self, features: &Features) -> Result<Coefficients, ModelError> {
        self.validate()?;
        Ok(Coefficients {
            k: vec![self.k; features.rows],
            c: vec![self.c; features.rows],
        })
    }
}

/// The shipped default coefficient model of `plan` and `fly`, as it lies in the
/// repository: the Neural-NF network trained on the `rooms` family, which meets the
/// zero-shot target on every shipped unseen room where the `flight` family's model misses
/// it on the rooms with interior corners (`models/README.md`).
pub const DEFAULT_MODEL_FILE: &str = "models/rooms.safetensors";

/// The bytes of [`DEFAULT_MODEL_FILE`], compiled into the binary (207 kB), so that a copy
/// of it away from its source tree plans with the default model.
pub const DEFAULT_MODEL_BYTES: &[u8] = include_bytes!("../../../models/rooms.safetensors");

/// Which coefficient model plans a field (`--model unlearned|unlearned:ε|PATH`).
#[derive(Debug, Clone, PartialEq)]
pub enum ModelChoice {
    /// The shipped default network ([`DEFAULT_MODEL_BYTES`], compiled in).
    Shipped,
    /// The unlearned PDE with its default constants (k = 1, c = 4, ε = 1 m).
    Unlearned,
    /// The unlearned PDE re-baselined at temperature ε, metres
    /// ([`UnlearnedPde::at_temperature`]).
    UnlearnedAt(f64),
    /// A trained Neural-NF model file (`.safetensors`).
    File(PathBuf),
}

impl Default for ModelChoice {
    /// The shipped default model ([`DEFAULT_MODEL_BYTES`]).
    fn default() -> Self {
        Self::Shipped
    }
}

impl std::str::FromStr for ModelChoice {
    type Err = std::convert::Infallible;

    /// `unlearned` (any case) is the unlearned PDE, `unlearned:ε` the one re-baselined
    /// at temperature ε metres (a positive number); anything else is a model file path.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.eq_ignore_ascii_case("unlearned") {
            return Ok(Self::Unlearned);
        }
        let temperature = s
            .split_once(':')
            .filter(|(head, _)| head.eq_ignore_ascii_case("unlearned"))
            .and_then(|(_, t)| t.parse::<f64>().ok());
        Ok(match temperature {
            Some(t) => Self::UnlearnedAt(t),
            None => Self::File(PathBuf::from(s)),
        })
    }
}

impl std::fmt::Display for ModelChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Unlearned => f.write_str("unlearned"),
            Self::UnlearnedAt(t) => write!(f, "unlearned:{t}"),
            Self::Shipped => f.write_str(&crate::scene::shipped_source(DEFAULT_MODEL_FILE)),
            Self::File(path) => write!(f, "{}", path.display()),
        }
    }
}

impl ModelChoice {
    /// Loads the model: the unlearned PDE, or the network file (one-line errors naming
    /// the file when it is missing, corrupted or not a groundstation model).
    pub fn load(&self) -> Result<Box<dyn CoefficientModel>, ModelError> {
        Ok(match self {
            Self::Unlearned => Box::new(UnlearnedPde::default()),
            Self::UnlearnedAt(t) => {
                let model = UnlearnedPde::at_temperature(*t);
                model.validate()?;
                Box::new(model)
            }
            Self::Shipped => Box::new(shipped_model()?),
            Self::File(path) => Box::new(NeuralModel::load(path)?),
        })
    }
}

/// The shipped default network, parsed from the bytes compiled in.
pub fn shipped_model() -> Result<NeuralModel, ModelError> {
    NeuralModel::from_bytes(DEFAULT_MODEL_BYTES, Path::new(DEFAULT_MODEL_FILE))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn features(rows: usize) -> Features {
        Features {
            names: vec!["a".into(), "b".into()],
            rows,
            data: (0..2 * rows).map(|i| i as f64).collect(),
        }
    }

    #[test]
    fn unlearned_pde_is_constant_and_named_by_its_parameters() {
        let model = UnlearnedPde::default();
        assert_eq!(model.id(), "unlearned-pde(k=1,c=4)");
        let coeffs = model.coefficients(&features(5)).expect("valid");
        assert_eq!(coeffs.k, vec![1.0; 5]);
        assert_eq!(coeffs.c, vec![4.0; 5]);
        coeffs.validate(5).expect("positive");
    }

    #[test]
    fn rejects_non_positive_parameters() {
        let model = UnlearnedPde {
            c: 0.0,
            ..UnlearnedPde::default()
        };
        assert!(matches!(
            model.coefficients(&features(3)),
            Err(ModelError::InvalidParameter { key: "c", .. })
        ));
    }

    #[test]
    fn the_unlearned_pde_at_a_temperature_is_named_by_it_and_refuses_a_bad_one() {
        let model = UnlearnedPde::at_temperature(0.25);
        assert_eq!(model.id(), "unlearned-pde(k=1,c=1,T=0.25)");
        assert_eq!(model.temperature_m(), 0.25);
        assert_eq!(
            "unlearned:0.25".parse::<ModelChoice>(),
            Ok(ModelChoice::UnlearnedAt(0.25))
        );
        assert_eq!(ModelChoice::UnlearnedAt(0.25).to_string(), "unlearned:0.25");
        let Err(e) = ModelChoice::UnlearnedAt(-1.0).load() else {
            panic!("a negative temperature loads");
        };
        assert!(e.to_string().contains("temperature_m"), "{e}");
    }

    #[test]
    fn validate_names_the_bad_node_and_length() {
        let coeffs = Coefficients {
            k: vec![1.0, f64::NAN],
            c: vec![1.0, 1.0],
        };
        assert!(matches!(
            coeffs.validate(2),
            Err(ModelError::NotPositive {
                field: "k",
                node: 1,
                ..
            })
        ));
        assert!(matches!(
            coeffs.validate(3),
            Err(ModelError::Length {
                field: "k",
                got: 2,
                rows: 3
            })
        ));
    }

    #[test]
    fn trait_is_object_safe() {
        let models: Vec<Box<dyn CoefficientModel>> = vec![Box::new(UnlearnedPde::default())];
        assert_eq!(
            models[0].coefficients(&features(2)).expect("valid").k.len(),
            2
        );
    }
}
