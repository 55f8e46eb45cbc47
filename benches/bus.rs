//! Criterion benches for the bus crate (to be written).
fn main() {}
