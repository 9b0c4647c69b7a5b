//! What an ONNX file of Kreisel's says about itself: the names of its input and output tensors
//! and its metadata (`metadata_props`), so that the trainer writes, and the runtime — or a user
//! of onnxruntime alone — reads, one definition.
//!
//! Every network file carries:
//!
//! | key | value |
//! | --- | --- |
//! | `kreisel.kind` | `segmentation` or `pose` ([`NetKind`]) |
//! | `kreisel.classes` | JSON list of class names, index = class id, `"background"` at 0 |
//! | `kreisel.input` | JSON [`InputSpec`]: `width`, `height`, `layout` (`NCHW`), `mean`, `std`, `pixel_scale` |
//! | `kreisel.pose` | pose nets only: JSON [`crate::pose::PoseSpec`] (block layout, `x, y` scaling, each class's crop size, reference distance, symmetry and diameter) |
//! | `kreisel.coarse_logits` | optional: the name of the tensor holding the logits before the graph's last `Resize` (bilinear, half-pixel) to the input size |
//!
//! The input tensor is `image` (`1 × 3 × height × width`, f32, the pixels normalised by
//! [`InputSpec::normalise`]); a segmentation net's only output is `logits`
//! (`1 × classes × height × width`: no softmax or argmax in the graph, they are cheaper in
//! plain Rust than in tract). Where `kreisel.coarse_logits` names a tensor, `logits` is that
//! tensor scaled bilinearly (half-pixel centres) to the input size, and a runtime may stop the
//! graph there and scale, or decide class boundaries, itself: the robot's runtime does, going
//! straight to the camera frame's size (the last `Resize` was a third of tract's time).
//!
//! Reading a file's metadata back ([`NetMetadata::from_props`]) checks every key and names the
//! file and the key that is missing or wrong.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Name of every network's input tensor.
pub const INPUT_NAME: &str = "image";
/// Name of the segmentation network's output tensor (per-class logits).
pub const SEG_OUTPUT_NAME: &str = "logits";
/// Metadata key: what the network is.
pub const KEY_KIND: &str = "kreisel.kind";
/// Metadata key: the class names, index = class id.
pub const KEY_CLASSES: &str = "kreisel.classes";
/// Metadata key: how to turn an image into the input tensor.
pub const KEY_INPUT: &str = "kreisel.input";
/// Metadata key (optional): the tensor of logits before their last bilinear scaling.
pub const KEY_COARSE_LOGITS: &str = "kreisel.coarse_logits";
/// Metadata key (pose nets): JSON [`crate::pose::PoseSpec`].
pub const KEY_POSE: &str = "kreisel.pose";
/// Name of the pose network's output tensor (`1 × blocks × 6`).
pub const POSE_OUTPUT_NAME: &str = "pose";
/// The name the trainer gives that tensor.
pub const SEG_COARSE_NAME: &str = "coarse_logits";
/// The name of class 0 in `kreisel.classes`.
pub const BACKGROUND_NAME: &str = "background";
/// The ONNX opset the trainer writes.
pub const OPSET: i64 = 17;

/// What a network file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NetKind {
    /// Whole frame → per-pixel class logits.
    Segmentation,
    /// Red-pushed crop → pose vector.
    Pose,
}

impl NetKind {
    /// The value of `kreisel.kind`.
    pub fn as_str(self) -> &'static str {
        match self {
            NetKind::Segmentation => "segmentation",
            NetKind::Pose => "pose",
        }
    }
}

/// How an 8-bit RGB image becomes the input tensor: `x = (pixel · pixel_scale − mean) / std`
/// per channel, laid out `NCHW` at `width × height`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSpec {
    /// Input width, pixels.
    pub width: u32,
    /// Input height, pixels.
    pub height: u32,
    /// Always `NCHW`.
    pub layout: String,
    /// Per-channel mean (R, G, B), after `pixel_scale`.
    pub mean: [f32; 3],
    /// Per-channel standard deviation (R, G, B), after `pixel_scale`.
    pub std: [f32; 3],
    /// Factor from 8-bit values to the scale of `mean` and `std` (1/255: values in [0, 1]).
    pub pixel_scale: f32,
}

