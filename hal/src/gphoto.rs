//! The DSLR backend: a still camera (the rig's Nikon D3400) through libgphoto2, with the
//! [gphoto2](https://docs.rs/gphoto2/3.4) crate (cargo feature `gphoto2`).
//!
//! Why it exists: the DSLR gives the high-resolution stills the training set is made of, and
//! libgphoto2 is the one maintained library that drives Nikons over USB (PTP). This module turns
//! its model (a camera, a port, config widgets, files in folders) into the HAL's
//! [`StillCamera`]: trigger, download into memory, stamp with the host clock, read the
//! camera's own exposure time from EXIF.
//!
//! What to know about tethered Nikons (see `firmware-notes/cameras.md`):
//! - Nikons capture into internal RAM by default ([`CaptureTarget::Ram`]); every shot must be
//!   downloaded (and is then deleted) before the next. [`CaptureTarget::Card`] keeps a copy on
//!   the memory card.
//! - A tethered shot takes about 1–2 s (trigger, autofocus, exposure, transfer): the DSLR sets
//!   the rig's pace.
//! - EXIF `DateTimeOriginal` has whole seconds; `SubSecTimeOriginal` adds digits where the
//!   camera writes them. It is the camera's own wall clock (no time zone unless
//!   `OffsetTimeOriginal` is set), so [`StillFrame::device_time_ns`] is only comparable with
//!   other times from the same camera; timestamp matching uses [`StillFrame::host_time_ns`].
//!
//! Every libgphoto2 call runs on the gphoto2 crate's worker thread; this module blocks on it
//! with `Task::try_wait`, so a call here blocks for the whole camera operation.
//!
//! Without a camera, libgphoto2's "Directory Browse" driver (`disk:/some/folder`) serves the
//! files of a folder (listing, download; no capture, no config), and a libgphoto2 built with
//! its virtual USB camera (`.ci/gphoto2-vusb.sh`) presents a capturing "Nikon DSC D750".

use crate::clock::{Clock, SystemClock, TimeNs};
use crate::device::{CaptureTarget, DeviceInfo, StillCamera};
use crate::error::{HalError, Result};
use crate::frame::StillFrame;
use crate::geometry::{Distortion, Intrinsics};
use gphoto2::error::ErrorKind;
use gphoto2::list::CameraDescriptor;
use gphoto2::widget::{RadioWidget, TextWidget};
use gphoto2::{Camera, Context};
use std::io::Cursor;
use std::path::Path;
use std::sync::Arc;

/// Width of the D3400's sensor (APS-C, DX format), millimetres.
pub const D3400_SENSOR_WIDTH_MM: f64 = 23.5;
/// Height of the D3400's sensor, millimetres (rounded; pixels are square, 3.92 µm).
pub const D3400_SENSOR_HEIGHT_MM: f64 = 15.6;
/// Full resolution of the D3400's JPEGs (large size), pixels.
pub const D3400_FULL_WIDTH_PX: u32 = 6000;
/// Full resolution of the D3400's JPEGs (large size), pixels.
pub const D3400_FULL_HEIGHT_PX: u32 = 4000;
/// Focal length assumed when the JPEG has no EXIF `FocalLength`, millimetres.
pub const DEFAULT_FOCAL_LENGTH_MM: f64 = 35.0;
/// Nominal delay from sending the trigger to the exposure, nanoseconds: 85 ms, the value the
/// simulated D3400 assumes (the middle of the 50–120 ms range it draws its lag from,
/// `firmware-notes/rig.md`). Not measured on the real camera: tethered PTP adds USB latency and
/// autofocus adds more, so measure it on the rig (a flash or an LED seen by both cameras).
pub const NOMINAL_SHUTTER_LAG_NS: TimeNs = 85_000_000;
/// The libgphoto2 config widget that selects where shots are stored.
pub const CAPTURE_TARGET_WIDGET: &str = "capturetarget";
/// libgphoto2's model name of the driver that serves a folder as a camera.
pub const DIRECTORY_BROWSE_MODEL: &str = "Directory Browse";

