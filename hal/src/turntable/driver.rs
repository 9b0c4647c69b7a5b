//! The host side of the serial turntable: [`SerialTurntable`] implements
//! [`crate::device::Turntable`] over the protocol in [`super::protocol`].
//!
//! It exists to turn an unreliable serial line into moves a capture session can trust:
//! - every command carries a sequence number and is retried with the *same* seq after a reply
//!   timeout or a checksum error, so a retried `MOVE` is answered from the firmware's reply
//!   cache instead of being executed twice; noise on the line is skipped;
//! - an I/O error or hang-up (cable pulled) makes it reopen the port by path until
//!   [`DriverConfig::reconnect_timeout`]; a re-powered turntable is re-homed (if this session
//!   had homed it), the speed restored, and the interrupted move redone;
//! - after a move it compares the encoder position with the target and sends corrective
//!   `GOTO`s for lost steps, up to [`DriverConfig::max_corrections`].
//!
//! Reply and reconnect timeouts are real time (the serial line and the cable are real);
//! polling for the end of a move sleeps on the given [`Clock`], so under a
//! [`crate::clock::SimClock`] a move costs no real time. [`Turntable::rotate_to`] takes the
//! shortest way (exactly half a turn goes positive).

use super::protocol::{
    decode_reply, encode_request, mdeg_to_steps, steps_to_mdeg, Command, DecodeError, ErrorCode,
    FaultFlags, HelloReport, LineEvent, LineReader, MotionState, Outcome, Reply, ReplyBody,
    Request, StatusReport, BAUD_RATE, MAX_STEPS_PER_REV, MODEL, PROTOCOL_VERSION,
};
use crate::clock::Clock;
use crate::device::{DeviceInfo, Turntable, TurntableStatus};
use crate::error::{HalError, Result};
use serialport::SerialPort;
use std::collections::VecDeque;
use std::f64::consts::TAU;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What [`HalError::WrongDevice`] says a turntable port should be.
const EXPECTED: &str = "Kreisel turntable (KREISEL-TT)";
/// Reconnect-and-retry cycles one call may go through before it gives up.
const MAX_RECOVERIES: u32 = 3;

/// Driver settings. Reply and reconnect times are real time; move timeout and poll interval
/// are on the driver's clock.
#[derive(Debug, Clone, PartialEq)]
pub struct DriverConfig {
    /// How long to wait for the reply to one attempt of a command (real time).
    pub reply_timeout: Duration,
    /// Attempts after the first, with the same seq, on timeout or checksum error.
    pub retries: u32,
    /// Pause between `STATUS` polls while waiting for a move (clock time).
    pub poll_interval: Duration,
    /// Longest a move or homing may take before it is reported as stuck (clock time).
    pub move_timeout: Duration,
    /// Largest accepted difference between reached and target position, radians.
    pub position_tolerance_rad: f64,
    /// Corrective `GOTO`s after lost steps before giving up.
    pub max_corrections: u32,
    /// How long to keep trying to reopen a port that went away (real time).
    pub reconnect_timeout: Duration,
    /// Pause between reopen attempts (real time).
    pub reconnect_interval: Duration,
}

impl Default for DriverConfig {
    fn default() -> Self {
        DriverConfig {
            reply_timeout: Duration::from_millis(250),
            retries: 3,
            poll_interval: Duration::from_millis(50),
            move_timeout: Duration::from_secs(120),
            position_tolerance_rad: 0.02_f64.to_radians(),
            max_corrections: 3,
            reconnect_timeout: Duration::from_secs(5),
            reconnect_interval: Duration::from_millis(100),
        }
    }
}

/// Why a transaction did not complete.
#[derive(Debug)]
enum LinkError {
    /// The port went away (I/O error, hang-up): reconnect and retry.
    Lost(String),
    /// Anything else: give up.
    Hal(HalError),
}

impl From<HalError> for LinkError {
    fn from(e: HalError) -> Self {
        LinkError::Hal(e)
    }
}

type LinkResult<T> = std::result::Result<T, LinkError>;

/// What came back for one attempt.
enum Heard {
    /// The reply to this seq (never `ERR CRC`/`TOOLONG`).
    Reply(Outcome),
    /// `ERR CRC` or `ERR TOOLONG` (any seq: a damaged frame's seq cannot be trusted): the
    /// turntable received the command damaged; resend at once.
    Rejected {
        code: ErrorCode,
        text: String,
    },
    /// A reply with a bad checksum: resend at once.
    Corrupt(Vec<u8>),
    /// A reply with this seq and a good checksum that does not decode (an unknown error code
    /// or state, a malformed field): the turntable answered, but not in protocol 1.
    Unreadable {
        line: Vec<u8>,
        reason: String,
    },
    Timeout,
}

