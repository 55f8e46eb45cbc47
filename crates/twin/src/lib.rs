//! flatd digital twin: a finite-element vertical vehicle-track interaction model of one rail
//! (Timoshenko rail, finite-width pads, sleepers, ballast), a moving unsprung mass with Hertz
//! contact, wheel flats entering through the wheel-centre trajectory, roughness, sensors, and
//! six-channel site recordings of whole trains. Pure: reads no clock; only `Scenario::from_file`
//! reads a file.
//!
//! The two rails are modelled as independent (no cross-coupling through sleepers), and the
//! wheels on one rail are simulated each on its own copy of the same linear track and
//! superposed (wheel-wheel coupling through the rail is neglected); up to four such runs step
//! side by side through one factorisation (`TwinModel::run_wheels`), each giving the result it
//! gives alone bit for bit. See `docs/validation.md`.

// Matrix kernels index several arrays with one index; iterator chains would hide the algebra.
#![allow(clippy::needless_range_loop)]

pub mod analysis;
pub mod band;
pub mod element;
pub mod scenario;
pub mod sim;
pub mod track;
pub mod wheel;

pub use analysis::{impact, receptance, ImpactReport, ImpactRequest, Receptance, SupportPoint};
pub use scenario::{check as check_scenario, simulate, Scenario, SimRecording};
pub use sim::{MovingLoad, TrackLayout, TwinModel, TwinOptions, WheelResult, WheelRun};
pub use wheel::{RoughnessSpec, RoughnessSpectrum};

/// Errors of the twin. Every message names the parameter, file or time that was wrong.
#[derive(Debug, thiserror::Error)]
pub enum TwinError {
    /// A parameter is non-physical or out of the model's range.
    #[error("`{parameter}` = {value}: {reason}")]
    InvalidParameter {
        /// Parameter name, dotted as in the files where there is one.
        parameter: String,
        /// The value as given.
        value: String,
        /// What is allowed.
        reason: String,
    },
    /// The site or track file did not load.
    #[error(transparent)]
    Config(#[from] flatd_types::ConfigError),
    /// A scenario file could not be read.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// File.
        path: std::path::PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// A scenario file did not parse (unknown key, wrong type, line given by toml).
    #[error("{path}: {message}")]
    Parse {
        /// File.
        path: std::path::PathBuf,
        /// What the parser said.
        message: String,
    },
    /// The numerical solution failed (singular matrix, non-finite state).
    #[error("numerical failure: {0}")]
    Numerical(String),
}

impl TwinError {
    /// An [`TwinError::InvalidParameter`] for a numeric value.
    pub fn invalid(parameter: &str, value: f64, reason: &str) -> Self {
        Self::InvalidParameter {
            parameter: parameter.to_string(),
            value: value.to_string(),
            reason: reason.to_string(),
        }
    }
}
