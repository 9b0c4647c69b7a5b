//! The libgphoto2 backend against libgphoto2's own test cameras.
//!
//! - The "Directory Browse" driver (`disk:<folder>`), in every libgphoto2 build: listing and
//!   downloading files; capture and config are refused.
//! - The virtual USB camera (a "Nikon DSC D750" on `usb:001,001`), only in a libgphoto2 built by
//!   `.ci/gphoto2-vusb.sh`: these tests run when `KREISEL_GPHOTO2_VUSB` is set (with that
//!   script's `env.sh` sourced) and print why they skip otherwise.
//!
//! The virtual camera serves `hal/tests/data/vusb/DSC_0001.JPG` and duplicates it on every
//! capture, so a captured file must be byte-for-byte that file, with its EXIF time and focal
//! length.
#![cfg(feature = "gphoto2")]

use kreisel_hal::clock::{Clock, SimClock};
use kreisel_hal::device::{CaptureTarget, StillCamera};
use kreisel_hal::gphoto::{self, GphotoCamera, NOMINAL_SHUTTER_LAG_NS};
use kreisel_hal::HalError;
use rand::{Rng, SeedableRng};
use std::io::Write;
use std::path::Path;
use std::sync::{Mutex, MutexGuard};

const VUSB_PORT: &str = "usb:001,001";
const SAMPLE_JPEG: &[u8] = include_bytes!("data/vusb/DSC_0001.JPG");
/// The sample's EXIF DateTimeOriginal 2017-05-04 13:14:15 + SubSecTimeOriginal 25.
const SAMPLE_TIME_NS: i64 = 1_493_903_655_250_000_000;
const SAMPLE_FOCAL_MM: f64 = 18.0;

/// The virtual camera is one per process (libgphoto2 keeps its file tree in globals):
/// tests using it take turns.
static VUSB: Mutex<()> = Mutex::new(());

/// `Some(guard)` when the vusb tests should run; otherwise prints why not.
fn vusb(test: &str) -> Option<MutexGuard<'static, ()>> {
    if std::env::var_os("KREISEL_GPHOTO2_VUSB").is_none() {
        // Straight to stderr, past the test harness's capture, so the skip shows in CI logs.
        let _ = writeln!(
            std::io::stderr(),
            "skipping {test}: KREISEL_GPHOTO2_VUSB is unset (run `bash .ci/gphoto2-vusb.sh`, \
             source $HOME/.cache/kreisel/libgphoto2-vusb/env.sh, set KREISEL_GPHOTO2_VUSB=1)"
        );
        return None;
    }
    Some(VUSB.lock().unwrap_or_else(|e| e.into_inner()))
}

fn open_vusb() -> GphotoCamera {
    GphotoCamera::open(Some(VUSB_PORT)).expect("the virtual camera opens on usb:001,001")
}

fn split(path: &str) -> (&str, &str) {
    let (folder, name) = path.rsplit_once('/').unwrap();
    (if folder.is_empty() { "/" } else { folder }, name)
}

fn assert_sample_shot(shot: &kreisel_hal::frame::StillFrame) {
    assert_eq!(
        shot.jpeg, SAMPLE_JPEG,
        "the virtual camera duplicates DCIM/100NIKON/DSC_0001.JPG"
    );
    let decoded = image::load_from_memory_with_format(&shot.jpeg, image::ImageFormat::Jpeg)
        .expect("a valid JPEG");
    assert_eq!((decoded.width(), decoded.height()), (120, 80));
    assert_eq!((shot.width, shot.height), (120, 80));
    assert_eq!(shot.device_time_ns, Some(SAMPLE_TIME_NS));
    let k = shot.intrinsics;
    assert_eq!((k.width, k.height), (120, 80));
    assert!(
        (k.fx - SAMPLE_FOCAL_MM * 120.0 / 23.5).abs() < 1e-9,
        "fx {}",
        k.fx
    );
    assert_eq!((k.cx, k.cy), (60.0, 40.0));
    assert!(
        shot.file_name.to_ascii_uppercase().ends_with(".JPG"),
        "{}",
        shot.file_name
    );
    assert!(shot.host_trigger_ns <= shot.host_downloaded_ns);
    assert_eq!(
        shot.host_time_ns,
        shot.host_trigger_ns + NOMINAL_SHUTTER_LAG_NS
    );
    assert!(shot.truth.is_none());
}

