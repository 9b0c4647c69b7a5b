//! Conformance of a turntable firmware to `firmware-notes/turntable-protocol.md`, checked on the
//! wire with raw frames (not through the driver), so a firmware author can run it against their
//! device.
//!
//! By default every check runs against the simulated firmware on a pseudo-terminal, in real
//! time. With `KREISEL_TURNTABLE_PORT` set they run against that port instead:
//!
//! ```text
//! KREISEL_TURNTABLE_PORT=/dev/ttyACM0 cargo test -p kreisel-sim --test turntable_conformance -- --nocapture
//! ```
//!
//! The platter turns (it homes and moves by up to a turn): keep it clear. The checks run one
//! after the other on one port; a failing check is reported by name and the others still run.
//! `STOP clears FAULT` needs the device in `FAULT`: the simulator is put there; a real device is
//! checked only if it is in `FAULT` when that check starts, otherwise the check says it was
//! skipped.

use kreisel_hal::clock::SystemClock;
use kreisel_hal::turntable::protocol::{
    crc8, decode_reply, is_valid_token, mdeg_to_steps, ErrorCode, FaultFlags, LineEvent,
    LineReader, MotionState, Outcome, Reply, ReplyBody, StatusReport, MAX_LINE_LEN,
    MAX_STEPS_PER_REV, MODEL, PROTOCOL_VERSION, REPLY_START,
};
use kreisel_sim::firmware::{FirmwareConfig, SimFirmware};
use serialport::SerialPort;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long a reply may take.
const REPLY_TIMEOUT: Duration = Duration::from_secs(1);
/// How long homing or a move may take to reach `IDLE`.
const MOTION_TIMEOUT: Duration = Duration::from_secs(60);
/// The reference firmware's stall tolerance: a finished move ends within this of its target.
const TOLERANCE_STEPS: i64 = 2;