/// Fault flags for messages: `DRIVER, STALL` or `none`.
fn fault_list(faults: FaultFlags) -> String {
    let names = faults.names();
    if names.is_empty() {
        "none".to_string()
    } else {
        names.join(", ")
    }
}

/// A move in progress, as far as it is known (survives a reconnect).
#[derive(Debug, Clone, Copy)]
enum Plan {
    /// Absolute target on the multi-turn counter, steps.
    Goto { target_steps: i64 },
    /// Relative move from a position just read; `target_steps` is where it should end.
    Move { delta_mdeg: i32, target_steps: i64 },
}

/// The serial turntable driver. See the module docs for its retry, reconnect and correction
/// behaviour.
pub struct SerialTurntable {
    path: String,
    device: String,
    config: DriverConfig,
    clock: Arc<dyn Clock>,
    port: Option<Box<dyn SerialPort>>,
    reader: LineReader,
    pending: VecDeque<LineEvent>,
    /// Start of the last line received that was not a reply (for "not a turntable" errors).
    last_noise: Option<Vec<u8>>,
    next_seq: u16,
    hello: HelloReport,
    session_homed: bool,
    speed_mdeg_s: Option<u32>,
    /// Last homed position seen, steps; survives a re-power (home is the same sensor).
    last_position_steps: Option<i64>,
    reconnects: u64,
}

impl std::fmt::Debug for SerialTurntable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialTurntable")
            .field("path", &self.path)
            .field("hello", &self.hello)
            .field("connected", &self.port.is_some())
            .finish()
    }
}

fn open_port(path: &str, device: &str) -> Result<Box<dyn SerialPort>> {
    serialport::new(path, BAUD_RATE)
        .timeout(Duration::from_millis(20))
        .open()
        .map_err(|e| match e.kind {
            serialport::ErrorKind::Io(std::io::ErrorKind::NotFound) => HalError::NotFound {
                device: device.to_string(),
                reason: format!("no such port `{path}`"),
            },
            serialport::ErrorKind::NoDevice => HalError::DeviceIo {
                device: device.to_string(),
                source: std::io::Error::new(
                    std::io::ErrorKind::ResourceBusy,
                    format!(
                        "cannot open `{path}`, is another program using it? ({})",
                        e.description
                    ),
                ),
            },
            serialport::ErrorKind::Io(kind) => HalError::DeviceIo {
                device: device.to_string(),
                source: std::io::Error::new(kind, format!("opening `{path}`: {}", e.description)),
            },
            _ => HalError::DeviceIo {
                device: device.to_string(),
                source: std::io::Error::other(format!("opening `{path}`: {}", e.description)),
            },
        })
}

fn escape(bytes: &[u8]) -> String {
    let s: String = bytes
        .iter()
        .take(48)
        .flat_map(|&b| std::ascii::escape_default(b))
        .map(char::from)
        .collect();
    if bytes.len() > 48 {
        format!("{s}…")
    } else {
        s
    }
}

fn is_transient(kind: std::io::ErrorKind) -> bool {
    matches!(
        kind,
        std::io::ErrorKind::TimedOut
            | std::io::ErrorKind::WouldBlock
            | std::io::ErrorKind::Interrupted
    )
}