impl InputSpec {
    /// The input for frames of `frame_width × frame_height` scaled to `width` pixels wide with
    /// the aspect kept (the SR300's 640 × 480 at 320 wide: 320 × 240), ImageNet's normalisation.
    pub fn for_frame(frame_width: u32, frame_height: u32, width: u32) -> Result<Self, String> {
        if frame_width == 0 || frame_height == 0 || width == 0 {
            return Err(format!(
                "a {frame_width}×{frame_height} frame cannot be scaled to {width} wide"
            ));
        }
        let height = (u64::from(width) * u64::from(frame_height) + u64::from(frame_width) / 2)
            / u64::from(frame_width);
        let height = u32::try_from(height.max(1)).map_err(|_| "height overflows".to_string())?;
        let spec = InputSpec {
            width,
            height,
            ..InputSpec::default()
        };
        spec.validate()?;
        Ok(spec)
    }

    /// Checks the fields; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        if !(8..=4096).contains(&self.width) || !(8..=4096).contains(&self.height) {
            return Err(format!(
                "width/height {}×{} must be 8–4096 pixels",
                self.width, self.height
            ));
        }
        if self.layout != "NCHW" {
            return Err(format!("layout `{}`: only NCHW is written", self.layout));
        }
        if !self.mean.iter().all(|m| m.is_finite()) {
            return Err(format!("mean {:?} must be finite", self.mean));
        }
        if !self.std.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(format!("std {:?} must be positive", self.std));
        }
        if !(self.pixel_scale.is_finite() && self.pixel_scale > 0.0) {
            return Err(format!("pixel_scale {} must be positive", self.pixel_scale));
        }
        Ok(())
    }

    /// One pixel as the three input values.
    #[inline]
    pub fn normalise(&self, rgb: [u8; 3]) -> [f32; 3] {
        let mut out = [0.0; 3];
        for c in 0..3 {
            out[c] = (f32::from(rgb[c]) * self.pixel_scale - self.mean[c]) / self.std[c];
        }
        out
    }
}

impl Default for InputSpec {
    /// 320 × 240 (an SR300 frame at half size), ImageNet mean and std on [0, 1] values.
    fn default() -> Self {
        InputSpec {
            width: 320,
            height: 240,
            layout: "NCHW".into(),
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
            pixel_scale: 1.0 / 255.0,
        }
    }
}

/// The metadata every Kreisel network file carries.
#[derive(Debug, Clone, PartialEq)]
pub struct NetMetadata {
    /// `kreisel.kind`.
    pub kind: NetKind,
    /// `kreisel.classes`: index = class id, [`BACKGROUND_NAME`] at 0.
    pub classes: Vec<String>,
    /// `kreisel.input`.
    pub input: InputSpec,
    /// `kreisel.coarse_logits`, if the file has it.
    pub coarse_logits: Option<String>,
    /// `kreisel.pose`: present exactly in pose nets.
    pub pose: Option<crate::pose::PoseSpec>,
}

/// A network file whose metadata breaks the contract.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{file}`: metadata `{key}`: {reason}")]
pub struct MetadataError {
    /// The file (as the caller named it).
    pub file: String,
    /// The metadata key at fault.
    pub key: String,
    /// What is wrong.
    pub reason: String,
}

impl NetMetadata {
    /// The `metadata_props` entries, key → value.
    pub fn to_props(&self) -> BTreeMap<String, String> {
        let mut props = BTreeMap::new();
        props.insert(KEY_KIND.to_string(), self.kind.as_str().to_string());
        // Serialising a Vec<String> and a plain struct cannot fail.
        props.insert(
            KEY_CLASSES.to_string(),
            serde_json::to_string(&self.classes).unwrap_or_default(),
        );
        props.insert(
            KEY_INPUT.to_string(),
            serde_json::to_string(&self.input).unwrap_or_default(),
        );
        if let Some(t) = &self.coarse_logits {
            props.insert(KEY_COARSE_LOGITS.to_string(), t.clone());
        }
        if let Some(p) = &self.pose {
            props.insert(
                KEY_POSE.to_string(),
                serde_json::to_string(p).unwrap_or_default(),
            );
        }
        props
    }