/// A still camera driven through libgphoto2.
///
/// Opened with [`GphotoCamera::open`]; host times come from its [`Clock`] (a [`SystemClock`]
/// of its own unless [`GphotoCamera::with_clock`] gives the capture session's).
pub struct GphotoCamera {
    camera: Camera,
    /// Kept alive for the camera's lifetime (the camera holds a reference too).
    _context: Context,
    /// `gphoto2:<port>`, how this camera is named in errors.
    uri: String,
    model: String,
    port: String,
    serial: Option<String>,
    firmware: Option<String>,
    /// Where shots go, if known (read at open where the camera has the widget).
    target: Option<CaptureTarget>,
    clock: Arc<dyn Clock>,
    /// Intrinsics of the last delivered shot (nominal full-resolution ones before any).
    intrinsics: Intrinsics,
}

impl std::fmt::Debug for GphotoCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GphotoCamera")
            .field("uri", &self.uri)
            .field("model", &self.model)
            .field("target", &self.target)
            .finish_non_exhaustive()
    }
}

/// Waits for a gphoto2 task and maps its error to a [`HalError`] naming the device.
fn wait<T: Send + 'static>(
    task: gphoto2::task::Task<gphoto2::Result<T>>,
    device: &str,
    command: &str,
) -> Result<T> {
    match task.try_wait() {
        Ok(result) => result.map_err(|e| map_error(e, device, command)),
        Err(_) => Err(HalError::DeviceError {
            device: device.to_string(),
            command: command.to_string(),
            reason: "the gphoto2 worker thread stopped before answering".into(),
        }),
    }
}

/// Maps a libgphoto2 error: "no such camera or port" becomes [`HalError::NotFound`], anything
/// else [`HalError::DeviceError`] with libgphoto2's message.
fn map_error(e: gphoto2::Error, device: &str, command: &str) -> HalError {
    match e.kind() {
        ErrorKind::IoUsbFind | ErrorKind::UnknownPort | ErrorKind::ModelNotFound => {
            HalError::NotFound {
                device: device.to_string(),
                reason: format!("libgphoto2 ({command}): {e}"),
            }
        }
        ErrorKind::IoUsbClaim | ErrorKind::IoLock => HalError::DeviceError {
            device: device.to_string(),
            command: command.to_string(),
            reason: format!(
                "{e} (another program holds the camera: a desktop's gvfs-gphoto2-volume-monitor, \
                 another gphoto2; close it or unmount the camera)"
            ),
        },
        _ => HalError::DeviceError {
            device: device.to_string(),
            command: command.to_string(),
            reason: e.to_string(),
        },
    }
}

fn new_context(device: &str) -> Result<Context> {
    Context::new().map_err(|e| map_error(e, device, "create libgphoto2 context"))
}

/// Cameras libgphoto2's autodetection sees, as (model, port), in its order.
fn autodetect(context: &Context, device: &str) -> Result<Vec<CameraDescriptor>> {
    Ok(wait(context.list_cameras(), device, "autodetect")?.collect())
}

/// Lists the cameras libgphoto2 autodetects (USB, and the virtual camera where built in).
///
/// `uri` is `gphoto2:<port>`, `model` libgphoto2's model name, `serial` the port (the serial
/// number is only read when a camera is opened). An empty list is not an error.
pub fn list_cameras() -> Result<Vec<DeviceInfo>> {
    let device = "gphoto2:auto";
    let context = new_context(device)?;
    Ok(autodetect(&context, device)?
        .into_iter()
        .map(|d| DeviceInfo {
            uri: format!("gphoto2:{}", d.port),
            model: d.model,
            serial: Some(d.port),
            firmware: None,
        })
        .collect())
}

