//! The serial turntable: the wire protocol ([`protocol`]), the host driver ([`driver`]) and a
//! simulated firmware behind a real pseudo-terminal ([`firmware`]).
//!
//! The protocol is specified in `firmware-notes/turntable-protocol.md`; the driver and the
//! simulator share [`protocol`]'s encoder and decoder so they cannot drift apart, and the
//! driver's tests run against the simulator over a real pty, by path, exactly as it talks to
//! `/dev/ttyACM0`.

pub mod driver;
pub mod firmware;
pub mod protocol;

pub use driver::{DriverConfig, SerialTurntable};
pub use firmware::{FirmwareConfig, FirmwareStats, SimFirmware};
