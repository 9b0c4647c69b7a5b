//! The RGB-D backend: Intel RealSense cameras through librealsense2, with the
//! [realsense-rust](https://docs.rs/realsense-rust/1.3) crate (cargo feature `realsense`).
//!
//! Why it exists: the rig's RGB-D camera gives the registered depth that turns turntable stops
//! into labelled views; librealsense is the one library that drives RealSense cameras. This
//! module turns its pipeline into the HAL's [`RgbdCamera`]: colour 640×480 RGB8 and depth Z16
//! at 30 Hz, depth registered to colour with librealsense's `align` processing block, frames
//! collected by a background thread into a bounded ring (about 3 s) that
//! [`RgbdCamera::poll_frames`] drains.
//!
//! Which cameras (see `firmware-notes/cameras.md`): realsense-rust 1.3 binds librealsense
//! ≥ 2.54, which drives the D400 series; the SR300 the thesis used was dropped after
//! librealsense 2.50, so an SR300 needs librealsense ≤ 2.50 and realsense-sys's
//! `buildtime-bindgen` feature to regenerate the bindings against it. librealsense2 is not in
//! Debian: CI only type-checks this module (feature `realsense-docs-only`).
//!
//! Time stamps:
//! - `device_time_ns`: the camera's own clock, from frame metadata (`SensorTimestamp`, the
//!   middle of the exposure, else `FrameTimestamp`, microseconds), else from the frame time
//!   stamp when its domain is the hardware clock (milliseconds).
//! - `host_time_ns`: librealsense's global time (the device clock mapped onto the host's
//!   system clock, which the backend switches on where a sensor offers it), moved onto the
//!   backend's [`Clock`]. A frame stamped in the hardware-clock domain only (global time
//!   unavailable) gets its arrival time instead (`TimeOfArrival` metadata, else the moment the
//!   thread received it), which is later than the exposure by the transfer latency.

use crate::clock::{Clock, SystemClock, TimeNs};
use crate::device::{DeviceInfo, RgbdCamera};
use crate::error::{HalError, Result};
use crate::frame::{DepthImage, RgbdFrame};
use crate::geometry::{Distortion, Intrinsics};
use image::RgbImage;
use realsense_rust::{
    config::Config,
    context::Context,
    device::Device,
    frame::{ColorFrame, CompositeFrame, DepthFrame, FrameEx},
    kind::{
        Rs2CameraInfo, Rs2DistortionModel, Rs2Format, Rs2FrameMetadata, Rs2Option, Rs2StreamKind,
        Rs2TimestampDomain,
    },
    pipeline::InactivePipeline,
    processing_blocks::align::Align,
};
use std::collections::{HashSet, VecDeque};
use std::ffi::CString;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// Colour and depth stream width, pixels.
pub const STREAM_WIDTH_PX: usize = 640;
/// Colour and depth stream height, pixels.
pub const STREAM_HEIGHT_PX: usize = 480;
/// Frame rate of both streams, Hz.
pub const STREAM_FPS: usize = 30;
/// Frames the ring keeps for [`RgbdCamera::poll_frames`]: 3 s at 30 Hz.
pub const RING_CAPACITY_FRAMES: usize = 90;
/// How long the background thread waits for a frame set before it checks for a stop request.
const THREAD_WAIT: Duration = Duration::from_millis(500);
/// How long `start` waits for the background thread to report the pipeline running.
const START_TIMEOUT: Duration = Duration::from_secs(10);

/// A bounded queue of frames: the oldest goes when a new one arrives at capacity, as with
/// librealsense's own frame queue.
#[derive(Debug)]
pub struct FrameRing {
    frames: VecDeque<RgbdFrame>,
    capacity: usize,
    /// Frames pushed out unread since the ring was made.
    dropped: u64,
}