impl SerialTurntable {
    /// Opens the turntable at `path` (e.g. `/dev/ttyACM0`), says `HELLO` and checks that it is
    /// a Kreisel turntable: [`HalError::NotFound`] if the path does not exist,
    /// [`HalError::WrongDevice`] if something else answers, [`HalError::Timeout`] if nothing
    /// does.
    pub fn open(path: &str, config: DriverConfig, clock: Arc<dyn Clock>) -> Result<Self> {
        let device = format!("serial:{path}");
        if !(config.position_tolerance_rad.is_finite() && config.position_tolerance_rad >= 0.0) {
            return Err(HalError::invalid(
                "position_tolerance_rad",
                "must be finite and >= 0",
            ));
        }
        let port = open_port(path, &device)?;
        let _ = port.clear(serialport::ClearBuffer::All);
        let mut tt = SerialTurntable {
            path: path.to_string(),
            device,
            config,
            clock,
            port: Some(port),
            reader: LineReader::new(),
            pending: VecDeque::new(),
            last_noise: None,
            next_seq: 1,
            hello: HelloReport {
                model: String::new(),
                firmware: String::new(),
                steps_per_rev: 1,
                serial: String::new(),
                protocol: 0,
            },
            session_homed: false,
            speed_mdeg_s: None,
            last_position_steps: None,
            reconnects: 0,
        };
        match tt.say_hello() {
            Ok(hello) => {
                tracing::info!(
                    device = %tt.device,
                    "turntable {} firmware {} serial {}, {} steps/rev",
                    hello.model, hello.firmware, hello.serial, hello.steps_per_rev
                );
                tt.hello = hello;
                Ok(tt)
            }
            Err(LinkError::Hal(HalError::Timeout { .. })) if tt.last_noise.is_some() => {
                let heard = tt.last_noise.take().unwrap_or_default();
                Err(HalError::WrongDevice {
                    device: tt.device.clone(),
                    expected: EXPECTED,
                    reason: format!(
                        "it answered HELLO with `{}`, not a KREISEL-TT reply",
                        escape(&heard)
                    ),
                })
            }
            Err(LinkError::Hal(e)) => Err(e),
            Err(LinkError::Lost(why)) => Err(HalError::DeviceIo {
                device: tt.device.clone(),
                source: std::io::Error::new(std::io::ErrorKind::NotConnected, why),
            }),
        }
    }

    /// The port path it was opened with.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// What the turntable answered to `HELLO`.
    pub fn hello(&self) -> &HelloReport {
        &self.hello
    }

    /// Steps per platter revolution.
    pub fn steps_per_rev(&self) -> u32 {
        self.hello.steps_per_rev
    }

    /// Stops any motion (controlled deceleration) and waits until the platter stands still;
    /// returns where it stopped, radians in `[0, 2π)`. Harmless when idle. An interrupted
    /// homing leaves the turntable not homed.
    pub fn stop(&mut self) -> Result<f64> {
        let st = self.with_recovery(|tt| {
            tt.request(Command::Stop)?;
            tt.wait_idle("STOP")
        })?;
        Ok(self.steps_to_rad(st.position_steps as i64))
    }

    /// The full `STATUS` report: state, fault flags, steps (for an operator's status line).
    pub fn report(&mut self) -> Result<StatusReport> {
        self.with_recovery(|tt| tt.status_report())
    }

    /// How many times the port was reopened after it went away.
    pub fn reconnect_count(&self) -> u64 {
        self.reconnects
    }

    fn steps_to_rad(&self, steps: i64) -> f64 {
        let spr = self.hello.steps_per_rev as i64;
        let r = steps.rem_euclid(spr) as f64 / spr as f64 * TAU;
        if r >= TAU {
            0.0
        } else {
            r
        }
    }

    fn tolerance_steps(&self) -> f64 {
        self.config.position_tolerance_rad / TAU * self.hello.steps_per_rev as f64
    }

    fn take_seq(&mut self) -> u16 {
        let s = self.next_seq;
        self.next_seq = if s == u16::MAX { 1 } else { s + 1 };
        s
    }

    fn write(&mut self, frame: &[u8]) -> LinkResult<bool> {
        let port = self
            .port
            .as_mut()
            .ok_or_else(|| LinkError::Lost("port not open".into()))?;
        let mut rest = frame;
        while !rest.is_empty() {
            match port.write(rest) {
                Ok(0) => return Err(LinkError::Lost("port accepts no data".into())),
                Ok(n) => rest = &rest[n..],
                Err(e) if is_transient(e.kind()) => return Ok(false),
                Err(e) => return Err(LinkError::Lost(format!("write: {e}"))),
            }
        }
        Ok(true)
    }

