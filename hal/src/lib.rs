//! # kreisel-hal
//!
//! The hardware abstraction layer of Kreisel: everything that touches the capture rig.
//!
//! - [`geometry`]: pinhole intrinsics, poses and the frame conventions every crate shares.
//! - [`clock`]: wall-clock and simulated clocks, so the simulated rig runs faster than real time.
//! - [`frame`]: what the cameras deliver ([`frame::RgbdFrame`], [`frame::StillFrame`]).
//! - [`device`]: the device traits ([`device::RgbdCamera`], [`device::StillCamera`],
//!   [`device::Turntable`]) and opening a device from a URI.
//! - [`turntable`]: the serial turntable protocol, its driver and the simulated firmware that
//!   runs behind a real pseudo-terminal.
//! - [`sim`]: the simulated rig: rasteriser, procedural objects, rig and bin scenes, sensor models.
//! - [`capture`]: capture sessions (background frame, sequences × turntable stops, timestamp
//!   matching) and the capture folder format.
//!
//! Real camera backends live behind cargo features: `gphoto2` (Nikon D3400 through libgphoto2)
//! and `realsense` (RGB-D cameras through librealsense2).

pub mod calibration;
pub mod capture;
pub mod clock;
pub mod device;
pub mod error;
pub mod frame;
pub mod fsutil;
pub mod geometry;
pub mod sim;
pub mod sync;
pub mod turntable;

#[cfg(feature = "gphoto2")]
pub mod gphoto;
#[cfg(feature = "realsense")]
pub mod realsense;

pub use error::{HalError, Result};