impl FrameRing {
    /// An empty ring holding at most `capacity` frames (at least one).
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        FrameRing {
            frames: VecDeque::with_capacity(capacity),
            capacity,
            dropped: 0,
        }
    }

    /// Adds a frame, dropping the oldest when full.
    pub fn push(&mut self, frame: RgbdFrame) {
        if self.frames.len() == self.capacity {
            self.frames.pop_front();
            self.dropped += 1;
        }
        self.frames.push_back(frame);
    }

    /// Takes every frame, oldest first.
    pub fn drain(&mut self) -> Vec<RgbdFrame> {
        self.frames.drain(..).collect()
    }

    /// Takes the oldest frame.
    pub fn pop(&mut self) -> Option<RgbdFrame> {
        self.frames.pop_front()
    }

    /// Frames queued now.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether no frame is queued.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Frames pushed out unread so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Drops every queued frame (not counted as dropped).
    pub fn clear(&mut self) {
        self.frames.clear();
    }
}

/// What the background thread shares with the camera handle.
#[derive(Debug)]
struct Shared {
    ring: Mutex<FrameRing>,
    arrived: Condvar,
    stop: AtomicBool,
    /// Why the thread stopped on its own, if it did.
    failure: Mutex<Option<String>>,
}

impl Shared {
    fn ring(&self) -> MutexGuard<'_, FrameRing> {
        // A panic while holding the lock leaves a consistent ring: keep using it.
        self.ring.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// An RGB-D camera streaming through librealsense2.
pub struct RealsenseCamera {
    /// `realsense:<serial>`, how the camera is named in errors.
    uri: String,
    serial: String,
    model: String,
    firmware: Option<String>,
    intrinsics: Intrinsics,
    depth_scale_m: f64,
    clock: Arc<dyn Clock>,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for RealsenseCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RealsenseCamera")
            .field("uri", &self.uri)
            .field("model", &self.model)
            .field("streaming", &self.thread.is_some())
            .finish_non_exhaustive()
    }
}

fn device_error(device: &str, command: &str, reason: impl std::fmt::Display) -> HalError {
    HalError::DeviceError {
        device: device.to_string(),
        command: command.to_string(),
        reason: reason.to_string(),
    }
}

fn info_string(device: &Device, what: Rs2CameraInfo) -> Option<String> {
    device
        .info(what)
        .map(|s| s.to_string_lossy().into_owned())
        .filter(|s| !s.is_empty())
}

fn new_context(device: &str) -> Result<Context> {
    Context::new().map_err(|e| device_error(device, "create librealsense context", e))
}

/// Lists the RealSense cameras librealsense sees (`uri` = `realsense:<serial>`).
pub fn list_devices() -> Result<Vec<DeviceInfo>> {
    let context = new_context("realsense:auto")?;
    Ok(context
        .query_devices(HashSet::new())
        .iter()
        .filter_map(|d| {
            let serial = info_string(d, Rs2CameraInfo::SerialNumber)?;
            Some(DeviceInfo {
                uri: format!("realsense:{serial}"),
                model: info_string(d, Rs2CameraInfo::Name)
                    .unwrap_or_else(|| "Intel RealSense".into()),
                serial: Some(serial),
                firmware: info_string(d, Rs2CameraInfo::FirmwareVersion),
            })
        })
        .collect())
}

/// The pipeline configuration: colour RGB8 and depth Z16, 640×480 at 30 Hz, from one camera.
fn stream_config(uri: &str, serial: &str) -> Result<Config> {
    let command = "configure streams";
    let c_serial = CString::new(serial)
        .map_err(|_| HalError::invalid("realsense serial", "contains a NUL byte"))?;
    let mut config = Config::new();
    config
        .enable_device_from_serial(&c_serial)
        .map_err(|e| device_error(uri, command, e))?
        .enable_stream(
            Rs2StreamKind::Color,
            None,
            STREAM_WIDTH_PX,
            STREAM_HEIGHT_PX,
            Rs2Format::Rgb8,
            STREAM_FPS,
        )
        .map_err(|e| device_error(uri, command, e))?
        .enable_stream(
            Rs2StreamKind::Depth,
            None,
            STREAM_WIDTH_PX,
            STREAM_HEIGHT_PX,
            Rs2Format::Z16,
            STREAM_FPS,
        )
        .map_err(|e| device_error(uri, command, e))?;
    Ok(config)
}

