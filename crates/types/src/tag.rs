//! External vehicle identity: one tag per vehicle as a wayside RFID/AEI tag reader reports it,
//! the input that lets flatd recognise a wheel on its next passage.

use serde::{Deserialize, Serialize};

/// Which way a vehicle runs relative to its own numbering.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Orientation {
    /// The vehicle's end 1 (its axle 1) leads in the direction of travel.
    #[default]
    Forward,
    /// The vehicle's end 2 leads: its axles pass in reverse order and its sides are swapped.
    Reversed,
}

/// One vehicle tag read at the site (MCAP topic `/flatd/vehicle_tags`, one JSON message per
/// tagged vehicle; `docs/recording-format.md`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleTag {
    /// Time the tag was read (the vehicle's centre at the reader), ns, on the samples' clock.
    pub time_ns: i64,
    /// The vehicle's identity as the tag gives it (e.g. a UIC/EVN number).
    pub vehicle_id: String,
    /// Orientation, when the reader reports it (absent: forward).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub orientation: Option<Orientation>,
    /// Direction of travel in site coordinates (+1 along x, -1 against), when the reader
    /// reports it (absent: +1). Needed to name a wheel's side in the vehicle's own frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub direction: Option<i8>,
}
