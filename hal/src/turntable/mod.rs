//! The serial turntable: protocol, driver, simulated firmware. (Being written.)

use crate::clock::Clock;
use crate::device::{DeviceInfo, Turntable, TurntableStatus};
use crate::error::{HalError, Result};
use std::sync::Arc;
use std::time::Duration;

/// Driver settings.
#[derive(Debug, Clone)]
pub struct DriverConfig {
    pub reply_timeout: Duration,
    pub retries: u32,
}

impl Default for DriverConfig {
    fn default() -> Self {
        DriverConfig {
            reply_timeout: Duration::from_millis(200),
            retries: 3,
        }
    }
}

/// The serial turntable driver.
pub struct SerialTurntable {
    path: String,
}

impl SerialTurntable {
    pub fn open(path: &str, _config: DriverConfig, _clock: Arc<dyn Clock>) -> Result<Self> {
        Err(HalError::NotFound {
            device: format!("serial:{path}"),
            reason: "not implemented yet".into(),
        })
    }
}

impl Turntable for SerialTurntable {
    fn info(&self) -> DeviceInfo {
        DeviceInfo {
            uri: format!("serial:{}", self.path),
            model: "Kreisel turntable".into(),
            serial: None,
            firmware: None,
        }
    }
    fn home(&mut self) -> Result<()> {
        unimplemented!()
    }
    fn rotate_to(&mut self, _angle_rad: f64) -> Result<f64> {
        unimplemented!()
    }
    fn rotate_by(&mut self, _delta_rad: f64) -> Result<f64> {
        unimplemented!()
    }
    fn position(&mut self) -> Result<f64> {
        unimplemented!()
    }
    fn set_speed(&mut self, _speed_rad_s: f64) -> Result<()> {
        unimplemented!()
    }
    fn status(&mut self) -> Result<TurntableStatus> {
        unimplemented!()
    }
}