    /// Reads until the reply to `seq` arrives, a damaged frame is seen, or `deadline`.
    fn listen(&mut self, seq: u16, deadline: Instant) -> LinkResult<Heard> {
        let mut buf = [0u8; 256];
        loop {
            while let Some(event) = self.pending.pop_front() {
                let line = match event {
                    LineEvent::TooLong => {
                        tracing::debug!(device = %self.device, "overlong line skipped");
                        self.last_noise = Some(b"(line longer than 128 bytes)".to_vec());
                        continue;
                    }
                    LineEvent::Line(l) => l,
                };
                match decode_reply(&line) {
                    Ok(Reply {
                        outcome:
                            Outcome::Err {
                                code: code @ (ErrorCode::Crc | ErrorCode::TooLong),
                                text,
                            },
                        ..
                    }) => return Ok(Heard::Rejected { code, text }),
                    Ok(r) if r.seq == seq => return Ok(Heard::Reply(r.outcome)),
                    Ok(r) => {
                        tracing::debug!(device = %self.device, seq = r.seq, "stale reply skipped");
                    }
                    Err(e @ DecodeError::Checksum { .. }) => {
                        tracing::warn!(device = %self.device, "damaged reply ({e})");
                        return Ok(Heard::Corrupt(line));
                    }
                    Err(DecodeError::Syntax {
                        seq: Some(s),
                        reason,
                    }) if s == seq => return Ok(Heard::Unreadable { line, reason }),
                    Err(e) => {
                        tracing::debug!(device = %self.device, "noise skipped ({e}): {}", escape(&line));
                        if !line.is_empty() {
                            self.last_noise = Some(line);
                        }
                    }
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(Heard::Timeout);
            }
            let port = self
                .port
                .as_mut()
                .ok_or_else(|| LinkError::Lost("port not open".into()))?;
            let wait = (deadline - now).min(Duration::from_millis(50));
            port.set_timeout(wait.max(Duration::from_millis(1)))
                .map_err(|e| LinkError::Lost(format!("set timeout: {e}")))?;
            match port.read(&mut buf) {
                Ok(0) => return Err(LinkError::Lost("port closed (end of file)".into())),
                Ok(n) => {
                    let events = self.reader.push(&buf[..n]);
                    self.pending.extend(events);
                }
                Err(e) if is_transient(e.kind()) => {}
                Err(e) => return Err(LinkError::Lost(format!("read: {e}"))),
            }
        }
    }

    /// One command with retries under one seq. Returns the firmware's outcome.
    fn transact(&mut self, command: Command) -> LinkResult<Outcome> {
        let seq = self.take_seq();
        let frame = encode_request(&Request { seq, command });
        let attempts = self.config.retries + 1;
        // What the attempts that got no usable reply heard instead, for the final error.
        let mut rejected: Option<(u32, String)> = None;
        let mut damaged: Option<(u32, Vec<u8>)> = None;
        for attempt in 1..=attempts {
            if attempt > 1 {
                tracing::warn!(
                    device = %self.device,
                    "no valid reply to `{command}` (seq {seq}), attempt {attempt} of {attempts}"
                );
            }
            let deadline = Instant::now() + self.config.reply_timeout;
            if !self.write(&frame)? {
                continue;
            }
            match self.listen(seq, deadline)? {
                Heard::Reply(outcome) => return Ok(outcome),
                Heard::Rejected { code, text } => {
                    tracing::warn!(device = %self.device, "turntable received `{command}` damaged: {} {text}", code.name());
                    let n = rejected.as_ref().map_or(0, |(n, _)| *n);
                    rejected = Some((n + 1, format!("{} {text}", code.name()).trim().to_string()));
                }
                Heard::Corrupt(line) => {
                    let n = damaged.as_ref().map_or(0, |(n, _)| *n);
                    damaged = Some((n + 1, line));
                    // Give the rest of a damaged burst a moment to arrive, then resend.
                    std::thread::sleep(Duration::from_millis(2));
                }
                Heard::Unreadable { line, reason } => {
                    return Err(LinkError::Hal(HalError::DeviceFailed {
                        device: self.device.clone(),
                        command: command.to_string(),
                        reason: format!(
                            "it answered `{}`, which this driver (protocol {PROTOCOL_VERSION}) cannot read: {reason}",
                            escape(&line)
                        ),
                    }))
                }
                Heard::Timeout => {}
            }
        }
        if rejected.is_none() && damaged.is_none() {
            return Err(LinkError::Hal(HalError::Timeout {
                device: self.device.clone(),
                command: command.to_string(),
                timeout_ms: self.config.reply_timeout.as_millis() as u64,
                attempts,
            }));
        }
        // It answered, but never usably: say what it answered.
        let mut heard = Vec::new();
        if let Some((n, last)) = &rejected {
            heard.push(format!(
                "{n} × `ERR {last}` (it received the command damaged)"
            ));
        }
        if let Some((n, line)) = &damaged {
            heard.push(format!(
                "{n} × a reply with a bad checksum (last `{}`)",
                escape(line)
            ));
        }
        let answered =
            rejected.as_ref().map_or(0, |(n, _)| *n) + damaged.as_ref().map_or(0, |(n, _)| *n);
        if answered < attempts {
            heard.push(format!(
                "{} × no reply within {} ms",
                attempts - answered,
                self.config.reply_timeout.as_millis()
            ));
        }
        Err(LinkError::Hal(HalError::DeviceFailed {
            device: self.device.clone(),
            command: command.to_string(),
            reason: format!(
                "no usable reply in {attempts} attempts: {}; is the line noisy?",
                heard.join(", ")
            ),
        }))
    }

    /// A command that must succeed; `ERR` becomes [`HalError::DeviceError`].
    fn request(&mut self, command: Command) -> LinkResult<ReplyBody> {
        match self.transact(command)? {
            Outcome::Ok(body) if body.name() == command.name() => Ok(body),
            Outcome::Ok(body) => Err(self.mismatch(&command.to_string(), &body)),
            Outcome::Err { code, text } => Err(LinkError::Hal(HalError::DeviceError {
                device: self.device.clone(),
                command: command.to_string(),
                reason: format!("{} {}", code.name(), text).trim().to_string(),
            })),
        }
    }

    fn mismatch(&self, command: &str, body: &ReplyBody) -> LinkError {
        LinkError::Hal(HalError::DeviceFailed {
            device: self.device.clone(),
            command: command.to_string(),
            reason: format!("answered as if to {}", body.name()),
        })
    }

    fn say_hello(&mut self) -> LinkResult<HelloReport> {
        let wrong = |tt: &Self, reason: String| {
            LinkError::Hal(HalError::WrongDevice {
                device: tt.device.clone(),
                expected: EXPECTED,
                reason,
            })
        };
        let hello = match self.transact(Command::Hello).map_err(|e| match e {
            // It answered HELLO, but nothing a KREISEL-TT answers.
            LinkError::Hal(HalError::DeviceFailed { reason, .. }) => {
                LinkError::Hal(HalError::WrongDevice {
                    device: self.device.clone(),
                    expected: EXPECTED,
                    reason,
                })
            }
            other => other,
        })? {
            Outcome::Ok(ReplyBody::Hello(h)) => h,
            Outcome::Ok(other) => {
                return Err(wrong(
                    self,
                    format!("it answered HELLO as if to {}", other.name()),
                ))
            }
            Outcome::Err { code, text } => {
                return Err(wrong(
                    self,
                    format!("it refused HELLO: {} {text}", code.name()),
                ))
            }
        };
        if hello.model != MODEL {
            return Err(wrong(
                self,
                format!(
                    "it says it is a `{}` (firmware {}, serial {})",
                    hello.model, hello.firmware, hello.serial
                ),
            ));
        }
        if hello.protocol != PROTOCOL_VERSION {
            return Err(wrong(
                self,
                format!(
                    "it speaks protocol version {}, this driver speaks {PROTOCOL_VERSION}",
                    hello.protocol
                ),
            ));
        }
        if hello.steps_per_rev == 0 || hello.steps_per_rev > MAX_STEPS_PER_REV {
            return Err(wrong(
                self,
                format!("it reports {} steps per revolution", hello.steps_per_rev),
            ));
        }
        Ok(hello)
    }

    fn status_report(&mut self) -> LinkResult<StatusReport> {
        match self.request(Command::Status)? {
            ReplyBody::Status(s) => {
                if s.homed {
                    self.last_position_steps = Some(s.position_steps as i64);
                    // This session relies on the home from now on (whoever homed it): after a
                    // re-power it homes again before redoing a move.
                    self.session_homed = true;
                }
                Ok(s)
            }
            other => Err(self.mismatch("STATUS", &other)),
        }
    }

    /// Polls `STATUS` until `IDLE`, sleeping on the clock.
    fn wait_idle(&mut self, what: &str) -> LinkResult<StatusReport> {
        let deadline = self.clock.now_ns() + self.config.move_timeout.as_nanos() as i64;
        loop {
            let st = self.status_report()?;
            match st.state {
                MotionState::Idle => return Ok(st),
                MotionState::Fault => {
                    return Err(LinkError::Hal(HalError::DeviceFailed {
                        device: self.device.clone(),
                        command: what.to_string(),
                        reason: format!(
                            "the turntable is in FAULT (faults: {}); STOP clears it",
                            fault_list(st.faults)
                        ),
                    }))
                }
                state => {
                    if self.clock.now_ns() > deadline {
                        // Do not leave the platter turning: stop it (best effort, no wait).
                        let stopped = match self.request(Command::Stop) {
                            Ok(_) => "sent STOP".to_string(),
                            Err(LinkError::Hal(e)) => format!("STOP failed too: {e}"),
                            Err(LinkError::Lost(why)) => format!("STOP failed too: {why}"),
                        };
                        return Err(LinkError::Hal(HalError::DeviceFailed {
                            device: self.device.clone(),
                            command: what.to_string(),
                            reason: format!(
                                "still {} after {} ms; {stopped}",
                                state.name(),
                                self.config.move_timeout.as_millis()
                            ),
                        }));
                    }
                }
            }
            self.clock.sleep(self.config.poll_interval);
        }
    }

    /// `STATUS` before the motion command `what`, first waiting for a motion left over from an
    /// earlier, failed call.
    fn idle_status(&mut self, what: &str) -> LinkResult<StatusReport> {
        let st = self.status_report()?;
        match st.state {
            MotionState::Idle => Ok(st),
            MotionState::Fault => self.wait_idle(what),
            _ => self.wait_idle(&format!("{what} (waiting for an earlier motion to end)")),
        }
    }

    fn home_link(&mut self) -> LinkResult<()> {
        // Like a move, homing first waits for a motion left over from an earlier call, instead
        // of being refused with BUSY.
        self.idle_status("HOME")?;
        self.request(Command::Home)?;
        let st = self.wait_idle("HOME")?;
        if !st.homed {
            return Err(LinkError::Hal(HalError::DeviceFailed {
                device: self.device.clone(),
                command: "HOME".into(),
                reason: format!(
                    "homing ended without finding the home sensor (faults: {})",
                    fault_list(st.faults)
                ),
            }));
        }
        Ok(())
    }

    /// Reopens the port after it went away and restores the session's state.
    fn recover(&mut self, why: &str) -> Result<()> {
        tracing::warn!(device = %self.device, "connection lost ({why}), reconnecting");
        let deadline = Instant::now() + self.config.reconnect_timeout;
        let mut last: String;
        loop {
            self.port = None;
            self.reader.clear();
            self.pending.clear();
            match self.reopen_and_restore() {
                Ok(()) => {
                    self.reconnects += 1;
                    tracing::info!(device = %self.device, "reconnected");
                    return Ok(());
                }
                Err(LinkError::Hal(e @ HalError::WrongDevice { .. })) => return Err(e),
                Err(LinkError::Hal(
                    e @ (HalError::DeviceError { .. } | HalError::DeviceFailed { .. }),
                )) => return Err(e),
                Err(LinkError::Hal(e)) => last = e.to_string(),
                Err(LinkError::Lost(w)) => last = w,
            }
            if Instant::now() >= deadline {
                self.port = None;
                return Err(HalError::DeviceIo {
                    device: self.device.clone(),
                    source: std::io::Error::new(
                        std::io::ErrorKind::NotConnected,
                        format!(
                            "connection lost ({why}) and the turntable did not come back within {} ms (last attempt: {last})",
                            self.config.reconnect_timeout.as_millis()
                        ),
                    ),
                });
            }
            std::thread::sleep(self.config.reconnect_interval);
        }
    }

    fn reopen_and_restore(&mut self) -> LinkResult<()> {
        let port = open_port(&self.path, &self.device)?;
        let _ = port.clear(serialport::ClearBuffer::All);
        self.port = Some(port);
        let hello = self.say_hello()?;
        if hello.serial != self.hello.serial || hello.steps_per_rev != self.hello.steps_per_rev {
            return Err(LinkError::Hal(HalError::WrongDevice {
                device: self.device.clone(),
                expected: EXPECTED,
                reason: format!(
                    "after reconnecting it is serial {} ({} steps/rev), before it was serial {} ({} steps/rev)",
                    hello.serial, hello.steps_per_rev, self.hello.serial, self.hello.steps_per_rev
                ),
            }));
        }
        let st = self.status_report()?;
        if !st.homed && self.session_homed {
            tracing::info!(device = %self.device, "turntable was re-powered, re-homing");
            self.home_link()?;
        }
        if let Some(speed_mdeg_s) = self.speed_mdeg_s {
            self.request(Command::Speed { speed_mdeg_s })?;
        }
        Ok(())
    }

    /// Runs `op`, reconnecting and rerunning it when the port goes away.
    fn with_recovery<T>(&mut self, mut op: impl FnMut(&mut Self) -> LinkResult<T>) -> Result<T> {
        let mut recoveries = 0;
        loop {
            match op(self) {
                Ok(v) => return Ok(v),
                Err(LinkError::Hal(e)) => return Err(e),
                Err(LinkError::Lost(why)) => {
                    if recoveries == MAX_RECOVERIES {
                        return Err(HalError::DeviceIo {
                            device: self.device.clone(),
                            source: std::io::Error::new(
                                std::io::ErrorKind::NotConnected,
                                format!(
                                    "connection lost {recoveries} times in one call, last: {why}"
                                ),
                            ),
                        });
                    }
                    recoveries += 1;
                    self.recover(&why)?;
                }
            }
        }
    }

    fn goto_command(&self, target_steps: i64) -> LinkResult<Command> {
        let mdeg = steps_to_mdeg(target_steps, self.hello.steps_per_rev);
        let target_mdeg = i32::try_from(mdeg).map_err(|_| {
            LinkError::Hal(HalError::invalid(
                "angle_rad",
                format!(
                    "target {mdeg} mdeg is beyond the turntable's step counter; home() resets it"
                ),
            ))
        })?;
        Ok(Command::Goto { target_mdeg })
    }

    /// Executes `plan` from the top: command, wait, verify and correct. Returns the reached
    /// position in steps.
    fn run_plan(&mut self, plan: &mut Plan) -> LinkResult<i64> {
        let (command, target_steps) = match *plan {
            Plan::Goto { target_steps } => (self.goto_command(target_steps)?, target_steps),
            Plan::Move {
                delta_mdeg,
                target_steps,
            } => (Command::Move { delta_mdeg }, target_steps),
        };
        let what = command.to_string();
        let target_steps = match self.request(command)? {
            ReplyBody::Move { target_steps: t } | ReplyBody::Goto { target_steps: t } => {
                if t as i64 != target_steps {
                    tracing::warn!(
                        device = %self.device,
                        "`{what}`: turntable targets step {t}, driver expected {target_steps}"
                    );
                }
                t as i64
            }
            _ => target_steps,
        };
        *plan = match *plan {
            Plan::Move { delta_mdeg, .. } => Plan::Move {
                delta_mdeg,
                target_steps,
            },
            Plan::Goto { .. } => Plan::Goto { target_steps },
        };
        let tolerance = self.tolerance_steps();
        let mut corrections = 0;
        loop {
            let st = self.wait_idle(&what)?;
            let error = target_steps - st.position_steps as i64;
            let stalled = st.faults.contains(FaultFlags::STALL);
            if (error as f64).abs() <= tolerance && !stalled {
                return Ok(st.position_steps as i64);
            }
            let lost_deg = error as f64 * 360.0 / self.hello.steps_per_rev as f64;
            if corrections == self.config.max_corrections {
                return Err(LinkError::Hal(HalError::DeviceFailed {
                    device: self.device.clone(),
                    command: what,
                    reason: format!(
                        "lost steps: stopped {lost_deg:.3}° short of the target after {corrections} corrective GOTOs (faults: {})",
                        fault_list(st.faults)
                    ),
                }));
            }
            corrections += 1;
            tracing::warn!(
                device = %self.device,
                "`{what}` lost {lost_deg:.3}° (faults: {}), corrective GOTO {corrections} of {}",
                fault_list(st.faults),
                self.config.max_corrections
            );
            let goto = self.goto_command(target_steps)?;
            self.request(goto)?;
        }
    }

    /// Runs a move through reconnects: after one, the re-powered (re-homed) turntable goes the
    /// shortest way to the move's target angle (the count of whole turns is lost with power).
    fn run_move(&mut self, plan: Plan) -> Result<f64> {
        let mut plan = plan;
        let mut seen_reconnects = self.reconnects;
        let steps = self.with_recovery(|tt| {
            if tt.reconnects != seen_reconnects {
                seen_reconnects = tt.reconnects;
                let target = match plan {
                    Plan::Goto { target_steps } | Plan::Move { target_steps, .. } => target_steps,
                };
                let here = tt.status_report()?.position_steps as i64;
                let spr = tt.hello.steps_per_rev as i64;
                let target_steps = here + shortest_delta(target - here, spr);
                tracing::info!(device = %tt.device, "redoing the interrupted move: GOTO step {target_steps}");
                plan = Plan::Goto { target_steps };
            }
            tt.run_plan(&mut plan)
        })?;
        Ok(self.steps_to_rad(steps))
    }
}

/// `delta` reduced to `(-spr/2, spr/2]` modulo `spr`.
fn shortest_delta(delta: i64, spr: i64) -> i64 {
    let d = delta.rem_euclid(spr);
    if d > spr / 2 {
        d - spr
    } else {
        d
    }
}

impl Turntable for SerialTurntable {
    fn info(&self) -> DeviceInfo {
        DeviceInfo {
            uri: self.device.clone(),
            model: "Kreisel turntable".into(),
            serial: Some(self.hello.serial.clone()),
            firmware: Some(self.hello.firmware.clone()),
        }
    }

