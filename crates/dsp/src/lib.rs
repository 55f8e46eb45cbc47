//! Signal processing of flatd: turns six aligned rail-acceleration channels into one
//! [`flatd_types::WheelRecord`] per wheel per passage — axle trajectories from the quasi-static
//! signatures, flat impacts from high-frequency bursts, impact features (peak, RMS, RMS around
//! the pinned–pinned bands), corrections for position, speed and load, and severity.
//!
//! Pure: reads no clock and opens no file. Plan once ([`Analyzer::new`]), then stream
//! ([`Analyzer::push`], [`Analyzer::finish`]).

// Numeric code over parallel per-channel arrays reads better with explicit indices.
#![allow(clippy::needless_range_loop)]

pub mod analyzer;
pub mod corrections;
pub mod faults;
pub mod filter;
pub mod passage;
pub mod strike;
pub mod synth;
pub mod track;
pub(crate) mod weigh;

pub use analyzer::{Analyzer, AnalyzerOptions};
pub use corrections::{CorrectionTable, Provenance, SensorAttenuation, SpeedLevelMap};
pub use passage::{AxleTrack, PassageAnalysis};
pub use strike::{SensorWindow, StrikeEstimator, StrikeOptions, StrikeTransfer};

/// Errors of the DSP set-up. Analysis itself never fails: a bad passage is data with flags.
#[derive(Debug, thiserror::Error)]
pub enum DspError {
    /// A filter could not be designed for the site's sample rate and track.
    #[error("site `{site}`: {what}: {source}")]
    Filter {
        /// Site id.
        site: String,
        /// Which filter.
        what: String,
        /// Cause.
        source: filter::DesignError,
    },
    /// The site cannot be analysed (sensor layout, sample rate).
    #[error("site `{site}`: {reason}")]
    Site {
        /// Site id.
        site: String,
        /// What is wrong.
        reason: String,
    },
    /// The correction table is malformed or does not belong to this site.
    #[error("correction table: {0}")]
    Corrections(String),
    /// The strike-force deconvolution cannot be planned (its options, or a transfer on
    /// another frequency grid).
    #[error("strike force: {0}")]
    Strike(String),
    /// An option is out of range.
    #[error("analyzer option `{name}` = {value}: {reason}")]
    Option {
        /// Option name.
        name: &'static str,
        /// Value given.
        value: f64,
        /// What is allowed.
        reason: &'static str,
    },
}
