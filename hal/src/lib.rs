//! # kreisel-hal
//!
//! The hardware abstraction layer of Kreisel: the types and devices every other crate shares,
//! and nothing heavier. The robot's runtime links it, so it holds no renderer, no tag detector
//! and no solver.
//!
//! - [`geometry`]: pinhole intrinsics, poses and the frame conventions every crate shares.
//! - [`clock`]: wall-clock and simulated clocks, so the simulated rig runs faster than real time.
//! - [`frame`]: what the cameras deliver ([`frame::RgbdFrame`], [`frame::StillFrame`]).
//! - [`device`]: the device traits ([`device::RgbdCamera`], [`device::StillCamera`],
//!   [`device::Turntable`]).
//! - [`uri`]: opening a real device from a URI, listing the devices this build can open.
//! - [`rig`]: [`rig::Rig`] (the three devices of a capture rig) and [`rig::Operator`].
//! - [`board`]: AprilTag 36h11 patterns and the tag board lying on the turntable.
//! - [`turntable`]: the serial turntable protocol and its host driver.
//! - [`capture`]: the capture folder format every later stage reads.
//! - [`sync`]: timestamp matching of RGB-D frames and stills.
//! - [`draw`]: the one small drawing and text helper of every plot, contact sheet and overlay.
//!
//! Real camera backends live behind cargo features: `gphoto2` (Nikon D3400 through libgphoto2)
//! and `realsense` (RGB-D cameras through librealsense2). The simulated twin of every device is
//! the `kreisel-sim` crate; capture sessions and calibration are `kreisel-capture`.

pub mod board;
pub mod capture;
pub mod clock;
pub mod device;
pub mod draw;
pub mod error;
pub mod frame;
pub mod fsutil;
pub mod geometry;
pub mod rig;
pub mod sync;
pub mod turntable;
pub mod uri;

#[cfg(feature = "gphoto2")]
pub mod gphoto;
#[cfg(feature = "realsense")]
pub mod realsense;

pub use error::{HalError, Result};
