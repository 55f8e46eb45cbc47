//! Detector health: the state of each sensor and whether the detector is fit to judge.

use serde::{Deserialize, Serialize};

use crate::N_CHANNELS;

/// State of one sensor channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SensorState {
    /// Delivering plausible data.
    #[default]
    Ok,
    /// Delivering no data, or a flat line.
    Dead,
    /// Hitting its range limit.
    Saturated,
    /// Noise floor well above its usual level.
    Noisy,
    /// Offset or low-frequency content drifting.
    Drifting,
    /// Its signals disagree with the other sensors' over a train (polarity reversed, or a gain
    /// far from theirs: a sensor mounted upside down, wired backwards or set to a wrong
    /// sensitivity); the passages are analysed without it.
    Inconsistent,
}

/// Health of the detector at a point in time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorHealth {
    /// When it was assessed, ns.
    pub t_ns: i64,
    /// Per channel, in site channel order.
    pub sensors: [SensorState; N_CHANNELS],
    /// Enough sensors work on both rails to judge wheels.
    pub fit_to_judge: bool,
    /// Why, for a person.
    pub detail: String,
}
