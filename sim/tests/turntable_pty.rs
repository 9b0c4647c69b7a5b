//! The serial turntable driver against the simulated firmware over a real pseudo-terminal,
//! opened by path, on an unthrottled simulated clock.

use kreisel_hal::clock::{Clock, SimClock};
use kreisel_hal::device::Turntable;
use kreisel_hal::turntable::{DriverConfig, SerialTurntable};
use kreisel_hal::HalError;
use kreisel_sim::firmware::{FirmwareConfig, SimFirmware};
use serialport::{SerialPort, TTYPort};
use std::f64::consts::{PI, TAU};
use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

const STEP_RAD: f64 = TAU / 57_600.0;

fn fast_config() -> DriverConfig {
    DriverConfig {
        reply_timeout: Duration::from_millis(100),
        retries: 3,
        reconnect_timeout: Duration::from_secs(1),
        reconnect_interval: Duration::from_millis(20),
        ..DriverConfig::default()
    }
}

fn rig(seed: u64) -> (Arc<SimClock>, SimFirmware, SerialTurntable) {
    let clock = SimClock::new(1_000_000_000, None);
    let fw = SimFirmware::spawn(
        FirmwareConfig {
            seed,
            ..FirmwareConfig::default()
        },
        clock.clone(),
    )
    .unwrap();
    let path = fw.path().to_str().unwrap().to_string();
    let tt = SerialTurntable::open(&path, fast_config(), clock.clone()).unwrap();
    (clock, fw, tt)
}

fn deg(rad: f64) -> f64 {
    rad.to_degrees()
}

fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(TAU);
    d.min(TAU - d)
}

#[test]
fn turntable_home_goto_rotate_by_status() {
    let (clock, fw, mut tt) = rig(1);
    let info = tt.info();
    assert_eq!(info.uri, format!("serial:{}", fw.path().display()));
    assert_eq!(info.serial.as_deref(), Some("KT0042"));
    assert_eq!(tt.steps_per_rev(), 57_600);

    let st = tt.status().unwrap();
    assert!(!st.homed && !st.moving);
    let e = tt.rotate_to(1.0).unwrap_err().to_string();
    assert!(e.contains("NOTHOMED") && e.contains("GOTO"), "{e}");

    let real = Instant::now();
    let t0 = clock.now_ns();
    tt.home().unwrap();
    assert!(tt.status().unwrap().homed);
    assert!(angle_diff(fw.actual_angle_rad(clock.now_ns()), 0.0) <= STEP_RAD);
    assert_eq!(tt.position().unwrap(), 0.0);

    let before = clock.now_ns();
    let reached = tt.rotate_to(PI / 2.0).unwrap();
    let after = clock.now_ns();
    assert!(
        angle_diff(reached, PI / 2.0) <= STEP_RAD,
        "{}",
        deg(reached)
    );
    // 90° at 30°/s with 90°/s² ramps takes 3.33 s, then 150 ms settling, on the sim clock.
    let took_s = (after - before) as f64 / 1e9;
    assert!((3.45..3.7).contains(&took_s), "{took_s} s");
    assert!(angle_diff(fw.actual_angle_rad(after), reached) <= STEP_RAD);
    // Mid-way through the move the platter really was mid-way (history of past times).
    let mid = deg(fw.actual_angle_rad(before + 1_715_000_000));
    assert!((40.0..50.0).contains(&mid), "{mid}");

    let reached = tt.rotate_by((-30.0f64).to_radians()).unwrap();
    assert!((deg(reached) - 60.0).abs() < 0.01, "{}", deg(reached));
    assert!(angle_diff(fw.actual_angle_rad(clock.now_ns()), reached) <= STEP_RAD);

    // Shortest way: 60° → 350° goes 70° backwards, through 0.
    let reached = tt.rotate_to(350f64.to_radians()).unwrap();
    assert!((deg(reached) - 350.0).abs() < 0.01, "{}", deg(reached));
    assert_eq!(fw.status_now().position_steps, -1600);

    let stopped = tt.stop().unwrap();
    assert!(
        (deg(stopped) - 350.0).abs() < 0.01,
        "stop when idle stays put"
    );

    tt.set_speed(60f64.to_radians()).unwrap();
    let st = tt.status().unwrap();
    assert!((deg(st.speed_rad_s) - 60.0).abs() < 1e-9);
    assert!(st.homed && !st.moving);
    assert!((deg(st.angle_rad) - 350.0).abs() < 0.01 && (deg(st.target_rad) - 350.0).abs() < 0.01);
    assert!(tt.set_speed(f64::NAN).is_err());
    let e = tt.set_speed(10.0).unwrap_err().to_string();
    assert!(e.contains("SPEED") && e.contains("BADARG"), "{e}");

    // Simulated minutes, real milliseconds.
    assert!(clock.now_ns() - t0 > 10_000_000_000);
    assert!(
        real.elapsed() < Duration::from_secs(3),
        "{:?}",
        real.elapsed()
    );
}

