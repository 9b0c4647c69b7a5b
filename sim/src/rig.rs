//! The simulated rig: the SR300, the D3400 and the turntable, looking at one object on the
//! turntable, on one simulated clock.
//!
//! The turntable is not faked at this level: the rig runs the simulated firmware behind a real
//! pseudo-terminal and hands out the real serial driver talking to it, and the renderer draws
//! the platter at the angle the firmware actually reached at each exposure.

use crate::firmware::{FirmwareConfig, SimFirmware};
use crate::objects::{load_object, SimObject};
use crate::raster::{render, RenderOutput};
use crate::scene::{RigAssets, RigGeometry};
use crate::sensors::*;
use kreisel_hal::board::BoardLayout;
use kreisel_hal::capture::RigTruth;
use kreisel_hal::clock::{Clock, SimClock, TimeNs};
use kreisel_hal::device::{CaptureTarget, DeviceInfo, RgbdCamera, StillCamera};
use kreisel_hal::error::{HalError, Result};
use kreisel_hal::frame::{RgbdFrame, StillFrame};
use kreisel_hal::geometry::{base_from_turntable, look_at, Intrinsics, Pose, PoseRecord};
use kreisel_hal::rig::{Operator, Rig};
use kreisel_hal::turntable::{DriverConfig, SerialTurntable};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Device numbers mixed into the per-frame random streams.
const DEVICE_SR300: u64 = 1;
const DEVICE_D3400: u64 = 2;
const DEVICE_OPERATOR: u64 = 3;

/// Everything that can be set about the simulated rig.
#[derive(Debug, Clone)]
pub struct SimRigConfig {
    pub seed: u64,
    /// Procedural object name, object file or OBJ path.
    pub object: String,
    pub sr300: Sr300Model,
    pub d3400: D3400Model,
    pub geometry: RigGeometry,
    pub board: BoardLayout,
    pub firmware: FirmwareConfig,
    /// `None`: unthrottled; `Some(k)`: k× real time.
    pub clock_speed: Option<f64>,
    /// Where the cameras stand, in the base frame (turntable centre, z up).
    pub sr300_eye_m: [f64; 3],
    pub d3400_eye_m: [f64; 3],
    /// Where both cameras look, base frame.
    pub look_at_m: [f64; 3],
    /// How the operator actually laid the printed board on the platter: shift x, y (metres)
    /// and turn (radians) of the board frame relative to the turntable frame. Nobody lays it
    /// perfectly centred; calibration must not depend on it.
    pub board_misplacement: [f64; 3],
}

impl Default for SimRigConfig {
    fn default() -> Self {
        SimRigConfig {
            seed: 0,
            object: "epsom_salts".into(),
            sr300: Sr300Model::default(),
            d3400: D3400Model::default(),
            geometry: RigGeometry::default(),
            board: BoardLayout::default(),
            firmware: FirmwareConfig::default(),
            clock_speed: None,
            sr300_eye_m: [0.04, -0.52, 0.34],
            d3400_eye_m: [-0.14, -0.78, 0.46],
            look_at_m: [0.0, 0.0, 0.05],
            board_misplacement: [0.0042, -0.0031, 0.047],
        }
    }
}

/// The world the simulated devices look at.
struct World {
    /// `turntable_from_object`, or `None` while the turntable is empty.
    placement: Option<Pose>,
    /// Bumped whenever the placement changes (render caches key on it).
    version: u64,
}

struct Shared {
    config: SimRigConfig,
    clock: Arc<SimClock>,
    object: SimObject,
    assets: RigAssets,
    firmware: SimFirmware,
    world: Mutex<World>,
    sr300_from_base: Pose,
    d3400_from_base: Pose,
}

impl Shared {
    fn placement(&self) -> (Option<Pose>, u64) {
        match self.world.lock() {
            Ok(w) => (w.placement, w.version),
            Err(p) => {
                let w = p.into_inner();
                (w.placement, w.version)
            }
        }
    }

