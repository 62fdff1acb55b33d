//! Placeholder until the synth benchmark lands.
fn main() {}