    /// Reads and checks the metadata of `file` from its `metadata_props`.
    pub fn from_props(file: &str, props: &BTreeMap<String, String>) -> Result<Self, MetadataError> {
        let err = |key: &str, reason: String| MetadataError {
            file: file.to_string(),
            key: key.to_string(),
            reason,
        };
        let get = |key: &str| {
            props
                .get(key)
                .ok_or_else(|| err(key, "missing: not a Kreisel network file".into()))
        };
        let kind = match get(KEY_KIND)?.as_str() {
            "segmentation" => NetKind::Segmentation,
            "pose" => NetKind::Pose,
            other => {
                return Err(err(
                    KEY_KIND,
                    format!("`{other}`: expected `segmentation` or `pose`"),
                ))
            }
        };
        let classes: Vec<String> = serde_json::from_str(get(KEY_CLASSES)?)
            .map_err(|e| err(KEY_CLASSES, format!("not a JSON list of names: {e}")))?;
        if classes.first().map(String::as_str) != Some(BACKGROUND_NAME) {
            return Err(err(
                KEY_CLASSES,
                format!("class 0 must be `{BACKGROUND_NAME}`"),
            ));
        }
        if classes.len() < 2 || classes.len() > crate::classes::MAX_CLASSES + 1 {
            return Err(err(
                KEY_CLASSES,
                format!(
                    "{} entries: need the background and 1–254 classes",
                    classes.len()
                ),
            ));
        }
        for (i, name) in classes.iter().enumerate() {
            if name.is_empty() || classes[..i].contains(name) {
                return Err(err(
                    KEY_CLASSES,
                    format!("entry {i} `{name}` is empty or repeated"),
                ));
            }
        }
        let input: InputSpec = serde_json::from_str(get(KEY_INPUT)?)
            .map_err(|e| err(KEY_INPUT, format!("not an input description: {e}")))?;
        input.validate().map_err(|r| err(KEY_INPUT, r))?;
        let coarse_logits = props.get(KEY_COARSE_LOGITS).cloned();
        if coarse_logits.as_deref().is_some_and(str::is_empty) {
            return Err(err(KEY_COARSE_LOGITS, "empty tensor name".into()));
        }
        let pose = match (kind, props.get(KEY_POSE)) {
            (NetKind::Pose, None) => {
                return Err(err(
                    KEY_POSE,
                    "missing: a pose net says how to read it".into(),
                ))
            }
            (NetKind::Pose, Some(text)) => {
                let spec: crate::pose::PoseSpec = serde_json::from_str(text)
                    .map_err(|e| err(KEY_POSE, format!("not a pose description: {e}")))?;
                spec.validate(&classes).map_err(|r| err(KEY_POSE, r))?;
                if input.width != input.height {
                    return Err(err(
                        KEY_INPUT,
                        format!(
                            "{}×{}: a pose net's crop is square",
                            input.width, input.height
                        ),
                    ));
                }
                Some(spec)
            }
            (NetKind::Segmentation, _) => None,
        };
        Ok(NetMetadata {
            kind,
            classes,
            input,
            coarse_logits,
            pose,
        })
    }