    /// Renders the rig as a camera sees it at time `at_ns`, reusing `cache` when neither the
    /// platter angle nor the placement changed since it was rendered (then it is refreshed).
    fn render_at(
        &self,
        camera_from_base: &Pose,
        intrinsics: &Intrinsics,
        at_ns: TimeNs,
        cache: Option<&mut Option<Rendered>>,
    ) -> Rendered {
        let angle = self.firmware.actual_angle_rad(at_ns);
        let (placement, version) = self.placement();
        let key = (angle.to_bits(), version);
        if let Some(Some(c)) = cache.as_deref() {
            if c.key == key {
                return c.clone();
            }
        }
        let scene = self
            .assets
            .scene(angle, placement.as_ref().map(|p| (&self.object, p)));
        let output = render(&scene, camera_from_base, intrinsics);
        let camera_from_object =
            placement.map(|p| camera_from_base * base_from_turntable(angle) * p);
        let rendered = Rendered {
            key,
            output: Arc::new(output),
            angle_rad: angle,
            camera_from_object,
        };
        if let Some(c) = cache {
            *c = Some(rendered.clone());
        }
        rendered
    }
}

/// The board laid on the platter shifted by `(dx_m, dy_m)` and turned by `yaw_rad` about the
/// platter's z axis: tag positions in turntable coordinates.
pub fn board_laid_on_platter(
    board: &BoardLayout,
    dx_m: f64,
    dy_m: f64,
    yaw_rad: f64,
) -> BoardLayout {
    let (s, c) = yaw_rad.sin_cos();
    let mut placed = board.clone();
    for t in &mut placed.tags {
        let [x, y] = t.centre_m;
        t.centre_m = [c * x - s * y + dx_m, s * x + c * y + dy_m];
        t.rotation_rad += yaw_rad;
    }
    placed
}

#[derive(Clone)]
struct Rendered {
    key: (u64, u64),
    output: Arc<RenderOutput>,
    angle_rad: f64,
    camera_from_object: Option<Pose>,
}

/// The simulated rig. Devices opened from it share its clock and world.
pub struct SimRig {
    shared: Arc<Shared>,
}

impl SimRig {
    /// Builds the rig: loads the object, starts the turntable firmware on a pseudo-terminal.
    pub fn new(config: SimRigConfig) -> Result<Self> {
        let object = load_object(&config.object)?;
        let clock = SimClock::new(1_000_000_000, config.clock_speed);
        let firmware = SimFirmware::spawn(config.firmware.clone(), clock.clone())?;
        let target = Point3::from(config.look_at_m);
        let sr300_from_base = look_at(&Point3::from(config.sr300_eye_m), &target, &Vector3::z());
        let d3400_from_base = look_at(&Point3::from(config.d3400_eye_m), &target, &Vector3::z());
        config.sr300.intrinsics.validate()?;
        config.board.validate()?;
        let [dx, dy, yaw] = config.board_misplacement;
        let placed = board_laid_on_platter(&config.board, dx, dy, yaw);
        placed.validate()?;
        let assets = RigAssets::new(&config.geometry, &placed);
        config.d3400.intrinsics().validate()?;
        Ok(SimRig {
            shared: Arc::new(Shared {
                config,
                clock,
                assets,
                object,
                firmware,
                world: Mutex::new(World {
                    placement: None,
                    version: 0,
                }),
                sr300_from_base,
                d3400_from_base,
            }),
        })
    }

    /// The rig's clock.
    pub fn clock(&self) -> Arc<SimClock> {
        self.shared.clock.clone()
    }

    /// The object on the rig.
    pub fn object(&self) -> &SimObject {
        &self.shared.object
    }

    /// The tag board as printed (board coordinates), what an operator's board file says.
    pub fn board(&self) -> &BoardLayout {
        &self.shared.config.board
    }

    /// The simulated turntable firmware (for fault injection in tests).
    pub fn firmware(&self) -> &SimFirmware {
        &self.shared.firmware
    }

    /// The true camera placement.
    pub fn truth(&self) -> RigTruth {
        RigTruth {
            rgbd_from_base: PoseRecord::from(&self.shared.sr300_from_base),
            still_from_base: PoseRecord::from(&self.shared.d3400_from_base),
            rgbd_intrinsics: self.shared.config.sr300.intrinsics,
            still_intrinsics: self.shared.config.d3400.intrinsics(),
        }
    }

    /// `sim:sr300`.
    pub fn open_rgbd(&self) -> SimSr300 {
        SimSr300 {
            shared: self.shared.clone(),
            streaming: false,
            start_ns: 0,
            next_frame: 0,
            cache: None,
        }
    }

    /// `sim:d3400`.
    pub fn open_still(&self) -> SimD3400 {
        SimD3400 {
            shared: self.shared.clone(),
            shots: 0,
            target: CaptureTarget::Ram,
        }
    }