/// Nominal intrinsics of a D3400 shot of `width × height` pixels with a lens at
/// `focal_length_mm`: square pixels (the sensor width over the image width), principal point
/// at the image centre, no distortion. The calibration refines them.
pub fn nominal_intrinsics(width: u32, height: u32, focal_length_mm: f64) -> Intrinsics {
    let pixel_pitch_mm = D3400_SENSOR_WIDTH_MM / f64::from(width.max(1));
    let f_px = focal_length_mm / pixel_pitch_mm;
    Intrinsics {
        width,
        height,
        fx: f_px,
        fy: f_px,
        cx: f64::from(width) / 2.0,
        cy: f64::from(height) / 2.0,
        distortion: Distortion::default(),
    }
}

/// What a JPEG's EXIF says about the shot.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ExifShot {
    /// `DateTimeOriginal` (+ `SubSecTimeOriginal`, − `OffsetTimeOriginal`) as nanoseconds since
    /// 1970-01-01 00:00:00 on the camera's clock; without an offset tag the camera's local
    /// time is read as if it were UTC.
    pub time_ns: Option<TimeNs>,
    /// `FocalLength`, millimetres.
    pub focal_length_mm: Option<f64>,
}

/// Reads [`ExifShot`] from a JPEG. A JPEG without EXIF (or with unreadable EXIF) gives the
/// default (nothing known); this never fails, as EXIF only refines a shot.
pub fn read_exif(jpeg: &[u8]) -> ExifShot {
    let exif = match exif::Reader::new().read_from_container(&mut Cursor::new(jpeg)) {
        Ok(exif) => exif,
        Err(e) => {
            tracing::debug!("no EXIF in the JPEG: {e}");
            return ExifShot::default();
        }
    };
    let ascii = |tag: exif::Tag| -> Option<Vec<u8>> {
        match &exif.get_field(tag, exif::In::PRIMARY)?.value {
            exif::Value::Ascii(values) => values.first().cloned(),
            _ => None,
        }
    };
    let time_ns = ascii(exif::Tag::DateTimeOriginal).and_then(|dto| {
        exif_time_ns(
            &dto,
            ascii(exif::Tag::SubSecTimeOriginal).as_deref(),
            ascii(exif::Tag::OffsetTimeOriginal).as_deref(),
        )
    });
    let focal_length_mm = exif
        .get_field(exif::Tag::FocalLength, exif::In::PRIMARY)
        .and_then(|f| match &f.value {
            exif::Value::Rational(v) => v.first().map(|r| r.to_f64()),
            _ => None,
        })
        .filter(|f| f.is_finite() && *f > 0.0);
    ExifShot {
        time_ns,
        focal_length_mm,
    }
}

/// Converts EXIF `DateTimeOriginal` (`YYYY:MM:DD HH:MM:SS`), optional `SubSecTimeOriginal`
/// (decimal digits of the second) and optional `OffsetTimeOriginal` (`±HH:MM`) into
/// nanoseconds since 1970-01-01 00:00:00 (UTC where an offset is given). `None` for a blank,
/// malformed or out-of-range date; a malformed sub-second or offset is ignored.
pub fn exif_time_ns(
    date_time: &[u8],
    sub_sec: Option<&[u8]>,
    offset: Option<&[u8]>,
) -> Option<TimeNs> {
    let mut dt = exif::DateTime::from_ascii(date_time).ok()?;
    if let Some(s) = sub_sec {
        // Cameras pad SubSecTime with spaces; kamadak-exif wants digits only.
        let digits: Vec<u8> = s
            .iter()
            .copied()
            .filter(|c| *c != b' ' && *c != 0)
            .collect();
        if !digits.is_empty() && dt.parse_subsec(&digits).is_err() {
            tracing::debug!(
                "ignoring malformed SubSecTimeOriginal {:?}",
                String::from_utf8_lossy(s)
            );
        }
    }
    if let Some(o) = offset {
        if dt.parse_offset(o).is_err() {
            tracing::debug!(
                "ignoring malformed OffsetTimeOriginal {:?}",
                String::from_utf8_lossy(o)
            );
        }
    }
    let (month, day) = (u32::from(dt.month), u32::from(dt.day));
    if !(1..=12).contains(&month)
        || day < 1
        || day > days_in_month(i64::from(dt.year), month)
        || dt.hour > 23
        || dt.minute > 59
        || dt.second > 60
    {
        return None;
    }
    // Years 0000–9999 fit in i64 seconds, but nanoseconds only reach 1677–2262: a time
    // outside that range is out of range, never a wrapped or panicking product.
    let days = days_from_civil(i64::from(dt.year), month, day);
    let seconds = days * 86_400
        + i64::from(dt.hour) * 3600
        + i64::from(dt.minute) * 60
        + i64::from(dt.second)
        - i64::from(dt.offset.unwrap_or(0)) * 60;
    let nanos = seconds
        .checked_mul(1_000_000_000)?
        .checked_add(i64::from(dt.nanosecond.unwrap_or(0)));
    if nanos.is_none() {
        tracing::debug!(
            "EXIF time {:?} is outside the range of i64 nanoseconds",
            String::from_utf8_lossy(date_time)
        );
    }
    nanos
}

