//! `kreisel rig turntable` on the simulated turntable (firmware on a pseudo-terminal).

use crate::common;

use common::{run_err, run_ok};

#[test]
fn goto_takes_negative_angles_and_status_shows_state_and_faults() {
    let out = run_ok(&[
        "rig",
        "turntable",
        "--device",
        "sim:turntable",
        "goto",
        "-10",
    ]);
    assert!(out.contains("at 350.000°"), "{out}");
    let out = run_ok(&[
        "rig",
        "turntable",
        "--device",
        "sim:turntable",
        "goto",
        "-370.5",
    ]);
    assert!(out.contains("at 349.500°"), "{out}");
    let out = run_ok(&["rig", "turntable", "--device", "sim:turntable", "status"]);
    assert!(
        out.contains("IDLE (standing), faults: none, not homed"),
        "{out}"
    );
    let out = run_ok(&["rig", "turntable", "--device", "sim:turntable", "stop"]);
    assert!(out.contains("stopped at"), "{out}");
}

#[test]
fn a_bad_port_is_one_message_naming_it() {
    let e = run_err(&["rig", "turntable", "--device", "serial:/dev/null", "status"]);
    assert!(e.contains("serial:/dev/null"), "{e}");
    // The cause is printed once, not repeated as a chain.
    assert_eq!(e.matches("opening `/dev/null`").count(), 1, "{e}");
    let e = run_err(&[
        "rig",
        "turntable",
        "--device",
        "serial:/dev/ttyKREISEL-none",
        "home",
    ]);
    assert!(
        e.contains("/dev/ttyKREISEL-none") && e.contains("not found"),
        "{e}"
    );
}