    /// `sim:turntable`: the real serial driver, talking to the simulated firmware over a pty.
    pub fn open_turntable(&self) -> Result<SerialTurntable> {
        let path = self.shared.firmware.path().to_string_lossy().to_string();
        let clock: Arc<dyn Clock> = self.shared.clock.clone();
        SerialTurntable::open(&path, DriverConfig::default(), clock)
    }

    /// The simulated operator, who puts the object on the turntable.
    pub fn operator(&self) -> SimOperator {
        SimOperator {
            shared: self.shared.clone(),
        }
    }

    /// All three devices as a capture [`Rig`], with ground truth.
    pub fn rig(&self) -> Result<Rig> {
        Ok(Rig {
            rgbd: Box::new(self.open_rgbd()),
            still: Box::new(self.open_still()),
            turntable: Box::new(self.open_turntable()?),
            clock: self.shared.clock.clone(),
            truth: Some(self.truth()),
        })
    }

    /// Puts the object on the turntable as for `sequence` (what [`SimOperator`] does).
    pub fn place_object(&self, sequence: u32) {
        place(&self.shared, Some(sequence));
    }

    /// Renders what the SR300 sees now, as the SR300 delivers it (for `kreisel rig render`).
    pub fn snapshot_rgbd(&self) -> RgbdFrame {
        let mut cam = self.open_rgbd();
        let now = self.shared.clock.now_ns();
        cam.make_frame(0, now)
    }

    /// Takes one still now without advancing the clock's download time.
    pub fn snapshot_still(&self) -> Result<StillFrame> {
        let mut cam = self.open_still();
        cam.shoot(false)
    }
}