#[test]
fn vusb_camera_is_autodetected() {
    let Some(_guard) = vusb("vusb_camera_is_autodetected") else {
        return;
    };
    let cameras = gphoto::list_cameras().unwrap();
    let vusb = cameras
        .iter()
        .find(|c| c.uri == format!("gphoto2:{VUSB_PORT}"))
        .unwrap_or_else(|| panic!("no camera on {VUSB_PORT} among {cameras:?}"));
    assert!(vusb.model.contains("D750"), "{vusb:?}");

    let camera = GphotoCamera::open(None).unwrap();
    let info = camera.info();
    assert_eq!(info.uri, format!("gphoto2:{VUSB_PORT}"));
    assert_eq!(info.model, vusb.model);
    assert_eq!(camera.port(), VUSB_PORT);
}

#[test]
fn vusb_capture_to_card_keeps_the_file() {
    let Some(_guard) = vusb("vusb_capture_to_card_keeps_the_file") else {
        return;
    };
    let clock = SimClock::new(1_000, None);
    let mut camera = open_vusb().with_clock(clock.clone());
    camera.set_capture_target(CaptureTarget::Card).unwrap();
    assert_eq!(camera.capture_target(), Some(CaptureTarget::Card));
    let before = camera.list_files().unwrap();

    let shot = camera.capture().unwrap();
    assert_sample_shot(&shot);
    // The SimClock stands still: every host time is the trigger time (+ the lag).
    assert_eq!(shot.host_trigger_ns, 1_000);
    assert_eq!(shot.host_downloaded_ns, clock.now_ns());
    assert_eq!(camera.intrinsics(), shot.intrinsics);

    let after = camera.list_files().unwrap();
    let new: Vec<&String> = after.iter().filter(|f| !before.contains(f)).collect();
    assert_eq!(new.len(), 1, "one new file on the card: {new:?}");
    let (folder, name) = split(new[0]);
    assert_eq!(name, shot.file_name);
    assert_eq!(camera.download(folder, name).unwrap(), shot.jpeg);
}

#[test]
fn vusb_capture_to_ram_deletes_after_download() {
    let Some(_guard) = vusb("vusb_capture_to_ram_deletes_after_download") else {
        return;
    };
    let mut camera = open_vusb();
    camera.set_capture_target(CaptureTarget::Ram).unwrap();
    assert_eq!(camera.capture_target(), Some(CaptureTarget::Ram));
    let before = camera.list_files().unwrap();
    for _ in 0..2 {
        let shot = camera.capture().unwrap();
        assert_sample_shot(&shot);
    }
    assert_eq!(
        camera.list_files().unwrap(),
        before,
        "shots in RAM are gone after download"
    );
}

#[test]
fn vusb_capture_target_switches_both_ways() {
    let Some(_guard) = vusb("vusb_capture_target_switches_both_ways") else {
        return;
    };
    let mut camera = open_vusb();
    for target in [CaptureTarget::Ram, CaptureTarget::Card, CaptureTarget::Ram] {
        camera.set_capture_target(target).unwrap();
        assert_eq!(camera.capture_target(), Some(target));
    }
    // The setting outlives the camera handle (libgphoto2 keeps it in its settings file).
    drop(camera);
    let camera = open_vusb();
    assert_eq!(camera.capture_target(), Some(CaptureTarget::Ram));
}

#[test]
fn vusb_lists_and_downloads_the_sample() {
    let Some(_guard) = vusb("vusb_lists_and_downloads_the_sample") else {
        return;
    };
    let camera = open_vusb();
    let files = camera.list_files().unwrap();
    let sample = files
        .iter()
        .find(|f| f.ends_with("/DSC_0001.JPG"))
        .unwrap_or_else(|| panic!("the sample is not listed: {files:?}"));
    let (folder, name) = split(sample);
    assert_eq!(camera.download(folder, name).unwrap(), SAMPLE_JPEG);
}

