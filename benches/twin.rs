//! Criterion benches for the twin crate (to be written).
fn main() {}
