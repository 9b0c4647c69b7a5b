//! The turntable's serial protocol as pure functions: framing, checksums, encoding and decoding
//! of every command and reply. Both the driver and the simulated firmware use this module, so
//! the two cannot disagree about the wire format; `firmware-notes/turntable-protocol.md` is the
//! specification it implements.
//!
//! A frame is one ASCII line: `@<seq> <CMD> [args]*<CC>\n` from the host, `!<seq> OK <CMD>
//! [key=value]*<CC>\n` or `!<seq> ERR <CODE> <text>*<CC>\n` from the firmware, where `CC` is
//! the CRC-8 (polynomial 0x07, init 0, CRC-8/SMBUS) of every byte from the start character up
//! to the `*`, as two upper-case hex digits.

use std::fmt;

/// Model name a Kreisel turntable answers `HELLO` with.
pub const MODEL: &str = "KREISEL-TT";
/// Protocol version this module speaks.
pub const PROTOCOL_VERSION: u32 = 1;
/// Baud rate of the port (a USB CDC device ignores it; a real UART needs it).
pub const BAUD_RATE: u32 = 115_200;
/// Longest frame in either direction, newline included.
pub const MAX_LINE_LEN: usize = 128;
/// Start character of a host → firmware frame.
pub const REQUEST_START: u8 = b'@';
/// Start character of a firmware → host frame.
pub const REPLY_START: u8 = b'!';
/// Millidegrees in a full turn.
pub const MDEG_PER_REV: i64 = 360_000;
/// Slowest speed `SPEED` accepts, millidegrees per second.
pub const MIN_SPEED_MDEG_S: u32 = 100;
/// Largest `steps_per_rev` the protocol supports: `GOTO` has 1 mdeg resolution, which must be
/// finer than a step for the host to address every step.
pub const MAX_STEPS_PER_REV: u32 = 360_000;

/// CRC-8/SMBUS (poly 0x07, init 0x00, no reflection, no final xor) of `bytes`.
pub fn crc8(bytes: &[u8]) -> u8 {
    let mut crc = 0u8;
    for &b in bytes {
        crc ^= b;
        for _ in 0..8 {
            crc = if crc & 0x80 != 0 {
                (crc << 1) ^ 0x07
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// Converts millidegrees to steps, rounding half away from zero (the firmware's rule, which the
/// host uses to predict where a move ends).
pub fn mdeg_to_steps(mdeg: i64, steps_per_rev: u32) -> i64 {
    let num = mdeg as i128 * steps_per_rev as i128;
    let den = MDEG_PER_REV as i128;
    let q = (num.abs() + den / 2) / den;
    (if num < 0 { -q } else { q }) as i64
}

/// Converts steps to millidegrees, rounding half away from zero.
pub fn steps_to_mdeg(steps: i64, steps_per_rev: u32) -> i64 {
    let num = steps as i128 * MDEG_PER_REV as i128;
    let den = steps_per_rev.max(1) as i128;
    let q = (num.abs() + den / 2) / den;
    (if num < 0 { -q } else { q }) as i64
}

/// A command from the host.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// Who are you? Also clears the firmware's reply cache (a new session starts).
    Hello,
    /// Find the home sensor and make it position 0.
    Home,
    /// Move to an absolute position on the multi-turn counter, millidegrees.
    Goto { target_mdeg: i32 },
    /// Move by a relative angle, millidegrees.
    Move { delta_mdeg: i32 },
    /// Report the encoder position.
    Pos,
    /// Set the speed of the following moves, millidegrees per second.
    Speed { speed_mdeg_s: u32 },
    /// Report the full state.
    Status,
    /// Decelerate to a stop now.
    Stop,
}

impl Command {
    /// The command's name on the wire.
    pub fn name(&self) -> &'static str {
        match self {
            Command::Hello => "HELLO",
            Command::Home => "HOME",
            Command::Goto { .. } => "GOTO",
            Command::Move { .. } => "MOVE",
            Command::Pos => "POS",
            Command::Speed { .. } => "SPEED",
            Command::Status => "STATUS",
            Command::Stop => "STOP",
        }
    }
}

impl fmt::Display for Command {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Command::Goto { target_mdeg } => write!(f, "GOTO {target_mdeg}"),
            Command::Move { delta_mdeg } => write!(f, "MOVE {delta_mdeg}"),
            Command::Speed { speed_mdeg_s } => write!(f, "SPEED {speed_mdeg_s}"),
            other => f.write_str(other.name()),
        }
    }
}

/// A host frame: a sequence number and a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Request {
    /// 1..=65535; a retry repeats the seq so the firmware does not execute it twice.
    pub seq: u16,
    /// What to do.
    pub command: Command,
}

/// What the motor is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotionState {
    /// Standing still; commands are accepted.
    Idle,
    /// Following a move profile.
    Moving,
    /// Move finished, platter oscillation decaying; not yet accepted as still.
    Settling,
    /// Looking for the home sensor.
    Homing,
    /// Motor driver fault; motion commands are refused until cleared by `STOP`.
    Fault,
}

