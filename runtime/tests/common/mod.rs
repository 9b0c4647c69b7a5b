//! A small segmentation file that follows the `kreisel-models` contract, written here with the
//! ONNX protobuf types, so the runtime's stages can be tested with exactly known logits: one
//! 1×1 convolution whose class 1 wins on red pixels and class 2 on green ones (background 0
//! elsewhere). Tweaks break one part of the contract at a time.

#![allow(dead_code)]

use kreisel_models::onnx::{InputSpec, NetKind, NetMetadata, INPUT_NAME, OPSET, SEG_OUTPUT_NAME};
use prost::Message;
use tract_onnx::pb;

/// What to write differently from a correct file.
#[derive(Debug, Clone, Default)]
pub struct Tweak {
    pub kind: Option<NetKind>,
    pub input_name: Option<&'static str>,
    pub output_name: Option<&'static str>,
    /// Output channels different from the class count.
    pub channels: Option<usize>,
    pub drop_key: Option<&'static str>,
    pub key_value: Option<(&'static str, &'static str)>,
    /// Logits at half the input (a stride-2 convolution) scaled up by a final bilinear
    /// `Resize`, named in `kreisel.coarse_logits` (as the trainer writes its nets).
    pub coarse: bool,
}

pub const CLASSES: [&str; 3] = ["background", "red_box", "green_disc"];

fn value_info(name: &str, shape: &[i64]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{dimension::Value, Dimension};
    pb::ValueInfoProto {
        name: name.to_string(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: 1,
                shape: Some(pb::TensorShapeProto {
                    dim: shape
                        .iter()
                        .map(|&d| Dimension {
                            value: Some(Value::DimValue(d)),
                            ..Dimension::default()
                        })
                        .collect(),
                }),
            })),
            ..pb::TypeProto::default()
        }),
        ..pb::ValueInfoProto::default()
    }
}

fn tensor(name: &str, dims: &[i64], data: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.to_string(),
        dims: dims.to_vec(),
        data_type: 1,
        raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..pb::TensorProto::default()
    }
}

