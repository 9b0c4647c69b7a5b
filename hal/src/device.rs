//! The device traits every backend implements (real ones in this crate, the simulated rig in
//! `kreisel-sim`). Opening a device from a URI is [`crate::uri`].

use crate::error::Result;
use crate::frame::{RgbdFrame, StillFrame};
use crate::geometry::Intrinsics;
use std::time::Duration;

/// What a device says about itself.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DeviceInfo {
    /// The URI it was opened with.
    pub uri: String,
    /// Model name (`Intel RealSense SR300`, `Nikon DSC D3400`, `Kreisel turntable`).
    pub model: String,
    /// Serial number or port, if known.
    pub serial: Option<String>,
    /// Firmware version, if known.
    pub firmware: Option<String>,
}

/// An RGB-D camera streaming colour and registered depth.
///
/// Frames go into a bounded queue (the last few seconds); a consumer polls it. A consumer that
/// polls late loses the oldest frames, as with librealsense's frame queue.
pub trait RgbdCamera: Send {
    fn info(&self) -> DeviceInfo;
    /// Colour intrinsics (depth is registered to colour).
    fn intrinsics(&self) -> Intrinsics;
    /// Metres per depth unit, as the camera reports it (SR300: 1/8000 m by default; D400
    /// series: 1/1000 m).
    fn depth_scale_m(&self) -> f64;
    /// Starts streaming.
    fn start(&mut self) -> Result<()>;
    /// Stops streaming.
    fn stop(&mut self) -> Result<()>;
    /// Drops every queued frame.
    fn flush(&mut self) -> Result<()>;
    /// Takes every frame queued since the last call, oldest first.
    fn poll_frames(&mut self) -> Result<Vec<RgbdFrame>>;
    /// Waits for the next frame.
    fn wait_frame(&mut self, timeout: Duration) -> Result<RgbdFrame>;
    /// Takes every queued frame, like [`RgbdCamera::poll_frames`], and keeps those whose host
    /// time lies within `window_ns` of `host_time_ns` (timestamp matching needs no others).
    /// Backends that decode frames lazily (the simulator) override it to skip the rest.
    fn frames_near(
        &mut self,
        host_time_ns: crate::clock::TimeNs,
        window_ns: crate::clock::TimeNs,
    ) -> Result<Vec<RgbdFrame>> {
        let mut frames = self.poll_frames()?;
        frames.retain(|f| (f.host_time_ns - host_time_ns).abs() <= window_ns);
        Ok(frames)
    }
}

/// Where a DSLR stores a shot before it is downloaded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CaptureTarget {
    /// Internal RAM: every shot must be downloaded before the next (Nikon's default).
    Ram,
    /// The memory card: shots are kept on the card as well.
    Card,
}

/// A still camera (the DSLR): trigger, then download.
pub trait StillCamera: Send {
    fn info(&self) -> DeviceInfo;
    /// Nominal intrinsics at the delivered resolution.
    fn intrinsics(&self) -> Intrinsics;
    fn set_capture_target(&mut self, target: CaptureTarget) -> Result<()>;
    /// Triggers a shot and downloads it (blocks for the whole capture + download).
    fn capture(&mut self) -> Result<StillFrame>;
}

/// State of the turntable.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TurntableStatus {
    /// Whether the turntable knows where zero is.
    pub homed: bool,
    /// Whether it is moving (or settling after a move).
    pub moving: bool,
    /// Where it is, radians in `[0, 2π)`.
    pub angle_rad: f64,
    /// Where it is going.
    pub target_rad: f64,
    /// Speed, radians per second.
    pub speed_rad_s: f64,
}

/// The turntable. Angles are radians, positive counter-clockwise seen from above.
pub trait Turntable: Send {
    fn info(&self) -> DeviceInfo;
    /// Finds the home position (angle 0) and waits until there.
    fn home(&mut self) -> Result<()>;
    /// Turns to an absolute angle, waits until the turntable stands still, and returns the
    /// angle it reports having reached.
    fn rotate_to(&mut self, angle_rad: f64) -> Result<f64>;
    /// Turns by a relative angle; as [`Turntable::rotate_to`].
    fn rotate_by(&mut self, delta_rad: f64) -> Result<f64>;
    /// The angle it reports now.
    fn position(&mut self) -> Result<f64>;
    /// Sets the speed for the next moves.
    fn set_speed(&mut self, speed_rad_s: f64) -> Result<()>;
    fn status(&mut self) -> Result<TurntableStatus>;
}