impl MotionState {
    /// Wire name.
    pub fn name(&self) -> &'static str {
        match self {
            MotionState::Idle => "IDLE",
            MotionState::Moving => "MOVING",
            MotionState::Settling => "SETTLING",
            MotionState::Homing => "HOMING",
            MotionState::Fault => "FAULT",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "IDLE" => MotionState::Idle,
            "MOVING" => MotionState::Moving,
            "SETTLING" => MotionState::Settling,
            "HOMING" => MotionState::Homing,
            "FAULT" => MotionState::Fault,
            _ => return None,
        })
    }
}

/// Fault flags as a bit set (two hex digits on the wire).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FaultFlags(pub u8);

impl FaultFlags {
    /// The last move ended further from its target than the firmware's tolerance (lost steps,
    /// seen by the encoder). Cleared by the next motion command.
    pub const STALL: u8 = 0x01;
    /// Homing did not find the home sensor within one and a half turns.
    pub const HOME_SENSOR: u8 = 0x02;
    /// The stepper driver chip reported over-temperature or over-current.
    pub const DRIVER: u8 = 0x04;

    /// Whether `flag` is set.
    pub fn contains(&self, flag: u8) -> bool {
        self.0 & flag != 0
    }

    /// Names of the set flags, for messages.
    pub fn names(&self) -> Vec<&'static str> {
        let mut v = Vec::new();
        for (bit, name) in [
            (Self::STALL, "STALL"),
            (Self::HOME_SENSOR, "HOME_SENSOR"),
            (Self::DRIVER, "DRIVER"),
        ] {
            if self.contains(bit) {
                v.push(name);
            }
        }
        v
    }
}

/// The `HELLO` reply: what the device is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HelloReport {
    /// Model, [`MODEL`] for a Kreisel turntable.
    pub model: String,
    /// Firmware version.
    pub firmware: String,
    /// Encoder/motor steps per platter revolution.
    pub steps_per_rev: u32,
    /// Serial number.
    pub serial: String,
    /// Protocol version ([`PROTOCOL_VERSION`]).
    pub protocol: u32,
}

/// The `STATUS` reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StatusReport {
    /// What the motor is doing.
    pub state: MotionState,
    /// Whether home was found since power-on.
    pub homed: bool,
    /// Encoder position, steps on the multi-turn counter (0 = home once homed).
    pub position_steps: i32,
    /// Target of the current or last move, steps.
    pub target_steps: i32,
    /// Speed of the following moves, millidegrees per second.
    pub speed_mdeg_s: u32,
    /// Fault flags.
    pub faults: FaultFlags,
}

/// The payload of an `OK` reply; one variant per command.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ReplyBody {
    /// Answer to `HELLO`.
    Hello(HelloReport),
    /// `HOME` accepted, homing started.
    Home,
    /// `GOTO` accepted; the move's target in steps.
    Goto { target_steps: i32 },
    /// `MOVE` accepted; the move's absolute target in steps.
    Move { target_steps: i32 },
    /// Answer to `POS`.
    Pos { position_steps: i32 },
    /// `SPEED` applied.
    Speed { speed_mdeg_s: u32 },
    /// Answer to `STATUS`.
    Status(StatusReport),
    /// `STOP` accepted; deceleration started.
    Stop,
}

impl ReplyBody {
    /// Name of the command this answers.
    pub fn name(&self) -> &'static str {
        match self {
            ReplyBody::Hello(_) => "HELLO",
            ReplyBody::Home => "HOME",
            ReplyBody::Goto { .. } => "GOTO",
            ReplyBody::Move { .. } => "MOVE",
            ReplyBody::Pos { .. } => "POS",
            ReplyBody::Speed { .. } => "SPEED",
            ReplyBody::Status(_) => "STATUS",
            ReplyBody::Stop => "STOP",
        }
    }
}

/// Error codes of an `ERR` reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorCode {
    /// The frame's checksum was wrong; nothing was executed. Retry with the same seq.
    Crc,
    /// Well-formed frame, unknown command.
    Unknown,
    /// Missing, extra or out-of-range argument.
    BadArg,
    /// A move was asked for before homing.
    NotHomed,
    /// A motion command arrived while moving, settling or homing.
    Busy,
    /// A motion command arrived in the `FAULT` state (`STOP` clears it).
    Fault,
    /// `MOVE` refused because the last move lost steps (use `GOTO` or `HOME`).
    Stall,
    /// The line exceeded [`MAX_LINE_LEN`]; it was discarded.
    TooLong,
}

impl ErrorCode {
    /// Wire name.
    pub fn name(&self) -> &'static str {
        match self {
            ErrorCode::Crc => "CRC",
            ErrorCode::Unknown => "UNKNOWN",
            ErrorCode::BadArg => "BADARG",
            ErrorCode::NotHomed => "NOTHOMED",
            ErrorCode::Busy => "BUSY",
            ErrorCode::Fault => "FAULT",
            ErrorCode::Stall => "STALL",
            ErrorCode::TooLong => "TOOLONG",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "CRC" => ErrorCode::Crc,
            "UNKNOWN" => ErrorCode::Unknown,
            "BADARG" => ErrorCode::BadArg,
            "NOTHOMED" => ErrorCode::NotHomed,
            "BUSY" => ErrorCode::Busy,
            "FAULT" => ErrorCode::Fault,
            "STALL" => ErrorCode::Stall,
            "TOOLONG" => ErrorCode::TooLong,
            _ => return None,
        })
    }
}

