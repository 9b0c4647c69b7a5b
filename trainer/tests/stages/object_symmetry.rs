//! A symmetric object's declared symmetry (in its object file's frame) is carried into the
//! object model's frame (the turntable's) by registering the file's mesh onto the fused cloud:
//! the dumbbell lies on its side on the turntable, so its axis is horizontal in the model frame.
//! The simulator's truth (`sim_from_model`) only measures.

use crate::common;

use kreisel_trainer::object_model::{sim_from_model, ObjectModelRecord};

#[test]
fn the_dumbbell_s_axis_is_carried_into_the_model_frame() {
    let model = common::model_dir("dumbbell", 8);
    let record: ObjectModelRecord =
        kreisel_hal::fsutil::read_json(&model.join("model.json")).unwrap();
    let axis = record
        .symmetry
        .continuous_axis()
        .expect("the dumbbell keeps its continuous axis");
    let object = kreisel_sim::objects::load_object("dumbbell").unwrap();
    let declared = object.symmetry.continuous_axis().unwrap();
    let truth = sim_from_model(&model)
        .unwrap()
        .expect("a simulated capture");
    let expected = truth.rotation.inverse() * declared.into_inner();
    // As lines: the dumbbell's flip turns the axis end over end.
    let deg = axis.dot(&expected).abs().min(1.0).acos().to_degrees();
    assert!(
        deg < 5.0,
        "model-frame axis {:?}, truth {:?}: {deg:.1}° apart",
        axis.into_inner(),
        expected
    );
    // The file's own axis (z) is not the model frame's here: the test would catch a copy.
    assert!(
        declared.dot(&expected).abs() < 0.9,
        "the dumbbell stands upright in this capture: pick another object"
    );
}