    fn home(&mut self) -> Result<()> {
        self.with_recovery(|tt| tt.home_link())?;
        self.session_homed = true;
        Ok(())
    }

    fn rotate_to(&mut self, angle_rad: f64) -> Result<f64> {
        if !angle_rad.is_finite() {
            return Err(HalError::invalid(
                "angle_rad",
                format!("{angle_rad} is not finite"),
            ));
        }
        let spr = self.hello.steps_per_rev as i64;
        let wanted =
            ((angle_rad.rem_euclid(TAU) / TAU * spr as f64).round() as i64).rem_euclid(spr);
        let here = self
            .with_recovery(|tt| tt.idle_status("GOTO"))?
            .position_steps as i64;
        let target_steps = here + shortest_delta(wanted - here, spr);
        self.run_move(Plan::Goto { target_steps })
    }

    fn rotate_by(&mut self, delta_rad: f64) -> Result<f64> {
        let mdeg = (delta_rad.to_degrees() * 1000.0).round();
        if !(mdeg.is_finite() && mdeg.abs() <= i32::MAX as f64) {
            return Err(HalError::invalid(
                "delta_rad",
                format!("{delta_rad} rad is not a finite angle within ±2147483 degrees"),
            ));
        }
        let delta_mdeg = mdeg as i32;
        let known_before = self.last_position_steps;
        let reconnects_before = self.reconnects;
        let here = self
            .with_recovery(|tt| tt.idle_status("MOVE"))?
            .position_steps as i64;
        let delta_steps = mdeg_to_steps(delta_mdeg as i64, self.hello.steps_per_rev);
        let plan = match known_before {
            // Re-powered before the move was sent: move relative to where it stood before.
            Some(start) if self.reconnects != reconnects_before => {
                let spr = self.hello.steps_per_rev as i64;
                Plan::Goto {
                    target_steps: here + shortest_delta(start + delta_steps - here, spr),
                }
            }
            _ => Plan::Move {
                delta_mdeg,
                target_steps: here + delta_steps,
            },
        };
        self.run_move(plan)
    }