fn is_leap_year(year: i64) -> bool {
    (year % 4 == 0 && year % 100 != 0) || year % 400 == 0
}

fn days_in_month(year: i64, month: u32) -> u32 {
    match month {
        1 | 3 | 5 | 7 | 8 | 10 | 12 => 31,
        4 | 6 | 9 | 11 => 30,
        2 if is_leap_year(year) => 29,
        2 => 28,
        _ => 0,
    }
}

/// Days from 1970-01-01 to the given proleptic Gregorian date (H. Hinnant's algorithm).
fn days_from_civil(year: i64, month: u32, day: u32) -> i64 {
    let y = if month <= 2 { year - 1 } else { year };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let m = i64::from(month);
    let doy = (153 * (if m > 2 { m - 3 } else { m + 9 }) + 2) / 5 + i64::from(day) - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// Width and height of a JPEG from its header, or why it is not one.
fn jpeg_dimensions(bytes: &[u8]) -> std::result::Result<(u32, u32), String> {
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| e.to_string())?;
    match reader.format() {
        Some(image::ImageFormat::Jpeg) => reader.into_dimensions().map_err(|e| e.to_string()),
        Some(other) => Err(format!("the file is {other:?}, not a JPEG")),
        None => Err("the file is not an image format the HAL knows (JPEG expected)".into()),
    }
}

/// Reads a camera's capture-target choice names: `(ram, card)` as libgphoto2 spells them
/// (`Internal RAM`, `Memory card` for Nikons).
///
/// libgphoto2 may translate the labels (NLS builds follow the locale); its ptp2 driver lists
/// RAM first and the card second, so two unrecognised choices are taken in that order.
fn target_choices(widget: &RadioWidget) -> (Option<String>, Option<String>) {
    let choices: Vec<String> = widget.choices_iter().collect();
    let find = |target: CaptureTarget| {
        choices
            .iter()
            .find(|c| target_from_choice(c) == Some(target))
            .cloned()
    };
    match (find(CaptureTarget::Ram), find(CaptureTarget::Card)) {
        (None, None) if choices.len() == 2 => (Some(choices[0].clone()), Some(choices[1].clone())),
        found => found,
    }
}

fn target_from_choice(choice: &str) -> Option<CaptureTarget> {
    let c = choice.to_ascii_lowercase();
    if c.contains("ram") {
        Some(CaptureTarget::Ram)
    } else if c.contains("card") {
        Some(CaptureTarget::Card)
    } else {
        None
    }
}

