//! # kreisel (the workstation library)
//!
//! What the workstation's `kreisel` command does beyond parsing its arguments, so that the
//! binary stays thin and tests can call the same code: choosing and opening a rig (simulated or
//! real devices) with its operator ([`workstation`]); the simulated rig's captures and object
//! models ([`rig`]); one learning run and the stages' times ([`learn`]); the default nets
//! ([`zoo`]); new objects learnt onto trained nets ([`onboard`]); the thesis's scenario end to
//! end ([`demo`]); the operator's web page over a data folder ([`console`]).

pub mod console;
pub mod demo;
pub mod learn;
pub mod onboard;
pub mod rig;
pub mod workstation;
pub mod zoo;