/// `OK` with a body or `ERR` with a code and text.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// The command was executed (or accepted, for motion).
    Ok(ReplyBody),
    /// The command was refused.
    Err {
        /// What went wrong.
        code: ErrorCode,
        /// Human-readable detail (printable ASCII without `*`, `!`, `@`).
        text: String,
    },
}

/// A firmware frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reply {
    /// The seq of the request answered; 0 when the request's seq could not be read.
    pub seq: u16,
    /// What happened.
    pub outcome: Outcome,
}

/// Why a line is not a valid frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DecodeError {
    /// No start character in the line: noise.
    NoFrame,
    /// No `*CC` trailer, or not two upper-case hex digits after the last `*`.
    MissingChecksum,
    /// The checksum does not match. `seq` is the frame's seq if it could be read.
    Checksum {
        /// Seq as read from the corrupt frame (not trustworthy).
        seq: Option<u16>,
        /// CRC computed over the frame.
        computed: u8,
        /// CRC written in the frame.
        received: u8,
    },
    /// Checksum fine, but the content does not parse.
    Syntax {
        /// Seq, if it could be read.
        seq: Option<u16>,
        /// What is wrong.
        reason: String,
    },
    /// Checksum fine, unknown command name.
    UnknownCommand {
        /// Seq of the frame.
        seq: u16,
        /// The name received.
        name: String,
    },
}

impl DecodeError {
    /// Seq of the offending frame, where known.
    pub fn seq(&self) -> Option<u16> {
        match self {
            DecodeError::NoFrame | DecodeError::MissingChecksum => None,
            DecodeError::Checksum { seq, .. } | DecodeError::Syntax { seq, .. } => *seq,
            DecodeError::UnknownCommand { seq, .. } => Some(*seq),
        }
    }

    /// The `ERR` code the firmware answers this with.
    pub fn error_code(&self) -> ErrorCode {
        match self {
            DecodeError::NoFrame | DecodeError::MissingChecksum | DecodeError::Checksum { .. } => {
                ErrorCode::Crc
            }
            DecodeError::Syntax { .. } => ErrorCode::BadArg,
            DecodeError::UnknownCommand { .. } => ErrorCode::Unknown,
        }
    }
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DecodeError::NoFrame => f.write_str("no frame start in line"),
            DecodeError::MissingChecksum => f.write_str("no *CC checksum trailer"),
            DecodeError::Checksum {
                computed, received, ..
            } => write!(
                f,
                "checksum {received:02X} received, {computed:02X} computed"
            ),
            DecodeError::Syntax { reason, .. } => f.write_str(reason),
            DecodeError::UnknownCommand { name, .. } => write!(f, "unknown command `{name}`"),
        }
    }
}

impl std::error::Error for DecodeError {}

/// Replaces characters that cannot appear in `ERR` text (`*`, `!`, `@`, control, non-ASCII)
/// with `?` and truncates it to 60 bytes, so any message fits in a frame.
pub fn sanitize_text(text: &str) -> String {
    text.chars()
        .map(|c| {
            if c.is_ascii_graphic() && !matches!(c, '*' | '!' | '@') || c == ' ' {
                c
            } else {
                '?'
            }
        })
        .take(60)
        .collect::<String>()
        .trim()
        .to_string()
}

/// Whether `s` may be a field value (`HELLO`'s model, firmware, serial): 1..=16 printable
/// ASCII characters without space, `*`, `!`, `@`, `=`.
pub fn is_valid_token(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 16
        && s.bytes()
            .all(|b| b.is_ascii_graphic() && !matches!(b, b'*' | b'!' | b'@' | b'='))
}

fn frame(start: u8, body: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(body.len() + 6);
    out.push(start);
    out.extend_from_slice(body.as_bytes());
    let crc = crc8(&out);
    out.extend_from_slice(format!("*{crc:02X}\n").as_bytes());
    out
}

/// Encodes a request as a complete line, newline included.
pub fn encode_request(request: &Request) -> Vec<u8> {
    frame(
        REQUEST_START,
        &format!("{} {}", request.seq, request.command),
    )
}

/// Encodes a reply as a complete line, newline included. `ERR` text is sanitised.
pub fn encode_reply(reply: &Reply) -> Vec<u8> {
    let body = match &reply.outcome {
        Outcome::Ok(b) => {
            let fields = match b {
                ReplyBody::Hello(h) => format!(
                    " model={} fw={} spr={} sn={} proto={}",
                    h.model, h.firmware, h.steps_per_rev, h.serial, h.protocol
                ),
                ReplyBody::Home | ReplyBody::Stop => String::new(),
                ReplyBody::Goto { target_steps } | ReplyBody::Move { target_steps } => {
                    format!(" target={target_steps}")
                }
                ReplyBody::Pos { position_steps } => format!(" pos={position_steps}"),
                ReplyBody::Speed { speed_mdeg_s } => format!(" speed={speed_mdeg_s}"),
                ReplyBody::Status(s) => format!(
                    " state={} homed={} pos={} target={} speed={} faults={:02X}",
                    s.state.name(),
                    u8::from(s.homed),
                    s.position_steps,
                    s.target_steps,
                    s.speed_mdeg_s,
                    s.faults.0
                ),
            };
            format!("{} OK {}{}", reply.seq, b.name(), fields)
        }
        Outcome::Err { code, text } => {
            let text = sanitize_text(text);
            if text.is_empty() {
                format!("{} ERR {}", reply.seq, code.name())
            } else {
                format!("{} ERR {} {}", reply.seq, code.name(), text)
            }
        }
    };
    frame(REPLY_START, &body)
}

