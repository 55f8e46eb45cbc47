//! Domain types shared by every flatd crate: units-bearing site configuration, sample blocks,
//! wheel records, alerts and synthetic ground truth. No I/O beyond parsing text handed in.

pub mod health;
pub mod record;
pub mod samples;
pub mod site;
pub mod tag;
pub mod truth;

pub use health::*;
pub use record::*;
pub use samples::*;
pub use site::*;
pub use tag::*;
pub use truth::*;

/// Number of accelerometer channels at a site: three per rail in consecutive bays.
pub const N_CHANNELS: usize = 6;

/// Version of the twin physics. Bumped whenever a change alters simulated signals, so that models
/// and correction functions derived from an older twin are recognised as such.
pub const TWIN_VERSION: &str = "twin-1";

/// Standard gravity, m/s^2.
pub const G_MPS2: f64 = 9.80665;
