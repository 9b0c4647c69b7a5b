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

use kreisel_hal::clock::{Clock, TimeNs};
use kreisel_hal::error::{HalError, Result};
use kreisel_hal::turntable::protocol::{
    self, decode_request, encode_reply, mdeg_to_steps, Command, DecodeError, ErrorCode, FaultFlags,
    HelloReport, LineEvent, LineReader, MotionState, Outcome, Reply, ReplyBody, Request,
    StatusReport, MAX_STEPS_PER_REV, MIN_SPEED_MDEG_S, REQUEST_START,
};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serialport::{SerialPort, TTYPort};
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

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

/// One phase of constant acceleration.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Phase {
    duration_s: f64,
    /// Signed start velocity, steps/s.
    v0: f64,
    /// Signed acceleration, steps/s².
    a: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SegmentKind {
    /// Standing (power-on, power-off).
    Hold,
    /// A `GOTO`/`MOVE`.
    Move,
    /// Homing.
    Home,
    /// Deceleration after `STOP`.
    Stop,
}

/// A motion from one standstill to the next, in mechanical steps (0 = home sensor).
#[derive(Debug, Clone, PartialEq)]
struct Segment {
    kind: SegmentKind,
    t0_ns: TimeNs,
    start_steps: i64,
    phases: Vec<Phase>,
    /// Real travel / commanded travel (< 1 with lost steps).
    scale: f64,
    /// Where the commanded profile ends.
    target_steps: i64,
    /// Where the platter really ends.
    end_steps: i64,
    t_end_ns: TimeNs,
    settle_end_ns: TimeNs,
    osc_amplitude_steps: f64,
    osc_omega_rad_s: f64,
    osc_decay_per_s: f64,
}

impl Segment {
    fn hold(t0_ns: TimeNs, steps: i64) -> Self {
        Segment {
            kind: SegmentKind::Hold,
            t0_ns,
            start_steps: steps,
            phases: Vec::new(),
            scale: 1.0,
            target_steps: steps,
            end_steps: steps,
            t_end_ns: t0_ns,
            settle_end_ns: t0_ns,
            osc_amplitude_steps: 0.0,
            osc_omega_rad_s: 0.0,
            osc_decay_per_s: 0.0,
        }
    }

    /// Commanded displacement and signed velocity `t_s` seconds into the profile.
    fn profile_at(&self, t_s: f64) -> (f64, f64) {
        let mut x = 0.0;
        let mut left = t_s.max(0.0);
        let mut v_end = 0.0;
        for p in &self.phases {
            let dt = left.min(p.duration_s);
            x += p.v0 * dt + 0.5 * p.a * dt * dt;
            v_end = p.v0 + p.a * dt;
            left -= dt;
            if left <= 0.0 {
                return (x, v_end);
            }
        }
        (x, if left > 0.0 { 0.0 } else { v_end })
    }

    /// Motor position (whole steps) at `t_ns`, without the settling oscillation.
    fn steps_at(&self, t_ns: TimeNs) -> i64 {
        if t_ns >= self.t_end_ns {
            return self.end_steps;
        }
        let (x, _) = self.profile_at((t_ns - self.t0_ns) as f64 * 1e-9);
        self.start_steps + (x * self.scale).round() as i64
    }

    /// Real platter angle in (fractional) steps at `t_ns`, oscillation included.
    fn mechanical_at(&self, t_ns: TimeNs) -> f64 {
        let base = self.steps_at(t_ns) as f64;
        if t_ns >= self.t_end_ns && t_ns < self.settle_end_ns {
            let tau = (t_ns - self.t_end_ns) as f64 * 1e-9;
            base + self.osc_amplitude_steps
                * (-self.osc_decay_per_s * tau).exp()
                * (self.osc_omega_rad_s * tau).sin()
        } else {
            base
        }
    }

    /// Signed motor velocity at `t_ns`, steps/s.
    fn velocity_at(&self, t_ns: TimeNs) -> f64 {
        if t_ns >= self.t_end_ns {
            return 0.0;
        }
        self.profile_at((t_ns - self.t0_ns) as f64 * 1e-9).1 * self.scale
    }
}