/// Converts librealsense intrinsics (principal point with pixel centres at integers) into the
/// HAL's (pixel centres at `i + 0.5`). Brown–Conrady coefficients are `[k1, k2, p1, p2, k3]`
/// in both; librealsense's "modified" and "inverse" Brown–Conrady variants are taken as plain
/// Brown–Conrady (exact for the zero coefficients D400 colour streams report; an
/// approximation otherwise, which the calibration refines). Other models give no distortion.
#[allow(clippy::too_many_arguments)]
pub fn intrinsics_from_librealsense(
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
    ppx: f64,
    ppy: f64,
    brown_conrady: bool,
    coeffs: [f32; 5],
) -> Intrinsics {
    let distortion = if brown_conrady {
        Distortion {
            k1: f64::from(coeffs[0]),
            k2: f64::from(coeffs[1]),
            p1: f64::from(coeffs[2]),
            p2: f64::from(coeffs[3]),
            k3: f64::from(coeffs[4]),
        }
    } else {
        Distortion::default()
    };
    Intrinsics {
        width,
        height,
        fx,
        fy,
        cx: ppx + 0.5,
        cy: ppy + 0.5,
        distortion,
    }
}

/// Copies tightly packed RGB8 rows out of a buffer with `stride` bytes per row; `None` when
/// the buffer is too small for `width × height`.
pub fn rgb_from_rows(data: &[u8], width: usize, height: usize, stride: usize) -> Option<RgbImage> {
    let row = width.checked_mul(3)?;
    if height == 0
        || stride < row
        || data.len() < stride.checked_mul(height - 1)?.checked_add(row)?
    {
        return None;
    }
    let mut out = Vec::with_capacity(row * height);
    for y in 0..height {
        out.extend_from_slice(&data[y * stride..y * stride + row]);
    }
    RgbImage::from_raw(u32::try_from(width).ok()?, u32::try_from(height).ok()?, out)
}

/// Copies Z16 (little-endian `u16`) rows out of a buffer with `stride` bytes per row; `None`
/// when the buffer is too small for `width × height`.
pub fn depth_from_rows(
    data: &[u8],
    width: usize,
    height: usize,
    stride: usize,
) -> Option<DepthImage> {
    let row = width.checked_mul(2)?;
    if height == 0
        || stride < row
        || data.len() < stride.checked_mul(height - 1)?.checked_add(row)?
    {
        return None;
    }
    let mut out = Vec::with_capacity(width * height);
    for y in 0..height {
        out.extend(
            data[y * stride..y * stride + row]
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]])),
        );
    }
    DepthImage::from_raw(u32::try_from(width).ok()?, u32::try_from(height).ok()?, out)
}

/// Moves a time on the host's system clock (nanoseconds since the Unix epoch) onto `clock`,
/// given both clocks read at (nearly) the same moment.
pub fn system_to_clock_ns(system_ns: i64, clock_now_ns: TimeNs, system_now_ns: i64) -> TimeNs {
    clock_now_ns + (system_ns - system_now_ns)
}

fn system_now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// The bytes of a frame's pixel buffer.
fn frame_bytes<K>(frame: &realsense_rust::frame::ImageFrame<K>) -> &[u8] {
    // SAFETY: librealsense owns a buffer of `get_data_size()` bytes for as long as the frame
    // lives; the slice borrows the frame, so it cannot outlive it.
    unsafe {
        std::slice::from_raw_parts(
            (frame.get_data() as *const std::os::raw::c_void).cast::<u8>(),
            frame.get_data_size(),
        )
    }
}

