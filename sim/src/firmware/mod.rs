//! The turntable's firmware, simulated behind a real pseudo-terminal.
//!
//! The simulated rig and the driver tests need a turntable that behaves like the real one on
//! the wire, including its failures, without hardware. [`SimFirmware`] runs a thread that
//! serves the master side of a pty pair from [`serialport::TTYPort::pair`]; the driver opens
//! the slave by path exactly as it opens `/dev/ttyACM0`. The path is a symlink in a private
//! temporary folder (`…/ttyKREISEL0 -> /dev/pts/N`), so a pulled cable can be simulated: the
//! pty is closed and the link removed ([`SimFirmware::unplug`]), and a new pty appears under
//! the same name when it is put back ([`SimFirmware::replug`]), with the MCU re-powered and
//! no longer homed.
//!
//! Motion runs on the given [`Clock`], which the firmware only reads (at the moment a command
//! arrives, and when asked where the platter was): under an unthrottled
//! [`kreisel_hal::clock::SimClock`] advanced by the driver's polling sleeps, an 18° move takes no
//! real time but the right simulated time. Moves follow a trapezoidal velocity profile,
//! quantised to motor steps, then a small damped oscillation while settling; a short history
//! of motion segments lets [`SimFirmware::actual_angle_rad`] answer for past frame times. The
//! firmware has an encoder: with lost steps injected the platter really stops short, and
//! `POS`/`STATUS` report where it really is, with the `STALL` flag.
//!
//! pty facts this relies on (checked on Linux): the slave from `pair()` is *not* locked,
//! whatever its `exclusive()` says, so the driver's `open()` succeeds and then holds the lock
//! (`TIOCEXCL` plus an exclusive `flock`; as root `TIOCEXCL` is bypassed but the `flock` still
//! refuses a second open). The firmware keeps the pair's slave handle open for the pty's whole
//! life: without any slave open the master polls as hung up, and dropping a slave `TTYPort`
//! issues `TIOCNXCL`, which would clear the driver's exclusive flag.

mod motion;
mod pty;
mod worker;

use kreisel_hal::clock::{Clock, TimeNs};
use kreisel_hal::error::{HalError, Result};
use kreisel_hal::turntable::protocol::LineReader;
use kreisel_hal::turntable::protocol::{self, StatusReport, MAX_STEPS_PER_REV, MIN_SPEED_MDEG_S};
use motion::Motion;
use pty::{device_name, plug, unique_dir};
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;
use worker::{Control, Worker};

/// Name of the port link inside the firmware's temporary folder.
pub const LINK_NAME: &str = "ttyKREISEL0";

/// The simulated turntable's build and tuning: what the real firmware has in its EEPROM.
#[derive(Debug, Clone, PartialEq)]
pub struct FirmwareConfig {
    /// Model answered to `HELLO` (set it to something else to simulate a foreign device).
    pub model: String,
    /// Firmware version answered to `HELLO`.
    pub firmware_version: String,
    /// Serial number answered to `HELLO`.
    pub serial_number: String,
    /// Steps per platter revolution: 200 full steps × 16 microsteps × 18:1 belt = 57600
    /// (160 steps per degree).
    pub steps_per_rev: u32,
    /// Speed after power-on, millidegrees per second.
    pub default_speed_mdeg_s: u32,
    /// Fastest speed `SPEED` accepts, millidegrees per second.
    pub max_speed_mdeg_s: u32,
    /// Acceleration and deceleration, millidegrees per second².
    pub acceleration_mdeg_s2: u32,
    /// Speed while looking for the home sensor, millidegrees per second.
    pub homing_speed_mdeg_s: u32,
    /// Time after a move during which the platter oscillates and the state is `SETTLING`.
    pub settle_ms: u32,
    /// Largest amplitude of the settling oscillation, millidegrees (at most 50).
    pub settle_amplitude_mdeg: u32,
    /// Frequency of the settling oscillation, Hz.
    pub settle_frequency_hz: f64,
    /// A move ending further than this from its target sets the `STALL` flag.
    pub stall_tolerance_steps: u32,
    /// Where the platter stands at the first power-on, millidegrees from the home sensor;
    /// `None` draws it from `seed`.
    pub initial_angle_mdeg: Option<u32>,
    /// How much motion history [`SimFirmware::actual_angle_rad`] can look back into.
    pub history_ms: u64,
    /// Seed of everything random (initial angle, oscillation, line noise).
    pub seed: u64,
}