/// Phases of a trapezoidal (or triangular) profile over `distance` steps from standstill.
fn trapezoid(distance_steps: i64, vmax_steps_s: f64, accel_steps_s2: f64) -> Vec<Phase> {
    let d = distance_steps.unsigned_abs() as f64;
    if d == 0.0 {
        return Vec::new();
    }
    let s = distance_steps.signum() as f64;
    let a = accel_steps_s2;
    let (v_peak, t_cruise) = if vmax_steps_s * vmax_steps_s / a >= d {
        ((d * a).sqrt(), 0.0)
    } else {
        (
            vmax_steps_s,
            (d - vmax_steps_s * vmax_steps_s / a) / vmax_steps_s,
        )
    };
    let t_acc = v_peak / a;
    vec![
        Phase {
            duration_s: t_acc,
            v0: 0.0,
            a: s * a,
        },
        Phase {
            duration_s: t_cruise,
            v0: s * v_peak,
            a: 0.0,
        },
        Phase {
            duration_s: t_acc,
            v0: s * v_peak,
            a: -s * a,
        },
    ]
}

fn phases_duration_ns(phases: &[Phase]) -> TimeNs {
    (phases.iter().map(|p| p.duration_s).sum::<f64>() * 1e9).ceil() as TimeNs
}

/// The firmware's motion controller and encoder: pure state over clock times, no I/O.
#[derive(Debug)]
struct Motion {
    config: FirmwareConfig,
    segments: VecDeque<Segment>,
    /// Mechanical steps of reported position 0 (the power-on position, then the home sensor).
    zero_steps: i64,
    homed: bool,
    speed_mdeg_s: u32,
    lost_step_fraction: f64,
    rng: Pcg64Mcg,
}

impl Motion {
    fn new(config: FirmwareConfig, now_ns: TimeNs) -> Self {
        let mut rng = Pcg64Mcg::seed_from_u64(config.seed ^ 0x6d6f_7469_6f6e);
        let spr = config.steps_per_rev;
        let initial = match config.initial_angle_mdeg {
            Some(mdeg) => mdeg_to_steps(mdeg as i64, spr).rem_euclid(spr as i64),
            None => rng.random_range(0..spr as i64),
        };
        let mut m = Motion {
            speed_mdeg_s: config.default_speed_mdeg_s,
            config,
            segments: VecDeque::from([Segment::hold(now_ns, initial)]),
            zero_steps: 0,
            homed: false,
            lost_step_fraction: 0.0,
            rng,
        };
        m.power_on(now_ns);
        m
    }

    fn steps_per_deg_f(&self) -> f64 {
        self.config.steps_per_rev as f64 / 360.0
    }

    fn latest(&self) -> &Segment {
        // `segments` is never empty: it starts with a hold and pruning keeps the last one.
        &self.segments[self.segments.len() - 1]
    }

    /// Segment in effect at `t_ns` (the first one for earlier times).
    fn segment_at(&self, t_ns: TimeNs) -> &Segment {
        let i = self.segments.partition_point(|s| s.t0_ns <= t_ns);
        &self.segments[i.saturating_sub(1)]
    }

    fn mechanical_at(&self, t_ns: TimeNs) -> f64 {
        let s = self.segment_at(t_ns);
        if t_ns < s.t0_ns {
            s.start_steps as f64
        } else {
            s.mechanical_at(t_ns)
        }
    }

    /// Applies what completed by `now_ns` (homing defines zero when it finishes).
    fn update(&mut self, now_ns: TimeNs) {
        let latest = self.latest();
        if latest.kind == SegmentKind::Home && now_ns >= latest.settle_end_ns && !self.homed {
            self.zero_steps = latest.end_steps;
            self.homed = true;
        }
    }

    fn state(&self, now_ns: TimeNs) -> MotionState {
        let s = self.latest();
        let motion = match s.kind {
            SegmentKind::Hold => return MotionState::Idle,
            SegmentKind::Home => return self.homing_state(s, now_ns),
            _ => s,
        };
        if now_ns < motion.t_end_ns {
            MotionState::Moving
        } else if now_ns < motion.settle_end_ns {
            MotionState::Settling
        } else {
            MotionState::Idle
        }
    }

    fn homing_state(&self, s: &Segment, now_ns: TimeNs) -> MotionState {
        if now_ns < s.settle_end_ns {
            MotionState::Homing
        } else {
            MotionState::Idle
        }
    }