/// Checks framing and checksum; returns the body between the start character and `*`.
fn unframe(line: &[u8], start: u8) -> Result<&str, DecodeError> {
    let mut line = line;
    if let Some((b'\n', rest)) = line.split_last() {
        line = rest;
    }
    if let Some((b'\r', rest)) = line.split_last() {
        line = rest;
    }
    // Noise before a frame is skipped: the frame starts at the last start character.
    let begin = line
        .iter()
        .rposition(|&b| b == start)
        .ok_or(DecodeError::NoFrame)?;
    let frame = &line[begin..];
    let star = frame
        .iter()
        .rposition(|&b| b == b'*')
        .ok_or(DecodeError::MissingChecksum)?;
    let trailer = &frame[star + 1..];
    let hex = |b: u8| match b {
        b'0'..=b'9' => Some(b - b'0'),
        b'A'..=b'F' => Some(b - b'A' + 10),
        _ => None,
    };
    let received = match trailer {
        [h, l] => match (hex(*h), hex(*l)) {
            (Some(h), Some(l)) => h << 4 | l,
            _ => return Err(DecodeError::MissingChecksum),
        },
        _ => return Err(DecodeError::MissingChecksum),
    };
    let covered = &frame[..star];
    let body_bytes = &covered[1..];
    let computed = crc8(covered);
    if computed != received {
        let seq = std::str::from_utf8(body_bytes)
            .ok()
            .and_then(|b| b.split(' ').next())
            .and_then(parse_seq);
        return Err(DecodeError::Checksum {
            seq,
            computed,
            received,
        });
    }
    let body = std::str::from_utf8(body_bytes).map_err(|_| DecodeError::Syntax {
        seq: None,
        reason: "frame is not ASCII".into(),
    })?;
    if !body.bytes().all(|b| b == b' ' || b.is_ascii_graphic()) {
        return Err(DecodeError::Syntax {
            seq: None,
            reason: "frame contains control or non-ASCII characters".into(),
        });
    }
    Ok(body)
}

