//! Wheel defects and the ground truth that synthetic recordings carry beside the samples.

use serde::{Deserialize, Serialize};

/// Rail (and so wheel) side, seen in the site's positive direction of travel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// Left rail.
    Left,
    /// Right rail.
    Right,
}

impl Side {
    /// Index 0 for left, 1 for right.
    pub fn index(self) -> usize {
        match self {
            Side::Left => 0,
            Side::Right => 1,
        }
    }
}

/// Shape of a wheel flat.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "shape")]
pub enum FlatShape {
    /// A fresh flat: a chord of the wheel, depth fixed by length and radius.
    New,
    /// A worn, rounded flat: z = -(d/2)(1 - cos(2 pi x / L)), length and depth independent.
    Rounded,
    /// Between the two: `wear` = 0 is new, 1 is rounded.
    Intermediate {
        /// Blend from new (0) to rounded (1).
        wear: f64,
    },
}

/// A wheel flat.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FlatSpec {
    /// Shape.
    #[serde(flatten)]
    pub shape: FlatShape,
    /// Length along the tread, m.
    pub length_m: f64,
    /// Depth, m. For a new flat this is derived from length and radius when absent.
    pub depth_m: Option<f64>,
    /// Angular position of the flat's centre on the wheel at the time the wheel enters the
    /// model, rad.
    pub angle_rad: f64,
}

impl FlatSpec {
    /// Depth of a fresh chord flat of `length_m` on a wheel of `radius_m`.
    pub fn chord_depth_m(length_m: f64, radius_m: f64) -> f64 {
        radius_m - (radius_m * radius_m - length_m * length_m / 4.0).sqrt()
    }

    /// Depth, m, using the chord depth for new flats when none is given.
    pub fn depth_or_chord_m(&self, radius_m: f64) -> f64 {
        self.depth_m
            .unwrap_or_else(|| Self::chord_depth_m(self.length_m, radius_m))
    }
}

/// One true impact of a flat on the rail in a synthetic recording.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImpactTruth {
    /// Time of the peak contact force, ns.
    pub t_ns: i64,
    /// Position of the wheel along the track at that time, site coordinates, m.
    pub position_m: f64,
    /// Peak contact force of this impact, N.
    pub peak_contact_force_n: f64,
}

/// Ground truth for one wheel in one passage of a synthetic recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WheelTruth {
    /// Axle index in the train, 0 = leading axle.
    pub axle_index: u32,
    /// Wheel side.
    pub side: Side,
    /// Static wheel load, N.
    pub static_load_n: f64,
    /// The flat on this wheel, if any.
    pub flat: Option<FlatSpec>,
    /// True F_max / F_static over the instrumented zone (1 plus dynamic wobble for a healthy wheel).
    pub load_ratio: f64,
    /// True peak contact force over the instrumented zone, N.
    pub peak_contact_force_n: f64,
    /// Impacts of the flat within the modelled zone.
    pub impacts: Vec<ImpactTruth>,
}

/// Ground truth for one train passage of a synthetic recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PassageTruth {
    /// Index of the train in the recording, from 0.
    pub train_index: u32,
    /// Direction: +1 in the site's positive x direction, -1 against it.
    pub direction: i8,
    /// Speed at the site, m/s (constant over the passage).
    pub speed_mps: f64,
    /// Time at which the leading axle passes x = 0, ns.
    pub t_axle0_at_origin_ns: i64,
    /// Axle positions from the leading axle, m (0 for the first).
    pub axle_offsets_m: Vec<f64>,
    /// Per-wheel truth, both sides for every axle.
    pub wheels: Vec<WheelTruth>,
}