impl GphotoCamera {
    /// Opens a camera.
    ///
    /// `None` opens the first camera libgphoto2 autodetects. `Some("usb:001,004")` (any port
    /// autodetection lists) opens the camera on that port. `Some("disk:/path")` opens the
    /// folder `/path` with the "Directory Browse" driver (listing and download only).
    ///
    /// Errors: no camera, no such port or no such folder → [`HalError::NotFound`] naming the
    /// port; libgphoto2 refusing → [`HalError::DeviceError`].
    pub fn open(port: Option<&str>) -> Result<Self> {
        let uri = format!("gphoto2:{}", port.unwrap_or("auto"));
        let context = new_context(&uri)?;
        let descriptor = match port {
            Some(p) if p.starts_with("disk:") => {
                let folder = &p["disk:".len()..];
                if folder.is_empty() || !Path::new(folder).is_dir() {
                    return Err(HalError::NotFound {
                        device: uri,
                        reason: format!("`{folder}` is not a folder (the Directory Browse driver serves a folder)"),
                    });
                }
                CameraDescriptor {
                    model: DIRECTORY_BROWSE_MODEL.to_string(),
                    port: p.to_string(),
                }
            }
            Some(p) => {
                let found = autodetect(&context, &uri)?;
                match found.iter().find(|d| d.port == p) {
                    Some(d) => d.clone(),
                    None => {
                        let seen = if found.is_empty() {
                            "libgphoto2 detects no camera at all".to_string()
                        } else {
                            let list: Vec<String> = found
                                .iter()
                                .map(|d| format!("{} on {}", d.model, d.port))
                                .collect();
                            format!("libgphoto2 detects only: {}", list.join(", "))
                        };
                        return Err(HalError::NotFound {
                            device: uri,
                            reason: format!("no camera on port `{p}`; {seen}"),
                        });
                    }
                }
            }
            None => match autodetect(&context, &uri)?.into_iter().next() {
                Some(d) => d,
                None => {
                    return Err(HalError::NotFound {
                        device: uri,
                        reason: "libgphoto2 autodetects no camera (plugged in, switched on, \
                                 not held by a desktop's file manager?)"
                            .into(),
                    })
                }
            },
        };
        let uri = format!("gphoto2:{}", descriptor.port);
        let camera = wait(context.get_camera(&descriptor), &uri, "open")?;
        // get_camera only chooses driver and port; the first operation connects. Do it here,
        // so a camera that is not there fails at open, not at the first shot.
        wait(camera.fs().list_folders("/"), &uri, "connect (list /)")?;

        let mut cam = GphotoCamera {
            camera,
            _context: context,
            uri,
            model: descriptor.model,
            port: descriptor.port,
            serial: None,
            firmware: None,
            target: None,
            clock: Arc::new(SystemClock::new()),
            intrinsics: nominal_intrinsics(
                D3400_FULL_WIDTH_PX,
                D3400_FULL_HEIGHT_PX,
                DEFAULT_FOCAL_LENGTH_MM,
            ),
        };
        if cam.model != DIRECTORY_BROWSE_MODEL {
            cam.serial = cam.text_config("serialnumber");
            cam.firmware = cam.text_config("deviceversion");
            cam.target = cam.read_capture_target();
        }
        Ok(cam)
    }

    /// Uses `clock` for the host times of shots (share the capture session's clock, so the
    /// DSLR's and the RGB-D camera's host times are on one time line).
    pub fn with_clock(mut self, clock: Arc<dyn Clock>) -> Self {
        self.clock = clock;
        self
    }

    /// The port the camera is on (`usb:001,004`, `disk:/path`).
    pub fn port(&self) -> &str {
        &self.port
    }

    /// Where shots go now, as the camera's `capturetarget` widget reads (`None` for cameras
    /// without it, such as the Directory Browse driver). libgphoto2's ptp2 driver keeps this
    /// setting in its settings file (`~/.gphoto/settings`), so it outlives the process.
    pub fn capture_target(&self) -> Option<CaptureTarget> {
        self.read_capture_target()
    }

