//! # kreisel (the workstation library)
//!
//! What the workstation's `kreisel` command does beyond parsing its arguments, so that the
//! binary stays thin and tests can call the same code: choosing and opening a rig (simulated or
//! real devices) with its operator ([`workstation`]); the thesis's scenario end to end ([`demo`]).

pub mod demo;
pub mod workstation;
