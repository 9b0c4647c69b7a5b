//! Opening real devices from URIs, and listing the devices this build can open.
//!
//! | URI | device |
//! | --- | --- |
//! | `sim:sr300`, `sim:d3400`, `sim:turntable` | the simulated rig's devices (`kreisel_sim::rig::SimRig`; not opened here) |
//! | `serial:/dev/ttyUSB0` | the serial turntable ([`crate::turntable::SerialTurntable`]) |
//! | `gphoto2:auto`, `gphoto2:usb:001,004`, `gphoto2:disk:/path` | a still camera through libgphoto2 (feature `gphoto2`) |
//! | `realsense:<serial>`, `realsense:auto` | an RGB-D camera through librealsense2 (feature `realsense`) |

use crate::device::{DeviceInfo, RgbdCamera, StillCamera, Turntable};
use crate::error::{HalError, Result};

/// A parsed device URI.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeviceUri {
    /// `sim:<device>`.
    Sim(String),
    /// `serial:<path>`.
    Serial(String),
    /// `gphoto2:auto` (`None`) or `gphoto2:<port>`.
    Gphoto2(Option<String>),
    /// `realsense:auto` (`None`) or `realsense:<serial>`.
    Realsense(Option<String>),
}

impl DeviceUri {
    /// Parses a URI, saying what is wrong with a bad one.
    pub fn parse(uri: &str) -> Result<DeviceUri> {
        let bad = |reason: &str| HalError::BadUri {
            uri: uri.to_string(),
            reason: reason.to_string(),
        };
        let (scheme, rest) = uri
            .split_once(':')
            .ok_or_else(|| bad("expected `scheme:…` (sim:, serial:, gphoto2:, realsense:)"))?;
        let auto = |r: &str| {
            if r.is_empty() || r == "auto" {
                None
            } else {
                Some(r.to_string())
            }
        };
        match scheme {
            "sim" => match rest {
                "sr300" | "d3400" | "turntable" => Ok(DeviceUri::Sim(rest.to_string())),
                _ => Err(bad(
                    "simulated devices are sim:sr300, sim:d3400 and sim:turntable",
                )),
            },
            "serial" if rest.is_empty() => {
                Err(bad("serial: needs a port path, e.g. serial:/dev/ttyUSB0"))
            }
            "serial" => Ok(DeviceUri::Serial(rest.to_string())),
            "gphoto2" => Ok(DeviceUri::Gphoto2(auto(rest))),
            "realsense" => Ok(DeviceUri::Realsense(auto(rest))),
            _ => Err(bad(
                "unknown scheme; known: sim:, serial:, gphoto2:, realsense:",
            )),
        }
    }
}

/// Opens a turntable from a non-simulated URI (`serial:…`). Simulated devices are opened from a
/// `kreisel_sim::rig::SimRig`.
pub fn open_turntable(uri: &str) -> Result<Box<dyn Turntable>> {
    match DeviceUri::parse(uri)? {
        DeviceUri::Serial(path) => Ok(Box::new(crate::turntable::SerialTurntable::open(
            &path,
            crate::turntable::DriverConfig::default(),
            std::sync::Arc::new(crate::clock::SystemClock::new()),
        )?)),
        DeviceUri::Sim(_) => Err(HalError::BadUri {
            uri: uri.into(),
            reason: "simulated devices are opened from the simulated rig (use --sim)".into(),
        }),
        _ => Err(HalError::BadUri {
            uri: uri.into(),
            reason: "not a turntable URI (expected serial:<path>)".into(),
        }),
    }
}

/// Opens a still camera from a non-simulated URI (`gphoto2:…`).
pub fn open_still_camera(uri: &str) -> Result<Box<dyn StillCamera>> {
    match DeviceUri::parse(uri)? {
        #[cfg(feature = "gphoto2")]
        DeviceUri::Gphoto2(port) => Ok(Box::new(crate::gphoto::GphotoCamera::open(
            port.as_deref(),
        )?)),
        #[cfg(not(feature = "gphoto2"))]
        DeviceUri::Gphoto2(_) => Err(HalError::FeatureMissing {
            uri: uri.into(),
            feature: "gphoto2",
        }),
        DeviceUri::Sim(_) => Err(HalError::BadUri {
            uri: uri.into(),
            reason: "simulated devices are opened from the simulated rig (use --sim)".into(),
        }),
        _ => Err(HalError::BadUri {
            uri: uri.into(),
            reason: "not a still-camera URI (expected gphoto2:auto or gphoto2:<port>)".into(),
        }),
    }
}

