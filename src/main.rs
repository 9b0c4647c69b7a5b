//! `kreisel`: the workstation command line. Thin: it parses arguments and calls the crates.
fn main() {}
