//! Criterion benches for the acquire crate (to be written).
fn main() {}