/// The colour net at `width × height` input.
pub fn colour_net(width: u32, height: u32, tweak: &Tweak) -> Vec<u8> {
    let classes = tweak.channels.unwrap_or(CLASSES.len());
    // logit_1 = R − G − 1, logit_2 = G − R − 1 on normalised values; background 0.
    let mut w = vec![0f32; classes * 3];
    let mut b = vec![0f32; classes];
    if classes >= 3 {
        w[3] = 1.0;
        w[4] = -1.0;
        b[1] = -1.0;
        w[6] = -1.0;
        w[7] = 1.0;
        b[2] = -1.0;
    }
    let input = tweak.input_name.unwrap_or(INPUT_NAME);
    let output = tweak.output_name.unwrap_or(SEG_OUTPUT_NAME);
    let (h, wd) = (i64::from(height), i64::from(width));
    let meta = NetMetadata {
        kind: tweak.kind.unwrap_or(NetKind::Segmentation),
        classes: CLASSES.iter().map(|s| s.to_string()).collect(),
        input: InputSpec {
            width,
            height,
            ..InputSpec::default()
        },
        coarse_logits: tweak.coarse.then(|| "coarse_logits".to_string()),
        pose: None,
    };
    let mut props = meta.to_props();
    if let Some(k) = tweak.drop_key {
        props.remove(k);
    }
    if let Some((k, v)) = tweak.key_value {
        props.insert(k.to_string(), v.to_string());
    }
    let mut initializer = vec![
        tensor("w", &[classes as i64, 3, 1, 1], &w),
        tensor("b", &[classes as i64], &b),
    ];
    let node = if tweak.coarse {
        initializer.push(pb::TensorProto {
            name: "sizes".into(),
            dims: vec![4],
            data_type: 7,
            raw_data: [1, classes as i64, h, wd]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            ..pb::TensorProto::default()
        });
        let attr = |name: &str, v: &str| pb::AttributeProto {
            name: name.into(),
            r#type: pb::attribute_proto::AttributeType::String as i32,
            s: v.as_bytes().to_vec(),
            ..pb::AttributeProto::default()
        };
        vec![
            pb::NodeProto {
                name: "conv".into(),
                op_type: "Conv".into(),
                input: vec![input.into(), "w".into(), "b".into()],
                output: vec!["coarse_logits".into()],
                attribute: vec![pb::AttributeProto {
                    name: "strides".into(),
                    r#type: pb::attribute_proto::AttributeType::Ints as i32,
                    ints: vec![2, 2],
                    ..pb::AttributeProto::default()
                }],
                ..pb::NodeProto::default()
            },
            pb::NodeProto {
                name: "resize".into(),
                op_type: "Resize".into(),
                input: vec![
                    "coarse_logits".into(),
                    String::new(),
                    String::new(),
                    "sizes".into(),
                ],
                output: vec![output.into()],
                attribute: vec![
                    attr("mode", "linear"),
                    attr("coordinate_transformation_mode", "half_pixel"),
                ],
                ..pb::NodeProto::default()
            },
        ]
    } else {
        vec![pb::NodeProto {
            name: "conv".into(),
            op_type: "Conv".into(),
            input: vec![input.into(), "w".into(), "b".into()],
            output: vec![output.into()],
            ..pb::NodeProto::default()
        }]
    };
    let model = pb::ModelProto {
        ir_version: 8,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        graph: Some(pb::GraphProto {
            name: "colour".into(),
            node,
            initializer,
            input: vec![value_info(input, &[1, 3, h, wd])],
            output: vec![value_info(output, &[1, classes as i64, h, wd])],
            ..pb::GraphProto::default()
        }),
        metadata_props: props
            .into_iter()
            .map(|(key, value)| pb::StringStringEntryProto { key, value })
            .collect(),
        ..pb::ModelProto::default()
    };
    model.encode_to_vec()
}

/// A grey 640 × 480 frame, depth 0.8 m everywhere, with a red square at (100..200, 80..180)
/// and a green disc of radius 60 at (420, 300) (depth 0.7 m on the disc).
pub fn scene() -> kreisel_hal::frame::RgbdFrame {
    let (w, h) = (640, 480);
    let in_disc = |x: u32, y: u32| {
        let (dx, dy) = (x as f64 + 0.5 - 420.0, y as f64 + 0.5 - 300.0);
        dx * dx + dy * dy < 60.0 * 60.0
    };
    let colour = image::RgbImage::from_fn(w, h, |x, y| {
        if (100..200).contains(&x) && (80..180).contains(&y) {
            image::Rgb([230, 20, 20])
        } else if in_disc(x, y) {
            image::Rgb([20, 230, 20])
        } else {
            image::Rgb([128, 128, 128])
        }
    });
    let depth = kreisel_hal::frame::DepthImage::from_fn(w, h, |x, y| {
        image::Luma([if in_disc(x, y) { 5600 } else { 6400 }])
    });
    kreisel_hal::frame::RgbdFrame {
        frame_number: 1,
        colour,
        depth,
        depth_scale_m: 1.0 / 8000.0,
        intrinsics: kreisel_hal::geometry::Intrinsics {
            width: w,
            height: h,
            fx: 600.0,
            fy: 600.0,
            cx: 320.0,
            cy: 240.0,
            distortion: Default::default(),
        },
        device_time_ns: 0,
        host_time_ns: 0,
        truth: None,
    }
}

/// What the pose file gives: per block `x, y` in [-1, 1] of the crop and a quaternion (not
/// normalised: the runtime normalises).
pub const POSE_OUT: [f32; 6] = [0.5, -0.5, 2.0, 0.0, 0.0, 0.0];

