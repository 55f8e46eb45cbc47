//! Gaussian-process model of the load ratio F_max / F_static from corrected impact features:
//! training (log marginal likelihood with analytic gradients, L-BFGS, seeded restarts, faer
//! Cholesky), JSON export, validated loading, and allocation-free inference per wheel.
//! Pure: the only I/O is in the `load` / `save` helpers, which take a path.

pub mod dataset;
pub mod eval;
pub mod inputs;
pub mod kernel;
pub mod model;
pub mod train;

pub use dataset::{Dataset, DatasetHeader, DatasetRow, DATASET_SCHEMA_VERSION};
pub use eval::{eval, eval_each, EvalReport};
pub use inputs::{InputName, InputSource, RecordInputs};
pub use kernel::KernelKind;
pub use model::{
    Approximation, Domain, GpModel, Hyperparameters, ModelFile, OutputTransform, PhysicsPrior,
    PredictScratch, Prediction, PredictiveNoise, Provenance, TrainingSummary, MODEL_KIND,
    MODEL_SCHEMA_VERSION,
};
pub use train::{train, train_xy, Objective, TrainOptions, TrainReport};

/// Errors of this crate; each names the file, field or row concerned.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: String,
        /// Cause.
        #[source]
        source: std::io::Error,
    },
    /// The file is not valid JSON of the expected shape.
    #[error("{path}: line {line}: {source}")]
    Json {
        /// File.
        path: String,
        /// Line (1-based; 0 when unknown).
        line: usize,
        /// Cause.
        #[source]
        source: serde_json::Error,
    },
    /// The file parsed but a field is wrong.
    #[error("{path}: field `{field}`: {reason}")]
    Invalid {
        /// File.
        path: String,
        /// Field.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// Training or evaluation could not proceed.
    #[error("training: {0}")]
    Training(String),
}
