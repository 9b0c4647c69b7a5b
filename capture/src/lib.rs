//! # kreisel-capture
//!
//! Capture sessions (thesis "Fast Training of Convolutional Neural Networks for Scene
//! Understanding", section 3.1.1) and the rig calibration from AprilTags ([`calibration`],
//! section 3.2), on any [`kreisel_hal::rig::Rig`]: real devices or the simulated rig. The
//! calibration turn is itself a short capture, and a capture starts with one, so both live here;
//! this crate holds the heavy parts (the AprilTag C library, the Levenberg–Marquardt solver) that
//! the robot's runtime never links. The folder format it writes is [`kreisel_hal::capture`].
//!
//! A session captures a background frame with no object on the turntable, then `sequences`
//! placements of the object (a different face up each time) × `stops` turntable angles. At every
//! stop the RGB-D stream and a DSLR still are matched by timestamp ([`kreisel_hal::sync`]); a still with
//! no RGB-D frame close enough is discarded, counted, and the stop is shot again.
//!
//! The folder a session writes is documented in [`kreisel_hal::capture`], beside its types.

pub mod calibration;
pub mod session;
pub mod shoot;
