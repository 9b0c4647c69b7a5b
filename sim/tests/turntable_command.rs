//! The operator's turntable commands (`kreisel rig turntable …`, as library calls) against the
//! simulated firmware over a real pseudo-terminal.

use kreisel_hal::clock::SimClock;
use kreisel_hal::turntable::command::{run, Action};
use kreisel_hal::turntable::{DriverConfig, SerialTurntable};
use kreisel_sim::firmware::{FirmwareConfig, SimFirmware};

fn rig() -> (SimFirmware, SerialTurntable) {
    let clock = SimClock::new(0, None);
    let fw = SimFirmware::spawn(FirmwareConfig::default(), clock.clone()).unwrap();
    let tt =
        SerialTurntable::open(fw.path().to_str().unwrap(), DriverConfig::default(), clock).unwrap();
    (fw, tt)
}

#[test]
fn status_shows_the_state_and_decoded_faults_and_stop_clears_fault() {
    let (fw, mut tt) = rig();
    let out = run(&mut tt, Action::Goto { angle_deg: -10.0 }).unwrap();
    assert_eq!(out, "not homed: homing first\nat 350.000°");
    let out = run(&mut tt, Action::Status).unwrap();
    assert!(
        out.contains("IDLE (standing), faults: none, homed, at 350.000°, target 350.000°"),
        "{out}"
    );
    assert!(
        out.contains("firmware 1.3.0") && out.contains("serial KT0042"),
        "{out}"
    );

    fw.inject_driver_fault();
    let out = run(&mut tt, Action::Status).unwrap();
    assert!(
        out.contains("FAULT") && out.contains("faults: DRIVER"),
        "{out}"
    );
    assert!(!out.contains("standing"), "{out}");
    let e = run(&mut tt, Action::Goto { angle_deg: 90.0 })
        .unwrap_err()
        .to_string();
    assert!(e.contains("FAULT") && e.contains("DRIVER"), "{e}");
    let e = run(&mut tt, Action::Home).unwrap_err().to_string();
    assert!(e.contains("FAULT"), "{e}");

    let out = run(&mut tt, Action::Stop).unwrap();
    assert_eq!(
        out,
        "FAULT cleared (faults were: DRIVER)\nstopped at 350.000°, homed"
    );
    let out = run(&mut tt, Action::Status).unwrap();
    assert!(out.contains("IDLE (standing), faults: none"), "{out}");
    assert_eq!(
        run(&mut tt, Action::Goto { angle_deg: 90.0 }).unwrap(),
        "at 90.000°"
    );
    // STOP when idle is harmless and says so plainly.
    assert_eq!(
        run(&mut tt, Action::Stop).unwrap(),
        "stopped at 90.000°, homed"
    );
}

#[test]
fn goto_refuses_a_non_number_and_home_homes() {
    let (_fw, mut tt) = rig();
    let e = run(
        &mut tt,
        Action::Goto {
            angle_deg: f64::NAN,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("angle") && e.contains("NaN"), "{e}");
    assert_eq!(run(&mut tt, Action::Home).unwrap(), "homed");
    let out = run(&mut tt, Action::Status).unwrap();
    assert!(out.contains(", homed, at 0.000°"), "{out}");
}
