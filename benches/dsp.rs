//! Criterion benches for the dsp crate (to be written).
fn main() {}