    /// The class list of `classes.json` this file's `kreisel.classes` stands for.
    pub fn class_list(&self) -> Option<crate::classes::ClassList> {
        crate::classes::ClassList::from_names(&self.classes[1..])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta() -> NetMetadata {
        NetMetadata {
            kind: NetKind::Segmentation,
            classes: vec!["background".into(), "drill_1".into(), "brush".into()],
            input: InputSpec::default(),
            coarse_logits: Some(SEG_COARSE_NAME.into()),
            pose: None,
        }
    }

    #[test]
    fn metadata_round_trips_through_props() {
        let m = meta();
        let props = m.to_props();
        assert_eq!(props["kreisel.kind"], "segmentation");
        assert_eq!(
            props["kreisel.classes"],
            r#"["background","drill_1","brush"]"#
        );
        assert!(props["kreisel.input"].contains(r#""layout":"NCHW""#));
        assert_eq!(props["kreisel.coarse_logits"], "coarse_logits");
        assert_eq!(NetMetadata::from_props("seg.onnx", &props).unwrap(), m);
        let list = m.class_list().unwrap();
        assert_eq!(list.id_of("brush"), Some(2));
    }

    #[test]
    fn every_broken_key_is_named_with_the_file() {
        let good = meta().to_props();
        let cases: [(&str, Option<&str>); 8] = [
            ("kreisel.coarse_logits", Some("")),
            ("kreisel.kind", None),
            ("kreisel.kind", Some("detector")),
            ("kreisel.classes", Some("drill_1")),
            ("kreisel.classes", Some(r#"["drill_1","brush"]"#)),
            ("kreisel.classes", Some(r#"["background","a","a"]"#)),
            ("kreisel.input", Some(r#"{"width":320}"#)),
            (
                "kreisel.input",
                Some(
                    r#"{"width":320,"height":240,"layout":"NHWC","mean":[0,0,0],"std":[1,1,1],"pixel_scale":1}"#,
                ),
            ),
        ];
        for (key, value) in cases {
            let mut props = good.clone();
            match value {
                Some(v) => props.insert(key.to_string(), v.to_string()),
                None => props.remove(key),
            };
            let e = NetMetadata::from_props("nets/seg.onnx", &props).unwrap_err();
            assert_eq!(e.key, key, "{e}");
            assert!(e.to_string().contains("nets/seg.onnx"), "{e}");
        }
    }

    fn pose_meta() -> NetMetadata {
        use crate::pose::{CropBackground, PoseBlocks, PoseObject, PoseSpec, XyScaling};
        let object = |name: &str| PoseObject {
            name: name.into(),
            crop_px: 300.0,
            reference_distance_m: 0.6,
            focal_px: 600.0,
            symmetry: crate::symmetry::Symmetry::none(),
            diameter_m: 0.2,
            model_points: Default::default(),
            point_m: [0.01, -0.02, 0.05],
        };
        NetMetadata {
            kind: NetKind::Pose,
            input: InputSpec {
                width: 128,
                height: 128,
                ..InputSpec::default()
            },
            coarse_logits: None,
            pose: Some(PoseSpec {
                blocks: PoseBlocks::Multi,
                xy: XyScaling::Unit,
                upright: true,
                background: CropBackground::Flat,
                objects: vec![object("drill_1"), object("brush")],
            }),
            ..meta()
        }
    }

    #[test]
    fn pose_metadata_round_trips_and_is_checked() {
        let m = pose_meta();
        let props = m.to_props();
        assert_eq!(NetMetadata::from_props("pose.onnx", &props).unwrap(), m);
        assert_eq!(m.pose.as_ref().unwrap().block_count(), 2);
        let mut missing = props.clone();
        missing.remove(KEY_POSE);
        let e = NetMetadata::from_props("nets/pose.onnx", &missing).unwrap_err();
        assert_eq!(e.key, KEY_POSE);
        let mut wrong = m.clone();
        wrong.pose.as_mut().unwrap().objects[1].name = "drill_2".into();
        let e = NetMetadata::from_props("nets/pose.onnx", &wrong.to_props()).unwrap_err();
        assert!(e.reason.contains("objects[1].name"), "{e}");
        let mut short = m.clone();
        short.pose.as_mut().unwrap().objects.pop();
        assert!(NetMetadata::from_props("p", &short.to_props()).is_err());
        let mut zero = m.clone();
        zero.pose.as_mut().unwrap().objects[0].crop_px = 0.0;
        assert!(NetMetadata::from_props("p", &zero.to_props()).is_err());
        let mut oblong = m;
        oblong.input.height = 96;
        let e = NetMetadata::from_props("p", &oblong.to_props()).unwrap_err();
        assert_eq!(e.key, KEY_INPUT);
    }

    #[test]
    fn input_keeps_the_frame_aspect_and_normalises_per_channel() {
        let s = InputSpec::for_frame(640, 480, 320).unwrap();
        assert_eq!((s.width, s.height), (320, 240));
        let s = InputSpec::for_frame(1920, 1080, 320).unwrap();
        assert_eq!((s.width, s.height), (320, 180));
        assert!(InputSpec::for_frame(0, 480, 320).is_err());
        assert!(InputSpec::for_frame(640, 480, 4).is_err());
        let n = InputSpec::default().normalise([255, 0, 124]);
        assert!((n[0] - (1.0 - 0.485) / 0.229).abs() < 1e-6);
        assert!((n[1] - (-0.456 / 0.224)).abs() < 1e-6);
        assert!((n[2] - ((124.0 / 255.0) - 0.406) / 0.225).abs() < 1e-5);
    }
}