#[test]
fn turntable_garbage_and_corrupt_replies_are_survived() {
    let (_clock, fw, mut tt) = rig(2);
    tt.home().unwrap();
    for k in 0..5u32 {
        fw.inject_garbage(40 + 37 * k as usize);
        let reached = tt.rotate_by(10f64.to_radians()).unwrap();
        assert!(
            (deg(reached) - 10.0 * (k + 1) as f64).abs() < 0.01,
            "{}",
            deg(reached)
        );
    }
    let before = fw.stats();
    fw.corrupt_replies(2);
    let reached = tt.rotate_by(10f64.to_radians()).unwrap();
    assert!((deg(reached) - 60.0).abs() < 0.01);
    let after = fw.stats();
    // The damaged replies were re-requested under the same seq and answered from the cache.
    assert!(
        after.replayed >= before.replayed + 2,
        "{before:?} {after:?}"
    );
    assert_eq!(after.motions_started, before.motions_started + 1);
}

#[test]
fn turntable_silence_is_a_timeout_naming_port_and_command() {
    let clock = SimClock::new(0, None);
    let fw = SimFirmware::spawn(FirmwareConfig::default(), clock.clone()).unwrap();
    let path = fw.path().to_str().unwrap().to_string();
    let mut tt = SerialTurntable::open(&path, DriverConfig::default(), clock).unwrap();
    fw.set_silent(true);
    let t = Instant::now();
    let e = tt.position().unwrap_err();
    let took = t.elapsed();
    assert!(took < Duration::from_secs(2), "{took:?}");
    match &e {
        HalError::Timeout {
            device,
            command,
            attempts,
            ..
        } => {
            assert!(device.contains(&path), "{e}");
            assert_eq!(command, "POS");
            assert_eq!(*attempts, 4);
        }
        other => panic!("expected Timeout, got {other}"),
    }
    assert!(fw.stats().ignored_while_silent >= 4);
    fw.set_silent(false);
    assert_eq!(tt.position().unwrap(), 0.0);

    // Silent from the start: opening times out on HELLO.
    let clock = SimClock::new(0, None);
    let fw = SimFirmware::spawn(FirmwareConfig::default(), clock.clone()).unwrap();
    fw.set_silent(true);
    let path = fw.path().to_str().unwrap().to_string();
    let e = SerialTurntable::open(&path, fast_config(), clock)
        .unwrap_err()
        .to_string();
    assert!(e.contains(&path) && e.contains("HELLO"), "{e}");
}

#[test]
fn turntable_cable_pulled_mid_move_rehomes_and_completes() {
    let (clock, fw, mut tt) = rig(3);
    tt.home().unwrap();
    tt.set_speed(45f64.to_radians()).unwrap();
    tt.rotate_to(30f64.to_radians()).unwrap();
    // STATUS, GOTO and three polls get through; the cable is pulled at the fourth poll,
    // 150 ms (clock) into the move.
    fw.schedule_cable_pull(6, Duration::from_millis(150));
    let real = Instant::now();
    let reached = tt.rotate_to(120f64.to_radians()).unwrap();
    assert!(real.elapsed() >= Duration::from_millis(150));
    assert!((deg(reached) - 120.0).abs() < 0.01, "{}", deg(reached));
    assert_eq!(tt.reconnect_count(), 1);
    assert_eq!(fw.stats().power_ons, 2);
    let st = tt.status().unwrap();
    assert!(st.homed, "re-homed after the re-power");
    // Speed was restored after the re-power.
    assert!((deg(st.speed_rad_s) - 45.0).abs() < 1e-9);
    assert!(angle_diff(fw.actual_angle_rad(clock.now_ns()), reached) <= STEP_RAD);

    // Pulled between commands and put back a little later by someone else.
    fw.unplug().unwrap();
    assert!(!fw.path().exists());
    std::thread::scope(|s| {
        s.spawn(|| {
            std::thread::sleep(Duration::from_millis(100));
            fw.replug().unwrap();
        });
        let reached = tt.rotate_by(15f64.to_radians()).unwrap();
        // After a re-power the target angle is kept, not the count of turns.
        assert!((deg(reached) - 135.0).abs() < 0.01, "{}", deg(reached));
    });
    assert_eq!(tt.reconnect_count(), 2);

    // Pulled for good: a clear error once the reconnect timeout has passed.
    fw.unplug().unwrap();
    let t = Instant::now();
    let e = kreisel_hal::error::chain(&tt.rotate_by(0.1).unwrap_err());
    assert!(t.elapsed() >= Duration::from_secs(1) && t.elapsed() < Duration::from_secs(3));
    assert!(
        e.contains("did not come back within 1000 ms") && e.contains("ttyKREISEL0"),
        "{e}"
    );
}