/// Opens an RGB-D camera from a non-simulated URI (`realsense:…`).
pub fn open_rgbd_camera(uri: &str) -> Result<Box<dyn RgbdCamera>> {
    match DeviceUri::parse(uri)? {
        #[cfg(feature = "realsense")]
        DeviceUri::Realsense(serial) => Ok(Box::new(crate::realsense::RealsenseCamera::open(
            serial.as_deref(),
        )?)),
        #[cfg(not(feature = "realsense"))]
        DeviceUri::Realsense(_) => Err(HalError::FeatureMissing {
            uri: uri.into(),
            feature: "realsense",
        }),
        DeviceUri::Sim(_) => Err(HalError::BadUri {
            uri: uri.into(),
            reason: "simulated devices are opened from the simulated rig (use --sim)".into(),
        }),
        _ => Err(HalError::BadUri {
            uri: uri.into(),
            reason: "not an RGB-D camera URI (expected realsense:auto or realsense:<serial>)"
                .into(),
        }),
    }
}

/// Serial ports that may hold a turntable: `/dev/ttyUSB*`, `/dev/ttyACM*` and `/dev/ttyS*` with a
/// driver behind them (a `device` link in `/sys/class/tty`), as `serial:` URIs. Pseudo-terminals
/// are never listed. A machine without `/sys/class/tty` has none.
pub fn list_serial_ports() -> Result<Vec<DeviceInfo>> {
    let dir = std::path::Path::new("/sys/class/tty");
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(Vec::new());
    };
    let mut out = Vec::new();
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        let kind = ["ttyUSB", "ttyACM", "ttyS"]
            .iter()
            .any(|prefix| name.starts_with(prefix));
        if kind && e.path().join("device").exists() {
            out.push(DeviceInfo {
                uri: format!("serial:/dev/{name}"),
                model: "serial port".into(),
                serial: None,
                firmware: None,
            });
        }
    }
    out.sort_by(|a, b| a.uri.cmp(&b.uri));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_known_uris() {
        assert_eq!(
            DeviceUri::parse("sim:sr300").unwrap(),
            DeviceUri::Sim("sr300".into())
        );
        assert_eq!(
            DeviceUri::parse("serial:/dev/ttyUSB0").unwrap(),
            DeviceUri::Serial("/dev/ttyUSB0".into())
        );
        assert_eq!(
            DeviceUri::parse("gphoto2:auto").unwrap(),
            DeviceUri::Gphoto2(None)
        );
        assert_eq!(
            DeviceUri::parse("gphoto2:usb:001,004").unwrap(),
            DeviceUri::Gphoto2(Some("usb:001,004".into()))
        );
        assert_eq!(
            DeviceUri::parse("realsense:0123").unwrap(),
            DeviceUri::Realsense(Some("0123".into()))
        );
    }

    #[test]
    fn bad_uris_say_what_is_wrong() {
        for (uri, needle) in [
            ("ttyUSB0", "scheme"),
            ("usb:1", "unknown scheme"),
            ("sim:kinect", "sim:sr300"),
            ("serial:", "port path"),
        ] {
            let e = DeviceUri::parse(uri).unwrap_err().to_string();
            assert!(e.contains(uri) && e.contains(needle), "{uri}: {e}");
        }
    }

    #[test]
    fn wrong_kind_of_uri_is_refused() {
        let e = open_turntable("gphoto2:auto").err().unwrap().to_string();
        assert!(e.contains("not a turntable"), "{e}");
        #[cfg(not(feature = "gphoto2"))]
        {
            let e = open_still_camera("gphoto2:auto").err().unwrap().to_string();
            assert!(e.contains("feature `gphoto2`"), "{e}");
        }
    }
}