impl Default for FirmwareConfig {
    fn default() -> Self {
        FirmwareConfig {
            model: protocol::MODEL.to_string(),
            firmware_version: "1.3.0".to_string(),
            serial_number: "KT0042".to_string(),
            steps_per_rev: 57_600,
            default_speed_mdeg_s: 30_000,
            max_speed_mdeg_s: 180_000,
            acceleration_mdeg_s2: 90_000,
            homing_speed_mdeg_s: 60_000,
            settle_ms: 150,
            settle_amplitude_mdeg: 40,
            settle_frequency_hz: 12.0,
            stall_tolerance_steps: 2,
            initial_angle_mdeg: None,
            history_ms: 120_000,
            seed: 0x07ee_17ab,
        }
    }
}

impl FirmwareConfig {
    fn validate(&self) -> Result<()> {
        let bad = |field: &str, reason: &str| Err(HalError::invalid(field, reason));
        if self.steps_per_rev == 0 || self.steps_per_rev > MAX_STEPS_PER_REV {
            return bad("steps_per_rev", "must be in 1..=360000");
        }
        if self.default_speed_mdeg_s < MIN_SPEED_MDEG_S
            || self.default_speed_mdeg_s > self.max_speed_mdeg_s
        {
            return bad("default_speed_mdeg_s", "must be in 100..=max_speed_mdeg_s");
        }
        if self.acceleration_mdeg_s2 == 0 || self.homing_speed_mdeg_s == 0 {
            return bad(
                "acceleration_mdeg_s2",
                "acceleration and homing speed must be > 0",
            );
        }
        if self.settle_amplitude_mdeg > 50 {
            return bad("settle_amplitude_mdeg", "at most 50 (0.05°)");
        }
        if !(self.settle_frequency_hz.is_finite() && self.settle_frequency_hz > 0.0) {
            return bad("settle_frequency_hz", "must be finite and > 0");
        }
        if !protocol::is_valid_token(&self.model)
            || !protocol::is_valid_token(&self.firmware_version)
            || !protocol::is_valid_token(&self.serial_number)
        {
            return bad(
                "model",
                "model, firmware_version and serial_number must be 1..=16 printable characters without space, *, !, @, =",
            );
        }
        Ok(())
    }
}

/// Counters of what the firmware saw, for tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FirmwareStats {
    /// Valid requests received (replays included).
    pub requests: u64,
    /// Requests executed (not replayed from the reply cache).
    pub executed: u64,
    /// Motion commands (`HOME`, `GOTO`, `MOVE`) executed and accepted.
    pub motions_started: u64,
    /// Requests answered from the reply cache (a retried seq).
    pub replayed: u64,
    /// Frames refused with a checksum error.
    pub checksum_errors: u64,
    /// Lines ignored because the firmware was silent.
    pub ignored_while_silent: u64,
    /// Power-ons (spawn and each replug).
    pub power_ons: u64,
}

/// Faults to inject, set from the handle, read by the firmware thread.
#[derive(Debug, Default)]
pub(super) struct Injection {
    garbage_bytes: usize,
    silent: bool,
    drop_replies: u32,
    /// Replies to drop only for this command name.
    drop_replies_to: Option<(String, u32)>,
    corrupt_replies: u32,
    /// (requests until the cable is pulled, how long it stays out).
    cable_pull: Option<(u32, Duration)>,
}

#[derive(Debug)]
pub(super) struct Shared {
    motion: Mutex<Motion>,
    injection: Mutex<Injection>,
    stats: Mutex<FirmwareStats>,
    plugged: AtomicBool,
    stop: AtomicBool,
}