#[test]
fn turntable_lost_steps_are_corrected_or_reported() {
    let (clock, fw, mut tt) = rig(4);
    tt.home().unwrap();
    let started = fw.stats().motions_started;
    fw.set_lost_step_fraction(0.1);
    let reached = tt.rotate_to(PI / 2.0).unwrap();
    assert!(
        angle_diff(reached, PI / 2.0) <= 0.02f64.to_radians(),
        "{}",
        deg(reached)
    );
    assert!(angle_diff(fw.actual_angle_rad(clock.now_ns()), reached) <= STEP_RAD);
    // 90° loses 9°, 9° loses 0.9°, 0.9° loses 0.09°, then 0.009° is within tolerance.
    assert_eq!(fw.stats().motions_started - started, 4);

    fw.set_lost_step_fraction(0.5);
    let e = tt.rotate_by(PI / 2.0).unwrap_err().to_string();
    // 90° · 0.5⁴ = 5.625° still missing after three corrections.
    assert!(
        e.contains("MOVE 90000") && e.contains("lost steps") && e.contains("5.625"),
        "{e}"
    );
    fw.set_lost_step_fraction(0.0);
    // The STALL flag makes the firmware refuse relative moves until an absolute one lands.
    let e = tt.rotate_by(0.1).unwrap_err().to_string();
    assert!(e.contains("STALL"), "{e}");
    let reached = tt.rotate_to(PI).unwrap();
    assert!(angle_diff(reached, PI) <= STEP_RAD);
}

#[test]
fn turntable_retried_move_is_not_executed_twice() {
    let (_clock, fw, mut tt) = rig(5);
    tt.home().unwrap();
    let before = fw.stats();
    fw.drop_replies_to("MOVE", 1);
    let reached = tt.rotate_by(30f64.to_radians()).unwrap();
    assert!(
        (deg(reached) - 30.0).abs() < 0.01,
        "moved twice? {}",
        deg(reached)
    );
    let after = fw.stats();
    assert_eq!(after.motions_started, before.motions_started + 1);
    // At least the MOVE was answered from the cache (a slow machine may add retries).
    assert!(after.replayed > before.replayed, "{before:?} {after:?}");
}

/// Serves a pty master with `answer` (given what was received) until dropped.
struct FakeDevice {
    path: String,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    _slave: TTYPort,
}

impl FakeDevice {
    fn spawn(answer: fn(&[u8]) -> Vec<u8>) -> Self {
        let (mut master, slave) = TTYPort::pair().unwrap();
        master.set_timeout(Duration::from_millis(5)).unwrap();
        let path = slave.name().unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let stop2 = stop.clone();
        let thread = std::thread::spawn(move || {
            let mut buf = [0u8; 256];
            while !stop2.load(Ordering::SeqCst) {
                if let Ok(n) = master.read(&mut buf) {
                    let _ = master.write_all(&answer(&buf[..n]));
                }
            }
        });
        FakeDevice {
            path,
            stop,
            thread: Some(thread),
            _slave: slave,
        }
    }
}

