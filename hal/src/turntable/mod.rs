//! The serial turntable: the wire protocol ([`protocol`]), the host driver ([`driver`]) and the
//! operator's commands ([`command`]). Its simulated firmware, behind a real pseudo-terminal, is
//! `kreisel_sim::firmware`.
//!
//! The protocol is specified in `firmware-notes/turntable-protocol.md`; the driver and the
//! simulator share [`protocol`]'s encoder and decoder so they cannot drift apart, and the
//! driver's tests run against the simulator over a real pty, by path, exactly as it talks to
//! `/dev/ttyACM0`.

pub mod command;
pub mod driver;
pub mod protocol;

pub use driver::{DriverConfig, SerialTurntable};
