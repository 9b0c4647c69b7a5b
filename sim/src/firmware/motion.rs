//! The firmware's motion controller and encoder: trapezoidal profiles quantised to steps, the
//! settling oscillation, lost steps, homing and the motion history, as pure state over clock
//! times (no I/O).

use super::FirmwareConfig;
use kreisel_hal::clock::TimeNs;
use kreisel_hal::turntable::protocol::{
    self, mdeg_to_steps, Command, ErrorCode, FaultFlags, HelloReport, MotionState, Outcome,
    ReplyBody, StatusReport, MIN_SPEED_MDEG_S,
};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use std::collections::VecDeque;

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
    /// Homing towards the sensor.
    Home,
    /// Homing with the sensor missing: the search runs its full length and fails.
    HomeSearch,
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
pub(super) struct Motion {
    pub(super) config: FirmwareConfig,
    segments: VecDeque<Segment>,
    /// Mechanical steps of reported position 0 (the power-on position, then the home sensor).
    zero_steps: i64,
    homed: bool,
    speed_mdeg_s: u32,
    pub(super) lost_step_fraction: f64,
    /// The home sensor does not respond (unplugged, broken): homing fails.
    pub(super) home_sensor_missing: bool,
    /// Latched fault bits (`DRIVER`, `HOME_SENSOR`); `STALL` is derived from the last move.
    latched: FaultFlags,
    rng: Pcg64Mcg,
}

/// How far homing looks for the sensor before it gives up, in turns (as a fraction 3/2).
const HOME_SEARCH_TURNS_NUM: i64 = 3;
const HOME_SEARCH_TURNS_DEN: i64 = 2;

