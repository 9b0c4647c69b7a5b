//! Shooting one matched pair at a turntable stop: a DSLR still and the RGB-D frame nearest it
//! in host time, shot again when none is close enough. Both capture sessions and the
//! calibration turn shoot this way.

use kreisel_hal::clock::TimeNs;
use kreisel_hal::frame::{RgbdFrame, StillFrame};
use kreisel_hal::rig::Rig;
use kreisel_hal::sync::match_greedy;
use kreisel_hal::{HalError, Result};
use std::time::Duration;

/// Stills shot at a stop before giving up, unless configured otherwise.
pub const DEFAULT_ATTEMPTS: u32 = 4;

/// How a pair is shot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shooting {
    /// Pairs further apart than this are discarded.
    pub max_dt: Duration,
    /// Stills shot before giving up.
    pub attempts: u32,
}

/// A matched pair.
pub struct Pair {
    /// The RGB-D frame nearest the still.
    pub rgbd: RgbdFrame,
    /// The still as downloaded.
    pub still: StillFrame,
    /// `still − rgbd` host time.
    pub dt_ns: TimeNs,
}

/// Shoots stills until one matches an RGB-D frame; returns it and how many were discarded.
pub fn shoot_pair(rig: &mut Rig, config: &Shooting, what: &str) -> Result<(Pair, u32)> {
    let max_dt_ns = config.max_dt.as_nanos() as TimeNs;
    let mut nearest_ms = f64::INFINITY;
    for attempt in 0..config.attempts {
        rig.rgbd.flush()?;
        let still = rig.still.capture()?;
        // Frames further than max dt can never match; twice the window keeps the nearest
        // neighbours for the log line below.
        let frames = rig.rgbd.frames_near(still.host_time_ns, 2 * max_dt_ns)?;
        let times: Vec<TimeNs> = frames.iter().map(|f| f.host_time_ns).collect();
        let result = match_greedy(&[still.host_time_ns], &times, max_dt_ns);
        if let Some(p) = result.pairs.first() {
            let (rgbd_index, dt_ns) = (p.rgbd, p.dt_ns);
            let rgbd = frames
                .into_iter()
                .nth(rgbd_index)
                .ok_or_else(|| HalError::invalid("match", "matched frame index out of range"))?;
            return Ok((Pair { rgbd, still, dt_ns }, attempt));
        }
        let nearest = times
            .iter()
            .map(|t| (t - still.host_time_ns).abs() as f64 / 1e6)
            .fold(f64::INFINITY, f64::min);
        nearest_ms = nearest_ms.min(nearest);
        if frames.is_empty() {
            tracing::warn!(
                "{what}: still {} discarded, no RGB-D frame within {:.0} ms (frames dropped)",
                still.file_name,
                2.0 * config.max_dt.as_secs_f64() * 1e3
            );
        } else {
            tracing::warn!(
                "{what}: still {} discarded, nearest RGB-D frame {nearest:.1} ms away",
                still.file_name
            );
        }
    }
    Err(HalError::DeviceError {
        device: rig.rgbd.info().uri,
        command: format!("capture {what}"),
        reason: format!(
            "no RGB-D frame within {:.1} ms of any of {} stills (nearest: {}); \
             is the camera streaming?",
            config.max_dt.as_secs_f64() * 1e3,
            config.attempts,
            if nearest_ms.is_finite() {
                format!("{nearest_ms:.1} ms")
            } else {
                "none at all".to_string()
            }
        ),
    })
}