/// Device and host time of a frame (see the module doc).
fn frame_times(frame: &impl FrameEx, clock: &dyn Clock) -> (TimeNs, TimeNs) {
    let clock_now = clock.now_ns();
    let system_now = system_now_ns();
    let stamp_ms = frame.timestamp();
    let ms_to_ns = |ms: f64| (ms * 1e6).round() as i64;
    let device_ns = frame
        .metadata(Rs2FrameMetadata::SensorTimestamp)
        .or_else(|| frame.metadata(Rs2FrameMetadata::FrameTimestamp))
        .map(|us| us.saturating_mul(1000))
        .unwrap_or_else(|| ms_to_ns(stamp_ms));
    let host_ns = match frame.timestamp_domain() {
        Rs2TimestampDomain::GlobalTime | Rs2TimestampDomain::SystemTime => {
            system_to_clock_ns(ms_to_ns(stamp_ms), clock_now, system_now)
        }
        Rs2TimestampDomain::HardwareClock => {
            match frame.metadata(Rs2FrameMetadata::TimeOfArrival) {
                Some(arrival_ms) => {
                    system_to_clock_ns(arrival_ms.saturating_mul(1_000_000), clock_now, system_now)
                }
                None => clock_now,
            }
        }
    };
    (device_ns, host_ns)
}

/// Builds an [`RgbdFrame`] from an aligned frame set; `Err` says what is missing.
fn rgbd_from_frames(
    frames: &CompositeFrame,
    intrinsics: Intrinsics,
    depth_scale_m: f64,
    clock: &dyn Clock,
) -> std::result::Result<RgbdFrame, String> {
    let colour = frames
        .frames_of_type::<ColorFrame>()
        .into_iter()
        .next()
        .ok_or("frame set without a colour frame")?;
    let depth = frames
        .frames_of_type::<DepthFrame>()
        .into_iter()
        .next()
        .ok_or("frame set without a depth frame")?;
    let formats = (
        colour.stream_profile().format(),
        depth.stream_profile().format(),
    );
    if formats != (Rs2Format::Rgb8, Rs2Format::Z16) {
        return Err(format!("frame formats are {formats:?}, not (Rgb8, Z16)"));
    }
    if (colour.width(), colour.height()) != (depth.width(), depth.height()) {
        return Err(format!(
            "aligned depth is {}×{}, colour {}×{}",
            depth.width(),
            depth.height(),
            colour.width(),
            colour.height()
        ));
    }
    let colour_image = rgb_from_rows(
        frame_bytes(&colour),
        colour.width(),
        colour.height(),
        colour.stride(),
    )
    .ok_or("colour buffer smaller than its size says")?;
    let depth_image = depth_from_rows(
        frame_bytes(&depth),
        depth.width(),
        depth.height(),
        depth.stride(),
    )
    .ok_or("depth buffer smaller than its size says")?;
    let (device_time_ns, host_time_ns) = frame_times(&colour, clock);
    Ok(RgbdFrame {
        frame_number: colour.frame_number(),
        colour: colour_image,
        depth: depth_image,
        depth_scale_m,
        intrinsics,
        device_time_ns,
        host_time_ns,
        truth: None,
    })
}