impl Motion {
    pub(super) fn new(config: FirmwareConfig, now_ns: TimeNs) -> Self {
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
            home_sensor_missing: false,
            latched: FaultFlags::default(),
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

    pub(super) fn mechanical_at(&self, t_ns: TimeNs) -> f64 {
        let s = self.segment_at(t_ns);
        if t_ns < s.t0_ns {
            s.start_steps as f64
        } else {
            s.mechanical_at(t_ns)
        }
    }

    /// Applies what completed by `now_ns` (homing defines zero when it finishes).
    pub(super) fn update(&mut self, now_ns: TimeNs) {
        let latest = self.latest();
        let (kind, end_steps) = (latest.kind, latest.end_steps);
        let done = now_ns >= latest.settle_end_ns;
        if kind == SegmentKind::Home && done && !self.homed {
            self.zero_steps = end_steps;
            self.homed = true;
        }
        if kind == SegmentKind::HomeSearch && done {
            self.latched.0 |= FaultFlags::HOME_SENSOR;
        }
    }

    fn state(&self, now_ns: TimeNs) -> MotionState {
        if self.latched.contains(FaultFlags::DRIVER) {
            return MotionState::Fault;
        }
        let s = self.latest();
        let motion = match s.kind {
            SegmentKind::Hold => return MotionState::Idle,
            SegmentKind::Home | SegmentKind::HomeSearch => return self.homing_state(s, now_ns),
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
        let stall = if s.kind == SegmentKind::Move
            && now_ns >= s.t_end_ns
            && lost > self.config.stall_tolerance_steps as u64
        {
            FaultFlags::STALL
        } else {
            0
        };
        FaultFlags(self.latched.0 | stall)
    }

    fn home_search_steps(&self) -> i64 {
        self.config.steps_per_rev as i64 * HOME_SEARCH_TURNS_NUM / HOME_SEARCH_TURNS_DEN
    }

    /// The stepper driver chip reports a fault: it de-energises the motor, which stops dead.
    pub(super) fn driver_fault(&mut self, now_ns: TimeNs) {
        let at = self.latest().steps_at(now_ns);
        self.push(Segment::hold(now_ns, at));
        self.latched.0 |= FaultFlags::DRIVER;
    }

    /// Encoder position relative to zero.
    fn reported_steps(&self, now_ns: TimeNs) -> i64 {
        self.mechanical_at(now_ns).round() as i64 - self.zero_steps
    }

    pub(super) fn status(&self, now_ns: TimeNs) -> StatusReport {
        let s = self.latest();
        let target = match s.kind {
            SegmentKind::Hold => self.reported_steps(now_ns),
            // While homing the firmware does not know where the sensor is: it reports the end
            // of its search (1.5 turns ahead); once homed, the sensor (0).
            SegmentKind::Home if !self.homed => s.start_steps + self.home_search_steps(),
            _ => s.target_steps,
        } - if s.kind == SegmentKind::Hold {
            0
        } else {
            self.zero_steps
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

    pub(super) fn power_off(&mut self, now_ns: TimeNs) {
        // The motor stops dead where it is.
        let at = self.latest().steps_at(now_ns);
        self.push(Segment::hold(now_ns, at));
    }

    pub(super) fn power_on(&mut self, now_ns: TimeNs) {
        let at = self.latest().steps_at(now_ns);
        self.push(Segment::hold(now_ns, at));
        self.zero_steps = at;
        self.homed = false;
        self.latched = FaultFlags::default();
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
    pub(super) fn execute(&mut self, command: Command, now_ns: TimeNs) -> Outcome {
        self.update(now_ns);
        let err = |code: ErrorCode, text: String| Outcome::Err { code, text };
        let state = self.state(now_ns);
        let is_motion = matches!(
            command,
            Command::Home | Command::Goto { .. } | Command::Move { .. }
        );
        // The order of checks is part of the protocol: FAULT, BUSY, NOTHOMED, STALL, range.
        if is_motion && state == MotionState::Fault {
            return err(
                ErrorCode::Fault,
                format!("faults {:02X}, STOP clears", self.faults(now_ns).0),
            );
        }
        if is_motion && state != MotionState::Idle {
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
                self.latched.0 &= !FaultFlags::HOME_SENSOR;
                let (kind, end) = if self.home_sensor_missing {
                    (SegmentKind::HomeSearch, at + self.home_search_steps())
                } else {
                    (SegmentKind::Home, sensor)
                };
                self.start_move(kind, now_ns, end, self.config.homing_speed_mdeg_s);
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
                if state == MotionState::Fault {
                    // Re-enables the driver chip: the DRIVER fault is cleared (a fault that
                    // persists sets it again at once); the motor already stands.
                    self.latched.0 &= !FaultFlags::DRIVER;
                } else {
                    self.stop(now_ns);
                }
                Outcome::Ok(ReplyBody::Stop)
            }
        }
    }
}

fn clamp_i32(v: i64) -> i32 {
    v.clamp(i32::MIN as i64, i32::MAX as i64) as i32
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

    fn code(out: Outcome) -> Option<ErrorCode> {
        match out {
            Outcome::Err { code, .. } => Some(code),
            Outcome::Ok(_) => None,
        }
    }

    #[test]
    fn checks_run_in_the_documented_order() {
        let mut m = motion();
        // Homing and not homed: BUSY comes before NOTHOMED.
        m.execute(Command::Home, 0);
        assert_eq!(
            code(m.execute(Command::Goto { target_mdeg: 0 }, 1)),
            Some(ErrorCode::Busy)
        );
        let t = m.latest().settle_end_ns;
        m.update(t);
        // A stalled move, then a fault while moving: FAULT comes before BUSY and STALL.
        m.lost_step_fraction = 0.5;
        m.execute(Command::Move { delta_mdeg: 10_000 }, t);
        let t = m.latest().settle_end_ns;
        assert!(m.status(t).faults.contains(FaultFlags::STALL));
        m.lost_step_fraction = 0.0;
        m.execute(
            Command::Goto {
                target_mdeg: 90_000,
            },
            t,
        );
        m.driver_fault(t + S);
        assert_eq!(m.state(t + S), MotionState::Fault);
        assert_eq!(
            code(m.execute(Command::Move { delta_mdeg: 1 }, t + S)),
            Some(ErrorCode::Fault)
        );
        assert_eq!(
            code(m.execute(Command::Home, t + S)),
            Some(ErrorCode::Fault)
        );
        // Non-motion commands still work in FAULT.
        assert_eq!(code(m.execute(Command::Pos, t + S)), None);
        assert_eq!(
            code(m.execute(Command::Speed { speed_mdeg_s: 99 }, t + S)),
            Some(ErrorCode::BadArg)
        );
    }

    #[test]
    fn a_driver_fault_stops_dead_and_stop_clears_it() {
        let mut m = motion();
        let t0 = home(&mut m);
        m.execute(
            Command::Goto {
                target_mdeg: 180_000,
            },
            t0,
        );
        let t1 = t0 + 2 * S;
        let at = m.reported_steps(t1);
        m.driver_fault(t1);
        let st = m.status(t1 + S);
        assert_eq!(st.state, MotionState::Fault);
        assert_eq!(st.faults, FaultFlags(FaultFlags::DRIVER));
        // Stopped dead where it was; target is where it stands; still homed (the encoder
        // kept counting).
        assert_eq!(st.position_steps as i64, at);
        assert_eq!(st.target_steps, st.position_steps);
        assert!(st.homed);
        assert_eq!(
            m.execute(Command::Stop, t1 + S),
            Outcome::Ok(ReplyBody::Stop)
        );
        let st = m.status(t1 + S);
        assert_eq!(st.state, MotionState::Idle);
        assert_eq!(st.faults, FaultFlags::default());
        assert!(matches!(
            m.execute(Command::Goto { target_mdeg: 0 }, t1 + S),
            Outcome::Ok(ReplyBody::Goto { target_steps: 0 })
        ));
    }

    #[test]
    fn homing_reports_its_search_end_and_a_missing_sensor() {
        let mut m = motion();
        // On the way the target is the end of the 1.5-turn search, not the (unknown) sensor.
        m.execute(Command::Home, 0);
        assert_eq!(m.status(S).target_steps, 86_400);
        assert_eq!(m.status(S).state, MotionState::Homing);
        let t = m.latest().settle_end_ns;
        m.update(t);
        let st = m.status(t);
        assert!(
            st.homed && st.position_steps == 0 && st.target_steps == 0,
            "{st:?}"
        );
        // Already on the sensor: homing completes without moving.
        m.execute(Command::Home, t);
        assert_eq!(m.latest().t_end_ns, t);
        m.update(t);
        assert!(m.status(t).homed && m.state(t) == MotionState::Idle);
        // Sensor missing: 1.5 turns, then IDLE, not homed, HOME_SENSOR; a new HOME retries.
        m.home_sensor_missing = true;
        m.execute(Command::Home, t);
        let end = m.latest().settle_end_ns;
        m.update(end);
        let st = m.status(end);
        assert_eq!(st.state, MotionState::Idle);
        assert!(!st.homed);
        assert_eq!(st.faults, FaultFlags(FaultFlags::HOME_SENSOR));
        assert_eq!(st.position_steps, 86_400);
        m.home_sensor_missing = false;
        m.execute(Command::Home, end);
        assert_eq!(m.status(end).faults, FaultFlags::default());
        let t = m.latest().settle_end_ns;
        m.update(t);
        assert!(m.status(t).homed);
    }
}
