//! The operator's turntable commands (`kreisel rig turntable home|goto|stop|status`): each one
//! runs against an open [`SerialTurntable`] and returns the text to print, so the command line
//! stays a thin call and the commands are tested against the simulated firmware.

use super::driver::{DriverConfig, SerialTurntable};
use super::protocol::{MotionState, StatusReport};
use crate::clock::SystemClock;
use crate::device::Turntable;
use crate::error::{HalError, Result};
use crate::uri::DeviceUri;
use std::sync::Arc;

/// What the operator asked for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// Find the home sensor (after waiting for a motion still under way).
    Home,
    /// Turn the shortest way to an absolute angle, homing first if needed.
    Goto {
        /// Degrees, any finite value (negative and beyond a turn are taken modulo 360).
        angle_deg: f64,
    },
    /// Stop any motion; clears the `FAULT` state.
    Stop,
    /// State, fault flags, angles and speed.
    Status,
}

/// Opens the turntable at a `serial:<path>` URI with the default driver settings.
pub fn open(uri: &str) -> Result<SerialTurntable> {
    match DeviceUri::parse(uri)? {
        DeviceUri::Serial(path) => {
            SerialTurntable::open(&path, DriverConfig::default(), Arc::new(SystemClock::new()))
        }
        _ => Err(HalError::BadUri {
            uri: uri.to_string(),
            reason: "not a turntable URI (expected serial:<path>, or sim:turntable)".into(),
        }),
    }
}

/// Runs `action` and returns what to print (one or more lines, no trailing newline).
pub fn run(tt: &mut SerialTurntable, action: Action) -> Result<String> {
    match action {
        Action::Home => {
            tt.home()?;
            Ok("homed".to_string())
        }
        Action::Goto { angle_deg } => {
            if !angle_deg.is_finite() {
                return Err(HalError::invalid(
                    "angle",
                    format!("{angle_deg} is not a number of degrees"),
                ));
            }
            let mut out = String::new();
            if !tt.report()?.homed {
                out.push_str("not homed: homing first\n");
                tt.home()?;
            }
            let reached = tt.rotate_to(angle_deg.to_radians())?;
            out.push_str(&format!("at {:.3}°", reached.to_degrees()));
            Ok(out)
        }
        Action::Stop => {
            let before = tt.report()?;
            let at = tt.stop()?;
            let after = tt.report()?;
            let mut out = String::new();
            if before.state == MotionState::Fault {
                out.push_str(&format!(
                    "FAULT cleared (faults were: {})\n",
                    faults(&before)
                ));
            }
            out.push_str(&format!(
                "stopped at {:.3}°, {}",
                at.to_degrees(),
                if after.homed { "homed" } else { "not homed" }
            ));
            Ok(out)
        }
        Action::Status => {
            let st = tt.report()?;
            let info = tt.info();
            let spr = tt.steps_per_rev();
            let state = match st.state {
                MotionState::Idle => "IDLE (standing)",
                MotionState::Moving => "MOVING",
                MotionState::Settling => "SETTLING",
                MotionState::Homing => "HOMING",
                MotionState::Fault => "FAULT (`stop` clears it)",
            };
            Ok(format!(
                "{} ({}{}{}): {state}, faults: {}, {}, at {:.3}°, target {:.3}°, speed {:.1}°/s",
                info.model,
                info.uri,
                info.firmware
                    .map(|f| format!(", firmware {f}"))
                    .unwrap_or_default(),
                info.serial
                    .map(|s| format!(", serial {s}"))
                    .unwrap_or_default(),
                faults(&st),
                if st.homed { "homed" } else { "not homed" },
                steps_to_deg(st.position_steps, spr),
                steps_to_deg(st.target_steps, spr),
                st.speed_mdeg_s as f64 / 1000.0
            ))
        }
    }
}

/// Decoded fault flags: `DRIVER, STALL`, `none`, plus any bits protocol 1 does not define.
fn faults(st: &StatusReport) -> String {
    let mut names: Vec<String> = st.faults.names().iter().map(|n| n.to_string()).collect();
    let known = super::protocol::FaultFlags::STALL
        | super::protocol::FaultFlags::HOME_SENSOR
        | super::protocol::FaultFlags::DRIVER;
    if st.faults.0 & !known != 0 {
        names.push(format!("unknown bits {:02X}", st.faults.0 & !known));
    }
    if names.is_empty() {
        "none".to_string()
    } else {
        names.join(", ")
    }
}

/// Steps on the multi-turn counter as degrees in `[0, 360)`.
fn steps_to_deg(steps: i32, steps_per_rev: u32) -> f64 {
    let spr = steps_per_rev.max(1) as i64;
    (steps as i64).rem_euclid(spr) as f64 * 360.0 / spr as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::turntable::protocol::FaultFlags;

    #[test]
    fn fault_flags_are_decoded_and_unknown_bits_shown() {
        let st = |f: u8| StatusReport {
            state: MotionState::Fault,
            homed: true,
            position_steps: 0,
            target_steps: 0,
            speed_mdeg_s: 30_000,
            faults: FaultFlags(f),
        };
        assert_eq!(faults(&st(0)), "none");
        assert_eq!(faults(&st(0x05)), "STALL, DRIVER");
        assert_eq!(faults(&st(0x84)), "DRIVER, unknown bits 80");
    }

    #[test]
    fn steps_are_shown_as_degrees_within_one_turn() {
        assert_eq!(steps_to_deg(-1600, 57_600), 350.0);
        assert_eq!(steps_to_deg(57_600 + 14_400, 57_600), 90.0);
    }

    #[test]
    fn only_serial_uris_open() {
        let e = open("gphoto2:auto").unwrap_err().to_string();
        assert!(e.contains("gphoto2:auto") && e.contains("serial:"), "{e}");
        let e = open("serial:/dev/ttyKREISEL-none").unwrap_err().to_string();
        assert!(e.contains("/dev/ttyKREISEL-none"), "{e}");
    }
}
