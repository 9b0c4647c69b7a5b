//! What the trainer's bench binaries share: progress printed as notes, `--name value` flags.

use kreisel_trainer::synth::run::Progress;

/// Prints the trainer's notes, ignores its bars.
pub struct Log;

impl Progress for Log {
    fn stage(&self, _: &str, _: u64) {}
    fn advance(&self, _: u64) {}
    fn note(&self, line: &str) {
        println!("  {line}");
    }
}

/// The value after the flag `name`, parsed (`None`: absent or unparsable).
pub fn arg<T: std::str::FromStr>(name: &str) -> Option<T> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
}