    fn position(&mut self) -> Result<f64> {
        let steps = self.with_recovery(|tt| match tt.request(Command::Pos)? {
            ReplyBody::Pos { position_steps } => Ok(position_steps),
            other => Err(tt.mismatch("POS", &other)),
        })?;
        Ok(self.steps_to_rad(steps as i64))
    }

    fn set_speed(&mut self, speed_rad_s: f64) -> Result<()> {
        let mdeg_s = (speed_rad_s.to_degrees() * 1000.0).round();
        if !(mdeg_s.is_finite() && mdeg_s >= 1.0 && mdeg_s <= u32::MAX as f64) {
            return Err(HalError::invalid(
                "speed_rad_s",
                format!("{speed_rad_s} rad/s is not a positive finite speed"),
            ));
        }
        let speed_mdeg_s = mdeg_s as u32;
        self.with_recovery(|tt| tt.request(Command::Speed { speed_mdeg_s }))?;
        self.speed_mdeg_s = Some(speed_mdeg_s);
        Ok(())
    }

    fn status(&mut self) -> Result<TurntableStatus> {
        let st = self.with_recovery(|tt| tt.status_report())?;
        Ok(TurntableStatus {
            homed: st.homed,
            moving: matches!(
                st.state,
                MotionState::Moving | MotionState::Settling | MotionState::Homing
            ),
            angle_rad: self.steps_to_rad(st.position_steps as i64),
            target_rad: self.steps_to_rad(st.target_steps as i64),
            speed_rad_s: (st.speed_mdeg_s as f64 / 1000.0).to_radians(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shortest_delta_prefers_positive_half_turn() {
        assert_eq!(shortest_delta(100, 57_600), 100);
        assert_eq!(shortest_delta(-100, 57_600), -100);
        assert_eq!(shortest_delta(57_500, 57_600), -100);
        assert_eq!(shortest_delta(28_800, 57_600), 28_800);
        assert_eq!(shortest_delta(-28_800, 57_600), 28_800);
        assert_eq!(shortest_delta(3 * 57_600 + 5, 57_600), 5);
    }

    #[test]
    fn escape_shows_bytes_readably() {
        assert_eq!(escape(b"AT\r\x00"), "AT\\r\\x00");
    }
}