pub(super) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic in the firmware thread must not cascade into the test thread.
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Handle to a simulated turntable firmware serving a pseudo-terminal. Dropping it stops the
/// firmware thread and removes the port link.
pub struct SimFirmware {
    link_path: PathBuf,
    dir: PathBuf,
    clock: Arc<dyn Clock>,
    shared: Arc<Shared>,
    control: mpsc::Sender<Control>,
    thread: Option<JoinHandle<()>>,
    steps_per_rev: u32,
}

impl std::fmt::Debug for SimFirmware {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimFirmware")
            .field("path", &self.link_path)
            .field("plugged", &self.shared.plugged.load(Ordering::SeqCst))
            .finish()
    }
}

impl SimFirmware {
    /// Powers the simulated turntable on behind a new pty and starts serving it. The driver
    /// opens [`SimFirmware::path`].
    pub fn spawn(config: FirmwareConfig, clock: Arc<dyn Clock>) -> Result<SimFirmware> {
        config.validate()?;
        let dir = unique_dir()?;
        let link_path = dir.join(LINK_NAME);
        let link = match plug(&link_path) {
            Ok(l) => l,
            Err(e) => {
                let _ = std::fs::remove_dir_all(&dir);
                return Err(e);
            }
        };
        let steps_per_rev = config.steps_per_rev;
        let seed = config.seed;
        let shared = Arc::new(Shared {
            motion: Mutex::new(Motion::new(config, clock.now_ns())),
            injection: Mutex::new(Injection::default()),
            stats: Mutex::new(FirmwareStats {
                power_ons: 1,
                ..Default::default()
            }),
            plugged: AtomicBool::new(true),
            stop: AtomicBool::new(false),
        });
        let (tx, rx) = mpsc::channel();
        let worker = Worker {
            shared: Arc::clone(&shared),
            clock: Arc::clone(&clock),
            link_path: link_path.clone(),
            link: Some(link),
            reader: LineReader::new(),
            cache: None,
            rng: Pcg64Mcg::seed_from_u64(seed ^ 0x006e_6f69_7365),
            replug_at: None,
            control: rx,
        };
        let thread = std::thread::Builder::new()
            .name("kreisel-tt-firmware".into())
            .spawn(move || worker.run())
            .map_err(|e| {
                let _ = std::fs::remove_dir_all(&dir);
                HalError::DeviceIo {
                    device: device_name(&link_path),
                    source: e,
                }
            })?;
        Ok(SimFirmware {
            link_path: dir.join(LINK_NAME),
            dir,
            clock,
            shared,
            control: tx,
            thread: Some(thread),
            steps_per_rev,
        })
    }

    /// The port path the driver opens (a symlink to the current `/dev/pts/N`).
    pub fn path(&self) -> &Path {
        &self.link_path
    }

    /// Steps per revolution of this firmware.
    pub fn steps_per_rev(&self) -> u32 {
        self.steps_per_rev
    }

    /// The angle the platter really has at clock time `at_ns`, radians in `[0, 2π)` from the
    /// home sensor: motor steps (lost ones included) plus the settling oscillation. Times
    /// before the kept history answer the oldest known position.
    pub fn actual_angle_rad(&self, at_ns: TimeNs) -> f64 {
        let m = lock(&self.shared.motion);
        let steps = m.mechanical_at(at_ns);
        let rev = m.config.steps_per_rev as f64;
        (steps.rem_euclid(rev) / rev * std::f64::consts::TAU).rem_euclid(std::f64::consts::TAU)
    }

    /// What `STATUS` would answer now (without going through the wire).
    pub fn status_now(&self) -> StatusReport {
        let now = self.clock.now_ns();
        let mut m = lock(&self.shared.motion);
        m.update(now);
        m.status(now)
    }

    /// Puts `bytes` seeded random bytes of line noise before the next reply.
    pub fn inject_garbage(&self, bytes: usize) {
        lock(&self.shared.injection).garbage_bytes += bytes;
    }

    /// Stops answering (requests are read and dropped, not executed) or resumes.
    pub fn set_silent(&self, silent: bool) {
        lock(&self.shared.injection).silent = silent;
    }