/// A small JPEG whose pixels come from `seed`.
fn random_jpeg(seed: u64, width: u32, height: u32) -> Vec<u8> {
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    let img = image::RgbImage::from_fn(width, height, |_, _| image::Rgb(rng.random::<[u8; 3]>()));
    let mut out = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut out),
        image::ImageFormat::Jpeg,
    )
    .unwrap();
    out
}

/// A folder of JPEGs for the Directory Browse driver; returns (path on the camera, bytes).
fn jpeg_folder(root: &Path) -> Vec<(String, Vec<u8>)> {
    let files = [
        ("/top.jpg", random_jpeg(1, 32, 24)),
        ("/DCIM/100TEST/DSC_0001.JPG", random_jpeg(2, 30, 20)),
        ("/DCIM/100TEST/DSC_0002.JPG", random_jpeg(3, 48, 32)),
        ("/DCIM/101TEST/DSC_0100.JPG", random_jpeg(4, 16, 16)),
    ];
    for (path, bytes) in &files {
        let on_disk = root.join(path.trim_start_matches('/'));
        std::fs::create_dir_all(on_disk.parent().unwrap()).unwrap();
        std::fs::write(on_disk, bytes).unwrap();
    }
    files.into_iter().map(|(p, b)| (p.to_string(), b)).collect()
}

#[test]
fn directory_browse_lists_and_downloads_the_files() {
    let dir = tempfile::tempdir().unwrap();
    let expected = jpeg_folder(dir.path());
    let port = format!("disk:{}", dir.path().display());
    let camera = GphotoCamera::open(Some(&port)).unwrap();
    assert_eq!(camera.info().model, "Directory Browse");
    assert_eq!(camera.info().uri, format!("gphoto2:{port}"));

    let mut listed = camera.list_files().unwrap();
    listed.sort();
    let mut want: Vec<String> = expected.iter().map(|(p, _)| p.clone()).collect();
    want.sort();
    assert_eq!(listed, want);
    for (path, bytes) in &expected {
        let (folder, name) = split(path);
        assert_eq!(&camera.download(folder, name).unwrap(), bytes, "{path}");
    }
    // A file that is not there is an error naming the device.
    let e = camera
        .download("/DCIM/100TEST", "DSC_9999.JPG")
        .unwrap_err()
        .to_string();
    assert!(e.contains(&port) && e.contains("DSC_9999.JPG"), "{e}");
}

#[test]
fn directory_browse_refuses_capture_target_and_capture() {
    let dir = tempfile::tempdir().unwrap();
    jpeg_folder(dir.path());
    let port = format!("disk:{}", dir.path().display());
    let mut camera = GphotoCamera::open(Some(&port)).unwrap();
    assert_eq!(camera.capture_target(), None);
    match camera.set_capture_target(CaptureTarget::Card) {
        Err(HalError::DeviceError { device, reason, .. }) => {
            assert_eq!(device, format!("gphoto2:{port}"));
            assert!(
                reason.contains("Directory Browse") && reason.contains("capturetarget"),
                "{reason}"
            );
        }
        other => panic!("expected a DeviceError, got {other:?}"),
    }
    let e = camera.capture().unwrap_err().to_string();
    assert!(e.contains(&port) && e.contains("capture"), "{e}");
}

#[test]
fn missing_ports_are_not_found() {
    for port in ["usb:099,099", "disk:/nonexistent/kreisel-gphoto2-test"] {
        match GphotoCamera::open(Some(port)) {
            Err(e @ HalError::NotFound { .. }) => {
                let text = e.to_string();
                assert!(text.contains(port), "{text}");
            }
            Err(other) => panic!("{port}: expected NotFound, got {other}"),
            Ok(camera) => panic!("{port}: opened {:?}", camera.info()),
        }
    }
    // Through the URI front door too.
    let e = kreisel_hal::uri::open_still_camera("gphoto2:usb:099,099")
        .err()
        .unwrap();
    assert!(
        matches!(e, HalError::NotFound { .. }) && e.to_string().contains("usb:099,099"),
        "{e}"
    );
}