    fn faults(&self, now_ns: TimeNs) -> FaultFlags {
        let s = self.latest();
        let lost = (s.end_steps - s.target_steps).unsigned_abs();
        if s.kind == SegmentKind::Move
            && now_ns >= s.t_end_ns
            && lost > self.config.stall_tolerance_steps as u64
        {
            FaultFlags(FaultFlags::STALL)
        } else {
            FaultFlags::default()
        }
    }

    /// Encoder position relative to zero.
    fn reported_steps(&self, now_ns: TimeNs) -> i64 {
        self.mechanical_at(now_ns).round() as i64 - self.zero_steps
    }

    fn status(&self, now_ns: TimeNs) -> StatusReport {
        let s = self.latest();
        let target = if s.kind == SegmentKind::Hold {
            self.reported_steps(now_ns)
        } else {
            s.target_steps - self.zero_steps
        };
        StatusReport {
            state: self.state(now_ns),
            homed: self.homed,
            position_steps: clamp_i32(self.reported_steps(now_ns)),
            target_steps: clamp_i32(target),
            speed_mdeg_s: self.speed_mdeg_s,
            faults: self.faults(now_ns),
        }
    }

    fn push(&mut self, segment: Segment) {
        let horizon = segment.t0_ns - (self.config.history_ms as TimeNs) * 1_000_000;
        self.segments.push_back(segment);
        while self.segments.len() > 2 && self.segments[1].t0_ns < horizon {
            self.segments.pop_front();
        }
    }

    /// Starts a profiled move from standstill to `target_steps` (mechanical).
    fn start_move(
        &mut self,
        kind: SegmentKind,
        now_ns: TimeNs,
        target_steps: i64,
        speed_mdeg_s: u32,
    ) {
        let start = self.latest().steps_at(now_ns);
        let commanded = target_steps - start;
        let lost = if kind == SegmentKind::Move {
            (commanded.unsigned_abs() as f64 * self.lost_step_fraction).round() as i64
        } else {
            0
        };
        let real = commanded - commanded.signum() * lost;
        let spd = self.steps_per_deg_f();
        let phases = trapezoid(
            commanded,
            speed_mdeg_s as f64 / 1000.0 * spd,
            self.config.acceleration_mdeg_s2 as f64 / 1000.0 * spd,
        );
        let scale = if commanded == 0 {
            1.0
        } else {
            real as f64 / commanded as f64
        };
        self.push_profiled(
            kind,
            now_ns,
            start,
            phases,
            scale,
            target_steps,
            start + real,
        );
    }

    #[allow(clippy::too_many_arguments)]
    fn push_profiled(
        &mut self,
        kind: SegmentKind,
        now_ns: TimeNs,
        start: i64,
        phases: Vec<Phase>,
        scale: f64,
        target_steps: i64,
        end_steps: i64,
    ) {
        let t_end_ns = now_ns + phases_duration_ns(&phases);
        let moved = end_steps != start;
        let amplitude = if moved {
            let max_steps =
                self.config.settle_amplitude_mdeg as f64 / 1000.0 * self.steps_per_deg_f();
            let sign = if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
            sign * max_steps * self.rng.random_range(0.5..=1.0)
        } else {
            0.0
        };
        let settle_ns = if moved {
            self.config.settle_ms as TimeNs * 1_000_000
        } else {
            0
        };
        let settle_s = (self.config.settle_ms.max(1)) as f64 / 1000.0;
        self.push(Segment {
            kind,
            t0_ns: now_ns,
            start_steps: start,
            phases,
            scale,
            target_steps,
            end_steps,
            t_end_ns,
            settle_end_ns: t_end_ns + settle_ns,
            osc_amplitude_steps: amplitude,
            osc_omega_rad_s: 2.0 * std::f64::consts::PI * self.config.settle_frequency_hz,
            osc_decay_per_s: 5.0 / settle_s,
        });
    }

    fn stop(&mut self, now_ns: TimeNs) {
        let s = self.latest();
        if now_ns >= s.t_end_ns {
            return; // standing or settling: nothing to stop
        }
        let start = s.steps_at(now_ns);
        let v = s.velocity_at(now_ns);
        let a = self.config.acceleration_mdeg_s2 as f64 / 1000.0 * self.steps_per_deg_f();
        let phases = vec![Phase {
            duration_s: v.abs() / a,
            v0: v,
            a: -v.signum() * a,
        }];
        let end = start + (v * v.abs() / (2.0 * a)).round() as i64;
        self.push_profiled(SegmentKind::Stop, now_ns, start, phases, 1.0, end, end);
    }