type Check = std::result::Result<(), String>;
/// One named conformance check.
type NamedCheck = (&'static str, fn(&mut Wire, &Target) -> Check);

macro_rules! ensure {
    ($cond:expr, $($fmt:tt)+) => {
        if !$cond {
            return Err(format!($($fmt)+));
        }
    };
}

/// The device under test: a port path, and the simulated firmware when it is the simulator.
struct Target {
    path: String,
    sim: Option<SimFirmware>,
}

fn target() -> Target {
    match std::env::var("KREISEL_TURNTABLE_PORT") {
        Ok(path) if !path.is_empty() => Target { path, sim: None },
        _ => {
            // Real time, with brisk motion so the checks take seconds.
            let fw = SimFirmware::spawn(
                FirmwareConfig {
                    default_speed_mdeg_s: 90_000,
                    homing_speed_mdeg_s: 180_000,
                    acceleration_mdeg_s2: 720_000,
                    ..FirmwareConfig::default()
                },
                Arc::new(SystemClock::new()),
            )
            .expect("start the simulated firmware");
            Target {
                path: fw.path().to_string_lossy().into_owned(),
                sim: Some(fw),
            }
        }
    }
}

/// A raw protocol session on the port.
struct Wire {
    port: Box<dyn SerialPort>,
    reader: LineReader,
    pending: std::collections::VecDeque<LineEvent>,
    next_seq: u16,
    steps_per_rev: u32,
}

fn framed(body: &str) -> Vec<u8> {
    format!("{body}*{:02X}\n", crc8(body.as_bytes())).into_bytes()
}

impl Wire {
    fn open(path: &str) -> Wire {
        let port = serialport::new(path, kreisel_hal::turntable::protocol::BAUD_RATE)
            .timeout(Duration::from_millis(20))
            .open()
            .unwrap_or_else(|e| panic!("open `{path}`: {e}"));
        let _ = port.clear(serialport::ClearBuffer::All);
        Wire {
            port,
            reader: LineReader::new(),
            pending: Default::default(),
            next_seq: 1,
            steps_per_rev: 57_600,
        }
    }

    fn seq(&mut self) -> u16 {
        let s = self.next_seq;
        self.next_seq = if s == u16::MAX { 1 } else { s + 1 };
        s
    }

    /// Sends `bytes` and returns the next reply line (from its `!`, without the newline).
    fn send_raw(&mut self, bytes: &[u8]) -> Result<String, String> {
        self.port
            .write_all(bytes)
            .map_err(|e| format!("write: {e}"))?;
        let deadline = Instant::now() + REPLY_TIMEOUT;
        let mut buf = [0u8; 256];
        loop {
            while let Some(ev) = self.pending.pop_front() {
                match ev {
                    LineEvent::Line(l) => {
                        if let Some(i) = l.iter().rposition(|&b| b == REPLY_START) {
                            let mut l = l[i..].to_vec();
                            if l.last() == Some(&b'\r') {
                                l.pop();
                            }
                            return String::from_utf8(l)
                                .map_err(|_| "reply is not ASCII".to_string());
                        }
                    }
                    LineEvent::TooLong => return Err("reply longer than 128 bytes".into()),
                }
            }
            if Instant::now() >= deadline {
                return Err(format!(
                    "no reply to `{}` within {} ms",
                    String::from_utf8_lossy(bytes).trim_end(),
                    REPLY_TIMEOUT.as_millis()
                ));
            }
            match self.port.read(&mut buf) {
                Ok(n) => {
                    let ev = self.reader.push(&buf[..n]);
                    self.pending.extend(ev);
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => return Err(format!("read: {e}")),
            }
        }
    }

    /// Sends `@<seq> <command>` and returns the reply line and its decoding.
    fn cmd_seq(&mut self, seq: u16, command: &str) -> Result<(String, Reply), String> {
        let line = self.send_raw(&framed(&format!("@{seq} {command}")))?;
        let reply =
            decode_reply(line.as_bytes()).map_err(|e| format!("`{line}` does not decode: {e}"))?;
        Ok((line, reply))
    }

    /// A new command; the reply must carry its seq.
    fn cmd(&mut self, command: &str) -> Result<Reply, String> {
        let seq = self.seq();
        let (line, reply) = self.cmd_seq(seq, command)?;
        ensure!(
            reply.seq == seq,
            "`{command}` (seq {seq}) answered `{line}`"
        );
        Ok(reply)
    }

    fn ok(&mut self, command: &str) -> Result<ReplyBody, String> {
        match self.cmd(command)?.outcome {
            Outcome::Ok(b) => Ok(b),
            Outcome::Err { code, text } => {
                Err(format!("`{command}` refused: ERR {} {text}", code.name()))
            }
        }
    }

    fn err(&mut self, command: &str, expected: ErrorCode) -> Check {
        match self.cmd(command)?.outcome {
            Outcome::Err { code, .. } if code == expected => Ok(()),
            other => Err(format!(
                "`{command}`: expected ERR {}, got {other:?}",
                expected.name()
            )),
        }
    }

    fn status(&mut self) -> Result<StatusReport, String> {
        match self.ok("STATUS")? {
            ReplyBody::Status(s) => Ok(s),
            other => Err(format!("STATUS answered as {}", other.name())),
        }
    }

    fn wait_idle(&mut self) -> Result<StatusReport, String> {
        let deadline = Instant::now() + MOTION_TIMEOUT;
        loop {
            let st = self.status()?;
            match st.state {
                MotionState::Idle => return Ok(st),
                MotionState::Fault => return Err(format!("went into FAULT: {st:?}")),
                _ if Instant::now() > deadline => {
                    let _ = self.ok("STOP");
                    return Err(format!("not IDLE after {MOTION_TIMEOUT:?}: {st:?}"));
                }
                _ => std::thread::sleep(Duration::from_millis(20)),
            }
        }
    }
}

fn hello_fields_and_limits(w: &mut Wire, _: &Target) -> Check {
    let seq = w.seq();
    let (line, reply) = w.cmd_seq(seq, "HELLO")?;
    ensure!(
        line.len() < MAX_LINE_LEN,
        "HELLO reply of {} bytes",
        line.len()
    );
    ensure!(reply.seq == seq, "HELLO (seq {seq}) answered `{line}`");
    let Outcome::Ok(ReplyBody::Hello(h)) = reply.outcome else {
        return Err(format!("HELLO answered `{line}`"));
    };
    ensure!(h.model == MODEL, "model `{}`, expected {MODEL}", h.model);
    ensure!(h.protocol == PROTOCOL_VERSION, "proto {}", h.protocol);
    ensure!(
        (1..=MAX_STEPS_PER_REV).contains(&h.steps_per_rev),
        "spr {} outside 1..={MAX_STEPS_PER_REV}",
        h.steps_per_rev
    );
    for (k, v) in [("fw", &h.firmware), ("sn", &h.serial)] {
        ensure!(
            is_valid_token(v),
            "{k}=`{v}` is not a 1..=16 character token"
        );
    }
    w.steps_per_rev = h.steps_per_rev;
    Ok(())
}

fn crc_rejection(w: &mut Wire, _: &Target) -> Check {
    // A wrong checksum: ERR CRC, seq as read (or 0), and nothing executed or cached.
    let seq = w.seq();
    let good = crc8(format!("@{seq} POS").as_bytes());
    let wrong = format!("@{seq} POS*{:02X}\n", good ^ 0x5A);
    let line = w.send_raw(wrong.as_bytes())?;
    ensure!(
        line.starts_with(&format!("!{seq} ERR CRC")) || line.starts_with("!0 ERR CRC"),
        "wrong checksum answered `{line}`"
    );
    // Its retry with the right checksum executes.
    let (line, reply) = w.cmd_seq(seq, "POS")?;
    ensure!(
        matches!(reply.outcome, Outcome::Ok(ReplyBody::Pos { .. })) && reply.seq == seq,
        "retry after ERR CRC answered `{line}`"
    );
    // No checksum at all.
    let seq = w.seq();
    let line = w.send_raw(format!("@{seq} POS\n").as_bytes())?;
    ensure!(
        line.contains(" ERR CRC"),
        "frame without *CC answered `{line}`"
    );
    // Lower-case hex is not the canonical encoding.
    let seq = (1..u16::MAX)
        .map(|_| w.seq())
        .find(|s| {
            format!("{:02X}", crc8(format!("@{s} POS").as_bytes()))
                .bytes()
                .any(|b| b.is_ascii_alphabetic())
        })
        .unwrap_or(1);
    let lower = format!(
        "@{seq} POS*{:02x}\n",
        crc8(format!("@{seq} POS").as_bytes())
    );
    let line = w.send_raw(lower.as_bytes())?;
    ensure!(
        line.contains(" ERR CRC"),
        "`{}` answered `{line}`",
        lower.trim_end()
    );
    Ok(())
}

fn too_long(w: &mut Wire, _: &Target) -> Check {
    let mut long = vec![b'#'; 200];
    long.push(b'\n');
    let line = w.send_raw(&long)?;
    ensure!(
        line.starts_with("!0 ERR TOOLONG"),
        "200-byte line answered `{line}`"
    );
    // 128 bytes with `\r\n` is accepted; 129 is not (noise before the frame counts).
    for (len, accepted) in [(MAX_LINE_LEN, true), (MAX_LINE_LEN + 1, false)] {
        let seq = w.seq();
        let frame = framed(&format!("@{seq} POS"));
        let mut bytes = vec![b'~'; len - frame.len() - 1];
        bytes.extend_from_slice(&frame[..frame.len() - 1]);
        bytes.extend_from_slice(b"\r\n");
        assert_eq!(bytes.len(), len);
        let line = w.send_raw(&bytes)?;
        if accepted {
            ensure!(
                line.starts_with(&format!("!{seq} OK POS")),
                "{len}-byte line answered `{line}`"
            );
        } else {
            ensure!(
                line.starts_with("!0 ERR TOOLONG"),
                "{len}-byte line answered `{line}`"
            );
        }
    }
    Ok(())
}

fn unknown_command(w: &mut Wire, _: &Target) -> Check {
    w.err("FLY", ErrorCode::Unknown)?;
    w.err("pos", ErrorCode::Unknown)
}

fn not_homed_and_range(w: &mut Wire, _: &Target) -> Check {
    // Get to "not homed" on any device: leave the sensor, start homing, stop it.
    if w.status()?.homed {
        w.ok("GOTO 45000")?;
        w.wait_idle()?;
    }
    w.ok("HOME")?;
    w.ok("STOP")?;
    let st = w.wait_idle()?;
    ensure!(!st.homed, "STOP during homing left homed=1");
    w.err("GOTO 1000", ErrorCode::NotHomed)?;
    w.err("MOVE 1000", ErrorCode::NotHomed)?;
    // Syntax and range, whatever the state.
    for bad in [
        "SPEED 99",
        "SPEED 4294967295",
        "SPEED -5",
        "GOTO 2147483648",
        "GOTO",
        "GOTO 1 2",
        "MOVE 1.5",
        "STATUS 1",
    ] {
        w.err(bad, ErrorCode::BadArg)?;
    }
    Ok(())
}

fn home_goto_status_reach_idle_at_target(w: &mut Wire, _: &Target) -> Check {
    w.ok("HOME")?;
    let st = w.status()?;
    if st.state == MotionState::Homing {
        ensure!(!st.homed, "homed=1 while HOMING");
        // BUSY is checked before NOTHOMED.
        w.err("GOTO 1000", ErrorCode::Busy)?;
    }
    let st = w.wait_idle()?;
    ensure!(
        st.homed && st.position_steps == 0 && st.target_steps == 0 && st.faults.0 == 0,
        "after homing: {st:?}"
    );
    let expect = mdeg_to_steps(90_000, w.steps_per_rev) as i32;
    match w.ok("GOTO 90000")? {
        ReplyBody::Goto { target_steps } => {
            ensure!(
                target_steps == expect,
                "GOTO 90000: target={target_steps}, expected {expect}"
            )
        }
        other => return Err(format!("GOTO answered as {}", other.name())),
    }
    let st = w.wait_idle()?;
    ensure!(
        (st.position_steps as i64 - expect as i64).abs() <= TOLERANCE_STEPS
            && st.target_steps == expect
            && st.faults.0 == 0,
        "after GOTO 90000: {st:?}"
    );
    Ok(())
}

fn busy_while_moving(w: &mut Wire, _: &Target) -> Check {
    let st = w.status()?;
    ensure!(st.homed, "needs a homed turntable: {st:?}");
    let far = st.position_steps as i64 * 360_000 / w.steps_per_rev as i64 - 360_000;
    w.ok(&format!("GOTO {far}"))?;
    let st = w.status()?;
    ensure!(
        st.state == MotionState::Moving,
        "right after a one-turn GOTO: {st:?}"
    );
    w.err("MOVE 1000", ErrorCode::Busy)?;
    w.err("GOTO 0", ErrorCode::Busy)?;
    w.err("HOME", ErrorCode::Busy)?;
    // Not motion: accepted while moving.
    let speed = st.speed_mdeg_s;
    w.ok(&format!("SPEED {speed}"))?;
    w.ok("POS")?;
    w.ok("STOP")?;
    let st = w.wait_idle()?;
    ensure!(
        (st.target_steps as i64 - st.position_steps as i64).abs() <= TOLERANCE_STEPS && st.homed,
        "after STOP: target is where it stopped, still homed: {st:?}"
    );
    Ok(())
}

fn retried_move_is_replayed_not_executed(w: &mut Wire, _: &Target) -> Check {
    let start = w.wait_idle()?;
    let seq = w.seq();
    let (first, reply) = w.cmd_seq(seq, "MOVE 10000")?;
    let Outcome::Ok(ReplyBody::Move { target_steps }) = reply.outcome else {
        return Err(format!("MOVE 10000 answered `{first}`"));
    };
    let delta = mdeg_to_steps(10_000, w.steps_per_rev) as i32;
    ensure!(
        target_steps == start.position_steps + delta,
        "`{first}` from {start:?}"
    );
    // The same bytes again at once (the host lost the reply; the cache holds only the last
    // executed request): the cached reply, byte for byte.
    let (again, _) = w.cmd_seq(seq, "MOVE 10000")?;
    ensure!(again == first, "retry answered `{again}`, first `{first}`");
    let st = w.wait_idle()?;
    ensure!(
        (st.position_steps as i64 - target_steps as i64).abs() <= TOLERANCE_STEPS,
        "moved twice? at {} after `{first}`",
        st.position_steps
    );
    // A new seq with the same command executes.
    match w.ok("MOVE 10000")? {
        ReplyBody::Move { target_steps: t } => {
            ensure!(t == target_steps + delta, "second MOVE targets {t}")
        }
        other => return Err(format!("MOVE answered as {}", other.name())),
    }
    w.wait_idle()?;
    Ok(())
}

fn stop_clears_fault(w: &mut Wire, t: &Target) -> Check {
    // Harmless when idle.
    w.wait_idle()?;
    w.ok("STOP")?;
    ensure!(
        w.status()?.state == MotionState::Idle,
        "STOP when idle left it not IDLE"
    );
    if let Some(fw) = &t.sim {
        fw.inject_driver_fault();
    }
    let st = w.status()?;
    if st.state != MotionState::Fault {
        println!("  stop_clears_fault: skipped (the device is not in FAULT)");
        return Ok(());
    }
    ensure!(
        st.faults.contains(FaultFlags::DRIVER),
        "FAULT without DRIVER: {st:?}"
    );
    w.err("GOTO 0", ErrorCode::Fault)?;
    w.err("HOME", ErrorCode::Fault)?;
    w.ok("STOP")?;
    let st = w.status()?;
    ensure!(
        st.state == MotionState::Idle && !st.faults.contains(FaultFlags::DRIVER),
        "after STOP: {st:?}"
    );
    w.ok("GOTO 0")?;
    w.wait_idle()?;
    Ok(())
}

#[test]
fn turntable_firmware_conforms_to_the_protocol() {
    let t = target();
    println!("turntable conformance on `{}`", t.path);
    let mut w = Wire::open(&t.path);
    let checks: [NamedCheck; 9] = [
        ("hello_fields_and_limits", hello_fields_and_limits),
        ("crc_rejection", crc_rejection),
        ("too_long", too_long),
        ("unknown_command", unknown_command),
        ("not_homed_and_range", not_homed_and_range),
        (
            "home_goto_status_reach_idle_at_target",
            home_goto_status_reach_idle_at_target,
        ),
        ("busy_while_moving", busy_while_moving),
        (
            "retried_move_is_replayed_not_executed",
            retried_move_is_replayed_not_executed,
        ),
        ("stop_clears_fault", stop_clears_fault),
    ];
    let mut failed = Vec::new();
    for (name, check) in checks {
        let t0 = Instant::now();
        match check(&mut w, &t) {
            Ok(()) => println!("  ok   {name} ({:.1} s)", t0.elapsed().as_secs_f64()),
            Err(why) => {
                println!("  FAIL {name}: {why}");
                failed.push(format!("{name}: {why}"));
                // Leave the platter standing for the next check.
                let _ = w.ok("STOP");
            }
        }
    }
    assert!(
        failed.is_empty(),
        "{} check(s) failed:\n{}",
        failed.len(),
        failed.join("\n")
    );
}
