//! Criterion benches for the model crate (to be written).
fn main() {}