    fn power_off(&mut self, now_ns: TimeNs) {
        // The motor stops dead where it is.
        let at = self.latest().steps_at(now_ns);
        self.push(Segment::hold(now_ns, at));
    }

    fn power_on(&mut self, now_ns: TimeNs) {
        let at = self.latest().steps_at(now_ns);
        self.push(Segment::hold(now_ns, at));
        self.zero_steps = at;
        self.homed = false;
        self.speed_mdeg_s = self.config.default_speed_mdeg_s;
    }

    fn hello(&self) -> ReplyBody {
        ReplyBody::Hello(HelloReport {
            model: self.config.model.clone(),
            firmware: self.config.firmware_version.clone(),
            steps_per_rev: self.config.steps_per_rev,
            serial: self.config.serial_number.clone(),
            protocol: protocol::PROTOCOL_VERSION,
        })
    }

    /// Executes a command at `now_ns`.
    fn execute(&mut self, command: Command, now_ns: TimeNs) -> Outcome {
        self.update(now_ns);
        let err = |code: ErrorCode, text: String| Outcome::Err { code, text };
        let state = self.state(now_ns);
        let busy = state != MotionState::Idle;
        let is_motion = matches!(
            command,
            Command::Home | Command::Goto { .. } | Command::Move { .. }
        );
        if is_motion && busy {
            return err(ErrorCode::Busy, format!("state {}", state.name()));
        }
        if matches!(command, Command::Goto { .. } | Command::Move { .. }) && !self.homed {
            return err(ErrorCode::NotHomed, "HOME first".into());
        }
        let spr = self.config.steps_per_rev;
        match command {
            Command::Hello => Outcome::Ok(self.hello()),
            Command::Home => {
                let at = self.latest().steps_at(now_ns);
                let sensor = at.div_euclid(spr as i64) * spr as i64
                    + if at.rem_euclid(spr as i64) == 0 {
                        0
                    } else {
                        spr as i64
                    };
                self.homed = false;
                self.start_move(
                    SegmentKind::Home,
                    now_ns,
                    sensor,
                    self.config.homing_speed_mdeg_s,
                );
                Outcome::Ok(ReplyBody::Home)
            }
            Command::Goto { target_mdeg } => {
                let target = mdeg_to_steps(target_mdeg as i64, spr);
                self.start_move(
                    SegmentKind::Move,
                    now_ns,
                    target + self.zero_steps,
                    self.speed_mdeg_s,
                );
                Outcome::Ok(ReplyBody::Goto {
                    target_steps: clamp_i32(target),
                })
            }
            Command::Move { delta_mdeg } => {
                if self.faults(now_ns).contains(FaultFlags::STALL) {
                    return err(
                        ErrorCode::Stall,
                        "last move lost steps; GOTO or HOME".into(),
                    );
                }
                let target = self.reported_steps(now_ns) + mdeg_to_steps(delta_mdeg as i64, spr);
                if i32::try_from(target).is_err() {
                    return err(ErrorCode::BadArg, "target outside the step counter".into());
                }
                self.start_move(
                    SegmentKind::Move,
                    now_ns,
                    target + self.zero_steps,
                    self.speed_mdeg_s,
                );
                Outcome::Ok(ReplyBody::Move {
                    target_steps: clamp_i32(target),
                })
            }
            Command::Pos => Outcome::Ok(ReplyBody::Pos {
                position_steps: clamp_i32(self.reported_steps(now_ns)),
            }),
            Command::Speed { speed_mdeg_s } => {
                if speed_mdeg_s < MIN_SPEED_MDEG_S || speed_mdeg_s > self.config.max_speed_mdeg_s {
                    return err(
                        ErrorCode::BadArg,
                        format!(
                            "speed must be {MIN_SPEED_MDEG_S}..={}",
                            self.config.max_speed_mdeg_s
                        ),
                    );
                }
                self.speed_mdeg_s = speed_mdeg_s;
                Outcome::Ok(ReplyBody::Speed { speed_mdeg_s })
            }
            Command::Status => Outcome::Ok(ReplyBody::Status(self.status(now_ns))),
            Command::Stop => {
                self.stop(now_ns);
                Outcome::Ok(ReplyBody::Stop)
            }
        }
    }
}