    /// Executes the next `n` requests but loses their replies on the line.
    pub fn drop_replies(&self, n: u32) {
        lock(&self.shared.injection).drop_replies += n;
    }

    /// Executes the next `n` requests named `command` (`"MOVE"`, `"STATUS"`, …) but loses
    /// their replies, leaving other commands alone.
    pub fn drop_replies_to(&self, command: &str, n: u32) {
        lock(&self.shared.injection).drop_replies_to = Some((command.to_string(), n));
    }

    /// Executes the next `n` requests and flips a bit in each reply.
    pub fn corrupt_replies(&self, n: u32) {
        lock(&self.shared.injection).corrupt_replies += n;
    }

    /// The stepper skips this fraction (0..=1) of the steps of every following `GOTO`/`MOVE`
    /// until set back to 0 (a too-heavy or jammed platter). Homing is not affected.
    pub fn set_lost_step_fraction(&self, fraction: f64) {
        let f = if fraction.is_finite() {
            fraction.clamp(0.0, 1.0)
        } else {
            0.0
        };
        lock(&self.shared.motion).lost_step_fraction = f;
    }

    /// The stepper driver chip reports over-temperature or over-current now: the motor is
    /// de-energised and stops dead, the state is `FAULT` with the `DRIVER` flag, and motion
    /// commands are answered `ERR FAULT` until a `STOP`.
    pub fn inject_driver_fault(&self) {
        let now = self.clock.now_ns();
        let mut m = lock(&self.shared.motion);
        m.update(now);
        m.driver_fault(now);
    }

    /// Makes the home sensor silent (or working again): the next homing searches 1.5 turns,
    /// stops, and reports `homed=0` with the `HOME_SENSOR` flag.
    pub fn set_home_sensor_missing(&self, missing: bool) {
        lock(&self.shared.motion).home_sensor_missing = missing;
    }

    /// Pulls the cable when the `after_requests`-th next valid request arrives (1 = the next;
    /// that request is lost) and puts it back `down_for` of real time later, re-powered. This
    /// pulls it mid-command, deterministically, where [`SimFirmware::unplug`] pulls it between
    /// commands.
    pub fn schedule_cable_pull(&self, after_requests: u32, down_for: Duration) {
        lock(&self.shared.injection).cable_pull = Some((after_requests.max(1), down_for));
    }

    /// Whether the cable is in.
    pub fn is_plugged(&self) -> bool {
        self.shared.plugged.load(Ordering::SeqCst)
    }

    /// Counters of what the firmware saw.
    pub fn stats(&self) -> FirmwareStats {
        *lock(&self.shared.stats)
    }

    /// Pulls the cable: the MCU loses power (the motor stops where it is), the pty closes (the
    /// driver sees a hang-up) and the port link disappears.
    pub fn unplug(&self) -> Result<()> {
        self.control_call(Control::Unplug)
    }

    /// Puts the cable back: a new pty appears under the same path and the MCU powers on, not
    /// homed, at default speed, with an empty reply cache. No-op if plugged.
    pub fn replug(&self) -> Result<()> {
        self.control_call(Control::Replug)
    }

    fn control_call(&self, make: fn(mpsc::Sender<Result<()>>) -> Control) -> Result<()> {
        let gone = || HalError::DeviceIo {
            device: device_name(&self.link_path),
            source: std::io::Error::other("firmware thread has exited"),
        };
        let (tx, rx) = mpsc::channel();
        self.control.send(make(tx)).map_err(|_| gone())?;
        rx.recv_timeout(Duration::from_secs(5))
            .map_err(|_| gone())?
    }
}

impl Drop for SimFirmware {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_is_validated() {
        let c = FirmwareConfig {
            settle_amplitude_mdeg: 80,
            ..FirmwareConfig::default()
        };
        assert!(c.validate().is_err());
        let c = FirmwareConfig {
            model: "has space".into(),
            ..FirmwareConfig::default()
        };
        assert!(c.validate().is_err());
        assert!(FirmwareConfig::default().validate().is_ok());
    }
}