impl RealsenseCamera {
    /// Opens a camera: `None` the first librealsense lists, `Some(serial)` that one.
    ///
    /// Reads the colour intrinsics (by resolving the stream configuration, without streaming)
    /// and the depth scale from the depth sensor. Errors: no such camera →
    /// [`HalError::NotFound`] naming the serial number and the cameras seen; a camera that
    /// cannot stream 640×480 colour + depth at 30 Hz → [`HalError::DeviceError`].
    pub fn open(serial: Option<&str>) -> Result<Self> {
        let wanted = format!("realsense:{}", serial.unwrap_or("auto"));
        let context = new_context(&wanted)?;
        let devices = context.query_devices(HashSet::new());
        let serials: Vec<String> = devices
            .iter()
            .map(|d| info_string(d, Rs2CameraInfo::SerialNumber).unwrap_or_default())
            .collect();
        let index = match serial {
            Some(s) => serials.iter().position(|d| d == s),
            None => (!devices.is_empty()).then_some(0),
        };
        let Some(index) = index else {
            return Err(HalError::NotFound {
                device: wanted,
                reason: if serials.is_empty() {
                    "librealsense sees no camera (plugged into USB 3, udev rules installed?)".into()
                } else {
                    format!("librealsense sees only the cameras {}", serials.join(", "))
                },
            });
        };
        let device = &devices[index];
        let serial = serials[index].clone();
        let uri = format!("realsense:{serial}");
        let model =
            info_string(device, Rs2CameraInfo::Name).unwrap_or_else(|| "Intel RealSense".into());
        let firmware = info_string(device, Rs2CameraInfo::FirmwareVersion);

        // Only the depth sensor has depth units.
        let depth_scale_m = device
            .sensors()
            .iter()
            .find_map(|s| s.get_option(Rs2Option::DepthUnits))
            .map(f64::from)
            .filter(|u| u.is_finite() && *u > 0.0)
            .ok_or_else(|| {
                device_error(&uri, "read depth units", "no sensor reports depth units")
            })?;

        let pipeline = InactivePipeline::try_from(&context)
            .map_err(|e| device_error(&uri, "create pipeline", e))?;
        let config = stream_config(&uri, &serial)?;
        let profile = pipeline.resolve(&config).ok_or_else(|| {
            device_error(
                &uri,
                "configure streams",
                format!(
                    "{model} cannot stream colour RGB8 and depth Z16 at \
                     {STREAM_WIDTH_PX}×{STREAM_HEIGHT_PX}, {STREAM_FPS} Hz"
                ),
            )
        })?;
        let colour = profile
            .streams()
            .iter()
            .find(|s| s.kind() == Rs2StreamKind::Color)
            .ok_or_else(|| {
                device_error(
                    &uri,
                    "configure streams",
                    "the resolved profile has no colour stream",
                )
            })?;
        let k = colour
            .intrinsics()
            .map_err(|e| device_error(&uri, "read colour intrinsics", e))?;
        let d = k.distortion();
        let brown_conrady = matches!(
            d.model,
            Rs2DistortionModel::BrownConrady
                | Rs2DistortionModel::BrownConradyModified
                | Rs2DistortionModel::BrownConradyInverse
        );
        let intrinsics = intrinsics_from_librealsense(
            u32::try_from(k.width()).unwrap_or(u32::MAX),
            u32::try_from(k.height()).unwrap_or(u32::MAX),
            f64::from(k.fx()),
            f64::from(k.fy()),
            f64::from(k.ppx()),
            f64::from(k.ppy()),
            brown_conrady,
            d.coeffs,
        );

        Ok(RealsenseCamera {
            uri,
            serial,
            model,
            firmware,
            intrinsics,
            depth_scale_m,
            clock: Arc::new(SystemClock::new()),
            shared: Arc::new(Shared {
                ring: Mutex::new(FrameRing::new(RING_CAPACITY_FRAMES)),
                arrived: Condvar::new(),
                stop: AtomicBool::new(false),
                failure: Mutex::new(None),
            }),
            thread: None,
        })
    }

    /// Uses `clock` for host times (share the capture session's clock). Call before `start`.
    pub fn with_clock(mut self, clock: Arc<dyn Clock>) -> Self {
        self.clock = clock;
        self
    }

    /// Frames the ring dropped because nobody polled in time.
    pub fn dropped_frames(&self) -> u64 {
        self.shared.ring().dropped()
    }

    fn not_streaming(&self, command: &str) -> HalError {
        let failure = self
            .shared
            .failure
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        device_error(
            &self.uri,
            command,
            failure.unwrap_or_else(|| "the stream is not started".into()),
        )
    }

    fn check_streaming(&self, command: &str) -> Result<()> {
        match &self.thread {
            Some(t) if !t.is_finished() => Ok(()),
            _ => Err(self.not_streaming(command)),
        }
    }
}