/// The turntable pose of the object for a sequence: resting face `sequence mod faces`, a random
/// yaw and a small offset from the centre, from the seed.
fn place(shared: &Shared, sequence: Option<u32>) {
    let placement = sequence.map(|s| {
        let poses = &shared.object.resting_poses;
        let rest = poses
            .get(s as usize % poses.len().max(1))
            .copied()
            .unwrap_or_else(Pose::identity);
        let mut rng = frame_rng(shared.config.seed, DEVICE_OPERATOR, s as u64);
        let yaw: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let dx: f64 = rng.random_range(-0.015..0.015);
        let dy: f64 = rng.random_range(-0.015..0.015);
        let shift = Isometry3::from_parts(
            Translation3::new(dx, dy, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
        );
        shift * rest
    });
    let mut w = match shared.world.lock() {
        Ok(w) => w,
        Err(p) => p.into_inner(),
    };
    w.placement = placement;
    w.version += 1;
}

/// The simulated operator.
pub struct SimOperator {
    shared: Arc<Shared>,
}

impl Operator for SimOperator {
    fn clear_turntable(&mut self) -> Result<()> {
        place(&self.shared, None);
        Ok(())
    }
    fn place_object(&mut self, sequence: u32, _resuming: bool) -> Result<()> {
        // Deterministic from the seed: a resumed sequence finds the object as it stood.
        place(&self.shared, Some(sequence));
        Ok(())
    }
}

/// The simulated SR300 (`sim:sr300`).
pub struct SimSr300 {
    shared: Arc<Shared>,
    streaming: bool,
    start_ns: TimeNs,
    next_frame: u64,
    cache: Option<Rendered>,
}

impl SimSr300 {
    fn model(&self) -> &Sr300Model {
        &self.shared.config.sr300
    }

    fn exposure_ns(&self, frame: u64) -> TimeNs {
        self.start_ns + (frame as u128 * self.model().frame_period.as_nanos()) as TimeNs
    }

    /// The last frame whose data has reached the host by now.
    fn last_available(&self) -> Option<u64> {
        let ready =
            self.shared.clock.now_ns() - self.model().latency.as_nanos() as TimeNs - self.start_ns;
        if ready < 0 {
            return None;
        }
        Some(ready as u64 / self.model().frame_period.as_nanos() as u64)
    }

    /// Whether the USB link lost this frame (a fixed function of seed and frame number).
    fn dropped(&self, frame: u64) -> bool {
        let m = self.model();
        let seed = self.shared.config.seed;
        let block = frame / 64;
        let mut brng = frame_rng(seed, DEVICE_SR300 + 100, block);
        if brng.random::<f64>() < m.burst_probability * 64.0 {
            let start = brng.random_range(0..64u64);
            let pos = frame % 64;
            if pos >= start && pos < start + m.burst_frames {
                return true;
            }
        }
        frame_rng(seed, DEVICE_SR300 + 200, frame).random::<f64>() < m.drop_probability
    }

    fn make_frame(&mut self, frame: u64, exposure_ns: TimeNs) -> RgbdFrame {
        let model = self.shared.config.sr300.clone();
        let rendered = self.shared.render_at(
            &self.shared.sr300_from_base,
            &model.intrinsics,
            exposure_ns,
            Some(&mut self.cache),
        );
        let mut rng = frame_rng(self.shared.config.seed, DEVICE_SR300, frame);
        let colour = noisy_colour(&rendered.output.colour, model.colour_noise, &mut rng);
        let depth = sr300_depth(&rendered.output, &model, &mut rng);
        let device_time_ns = (exposure_ns as f64 * (1.0 + model.clock_drift_ppm * 1e-6)) as TimeNs
            + model.clock_offset_ns;
        let host_err: f64 = rng.random_range(-1.0..1.0) * model.host_time_error.as_nanos() as f64;
        let truth = truth_of(
            &rendered.output,
            rendered.camera_from_object,
            self.shared.sr300_from_base,
            rendered.angle_rad,
        );
        RgbdFrame {
            frame_number: frame,
            colour,
            depth,
            depth_scale_m: model.depth_scale_m,
            intrinsics: model.intrinsics,
            device_time_ns,
            host_time_ns: exposure_ns + host_err as TimeNs,
            truth: Some(Arc::new(truth)),
        }
    }

    /// Empties the queue (the last `queue_frames` frames that reached the host), rendering the
    /// frames whose exposure time passes `wanted` and that the USB link did not lose.
    fn take_queued(&mut self, wanted: impl Fn(TimeNs) -> bool) -> Result<Vec<RgbdFrame>> {
        if !self.streaming {
            return Err(self.not_streaming());
        }
        let Some(last) = self.last_available() else {
            return Ok(Vec::new());
        };
        let queue = self.model().queue_frames as u64;
        let first = self.next_frame.max((last + 1).saturating_sub(queue));
        let mut out = Vec::new();
        for k in first..=last {
            let t = self.exposure_ns(k);
            if wanted(t) && !self.dropped(k) {
                out.push(self.make_frame(k, t));
            }
        }
        self.next_frame = last + 1;
        Ok(out)
    }

    fn not_streaming(&self) -> HalError {
        HalError::DeviceError {
            device: "sim:sr300".into(),
            command: "read frames".into(),
            reason: "the stream is not started".into(),
        }
    }
}

impl RgbdCamera for SimSr300 {
    fn info(&self) -> DeviceInfo {
        DeviceInfo {
            uri: "sim:sr300".into(),
            model: "Intel RealSense SR300 (simulated)".into(),
            serial: Some(format!("SIM-SR300-{}", self.shared.config.seed)),
            firmware: Some("3.26.1.0".into()),
        }
    }
    fn intrinsics(&self) -> Intrinsics {
        self.model().intrinsics
    }
    fn depth_scale_m(&self) -> f64 {
        self.model().depth_scale_m
    }
    fn start(&mut self) -> Result<()> {
        if !self.streaming {
            self.streaming = true;
            self.start_ns = self.shared.clock.now_ns();
            self.next_frame = 0;
        }
        Ok(())
    }
    fn stop(&mut self) -> Result<()> {
        self.streaming = false;
        Ok(())
    }
    fn flush(&mut self) -> Result<()> {
        if !self.streaming {
            return Err(self.not_streaming());
        }
        if let Some(last) = self.last_available() {
            self.next_frame = self.next_frame.max(last + 1);
        }
        Ok(())
    }
    fn poll_frames(&mut self) -> Result<Vec<RgbdFrame>> {
        self.take_queued(|_| true)
    }
    fn frames_near(&mut self, host_time_ns: TimeNs, window_ns: TimeNs) -> Result<Vec<RgbdFrame>> {
        // Host time is exposure time ± the mapping error: frames outside the window plus that
        // margin are never rendered; the exact host time then filters.
        let margin = window_ns + self.model().host_time_error.as_nanos() as TimeNs;
        let mut frames = self.take_queued(|exposure| (exposure - host_time_ns).abs() <= margin)?;
        frames.retain(|f| (f.host_time_ns - host_time_ns).abs() <= window_ns);
        Ok(frames)
    }
    fn wait_frame(&mut self, timeout: Duration) -> Result<RgbdFrame> {
        if !self.streaming {
            return Err(self.not_streaming());
        }
        let deadline = self.shared.clock.now_ns() + timeout.as_nanos() as TimeNs;
        let mut k = self.next_frame;
        while self.dropped(k) {
            k += 1;
        }
        let ready = self.exposure_ns(k) + self.model().latency.as_nanos() as TimeNs;
        if ready > deadline {
            self.shared.clock.sleep(Duration::from_nanos(
                (deadline - self.shared.clock.now_ns()).max(0) as u64,
            ));
            return Err(HalError::Timeout {
                device: "sim:sr300".into(),
                command: "wait for frame".into(),
                timeout_ms: timeout.as_millis() as u64,
                attempts: 1,
            });
        }
        let now = self.shared.clock.now_ns();
        if ready > now {
            self.shared
                .clock
                .sleep(Duration::from_nanos((ready - now) as u64));
        }
        self.next_frame = k + 1;
        let t = self.exposure_ns(k);
        Ok(self.make_frame(k, t))
    }
}

/// The simulated Nikon D3400 (`sim:d3400`).
pub struct SimD3400 {
    shared: Arc<Shared>,
    shots: u64,
    target: CaptureTarget,
}

impl SimD3400 {
    fn shoot(&mut self, wait: bool) -> Result<StillFrame> {
        let model = self.shared.config.d3400.clone();
        let intrinsics = model.intrinsics();
        let shot = self.shots;
        self.shots += 1;
        let mut rng = frame_rng(self.shared.config.seed, DEVICE_D3400, shot);
        let clock = &self.shared.clock;
        let trigger = clock.now_ns();
        let lag = rng
            .random_range(model.shutter_lag_min.as_nanos()..=model.shutter_lag_max.as_nanos())
            as TimeNs;
        let download = rng
            .random_range(model.download_min.as_nanos()..=model.download_max.as_nanos())
            as TimeNs;
        let exposure = trigger + lag;
        let rendered =
            self.shared
                .render_at(&self.shared.d3400_from_base, &intrinsics, exposure, None);
        let colour = noisy_colour(&rendered.output.colour, model.colour_noise, &mut rng);
        let jpeg = encode_jpeg(&colour, model.jpeg_quality)?;
        if wait {
            clock.sleep(Duration::from_nanos((lag + download) as u64));
        }
        let device_ns = (exposure as f64 * (1.0 + model.clock_drift_ppm * 1e-6)) as TimeNs
            + model.clock_offset_ns;
        let truth = truth_of(
            &rendered.output,
            rendered.camera_from_object,
            self.shared.d3400_from_base,
            rendered.angle_rad,
        );
        Ok(StillFrame {
            jpeg,
            file_name: format!("DSC_{:04}.JPG", shot % 9999 + 1),
            width: intrinsics.width,
            height: intrinsics.height,
            intrinsics,
            device_time_ns: Some(device_ns - device_ns.rem_euclid(10_000_000)),
            host_trigger_ns: trigger,
            host_downloaded_ns: clock.now_ns(),
            host_time_ns: trigger + model.nominal_shutter_lag.as_nanos() as TimeNs,
            truth: Some(Arc::new(truth)),
        })
    }
}

impl StillCamera for SimD3400 {
    fn info(&self) -> DeviceInfo {
        DeviceInfo {
            uri: "sim:d3400".into(),
            model: "Nikon DSC D3400 (simulated)".into(),
            serial: Some(format!("SIM-D3400-{}", self.shared.config.seed)),
            firmware: Some("1.13".into()),
        }
    }
    fn intrinsics(&self) -> Intrinsics {
        self.shared.config.d3400.intrinsics()
    }
    fn set_capture_target(&mut self, target: CaptureTarget) -> Result<()> {
        self.target = target;
        Ok(())
    }
    fn capture(&mut self) -> Result<StillFrame> {
        self.shoot(true)
    }
}

impl std::fmt::Debug for SimRig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimRig")
            .field("object", &self.shared.object.name)
            .field("seed", &self.shared.config.seed)
            .finish()
    }
}