impl Drop for FakeDevice {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn expect_wrong_device(path: &str, needle: &str) {
    let e = SerialTurntable::open(path, fast_config(), SimClock::new(0, None)).unwrap_err();
    assert!(matches!(e, HalError::WrongDevice { .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.contains(path) && msg.contains(needle), "{msg}");
}

#[test]
fn turntable_a_port_that_is_not_a_turntable_is_refused() {
    let echo = FakeDevice::spawn(|rx| rx.to_vec());
    expect_wrong_device(&echo.path, "@1 HELLO");
    let modem = FakeDevice::spawn(|_| b"\r\nOK\r\n".to_vec());
    expect_wrong_device(&modem.path, "OK");

    let clock = SimClock::new(0, None);
    let other = SimFirmware::spawn(
        FirmwareConfig {
            model: "DREHTELLER-9".into(),
            ..FirmwareConfig::default()
        },
        clock,
    )
    .unwrap();
    expect_wrong_device(other.path().to_str().unwrap(), "DREHTELLER-9");
}

#[test]
fn turntable_missing_port_is_not_found_and_open_is_exclusive() {
    let e = SerialTurntable::open(
        "/dev/ttyKREISEL-nope",
        fast_config(),
        SimClock::new(0, None),
    )
    .unwrap_err();
    assert!(matches!(e, HalError::NotFound { .. }), "{e}");
    assert!(e.to_string().contains("/dev/ttyKREISEL-nope"), "{e}");

    let (clock, fw, mut tt) = rig(6);
    let path = fw.path().to_str().unwrap();
    // A second program cannot open the port while the driver holds it (flock, even as root).
    let e = SerialTurntable::open(path, fast_config(), clock.clone()).unwrap_err();
    let e = kreisel_hal::error::chain(&e);
    assert!(e.contains("another program"), "{e}");
    assert!(tt.status().is_ok());
    drop(tt);
    // Released on drop.
    let mut tt = SerialTurntable::open(path, fast_config(), clock).unwrap();
    assert!(tt.status().is_ok());
}

/// Sends raw bytes to the firmware and returns the next reply line.
fn exchange(port: &mut Box<dyn SerialPort>, bytes: &[u8]) -> String {
    port.write_all(bytes).unwrap();
    let deadline = Instant::now() + Duration::from_secs(2);
    let mut line = Vec::new();
    let mut b = [0u8; 1];
    while Instant::now() < deadline {
        match port.read(&mut b) {
            Ok(1) if b[0] == b'\n' => return String::from_utf8_lossy(&line).into_owned(),
            Ok(1) => line.push(b[0]),
            _ => {}
        }
    }
    panic!("no reply to {:?}", String::from_utf8_lossy(bytes));
}

fn frame(body: &str) -> Vec<u8> {
    let crc = kreisel_hal::turntable::protocol::crc8(body.as_bytes());
    format!("{body}*{crc:02X}\n").into_bytes()
}

#[test]
fn turntable_firmware_speaks_the_documented_protocol_on_the_wire() {
    let clock = SimClock::new(0, None);
    let fw = SimFirmware::spawn(FirmwareConfig::default(), clock.clone()).unwrap();
    let mut port = serialport::new(fw.path().to_str().unwrap(), 115_200)
        .timeout(Duration::from_millis(20))
        .open()
        .unwrap();
    let hello = exchange(&mut port, &frame("@1 HELLO"));
    assert_eq!(
        hello,
        "!1 OK HELLO model=KREISEL-TT fw=1.3.0 spr=57600 sn=KT0042 proto=1*22"
    );
    assert!(exchange(&mut port, b"@2 POS*00\n").starts_with("!2 ERR CRC "));
    assert!(exchange(&mut port, &frame("@3 FLY")).starts_with("!3 ERR UNKNOWN "));
    assert!(exchange(&mut port, &frame("@4 GOTO ninety")).starts_with("!4 ERR BADARG "));
    assert!(exchange(&mut port, &frame("@5 GOTO 1000")).starts_with("!5 ERR NOTHOMED "));
    let mut long = vec![b'#'; 200];
    long.push(b'\n');
    assert!(exchange(&mut port, &long).starts_with("!0 ERR TOOLONG "));
    // Noise before a frame on the same line is skipped.
    let mut noisy = b"\x13\xfe~~".to_vec();
    noisy.extend(frame("@6 POS"));
    assert!(exchange(&mut port, &noisy).starts_with("!6 OK POS pos=0*"));
    assert!(exchange(&mut port, &frame("@7 HOME")).starts_with("!7 OK HOME*"));
    let st = exchange(&mut port, &frame("@8 STATUS"));
    assert!(st.contains("state=HOMING homed=0"), "{st}");
    assert!(exchange(&mut port, &frame("@9 GOTO 1000")).starts_with("!9 ERR BUSY "));
    // Let simulated time pass: homing is at most one turn at 60°/s.
    clock.advance(Duration::from_secs(8));
    let st = exchange(&mut port, &frame("@10 STATUS"));
    assert!(st.contains("state=IDLE homed=1 pos=0 "), "{st}");
    // The same seq and bytes again: answered from the cache, not executed twice.
    let first = exchange(&mut port, &frame("@11 MOVE 10000"));
    assert!(first.starts_with("!11 OK MOVE target=1600*"), "{first}");
    clock.advance(Duration::from_secs(2));
    let again = exchange(&mut port, &frame("@11 MOVE 10000"));
    assert_eq!(again, first);
    let st = exchange(&mut port, &frame("@12 STATUS"));
    assert!(
        st.contains("state=IDLE homed=1 pos=1600 target=1600 "),
        "{st}"
    );
    // A new seq executes.
    assert!(exchange(&mut port, &frame("@13 MOVE 10000")).starts_with("!13 OK MOVE target=3200*"));
    assert_eq!(fw.stats().replayed, 1);
    // STOP mid-move decelerates (30°/s at 90°/s²: 5° more) and stays homed.
    clock.advance(Duration::from_secs(2));
    assert!(exchange(&mut port, &frame("@14 GOTO 180000")).starts_with("!14 OK GOTO target=28800*"));
    clock.advance(Duration::from_secs(2)); // cruising: 5° + 30°/s · 1.667 s = 55° past 20°
    assert!(exchange(&mut port, &frame("@15 STOP")).starts_with("!15 OK STOP*"));
    clock.advance(Duration::from_secs(1));
    let st = exchange(&mut port, &frame("@16 STATUS"));
    // 20° + 55° + 5° = 80° = 12800 steps.
    assert!(
        st.contains("state=IDLE homed=1 pos=12800 target=12800 "),
        "{st}"
    );
}

/// How the fake turntable answers a command, given its seq.
type Answer = fn(u16) -> String;

/// The fake turntable's answer to every command but HELLO.
static FAKE_ANSWER: std::sync::Mutex<Option<Answer>> = std::sync::Mutex::new(None);

/// A fake turntable that answers HELLO like a KREISEL-TT and every other command with
/// [`FAKE_ANSWER`], with correct checksums. Tests using it hold [`FAKE_LOCK`].
fn fake_turntable(answer: Answer) -> FakeDevice {
    fn respond(rx: &[u8]) -> Vec<u8> {
        use kreisel_hal::turntable::protocol::{decode_request, Command};
        let mut out = Vec::new();
        for line in rx.split(|&b| b == b'\n') {
            let Ok(req) = decode_request(line) else {
                continue;
            };
            let body = match *FAKE_ANSWER.lock().unwrap() {
                Some(answer) if req.command != Command::Hello => answer(req.seq),
                _ => format!(
                    "!{} OK HELLO model=KREISEL-TT fw=9.9.9 spr=57600 sn=FAKE1 proto=1",
                    req.seq
                ),
            };
            out.extend(frame(&body));
        }
        out
    }
    *FAKE_ANSWER.lock().unwrap() = Some(answer);
    FakeDevice::spawn(respond)
}

static FAKE_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn turntable_answers_it_cannot_read_are_reported_not_timed_out() {
    let _serial = FAKE_LOCK.lock().unwrap_or_else(|p| p.into_inner());
    let cases: [(Answer, &str, &str); 3] = [
        // An error code protocol 1 does not define.
        (
            |seq| format!("!{seq} ERR JAMMED platter blocked"),
            "unknown error code `JAMMED`",
            "JAMMED platter blocked",
        ),
        // A state protocol 1 does not define.
        (
            |seq| {
                format!(
                    "!{seq} OK STATUS state=BRAKING homed=1 pos=0 target=0 speed=30000 faults=00"
                )
            },
            "unknown state `BRAKING`",
            "state=BRAKING",
        ),
        // ERR CRC to every attempt: the device answered, it did not stay silent.
        (
            |seq| format!("!{seq} ERR CRC checksum 00 received"),
            "4 × `ERR CRC",
            "received the command damaged",
        ),
    ];
    for (answer, needle, quoted) in cases {
        let fake = fake_turntable(answer);
        let mut tt =
            SerialTurntable::open(&fake.path, fast_config(), SimClock::new(0, None)).unwrap();
        let t = Instant::now();
        let e = tt.status().unwrap_err();
        assert!(
            matches!(e, HalError::DeviceFailed { .. }),
            "expected DeviceFailed, got {e}"
        );
        let msg = e.to_string();
        assert!(!msg.contains("did not answer"), "{msg}");
        assert!(
            msg.contains(needle) && msg.contains(quoted) && msg.contains("STATUS"),
            "{msg}"
        );
        if !needle.contains("CRC") {
            // Reported at the first answer, not after the retries' timeouts.
            assert!(
                t.elapsed() < Duration::from_millis(100),
                "{:?}",
                t.elapsed()
            );
        }
    }
}

#[test]
fn turntable_failures_after_acceptance_say_what_happened() {
    let (_clock, fw, mut tt) = rig(7);
    // Homing that finds no sensor.
    fw.set_home_sensor_missing(true);
    let e = tt.home().unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, HalError::DeviceFailed { .. }), "{msg}");
    assert!(
        msg.contains("`HOME` failed") && msg.contains("HOME_SENSOR") && !msg.contains("refused"),
        "{msg}"
    );
    fw.set_home_sensor_missing(false);
    tt.home().unwrap();
    // A driver fault mid-way: FAULT with its flags, cleared by STOP.
    fw.inject_driver_fault();
    let e = tt.rotate_to(1.0).unwrap_err().to_string();
    assert!(
        e.contains("`GOTO` failed")
            && e.contains("FAULT")
            && e.contains("DRIVER")
            && e.contains("STOP clears"),
        "{e}"
    );
    let e = tt.home().unwrap_err().to_string();
    assert!(e.contains("FAULT") && e.contains("DRIVER"), "{e}");
    tt.stop().unwrap();
    let st = fw.status_now();
    assert_eq!(st.faults.0, 0, "{st:?}");
    assert!(
        st.homed,
        "a driver fault keeps the home (the encoder kept counting)"
    );
    let reached = tt.rotate_to(PI).unwrap();
    assert!(angle_diff(reached, PI) <= STEP_RAD);
}

#[test]
fn turntable_move_timeout_stops_the_platter_and_home_waits_for_it() {
    let clock = SimClock::new(0, None);
    let fw = SimFirmware::spawn(
        FirmwareConfig {
            initial_angle_mdeg: Some(350_000),
            homing_speed_mdeg_s: 180_000,
            acceleration_mdeg_s2: 360_000,
            ..FirmwareConfig::default()
        },
        clock.clone(),
    )
    .unwrap();
    let config = DriverConfig {
        move_timeout: Duration::from_secs(1),
        ..fast_config()
    };
    let mut tt = SerialTurntable::open(fw.path().to_str().unwrap(), config, clock.clone()).unwrap();
    tt.home().unwrap();
    // 90° backwards at 30°/s takes 3 s: longer than the move timeout.
    let e = tt.rotate_to(270f64.to_radians()).unwrap_err().to_string();
    assert!(
        e.contains("`GOTO -90000` failed")
            && e.contains("still MOVING after 1000 ms")
            && e.contains("sent STOP"),
        "{e}"
    );
    // The platter decelerates to a stop about 30° back instead of going on to -90° (-14400).
    let st = fw.status_now();
    assert!(
        st.target_steps > -6_000 && st.target_steps < -4_000,
        "not stopped: {st:?}"
    );
    assert_ne!(
        st.state,
        kreisel_hal::turntable::protocol::MotionState::Idle
    );
    // HOME now waits for the deceleration instead of being refused BUSY.
    tt.home().unwrap();
    assert_eq!(fw.status_now().position_steps, 0);
}

#[test]
fn turntable_homed_by_an_earlier_run_is_rehomed_after_a_repower() {
    let (clock, fw, mut tt) = rig(8);
    tt.home().unwrap();
    drop(tt);
    // A later run that did not home: it relies on the earlier run's home all the same.
    let path = fw.path().to_str().unwrap().to_string();
    let mut tt = SerialTurntable::open(&path, fast_config(), clock.clone()).unwrap();
    // STATUS, GOTO and one poll get through; the cable is pulled at the second poll.
    fw.schedule_cable_pull(4, Duration::from_millis(50));
    let reached = tt.rotate_to(60f64.to_radians()).unwrap();
    assert!((deg(reached) - 60.0).abs() < 0.01, "{}", deg(reached));
    assert_eq!(fw.stats().power_ons, 2);
    assert!(fw.status_now().homed, "re-homed after the re-power");
    assert!(angle_diff(fw.actual_angle_rad(clock.now_ns()), reached) <= STEP_RAD);
}
