//! Opening the rig a command runs on: the simulated rig (`--sim`) or real devices from URIs,
//! each with the operator who places the object (the simulation itself, or a person asked on
//! the terminal).

use kreisel_hal::clock::SystemClock;
use kreisel_hal::rig::{Operator, Rig};
use kreisel_hal::uri;
use kreisel_hal::{HalError, Result};
use kreisel_sim::rig::{SimRig, SimRigConfig};
use std::io::{BufRead, IsTerminal, Write};
use std::sync::Arc;

/// Which rig a command runs on.
#[derive(Debug, Clone)]
pub enum RigChoice {
    /// The simulated rig: SR300, D3400 and the turntable firmware on a pseudo-terminal.
    Sim(Box<SimRigConfig>),
    /// Real devices, by URI (`realsense:auto`, `gphoto2:auto`, `serial:/dev/ttyUSB0`).
    Real {
        rgbd: String,
        still: String,
        turntable: String,
    },
}

/// An open rig and its operator. Keeps the simulator (if any) alive as long as the rig.
pub struct OpenRig {
    /// The three devices and the host clock.
    pub rig: Rig,
    /// Who places the object.
    pub operator: Box<dyn Operator>,
    /// The simulated rig behind `rig`, on `--sim`.
    pub sim: Option<SimRig>,
}

impl RigChoice {
    /// Opens the devices. Real devices are opened in the order RGB-D camera, still camera,
    /// turntable; the first that fails names its URI.
    pub fn open(&self) -> Result<OpenRig> {
        match self {
            RigChoice::Sim(config) => {
                let sim = SimRig::new(config.as_ref().clone())?;
                Ok(OpenRig {
                    rig: sim.rig()?,
                    operator: Box::new(sim.operator()),
                    sim: Some(sim),
                })
            }
            RigChoice::Real {
                rgbd,
                still,
                turntable,
            } => Ok(OpenRig {
                rig: Rig {
                    rgbd: uri::open_rgbd_camera(rgbd)?,
                    still: uri::open_still_camera(still)?,
                    turntable: uri::open_turntable(turntable)?,
                    clock: Arc::new(SystemClock::new()),
                    truth: None,
                },
                operator: Box::new(TerminalOperator),
                sim: None,
            }),
        }
    }
}

/// Asks the person at the rig, on the terminal (stdin must be one: a capture cannot run
/// unattended on a real rig).
pub struct TerminalOperator;

impl TerminalOperator {
    fn ask(&self, what: &str) -> Result<()> {
        if !std::io::stdin().is_terminal() {
            return Err(HalError::invalid(
                "operator",
                format!("{what}: needs a person at the terminal (stdin is not a terminal)"),
            ));
        }
        eprint!("{what} Press Enter when done. ");
        let _ = std::io::stderr().flush();
        let mut line = String::new();
        std::io::stdin()
            .lock()
            .read_line(&mut line)
            .map_err(|e| HalError::DeviceIo {
                device: "terminal (stdin)".into(),
                source: e,
            })?;
        Ok(())
    }
}

impl Operator for TerminalOperator {
    fn clear_turntable(&mut self) -> Result<()> {
        self.ask("Take everything off the turntable for the background frame.")
    }
    fn place_object(&mut self, sequence: u32, resuming: bool) -> Result<()> {
        if resuming {
            self.ask(&format!(
                "Resuming sequence {sequence}: leave the object as it stands (or put it back exactly)."
            ))
        } else {
            self.ask(&format!(
                "Sequence {sequence}: put the object on the turntable with a new face up."
            ))
        }
    }
}
