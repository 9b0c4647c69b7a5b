//! A rig: the three devices of a capture rig and the operator who places the object.
//!
//! Both the real rig (devices opened from URIs, a person at the terminal) and the simulated
//! rig (`kreisel-sim`) build one; capture sessions and the calibration turn (`kreisel-capture`)
//! run on either.

use crate::capture::RigTruth;
use crate::clock::Clock;
use crate::device::{RgbdCamera, StillCamera, Turntable};
use crate::error::Result;
use std::sync::Arc;

/// The person (or, on the simulated rig, the simulation) that puts the object on the turntable.
pub trait Operator {
    /// Make sure the turntable is empty for the background frame.
    fn clear_turntable(&mut self) -> Result<()>;
    /// Put the object on the turntable for `sequence` (a different face up each time).
    /// `resuming` says the sequence was started before: on a real rig the object should still
    /// be standing as it was.
    fn place_object(&mut self, sequence: u32, resuming: bool) -> Result<()>;
}

/// The three devices of a rig, and the host clock they are stamped with.
pub struct Rig {
    pub rgbd: Box<dyn RgbdCamera>,
    pub still: Box<dyn StillCamera>,
    pub turntable: Box<dyn Turntable>,
    pub clock: Arc<dyn Clock>,
    /// The simulated rig's true camera placement (written to `ground_truth/rig.json`).
    pub truth: Option<RigTruth>,
}