    /// A text config value (serial number, firmware), if the camera has it.
    fn text_config(&self, key: &str) -> Option<String> {
        match self.camera.config_key::<TextWidget>(key).try_wait() {
            Ok(Ok(w)) => Some(w.value()).filter(|v| !v.trim().is_empty()),
            _ => None,
        }
    }

    fn read_capture_target(&self) -> Option<CaptureTarget> {
        match self
            .camera
            .config_key::<RadioWidget>(CAPTURE_TARGET_WIDGET)
            .try_wait()
        {
            Ok(Ok(w)) => {
                let choice = w.choice();
                match target_choices(&w) {
                    (Some(ram), _) if ram == choice => Some(CaptureTarget::Ram),
                    (_, Some(card)) if card == choice => Some(CaptureTarget::Card),
                    _ => None,
                }
            }
            _ => None,
        }
    }

    /// Every file on the camera, as absolute paths (`/DCIM/100NIKON/DSC_0001.JPG`), folders
    /// walked depth first in the camera's order.
    pub fn list_files(&self) -> Result<Vec<String>> {
        let mut files = Vec::new();
        let mut folders = vec!["/".to_string()];
        while let Some(folder) = folders.pop() {
            let join = |name: &str| {
                if folder == "/" {
                    format!("/{name}")
                } else {
                    format!("{folder}/{name}")
                }
            };
            let command = format!("list files in {folder}");
            for name in wait(self.camera.fs().list_files(&folder), &self.uri, &command)? {
                files.push(join(&name));
            }
            let command = format!("list folders in {folder}");
            let mut subfolders: Vec<String> =
                wait(self.camera.fs().list_folders(&folder), &self.uri, &command)?
                    .map(|name| join(&name))
                    .collect();
            // Pop visits them in the camera's order.
            subfolders.reverse();
            folders.extend(subfolders);
        }
        Ok(files)
    }

    /// Downloads `folder/name` into memory.
    pub fn download(&self, folder: &str, name: &str) -> Result<Vec<u8>> {
        let command = format!("download {folder}/{name}");
        let file = wait(self.camera.fs().download(folder, name), &self.uri, &command)?;
        let data = wait(file.get_data(&self.camera), &self.uri, &command)?;
        Ok(data.into_vec())
    }

    /// Deletes `folder/name` on the camera.
    pub fn delete(&self, folder: &str, name: &str) -> Result<()> {
        let command = format!("delete {folder}/{name}");
        wait(
            self.camera.fs().delete_file(folder, name),
            &self.uri,
            &command,
        )
    }
}

impl StillCamera for GphotoCamera {
    fn info(&self) -> DeviceInfo {
        DeviceInfo {
            uri: self.uri.clone(),
            model: self.model.clone(),
            serial: self.serial.clone().or_else(|| Some(self.port.clone())),
            firmware: self.firmware.clone(),
        }
    }

    fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    fn set_capture_target(&mut self, target: CaptureTarget) -> Result<()> {
        let command = format!("set {CAPTURE_TARGET_WIDGET}");
        let widget = match self
            .camera
            .config_key::<RadioWidget>(CAPTURE_TARGET_WIDGET)
            .try_wait()
        {
            Ok(Ok(w)) => w,
            Ok(Err(e)) => {
                return Err(HalError::DeviceError {
                    device: self.uri.clone(),
                    command,
                    reason: format!(
                    "camera `{}` has no `{CAPTURE_TARGET_WIDGET}` config widget (libgphoto2: {e})",
                    self.model
                ),
                })
            }
            Err(_) => {
                return Err(HalError::DeviceError {
                    device: self.uri.clone(),
                    command,
                    reason: "the gphoto2 worker thread stopped before answering".into(),
                })
            }
        };
        let (ram, card) = target_choices(&widget);
        let choice = match target {
            CaptureTarget::Ram => ram,
            CaptureTarget::Card => card,
        };
        let Some(choice) = choice else {
            let all: Vec<String> = widget.choices_iter().collect();
            return Err(HalError::DeviceError {
                device: self.uri.clone(),
                command,
                reason: format!(
                    "camera `{}` offers no {target:?} choice for `{CAPTURE_TARGET_WIDGET}` (choices: {})",
                    self.model,
                    all.join(", ")
                ),
            });
        };
        widget
            .set_choice(&choice)
            .map_err(|e| map_error(e, &self.uri, &command))?;
        wait(self.camera.set_config(&widget), &self.uri, &command)?;
        self.target = Some(target);
        Ok(())
    }