fn clamp_i32(v: i64) -> i32 {
    v.clamp(i32::MIN as i64, i32::MAX as i64) as i32
}

/// Faults to inject, set from the handle, read by the firmware thread.
#[derive(Debug, Default)]
struct Injection {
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
struct Shared {
    motion: Mutex<Motion>,
    injection: Mutex<Injection>,
    stats: Mutex<FirmwareStats>,
    plugged: AtomicBool,
    stop: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic in the firmware thread must not cascade into the test thread.
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

enum Control {
    Unplug(mpsc::Sender<Result<()>>),
    Replug(mpsc::Sender<Result<()>>),
}

/// The pty currently "plugged in".
struct Link {
    master: TTYPort,
    /// Kept open so the master never polls hung up and the driver's lock is not cleared.
    _slave: TTYPort,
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

fn unique_dir() -> Result<PathBuf> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let base = std::env::temp_dir();
    for _ in 0..100 {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        let dir = base.join(format!(
            "kreisel-tt-{}-{}-{nanos:08x}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::SeqCst)
        ));
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(HalError::file("create folder", dir, e)),
        }
    }
    Err(HalError::invalid(
        "temp_dir",
        format!("no free folder name under {}", base.display()),
    ))
}

fn device_name(path: &Path) -> String {
    format!("sim-firmware:{}", path.display())
}

/// Opens a pty pair and points `link` at its slave (atomically, through a rename).
fn plug(link: &Path) -> Result<Link> {
    let io_err = |e: std::io::Error| HalError::DeviceIo {
        device: device_name(link),
        source: e,
    };
    let (mut master, slave) =
        TTYPort::pair().map_err(|e| io_err(std::io::Error::other(e.to_string())))?;
    master
        .set_timeout(Duration::from_millis(5))
        .map_err(|e| io_err(std::io::Error::other(e.to_string())))?;
    let pts = slave
        .name()
        .ok_or_else(|| io_err(std::io::Error::other("pty slave has no name")))?;
    let tmp = link.with_extension("new");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(&pts, &tmp).map_err(|e| HalError::file("create link", &tmp, e))?;
    std::fs::rename(&tmp, link).map_err(|e| HalError::file("rename link", link, e))?;
    Ok(Link {
        master,
        _slave: slave,
    })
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

/// The firmware thread.
struct Worker {
    shared: Arc<Shared>,
    clock: Arc<dyn Clock>,
    link_path: PathBuf,
    link: Option<Link>,
    reader: LineReader,
    /// Last executed request (its frame bytes) and the reply sent.
    cache: Option<(u16, Vec<u8>, Vec<u8>)>,
    rng: Pcg64Mcg,
    replug_at: Option<Instant>,
    control: mpsc::Receiver<Control>,
}

impl Worker {
    fn run(mut self) {
        let mut buf = [0u8; 256];
        while !self.shared.stop.load(Ordering::SeqCst) {
            let msg = if self.link.is_some() {
                self.control.try_recv().ok()
            } else {
                self.control.recv_timeout(Duration::from_millis(5)).ok()
            };
            match msg {
                Some(Control::Unplug(ack)) => {
                    self.unplug();
                    let _ = ack.send(Ok(()));
                }
                Some(Control::Replug(ack)) => {
                    let _ = ack.send(self.replug());
                }
                None => {}
            }
            if self.replug_at.is_some_and(|t| Instant::now() >= t) {
                if let Err(e) = self.replug() {
                    tracing::error!("simulated turntable: replug failed: {e}");
                }
            }
            let Some(link) = self.link.as_mut() else {
                continue;
            };
            match link.master.read(&mut buf) {
                Ok(0) => {}
                Ok(n) => {
                    for event in self.reader.push(&buf[..n]) {
                        self.handle(event);
                        if self.link.is_none() {
                            break;
                        }
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => {
                    tracing::debug!("simulated turntable: read: {e}");
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
        }
        let _ = std::fs::remove_file(&self.link_path);
    }

    fn unplug(&mut self) {
        if self.link.take().is_some() {
            lock(&self.shared.motion).power_off(self.clock.now_ns());
        }
        self.shared.plugged.store(false, Ordering::SeqCst);
        self.replug_at = None;
        let _ = std::fs::remove_file(&self.link_path);
    }

    fn replug(&mut self) -> Result<()> {
        self.replug_at = None;
        if self.link.is_some() {
            return Ok(());
        }
        let link = plug(&self.link_path)?;
        self.link = Some(link);
        self.reader.clear();
        self.cache = None;
        lock(&self.shared.motion).power_on(self.clock.now_ns());
        lock(&self.shared.stats).power_ons += 1;
        self.shared.plugged.store(true, Ordering::SeqCst);
        Ok(())
    }

    fn handle(&mut self, event: LineEvent) {
        let silent = lock(&self.shared.injection).silent;
        let line = match event {
            LineEvent::TooLong => {
                if silent {
                    lock(&self.shared.stats).ignored_while_silent += 1;
                } else {
                    self.send(&Reply {
                        seq: 0,
                        outcome: Outcome::Err {
                            code: ErrorCode::TooLong,
                            text: format!("line exceeds {} bytes", protocol::MAX_LINE_LEN),
                        },
                    });
                }
                return;
            }
            LineEvent::Line(l) => l,
        };
        if silent {
            lock(&self.shared.stats).ignored_while_silent += 1;
            return;
        }
        match decode_request(&line) {
            Ok(request) => self.handle_request(request, &line),
            // Pure noise (no frame start) is not answered.
            Err(DecodeError::NoFrame) => {}
            Err(e) => {
                if matches!(
                    e,
                    DecodeError::Checksum { .. } | DecodeError::MissingChecksum
                ) {
                    lock(&self.shared.stats).checksum_errors += 1;
                }
                self.send(&Reply {
                    seq: e.seq().unwrap_or(0),
                    outcome: Outcome::Err {
                        code: e.error_code(),
                        text: e.to_string(),
                    },
                });
            }
        }
    }

    fn handle_request(&mut self, request: Request, line: &[u8]) {
        lock(&self.shared.stats).requests += 1;
        let pull = {
            let mut inj = lock(&self.shared.injection);
            match inj.cable_pull.as_mut() {
                Some((n, down)) if *n <= 1 => {
                    let down = *down;
                    inj.cable_pull = None;
                    Some(down)
                }
                Some((n, _)) => {
                    *n -= 1;
                    None
                }
                None => None,
            }
        };
        if let Some(down) = pull {
            tracing::debug!("simulated turntable: cable pulled at {}", request.command);
            self.unplug();
            self.replug_at = Some(Instant::now() + down);
            return;
        }
        let begin = line.iter().rposition(|&b| b == REQUEST_START).unwrap_or(0);
        let frame = line[begin..].to_vec();
        if let Some((seq, cached_frame, reply)) = &self.cache {
            if *seq == request.seq && *cached_frame == frame {
                let reply = reply.clone();
                lock(&self.shared.stats).replayed += 1;
                self.send_bytes(reply);
                return;
            }
        }
        if request.command == Command::Hello {
            self.cache = None;
        }
        let now = self.clock.now_ns();
        let outcome = lock(&self.shared.motion).execute(request.command, now);
        {
            let mut stats = lock(&self.shared.stats);
            stats.executed += 1;
            if matches!(
                outcome,
                Outcome::Ok(ReplyBody::Home | ReplyBody::Goto { .. } | ReplyBody::Move { .. })
            ) {
                stats.motions_started += 1;
            }
        }
        let bytes = encode_reply(&Reply {
            seq: request.seq,
            outcome,
        });
        self.cache = Some((request.seq, frame, bytes.clone()));
        let dropped = {
            let mut inj = lock(&self.shared.injection);
            match inj.drop_replies_to.as_mut() {
                Some((name, n)) if name == request.command.name() && *n > 0 => {
                    *n -= 1;
                    true
                }
                _ => false,
            }
        };
        if !dropped {
            self.send_bytes(bytes);
        }
    }

    fn send(&mut self, reply: &Reply) {
        self.send_bytes(encode_reply(reply));
    }

    fn send_bytes(&mut self, mut bytes: Vec<u8>) {
        let (garbage, drop, corrupt) = {
            let mut inj = lock(&self.shared.injection);
            let g = std::mem::take(&mut inj.garbage_bytes);
            let d = inj.drop_replies > 0;
            if d {
                inj.drop_replies -= 1;
            }
            let c = !d && inj.corrupt_replies > 0;
            if c {
                inj.corrupt_replies -= 1;
            }
            (g, d, c)
        };
        let mut out: Vec<u8> = (0..garbage).map(|_| self.rng.random::<u8>()).collect();
        if !drop {
            if corrupt && bytes.len() > 2 {
                let i = self.rng.random_range(1..bytes.len() - 1);
                bytes[i] ^= 0x01;
            }
            out.extend_from_slice(&bytes);
        }
        if out.is_empty() {
            return;
        }
        if let Some(link) = self.link.as_mut() {
            if let Err(e) = link
                .master
                .write_all(&out)
                .and_then(|_| link.master.flush())
            {
                tracing::debug!("simulated turntable: write: {e}");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn motion() -> Motion {
        Motion::new(
            FirmwareConfig {
                initial_angle_mdeg: Some(10_000),
                ..FirmwareConfig::default()
            },
            0,
        )
    }

    const S: TimeNs = 1_000_000_000;

    fn home(m: &mut Motion) -> TimeNs {
        assert_eq!(m.execute(Command::Home, 0), Outcome::Ok(ReplyBody::Home));
        let t = m.latest().settle_end_ns;
        m.update(t);
        assert!(m.homed);
        t
    }

    #[test]
    fn homing_goes_forward_to_the_sensor_and_zeroes() {
        let mut m = motion();
        // Power-on reports 0 wherever it stands; the platter is at 10°.
        assert_eq!(m.reported_steps(0), 0);
        assert!(matches!(
            m.execute(Command::Goto { target_mdeg: 0 }, 0),
            Outcome::Err {
                code: ErrorCode::NotHomed,
                ..
            }
        ));
        let t = home(&mut m);
        // From 10° forward to 360° at 60°/s with 90°/s² ramps: 350/60 + 60/90 s.
        let expect_s = 350.0 / 60.0 + 60.0 / 90.0;
        let moved_s = (m.latest().t_end_ns) as f64 / 1e9;
        assert!((moved_s - expect_s).abs() < 1e-3, "{moved_s} vs {expect_s}");
        assert_eq!(m.reported_steps(t), 0);
        assert_eq!(m.mechanical_at(t).rem_euclid(57_600.0), 0.0);
    }

    #[test]
    fn trapezoid_profile_timing_and_shape() {
        let mut m = motion();
        let t0 = home(&mut m);
        // 18° at 30°/s, 90°/s²: ramps of 1/3 s and 5° each, cruise 8° in 0.2667 s.
        let out = m.execute(Command::Move { delta_mdeg: 18_000 }, t0);
        assert_eq!(out, Outcome::Ok(ReplyBody::Move { target_steps: 2880 }));
        let seg = m.latest().clone();
        let dur = (seg.t_end_ns - t0) as f64 / 1e9;
        assert!((dur - (2.0 / 3.0 + 8.0 / 30.0)).abs() < 1e-6, "{dur}");
        // Half-way in time is half-way in angle (symmetric profile).
        let mid = t0 + (seg.t_end_ns - t0) / 2;
        assert!((m.reported_steps(mid) - 1440).abs() <= 1);
        // After the accel ramp: 5° = 800 steps.
        let ramp = t0 + S / 3;
        assert!((m.reported_steps(ramp) - 800).abs() <= 1);
        // Motion is monotonic while moving and quantised to whole steps.
        let mut last = -1i64;
        for k in 0..=100 {
            let t = t0 + (seg.t_end_ns - t0) * k / 100;
            let s = seg.steps_at(t);
            assert!(s >= last);
            last = s;
        }
        assert_eq!(m.state(t0 + 1), MotionState::Moving);
        assert_eq!(m.state(seg.t_end_ns + 1), MotionState::Settling);
        assert_eq!(m.state(seg.settle_end_ns), MotionState::Idle);
        assert_eq!(m.reported_steps(seg.settle_end_ns), 2880);
    }

    #[test]
    fn settling_oscillation_is_small_and_decays() {
        let mut m = motion();
        let t0 = home(&mut m);
        m.execute(
            Command::Goto {
                target_mdeg: 90_000,
            },
            t0,
        );
        let seg = m.latest().clone();
        let mut max_dev: f64 = 0.0;
        let mut t = seg.t_end_ns;
        while t < seg.settle_end_ns {
            let dev = (m.mechanical_at(t) - m.zero_steps as f64 - 14_400.0).abs();
            max_dev = max_dev.max(dev);
            t += 1_000_000;
        }
        // ≤ 0.05° = 8 steps, and it really oscillates.
        assert!(max_dev <= 8.0 && max_dev > 1.0, "{max_dev}");
        let late = seg.settle_end_ns - 5_000_000;
        assert!((m.mechanical_at(late) - m.zero_steps as f64 - 14_400.0).abs() < 0.2);
    }

    #[test]
    fn lost_steps_stop_short_and_flag_stall() {
        let mut m = motion();
        let t0 = home(&mut m);
        m.lost_step_fraction = 0.1;
        m.execute(
            Command::Goto {
                target_mdeg: 90_000,
            },
            t0,
        );
        let end = m.latest().settle_end_ns;
        let st = m.status(end);
        assert_eq!(st.position_steps, 14_400 - 1_440);
        assert_eq!(st.target_steps, 14_400);
        assert!(st.faults.contains(FaultFlags::STALL));
        assert!(matches!(
            m.execute(Command::Move { delta_mdeg: 1000 }, end),
            Outcome::Err {
                code: ErrorCode::Stall,
                ..
            }
        ));
        // A corrective GOTO clears the flag once it lands within tolerance.
        m.lost_step_fraction = 0.0;
        m.execute(
            Command::Goto {
                target_mdeg: 90_000,
            },
            end,
        );
        let end2 = m.latest().settle_end_ns;
        let st = m.status(end2);
        assert_eq!(st.position_steps, 14_400);
        assert_eq!(st.faults, FaultFlags::default());
    }

    #[test]
    fn busy_and_stop_decelerate() {
        let mut m = motion();
        let t0 = home(&mut m);
        m.execute(
            Command::Goto {
                target_mdeg: 180_000,
            },
            t0,
        );
        let t1 = t0 + 2 * S; // cruising at 30°/s = 4800 steps/s
        assert!(matches!(
            m.execute(Command::Goto { target_mdeg: 0 }, t1),
            Outcome::Err {
                code: ErrorCode::Busy,
                ..
            }
        ));
        let at = m.reported_steps(t1);
        m.execute(Command::Stop, t1);
        let seg = m.latest().clone();
        // v²/2a = 30²/180 = 5° = 800 steps more.
        assert!((seg.end_steps - m.zero_steps - at - 800).abs() <= 1);
        assert!(((seg.t_end_ns - t1) as f64 / 1e9 - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(m.state(seg.settle_end_ns), MotionState::Idle);
    }

    #[test]
    fn history_answers_past_times() {
        let mut m = motion();
        let t0 = home(&mut m);
        m.execute(
            Command::Goto {
                target_mdeg: 90_000,
            },
            t0,
        );
        let t1 = m.latest().settle_end_ns;
        m.execute(
            Command::Goto {
                target_mdeg: 45_000,
            },
            t1,
        );
        let t2 = m.latest().settle_end_ns;
        assert_eq!(
            m.mechanical_at(t1 - 1).round() as i64 - m.zero_steps,
            14_400
        );
        assert_eq!(m.mechanical_at(t2).round() as i64 - m.zero_steps, 7_200);
        assert_eq!(m.mechanical_at(t0 - 10 * S), m.mechanical_at(0));
    }

    #[test]
    fn power_cycle_forgets_home_but_not_the_platter() {
        let mut m = motion();
        let t0 = home(&mut m);
        m.execute(
            Command::Goto {
                target_mdeg: 90_000,
            },
            t0,
        );
        let t1 = t0 + S / 2;
        let mech = m.latest().steps_at(t1);
        m.power_off(t1);
        m.power_on(t1 + S);
        assert!(!m.homed);
        assert_eq!(m.reported_steps(t1 + 2 * S), 0);
        assert_eq!(m.mechanical_at(t1 + 2 * S) as i64, mech);
        assert_eq!(m.state(t1 + 2 * S), MotionState::Idle);
    }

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