/// A pose file for [`CLASSES`] with a `side`-pixel crop: a zero-weight convolution over the
/// whole crop whose bias is [`POSE_OUT`] for every block (multi-block), so its output is known.
/// `classes` replaces the class list (to make files that disagree with the segmentation net).
pub fn pose_net(side: u32, classes: Option<&[&str]>) -> Vec<u8> {
    pose_net_with_points(side, classes, &Default::default())
}

/// The red square of [`scene`] as model points: a plate of 0.8 m · 100 px / 600 px a side
/// centred on the origin, 5 mm apart, its face (normal −z) towards a camera looking along +z.
pub fn plate_points() -> kreisel_models::pose::ModelPoints {
    let side = 0.8 * 100.0 / 600.0;
    let n = 27;
    let (mut p, mut normals) = (Vec::new(), Vec::new());
    for i in 0..n {
        for j in 0..n {
            let f = |k: i32| -side / 2.0 + side * f64::from(k) / f64::from(n - 1);
            p.push([f(i), f(j), 0.0]);
            normals.push([0.0, 0.0, -1.0]);
        }
    }
    kreisel_models::pose::ModelPoints::from_metres(&p, &normals)
}

/// [`pose_net`] whose objects carry `points` (every class the same).
pub fn pose_net_with_points(
    side: u32,
    classes: Option<&[&str]>,
    points: &kreisel_models::pose::ModelPoints,
) -> Vec<u8> {
    use kreisel_models::pose::{PoseBlocks, PoseObject, PoseSpec, XyScaling};
    let names: Vec<String> = classes
        .unwrap_or(&CLASSES)
        .iter()
        .map(|s| s.to_string())
        .collect();
    let blocks = names.len() - 1;
    let spec = PoseSpec {
        blocks: PoseBlocks::Multi,
        xy: XyScaling::Unit,
        upright: false,
        background: Default::default(),
        objects: names[1..]
            .iter()
            .map(|n| PoseObject {
                name: n.clone(),
                crop_px: 200.0,
                reference_distance_m: 0.8,
                focal_px: 600.0,
                symmetry: Default::default(),
                diameter_m: 0.15,
                model_points: points.clone(),
                point_m: [0.0; 3],
            })
            .collect(),
    };
    let meta = NetMetadata {
        kind: NetKind::Pose,
        classes: names,
        input: InputSpec {
            width: side,
            height: side,
            ..InputSpec::default()
        },
        coarse_logits: None,
        pose: Some(spec),
    };
    let s = i64::from(side);
    let n = 6 * blocks as i64;
    let bias: Vec<f32> = (0..blocks).flat_map(|_| POSE_OUT).collect();
    let initializer = vec![
        tensor("w", &[n, 3, s, s], &vec![0.0; (n * 3 * s * s) as usize]),
        tensor("b", &[n], &bias),
        pb::TensorProto {
            name: "shape".into(),
            dims: vec![3],
            data_type: 7,
            raw_data: [1, blocks as i64, 6]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            ..pb::TensorProto::default()
        },
    ];
    let node = vec![
        pb::NodeProto {
            name: "conv".into(),
            op_type: "Conv".into(),
            input: vec![INPUT_NAME.into(), "w".into(), "b".into()],
            output: vec!["flat".into()],
            ..pb::NodeProto::default()
        },
        pb::NodeProto {
            name: "reshape".into(),
            op_type: "Reshape".into(),
            input: vec!["flat".into(), "shape".into()],
            output: vec!["pose".into()],
            ..pb::NodeProto::default()
        },
    ];
    pb::ModelProto {
        ir_version: 8,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        graph: Some(pb::GraphProto {
            name: "pose".into(),
            node,
            initializer,
            input: vec![value_info(INPUT_NAME, &[1, 3, s, s])],
            output: vec![value_info("pose", &[1, blocks as i64, 6])],
            ..pb::GraphProto::default()
        }),
        metadata_props: meta
            .to_props()
            .into_iter()
            .map(|(key, value)| pb::StringStringEntryProto { key, value })
            .collect(),
        ..pb::ModelProto::default()
    }
    .encode_to_vec()
}