    fn capture(&mut self) -> Result<StillFrame> {
        let host_trigger_ns = self.clock.now_ns();
        let path = wait(self.camera.capture_image(), &self.uri, "capture")?;
        let (folder, name) = (path.folder().into_owned(), path.name().into_owned());
        let jpeg = self.download(&folder, &name)?;
        let host_downloaded_ns = self.clock.now_ns();
        // A shot in RAM blocks the next one until it is gone; a shot on the card stays.
        if self.target == Some(CaptureTarget::Ram) {
            self.delete(&folder, &name)?;
        }
        let (width, height) = jpeg_dimensions(&jpeg).map_err(|reason| HalError::DeviceError {
            device: self.uri.clone(),
            command: format!("capture ({folder}/{name})"),
            reason: format!("{reason}; set the camera's image quality to JPEG"),
        })?;
        let exif = read_exif(&jpeg);
        let intrinsics = nominal_intrinsics(
            width,
            height,
            exif.focal_length_mm.unwrap_or(DEFAULT_FOCAL_LENGTH_MM),
        );
        self.intrinsics = intrinsics;
        Ok(StillFrame {
            jpeg,
            file_name: name,
            width,
            height,
            intrinsics,
            device_time_ns: exif.time_ns,
            host_trigger_ns,
            host_downloaded_ns,
            host_time_ns: host_trigger_ns + NOMINAL_SHUTTER_LAG_NS,
            truth: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn exif_time_of_known_dates() {
        assert_eq!(exif_time_ns(b"1970:01:01 00:00:00", None, None), Some(0));
        // 2017-05-04 13:14:15 UTC = 1493903655 s.
        assert_eq!(
            exif_time_ns(b"2017:05:04 13:14:15", Some(b"25"), None),
            Some(1_493_903_655_250_000_000)
        );
        // The same local time at +02:00 is two hours earlier in UTC.
        assert_eq!(
            exif_time_ns(b"2017:05:04 13:14:15", None, Some(b"+02:00")),
            Some(1_493_903_655_000_000_000 - 7_200_000_000_000)
        );
        // Space padding in SubSecTime (as cameras write it) is ignored.
        assert_eq!(
            exif_time_ns(b"2000:02:29 23:59:59", Some(b"5  "), None),
            Some(951_868_799_500_000_000)
        );
    }

    #[test]
    fn bad_exif_times_are_none() {
        for bad in [
            &b"    :  :     :  :  "[..],
            b"2017:13:01 00:00:00",
            b"2017:02:29 00:00:00",
            b"2017:04:31 00:00:00",
            b"2017:05:04 24:00:00",
            b"garbage",
        ] {
            assert_eq!(
                exif_time_ns(bad, None, None),
                None,
                "{}",
                String::from_utf8_lossy(bad)
            );
        }
    }

    #[test]
    fn exif_years_outside_i64_nanoseconds_are_none() {
        // i64 nanoseconds since 1970 span 1677-09-21 00:12:43.145224192 to
        // 2262-04-11 23:47:16.854775807; EXIF years go from 0000 to 9999.
        for bad in [
            &b"9999:12:31 23:59:59"[..],
            b"2262:04:12 00:00:00",
            b"2263:01:01 00:00:00",
            b"0000:01:01 00:00:00",
            b"1677:09:21 00:12:43",
            b"1000:06:15 12:00:00",
        ] {
            assert_eq!(
                exif_time_ns(bad, Some(b"999999999"), None),
                None,
                "{}",
                String::from_utf8_lossy(bad)
            );
        }
        // The last whole second that fits, with and without sub-seconds.
        assert_eq!(
            exif_time_ns(b"2262:04:11 23:47:16", None, None),
            Some(9_223_372_036_000_000_000)
        );
        assert_eq!(
            exif_time_ns(b"2262:04:11 23:47:16", Some(b"854775807"), None),
            Some(i64::MAX)
        );
        assert_eq!(
            exif_time_ns(b"2262:04:11 23:47:16", Some(b"854775808"), None),
            None
        );
        // The first whole second after the lower end that fits.
        assert_eq!(
            exif_time_ns(b"1677:09:21 00:12:44", None, None),
            Some(-9_223_372_036_000_000_000)
        );
    }

    #[test]
    fn exif_of_the_shipped_sample_jpeg() {
        // The picture the virtual camera serves (hal/tests/data/vusb/README.md).
        let jpeg = include_bytes!("../tests/data/vusb/DSC_0001.JPG");
        let shot = read_exif(jpeg);
        assert_eq!(shot.time_ns, Some(1_493_903_655_250_000_000));
        assert_eq!(shot.focal_length_mm, Some(18.0));
        assert_eq!(jpeg_dimensions(jpeg), Ok((120, 80)));
        assert_eq!(read_exif(b"no exif here"), ExifShot::default());
    }

    #[test]
    fn nominal_intrinsics_follow_sensor_and_lens() {
        let k = nominal_intrinsics(6000, 4000, 35.0);
        assert!((k.fx - 35.0 * 6000.0 / 23.5).abs() < 1e-9);
        assert_eq!(k.fx, k.fy);
        assert_eq!((k.cx, k.cy), (3000.0, 2000.0));
        // Half the resolution: half the focal length in pixels.
        let h = nominal_intrinsics(3000, 2000, 35.0);
        assert!((h.fx * 2.0 - k.fx).abs() < 1e-9);
    }

    #[test]
    fn jpeg_dimensions_reject_other_files() {
        assert!(jpeg_dimensions(b"not an image").is_err());
        let png = {
            let mut out = Vec::new();
            image::RgbImage::new(4, 3)
                .write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
                .unwrap();
            out
        };
        assert!(jpeg_dimensions(&png).unwrap_err().contains("Png"));
    }

    #[test]
    fn capture_target_choices_are_recognised() {
        assert_eq!(target_from_choice("Internal RAM"), Some(CaptureTarget::Ram));
        assert_eq!(target_from_choice("Memory card"), Some(CaptureTarget::Card));
        assert_eq!(target_from_choice("Unknown value 0002"), None);
    }

    /// Days counted one by one from 1970, the slow and obvious way.
    fn days_by_counting(year: i64, month: u32, day: u32) -> i64 {
        let mut days = 0;
        for y in 1970..year {
            days += if is_leap_year(y) { 366 } else { 365 };
        }
        for m in 1..month {
            days += i64::from(days_in_month(year, m));
        }
        days + i64::from(day) - 1
    }

    proptest! {
        #[test]
        fn exif_time_matches_day_counting(
            year in 1970i64..2200, month in 1u32..=12, day_seed in 0u32..31,
            hour in 0u32..24, minute in 0u32..60, second in 0u32..60, centis in 0u32..100,
        ) {
            let day = 1 + day_seed % days_in_month(year, month);
            let text = format!("{year:04}:{month:02}:{day:02} {hour:02}:{minute:02}:{second:02}");
            let sub = format!("{centis:02}");
            let want = (days_by_counting(year, month, day) * 86_400
                + i64::from(hour * 3600 + minute * 60 + second)) * 1_000_000_000
                + i64::from(centis) * 10_000_000;
            prop_assert_eq!(exif_time_ns(text.as_bytes(), Some(sub.as_bytes()), None), Some(want));
        }
    }
}