fn parse_seq(s: &str) -> Option<u16> {
    if s.is_empty() || s.len() > 5 || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

fn parse_i32(s: &str) -> Option<i32> {
    let digits = s.strip_prefix('-').unwrap_or(s);
    if digits.is_empty() || digits.len() > 10 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

fn parse_u32(s: &str) -> Option<u32> {
    if s.is_empty() || s.len() > 10 || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

/// Decodes one line (with or without its newline) as a request.
pub fn decode_request(line: &[u8]) -> Result<Request, DecodeError> {
    let body = unframe(line, REQUEST_START)?;
    let mut tokens = body.split(' ');
    let seq_token = tokens.next().unwrap_or("");
    let seq = parse_seq(seq_token).ok_or_else(|| DecodeError::Syntax {
        seq: None,
        reason: format!("bad seq `{seq_token}`"),
    })?;
    let syntax = |reason: String| DecodeError::Syntax {
        seq: Some(seq),
        reason,
    };
    let name = tokens.next().ok_or_else(|| syntax("no command".into()))?;
    let args: Vec<&str> = tokens.collect();
    let no_args = |c: Command| {
        if args.is_empty() {
            Ok(c)
        } else {
            Err(syntax(format!("{name} takes no argument")))
        }
    };
    let one_arg = || match args.as_slice() {
        [a] => Ok(*a),
        _ => Err(syntax(format!("{name} takes exactly one argument"))),
    };
    let command = match name {
        "HELLO" => no_args(Command::Hello)?,
        "HOME" => no_args(Command::Home)?,
        "POS" => no_args(Command::Pos)?,
        "STATUS" => no_args(Command::Status)?,
        "STOP" => no_args(Command::Stop)?,
        "GOTO" => {
            let a = one_arg()?;
            Command::Goto {
                target_mdeg: parse_i32(a)
                    .ok_or_else(|| syntax(format!("GOTO: bad millidegrees `{a}`")))?,
            }
        }
        "MOVE" => {
            let a = one_arg()?;
            Command::Move {
                delta_mdeg: parse_i32(a)
                    .ok_or_else(|| syntax(format!("MOVE: bad millidegrees `{a}`")))?,
            }
        }
        "SPEED" => {
            let a = one_arg()?;
            Command::Speed {
                speed_mdeg_s: parse_u32(a)
                    .ok_or_else(|| syntax(format!("SPEED: bad millidegrees/s `{a}`")))?,
            }
        }
        "" => return Err(syntax("empty command".into())),
        other => {
            return Err(DecodeError::UnknownCommand {
                seq,
                name: other.to_string(),
            })
        }
    };
    Ok(Request { seq, command })
}

/// `key=value` fields of an `OK` reply, in order; duplicates refused.
struct Fields<'a> {
    pairs: Vec<(&'a str, &'a str)>,
}

impl<'a> Fields<'a> {
    fn parse(tokens: &[&'a str]) -> Result<Self, String> {
        let mut pairs: Vec<(&str, &str)> = Vec::new();
        for t in tokens {
            let (k, v) = t
                .split_once('=')
                .ok_or_else(|| format!("field `{t}` is not key=value"))?;
            if pairs.iter().any(|(pk, _)| *pk == k) {
                return Err(format!("field `{k}` twice"));
            }
            pairs.push((k, v));
        }
        Ok(Fields { pairs })
    }

    fn get(&self, key: &str) -> Result<&'a str, String> {
        self.pairs
            .iter()
            .find(|(k, _)| *k == key)
            .map(|(_, v)| *v)
            .ok_or_else(|| format!("missing field `{key}`"))
    }

    fn i32(&self, key: &str) -> Result<i32, String> {
        let v = self.get(key)?;
        parse_i32(v).ok_or_else(|| format!("field `{key}`: bad integer `{v}`"))
    }

    fn u32(&self, key: &str) -> Result<u32, String> {
        let v = self.get(key)?;
        parse_u32(v).ok_or_else(|| format!("field `{key}`: bad integer `{v}`"))
    }

    fn token(&self, key: &str) -> Result<String, String> {
        let v = self.get(key)?;
        if is_valid_token(v) {
            Ok(v.to_string())
        } else {
            Err(format!("field `{key}`: bad value `{v}`"))
        }
    }
}

/// Decodes one line (with or without its newline) as a reply. Unknown `key=value` fields are
/// ignored in every reply (`HOME` and `STOP` included), so a newer firmware may add fields;
/// duplicate keys, an unknown error code or an unknown state are [`DecodeError::Syntax`] with
/// the frame's seq, so the host can report what the device answered.
pub fn decode_reply(line: &[u8]) -> Result<Reply, DecodeError> {
    let body = unframe(line, REPLY_START)?;
    let tokens: Vec<&str> = body.split(' ').collect();
    let seq = parse_seq(tokens[0]).ok_or_else(|| DecodeError::Syntax {
        seq: None,
        reason: format!("bad seq `{}`", tokens[0]),
    })?;
    let syntax = |reason: String| DecodeError::Syntax {
        seq: Some(seq),
        reason,
    };
    match tokens.get(1).copied() {
        Some("OK") => {
            let name = tokens
                .get(2)
                .copied()
                .ok_or_else(|| syntax("OK without command name".into()))?;
            let fields = Fields::parse(&tokens[3..]).map_err(&syntax)?;
            let body: Result<ReplyBody, String> = match name {
                "HELLO" => (|| {
                    Ok(ReplyBody::Hello(HelloReport {
                        model: fields.token("model")?,
                        firmware: fields.token("fw")?,
                        steps_per_rev: fields.u32("spr")?,
                        serial: fields.token("sn")?,
                        protocol: fields.u32("proto")?,
                    }))
                })(),
                // No fields defined; unknown ones are ignored as for every reply.
                "HOME" => Ok(ReplyBody::Home),
                "STOP" => Ok(ReplyBody::Stop),
                "GOTO" => fields
                    .i32("target")
                    .map(|target_steps| ReplyBody::Goto { target_steps }),
                "MOVE" => fields
                    .i32("target")
                    .map(|target_steps| ReplyBody::Move { target_steps }),
                "POS" => fields
                    .i32("pos")
                    .map(|position_steps| ReplyBody::Pos { position_steps }),
                "SPEED" => fields
                    .u32("speed")
                    .map(|speed_mdeg_s| ReplyBody::Speed { speed_mdeg_s }),
                "STATUS" => (|| {
                    let state = fields.get("state")?;
                    let homed = fields.get("homed")?;
                    let faults = fields.get("faults")?;
                    Ok(ReplyBody::Status(StatusReport {
                        state: MotionState::parse(state)
                            .ok_or_else(|| format!("unknown state `{state}`"))?,
                        homed: match homed {
                            "0" => false,
                            "1" => true,
                            _ => return Err(format!("field `homed`: `{homed}` is not 0/1")),
                        },
                        position_steps: fields.i32("pos")?,
                        target_steps: fields.i32("target")?,
                        speed_mdeg_s: fields.u32("speed")?,
                        faults: FaultFlags(
                            (faults.len() == 2 && faults.bytes().all(|b| b.is_ascii_hexdigit()))
                                .then(|| u8::from_str_radix(faults, 16).ok())
                                .flatten()
                                .ok_or_else(|| format!("field `faults`: bad hex `{faults}`"))?,
                        ),
                    }))
                })(),
                other => Err(format!("OK for unknown command `{other}`")),
            };
            Ok(Reply {
                seq,
                outcome: Outcome::Ok(body.map_err(syntax)?),
            })
        }
        Some("ERR") => {
            let code_token = tokens
                .get(2)
                .copied()
                .ok_or_else(|| syntax("ERR without code".into()))?;
            let code = ErrorCode::parse(code_token)
                .ok_or_else(|| syntax(format!("unknown error code `{code_token}`")))?;
            Ok(Reply {
                seq,
                outcome: Outcome::Err {
                    code,
                    text: tokens[3..].join(" "),
                },
            })
        }
        other => Err(syntax(format!(
            "expected OK or ERR, got `{}`",
            other.unwrap_or("")
        ))),
    }
}

/// What [`LineReader::push`] found in the byte stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LineEvent {
    /// A complete line without its newline.
    Line(Vec<u8>),
    /// A line longer than [`MAX_LINE_LEN`] was discarded (up to and including its newline).
    TooLong,
}

/// Splits a byte stream into lines, discarding overlong ones up to the next newline: the
/// resynchronisation rule of the protocol.
#[derive(Debug, Default, Clone)]
pub struct LineReader {
    buf: Vec<u8>,
    overflow: bool,
}

impl LineReader {
    /// An empty reader.
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets any partial line (after a reconnect).
    pub fn clear(&mut self) {
        self.buf.clear();
        self.overflow = false;
    }

    /// Feeds bytes; returns the complete lines and overflows they finished.
    pub fn push(&mut self, bytes: &[u8]) -> Vec<LineEvent> {
        let mut events = Vec::new();
        for &b in bytes {
            if b == b'\n' {
                if self.overflow {
                    events.push(LineEvent::TooLong);
                } else {
                    events.push(LineEvent::Line(std::mem::take(&mut self.buf)));
                }
                self.buf.clear();
                self.overflow = false;
            } else if !self.overflow {
                // MAX_LINE_LEN counts the newline.
                if self.buf.len() + 1 >= MAX_LINE_LEN {
                    self.overflow = true;
                    self.buf.clear();
                } else {
                    self.buf.push(b);
                }
            }
        }
        events
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn crc8_check_value() {
        // The catalogue check value of CRC-8/SMBUS.
        assert_eq!(crc8(b"123456789"), 0xF4);
        assert_eq!(crc8(b""), 0);
    }

    #[test]
    fn known_frames() {
        let line = encode_request(&Request {
            seq: 12,
            command: Command::Goto { target_mdeg: 90000 },
        });
        let s = String::from_utf8(line.clone()).unwrap();
        assert!(s.starts_with("@12 GOTO 90000*") && s.ends_with('\n') && s.len() == 18);
        assert_eq!(
            format!("{:02X}", crc8(b"@12 GOTO 90000")),
            &s[15..17],
            "checksum covers start char to before *"
        );
        let r = Reply {
            seq: 3,
            outcome: Outcome::Err {
                code: ErrorCode::NotHomed,
                text: "home first".into(),
            },
        };
        let s = String::from_utf8(encode_reply(&r)).unwrap();
        assert!(s.starts_with("!3 ERR NOTHOMED home first*"), "{s}");
    }

    /// The example session in `firmware-notes/turntable-protocol.md`.
    #[test]
    fn documented_session_frames() {
        let req =
            |seq, command| String::from_utf8(encode_request(&Request { seq, command })).unwrap();
        assert_eq!(req(1, Command::Hello), "@1 HELLO*7F\n");
        assert_eq!(req(2, Command::Home), "@2 HOME*52\n");
        assert_eq!(req(3, Command::Status), "@3 STATUS*C0\n");
        assert_eq!(
            req(
                5,
                Command::Goto {
                    target_mdeg: 90_000
                }
            ),
            "@5 GOTO 90000*A0\n"
        );
        assert_eq!(
            req(6, Command::Move { delta_mdeg: 90_000 }),
            "@6 MOVE 90000*AB\n"
        );
        let rep = |seq, outcome| String::from_utf8(encode_reply(&Reply { seq, outcome })).unwrap();
        assert_eq!(
            rep(
                1,
                Outcome::Ok(ReplyBody::Hello(HelloReport {
                    model: MODEL.into(),
                    firmware: "1.3.0".into(),
                    steps_per_rev: 57_600,
                    serial: "KT0042".into(),
                    protocol: 1,
                }))
            ),
            "!1 OK HELLO model=KREISEL-TT fw=1.3.0 spr=57600 sn=KT0042 proto=1*22\n"
        );
        assert_eq!(
            rep(
                3,
                Outcome::Ok(ReplyBody::Status(StatusReport {
                    state: MotionState::Homing,
                    homed: false,
                    position_steps: 12_000,
                    // While homing: the end of the 1.5-turn search.
                    target_steps: 86_400,
                    speed_mdeg_s: 30_000,
                    faults: FaultFlags::default(),
                }))
            ),
            "!3 OK STATUS state=HOMING homed=0 pos=12000 target=86400 speed=30000 faults=00*65\n"
        );
        assert_eq!(
            rep(
                0,
                Outcome::Err {
                    code: ErrorCode::TooLong,
                    text: format!("line exceeds {MAX_LINE_LEN} bytes"),
                }
            ),
            "!0 ERR TOOLONG line exceeds 128 bytes*C1\n"
        );
        assert_eq!(
            rep(
                8,
                Outcome::Err {
                    code: ErrorCode::Fault,
                    text: "faults 04, STOP clears".into()
                }
            ),
            "!8 ERR FAULT faults 04, STOP clears*8D\n"
        );
        assert_eq!(
            rep(
                5,
                Outcome::Ok(ReplyBody::Goto {
                    target_steps: 14_400
                })
            ),
            "!5 OK GOTO target=14400*BC\n"
        );
        assert_eq!(
            rep(
                6,
                Outcome::Err {
                    code: ErrorCode::Busy,
                    text: "state MOVING".into()
                }
            ),
            "!6 ERR BUSY state MOVING*2C\n"
        );
    }

    fn framed(body: &str) -> Vec<u8> {
        format!("{body}*{:02X}", crc8(body.as_bytes())).into_bytes()
    }

    #[test]
    fn unknown_fields_are_ignored_in_every_reply_but_unknown_codes_and_states_are_not() {
        // HOME and STOP define no fields; a newer firmware's extra ones are ignored there too.
        let r = decode_reply(&framed("!4 OK HOME eta=3000")).unwrap();
        assert_eq!(r.outcome, Outcome::Ok(ReplyBody::Home));
        let r = decode_reply(&framed("!5 OK STOP decel=90000")).unwrap();
        assert_eq!(r.outcome, Outcome::Ok(ReplyBody::Stop));
        assert!(decode_reply(&framed("!5 OK STOP a=1 a=2")).is_err());
        // What the host cannot read is a syntax error carrying the frame's seq.
        for (line, why) in [
            ("!6 ERR JAMMED blocked", "unknown error code `JAMMED`"),
            (
                "!7 OK STATUS state=BRAKING homed=1 pos=0 target=0 speed=1 faults=00",
                "unknown state `BRAKING`",
            ),
            (
                "!8 OK HELLO model=KREISEL-TT fw=1.3.0-with-a-long-tail spr=57600 sn=X proto=1",
                "field `fw`",
            ),
        ] {
            match decode_reply(&framed(line)) {
                Err(DecodeError::Syntax {
                    seq: Some(_),
                    reason,
                }) => assert!(reason.contains(why), "{reason}"),
                other => panic!("{line}: {other:?}"),
            }
        }
    }

    #[test]
    fn steps_conversion_rounds_half_away_and_roundtrips() {
        assert_eq!(mdeg_to_steps(90_000, 57_600), 14_400);
        assert_eq!(mdeg_to_steps(-90_000, 57_600), -14_400);
        // 3.125 mdeg is half a step at 160 steps/deg.
        assert_eq!(mdeg_to_steps(3, 57_600), 0);
        assert_eq!(mdeg_to_steps(4, 57_600), 1);
        assert_eq!(mdeg_to_steps(-4, 57_600), -1);
        for steps in -100_000..100_000i64 {
            let mdeg = steps_to_mdeg(steps, 57_600);
            assert_eq!(mdeg_to_steps(mdeg, 57_600), steps);
        }
    }

    #[test]
    fn noise_before_frame_is_skipped_and_overlong_lines_discarded() {
        let mut line = b"\x07\xffgarbage@@ 1".to_vec();
        line.extend(encode_request(&Request {
            seq: 9,
            command: Command::Status,
        }));
        assert_eq!(decode_request(&line).unwrap().seq, 9);
        let mut r = LineReader::new();
        let long = vec![b'x'; 300];
        let mut ev = r.push(&long);
        ev.extend(r.push(b"\n@1 POS"));
        ev.extend(r.push(b"*00\n"));
        assert_eq!(
            ev,
            vec![LineEvent::TooLong, LineEvent::Line(b"@1 POS*00".to_vec())]
        );
        // A line of exactly MAX_LINE_LEN bytes (newline included) is accepted.
        let ok = vec![b'y'; MAX_LINE_LEN - 1];
        let mut ev = r.push(&ok);
        ev.extend(r.push(b"\n"));
        assert_eq!(ev, vec![LineEvent::Line(ok)]);
    }

    #[test]
    fn decoder_errors_map_to_codes() {
        let e = decode_request(b"@5 FLY*").unwrap_err();
        assert_eq!(e, DecodeError::MissingChecksum);
        let body = b"@5 FLY";
        let line = format!("@5 FLY*{:02X}", crc8(body));
        let e = decode_request(line.as_bytes()).unwrap_err();
        assert_eq!(e.error_code(), ErrorCode::Unknown);
        assert_eq!(e.seq(), Some(5));
        let line = format!("@6 GOTO x*{:02X}", crc8(b"@6 GOTO x"));
        let e = decode_request(line.as_bytes()).unwrap_err();
        assert_eq!(e.error_code(), ErrorCode::BadArg);
        let line = format!("@7 GOTO 1 2*{:02X}", crc8(b"@7 GOTO 1 2"));
        assert_eq!(
            decode_request(line.as_bytes()).unwrap_err().error_code(),
            ErrorCode::BadArg
        );
        let e = decode_request(b"@8 POS*01").unwrap_err();
        assert!(
            matches!(e, DecodeError::Checksum { seq: Some(8), .. }),
            "{e:?}"
        );
        // Lower-case hex is not accepted: the encoding is canonical.
        let line = format!("@8 POS*{:02x}", crc8(b"@8 POS"));
        if line.bytes().any(|b| b.is_ascii_lowercase()) {
            assert!(decode_request(line.as_bytes()).is_err());
        }
    }

    fn token() -> impl Strategy<Value = String> {
        "[A-Za-z0-9._-]{1,16}"
    }

    fn command() -> impl Strategy<Value = Command> {
        prop_oneof![
            Just(Command::Hello),
            Just(Command::Home),
            any::<i32>().prop_map(|target_mdeg| Command::Goto { target_mdeg }),
            any::<i32>().prop_map(|delta_mdeg| Command::Move { delta_mdeg }),
            Just(Command::Pos),
            any::<u32>().prop_map(|speed_mdeg_s| Command::Speed { speed_mdeg_s }),
            Just(Command::Status),
            Just(Command::Stop),
        ]
    }

    fn state() -> impl Strategy<Value = MotionState> {
        prop_oneof![
            Just(MotionState::Idle),
            Just(MotionState::Moving),
            Just(MotionState::Settling),
            Just(MotionState::Homing),
            Just(MotionState::Fault),
        ]
    }

    fn code() -> impl Strategy<Value = ErrorCode> {
        prop_oneof![
            Just(ErrorCode::Crc),
            Just(ErrorCode::Unknown),
            Just(ErrorCode::BadArg),
            Just(ErrorCode::NotHomed),
            Just(ErrorCode::Busy),
            Just(ErrorCode::Fault),
            Just(ErrorCode::Stall),
            Just(ErrorCode::TooLong),
        ]
    }

    fn body() -> impl Strategy<Value = ReplyBody> {
        prop_oneof![
            (token(), token(), any::<u32>(), token(), any::<u32>()).prop_map(
                |(model, firmware, steps_per_rev, serial, protocol)| {
                    ReplyBody::Hello(HelloReport {
                        model,
                        firmware,
                        steps_per_rev,
                        serial,
                        protocol,
                    })
                }
            ),
            Just(ReplyBody::Home),
            any::<i32>().prop_map(|target_steps| ReplyBody::Goto { target_steps }),
            any::<i32>().prop_map(|target_steps| ReplyBody::Move { target_steps }),
            any::<i32>().prop_map(|position_steps| ReplyBody::Pos { position_steps }),
            any::<u32>().prop_map(|speed_mdeg_s| ReplyBody::Speed { speed_mdeg_s }),
            (
                state(),
                any::<bool>(),
                any::<i32>(),
                any::<i32>(),
                any::<u32>(),
                any::<u8>()
            )
                .prop_map(|(state, homed, p, t, speed_mdeg_s, f)| {
                    ReplyBody::Status(StatusReport {
                        state,
                        homed,
                        position_steps: p,
                        target_steps: t,
                        speed_mdeg_s,
                        faults: FaultFlags(f),
                    })
                }),
            Just(ReplyBody::Stop),
        ]
    }

    fn reply() -> impl Strategy<Value = Reply> {
        (
            any::<u16>(),
            prop_oneof![
                body().prop_map(Outcome::Ok),
                (code(), "[ -~]{0,60}").prop_map(|(code, text)| Outcome::Err {
                    code,
                    // What survives the wire: sanitised, single-spaced.
                    text: sanitize_text(&text)
                        .split(' ')
                        .filter(|t| !t.is_empty())
                        .collect::<Vec<_>>()
                        .join(" "),
                }),
            ],
        )
            .prop_map(|(seq, outcome)| Reply { seq, outcome })
    }

    proptest! {
        #[test]
        fn request_roundtrip(seq in any::<u16>(), command in command()) {
            let r = Request { seq, command };
            let line = encode_request(&r);
            prop_assert!(line.len() <= MAX_LINE_LEN);
            prop_assert_eq!(decode_request(&line), Ok(r));
        }

        #[test]
        fn reply_roundtrip(r in reply()) {
            let line = encode_reply(&r);
            prop_assert!(line.len() <= MAX_LINE_LEN, "{} bytes", line.len());
            prop_assert_eq!(decode_reply(&line), Ok(r));
        }

        #[test]
        fn garbage_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
            let _ = decode_request(&bytes);
            let _ = decode_reply(&bytes);
            let mut lr = LineReader::new();
            for ev in lr.push(&bytes) {
                if let LineEvent::Line(l) = ev {
                    prop_assert!(l.len() < MAX_LINE_LEN);
                    let _ = decode_reply(&l);
                }
            }
        }

        #[test]
        fn garbage_with_frame_chars_never_panics(
            s in "[@!*= 0-9A-Z\\-]{0,80}"
        ) {
            let _ = decode_request(s.as_bytes());
            let _ = decode_reply(s.as_bytes());
        }

        /// Any single changed byte is detected (CRC-8 catches every burst of up to 8 bits),
        /// except a change into a start character or newline, which resynchronises framing.
        #[test]
        fn corrupted_byte_is_rejected(
            r in reply(), seq in any::<u16>(), command in command(),
            pos in any::<prop::sample::Index>(), value in any::<u8>()
        ) {
            prop_assume!(!matches!(value, b'@' | b'!' | b'\n'));
            for (line, is_request) in [(encode_request(&Request { seq, command }), true), (encode_reply(&r), false)] {
                let mut bad = line.clone();
                let i = pos.index(line.len() - 1); // never the newline
                prop_assume!(bad[i] != value);
                bad[i] = value;
                if is_request {
                    prop_assert!(decode_request(&bad).is_err(), "{:?}", String::from_utf8_lossy(&bad));
                } else {
                    prop_assert!(decode_reply(&bad).is_err(), "{:?}", String::from_utf8_lossy(&bad));
                }
            }
        }
    }
}
