//! # kreisel-sim
//!
//! The simulated rig: the ground truth every test and accuracy figure of the project stands on.
//! It implements `kreisel-hal`'s device traits (and hal never imports it), so captures,
//! calibration, training and evaluation run without hardware.
//!
//! - [`mesh`]: triangle meshes, materials, instances and scenes.
//! - [`raster`]: the z-buffered rasteriser that renders colour plus exact per-pixel depth,
//!   instance, label, object coordinates and the surface facts the sensor models need.
//! - [`objects`]: procedural stand-ins for the thesis's ARC items and OBJ/object-file loading.
//! - [`scene`]: the capture rig (turntable, tag board, backdrop, table, light) and bin scenes.
//! - [`sensors`]: the SR300 and D3400 sensor models (noise, holes, timing, JPEG).
//! - [`rig`]: [`rig::SimRig`], the three simulated devices on one simulated clock.
//! - [`preview`]: one simulated frame written as pictures for a person.
//! - [`firmware`]: the turntable's firmware, simulated behind a real pseudo-terminal.

pub mod firmware;
pub mod mesh;
pub mod objects;
pub mod preview;
pub mod raster;
pub mod rig;
pub mod scene;
pub mod sensors;
