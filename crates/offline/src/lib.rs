//! Offline workbench: runs the twin through the same DSP as operation to derive correction
//! functions, generate labelled training datasets, and diagnose model discrepancy.

pub mod corrections;
pub mod dataset;
pub mod diagnose;
pub mod strike;