/// The background thread: owns context, pipeline and align block (librealsense objects stay on
/// the thread that made them), reports start-up through `ready`, then fills the ring.
fn stream_thread(
    uri: String,
    serial: String,
    intrinsics: Intrinsics,
    depth_scale_m: f64,
    clock: Arc<dyn Clock>,
    shared: Arc<Shared>,
    ready: mpsc::SyncSender<Result<()>>,
) {
    let started = (|| -> Result<_> {
        let context = new_context(&uri)?;
        // Global time maps the device clock onto the host's; switch it on where offered.
        for device in context.query_devices(HashSet::new()) {
            if info_string(&device, Rs2CameraInfo::SerialNumber).as_deref() == Some(serial.as_str())
            {
                for mut sensor in device.sensors() {
                    if sensor.supports_option(Rs2Option::GlobalTimeEnabled)
                        && !sensor.is_option_read_only(Rs2Option::GlobalTimeEnabled)
                    {
                        if let Err(e) = sensor.set_option(Rs2Option::GlobalTimeEnabled, 1.0) {
                            tracing::warn!("{uri}: could not enable global time: {e}");
                        }
                    }
                }
            }
        }
        let pipeline = InactivePipeline::try_from(&context)
            .map_err(|e| device_error(&uri, "create pipeline", e))?;
        let config = stream_config(&uri, &serial)?;
        let active = pipeline
            .start(Some(config))
            .map_err(|e| device_error(&uri, "start streaming", e))?;
        let align = Align::new(Rs2StreamKind::Color, 2)
            .map_err(|e| device_error(&uri, "create align block", e))?;
        Ok((context, active, align))
    })();
    let (_context, mut pipeline, mut align) = match started {
        Ok(parts) => {
            let _ = ready.send(Ok(()));
            parts
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    let mut failure = None;
    while !shared.stop.load(Ordering::SeqCst) {
        let frames = match pipeline.wait(Some(THREAD_WAIT)) {
            Ok(frames) => frames,
            Err(realsense_rust::pipeline::FrameWaitError::DidTimeoutBeforeFrameArrival) => continue,
            Err(e) => {
                failure = Some(format!("streaming stopped: {e}"));
                break;
            }
        };
        if let Err(e) = align.queue(frames) {
            failure = Some(format!("align block refused a frame set: {e}"));
            break;
        }
        let aligned = match align.wait(THREAD_WAIT) {
            Ok(aligned) => aligned,
            Err(e) => {
                tracing::warn!("{uri}: no aligned frame set: {e}");
                continue;
            }
        };
        match rgbd_from_frames(&aligned, intrinsics, depth_scale_m, clock.as_ref()) {
            Ok(frame) => {
                shared.ring().push(frame);
                shared.arrived.notify_all();
            }
            Err(reason) => tracing::warn!("{uri}: skipping a frame set: {reason}"),
        }
    }
    if let Some(f) = failure {
        tracing::error!("{uri}: {f}");
        *shared.failure.lock().unwrap_or_else(|e| e.into_inner()) = Some(f);
        shared.arrived.notify_all();
    }
    let _ = pipeline.stop();
}

impl RgbdCamera for RealsenseCamera {
    fn info(&self) -> DeviceInfo {
        DeviceInfo {
            uri: self.uri.clone(),
            model: self.model.clone(),
            serial: Some(self.serial.clone()),
            firmware: self.firmware.clone(),
        }
    }

    fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    fn depth_scale_m(&self) -> f64 {
        self.depth_scale_m
    }

    fn start(&mut self) -> Result<()> {
        if self.thread.as_ref().is_some_and(|t| !t.is_finished()) {
            return Ok(());
        }
        self.stop()?;
        self.shared.stop.store(false, Ordering::SeqCst);
        *self
            .shared
            .failure
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = None;
        self.shared.ring().clear();
        let (ready_tx, ready_rx) = mpsc::sync_channel(1);
        let (uri, serial, intrinsics, depth_scale_m, clock, shared) = (
            self.uri.clone(),
            self.serial.clone(),
            self.intrinsics,
            self.depth_scale_m,
            self.clock.clone(),
            self.shared.clone(),
        );
        let thread = std::thread::Builder::new()
            .name(format!("realsense-{}", self.serial))
            .spawn(move || {
                stream_thread(
                    uri,
                    serial,
                    intrinsics,
                    depth_scale_m,
                    clock,
                    shared,
                    ready_tx,
                )
            })
            .map_err(|e| HalError::DeviceIo {
                device: self.uri.clone(),
                source: e,
            })?;
        self.thread = Some(thread);
        match ready_rx.recv_timeout(START_TIMEOUT) {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => {
                self.stop()?;
                Err(e)
            }
            Err(_) => {
                self.stop()?;
                Err(HalError::Timeout {
                    device: self.uri.clone(),
                    command: "start streaming".into(),
                    timeout_ms: START_TIMEOUT.as_millis() as u64,
                    attempts: 1,
                })
            }
        }
    }

    fn stop(&mut self) -> Result<()> {
        if let Some(thread) = self.thread.take() {
            self.shared.stop.store(true, Ordering::SeqCst);
            if thread.join().is_err() {
                return Err(device_error(
                    &self.uri,
                    "stop streaming",
                    "the streaming thread panicked",
                ));
            }
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        self.check_streaming("flush frames")?;
        self.shared.ring().clear();
        Ok(())
    }

    fn poll_frames(&mut self) -> Result<Vec<RgbdFrame>> {
        self.check_streaming("read frames")?;
        Ok(self.shared.ring().drain())
    }

    fn wait_frame(&mut self, timeout: Duration) -> Result<RgbdFrame> {
        self.check_streaming("wait for frame")?;
        let deadline = std::time::Instant::now() + timeout;
        let mut ring = self.shared.ring();
        loop {
            if let Some(frame) = ring.pop() {
                return Ok(frame);
            }
            let now = std::time::Instant::now();
            if now >= deadline {
                return Err(HalError::Timeout {
                    device: self.uri.clone(),
                    command: "wait for frame".into(),
                    timeout_ms: timeout.as_millis() as u64,
                    attempts: 1,
                });
            }
            ring = self
                .shared
                .arrived
                .wait_timeout(ring, deadline - now)
                .map(|(guard, _)| guard)
                .unwrap_or_else(|e| e.into_inner().0);
            if self
                .shared
                .failure
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .is_some()
                && ring.is_empty()
            {
                drop(ring);
                return Err(self.not_streaming("wait for frame"));
            }
        }
    }
}

impl Drop for RealsenseCamera {
    fn drop(&mut self) {
        if let Err(e) = self.stop() {
            tracing::warn!("{e}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(n: u64) -> RgbdFrame {
        RgbdFrame {
            frame_number: n,
            colour: RgbImage::new(2, 2),
            depth: DepthImage::new(2, 2),
            depth_scale_m: 0.001,
            intrinsics: intrinsics_from_librealsense(2, 2, 1.0, 1.0, 0.5, 0.5, false, [0.0; 5]),
            device_time_ns: n as i64,
            host_time_ns: n as i64,
            truth: None,
        }
    }

    #[test]
    fn ring_keeps_the_newest_frames() {
        let mut ring = FrameRing::new(3);
        for n in 0..5 {
            ring.push(frame(n));
        }
        assert_eq!(ring.dropped(), 2);
        let numbers: Vec<u64> = ring.drain().iter().map(|f| f.frame_number).collect();
        assert_eq!(numbers, vec![2, 3, 4]);
        assert!(ring.is_empty());
    }

    #[test]
    fn rows_are_copied_without_padding() {
        // 2×2 RGB with 2 bytes of padding per row.
        let data = [1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12];
        let img = rgb_from_rows(&data, 2, 2, 8).unwrap();
        assert_eq!(img.into_raw(), vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
        assert!(rgb_from_rows(&data[..13], 2, 2, 8).is_none());
        let depth = [0x01, 0x02, 0xff, 0xff, 0, 0, 0x10, 0x00, 0x00, 0x10];
        let d = depth_from_rows(&depth, 2, 2, 6).unwrap();
        assert_eq!(d.into_raw(), vec![0x0201, 0xffff, 0x0010, 0x1000]);
    }

    #[test]
    fn principal_point_moves_to_pixel_corner_origin() {
        let k = intrinsics_from_librealsense(
            640,
            480,
            615.0,
            616.0,
            319.5,
            239.5,
            true,
            [0.1, -0.2, 0.0, 0.0, 0.05],
        );
        assert_eq!((k.cx, k.cy), (320.0, 240.0));
        assert!((k.distortion.k1 - 0.1).abs() < 1e-7 && (k.distortion.k3 - 0.05).abs() < 1e-7);
        assert_eq!(system_to_clock_ns(1_500, 100, 1_000), 600);
    }
}
