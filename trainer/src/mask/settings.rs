//! What the operator may set about masking, and the record of what a run chose.

use crate::error::{Result, TrainError};
use kreisel_hal::fsutil::{read_json, write_json_atomic};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What to do with the holes of the object's silhouette (thesis 3.1.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaskShape {
    /// The object has real holes (a paper roll seen from above): keep them; only holes smaller
    /// than [`MaskSettings::min_hole_px`] (noise) are filled.
    #[default]
    Holes,
    /// The object is convex: the mask is the convex hull of the largest component.
    Convex,
    /// Neither: every hole of the largest component is filled.
    Fill,
}

/// How masks are made. Every field has a default, so `{}` is a valid settings file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MaskSettings {
    /// Colour-difference threshold of the SR300 (0–255 units of the largest channel
    /// difference); `None` = automatic per capture (Otsu, checked against depth).
    pub threshold: Option<f32>,
    /// The same for the DSLR stills; `None` = automatic per capture.
    pub still_threshold: Option<f32>,
    /// What to do with holes.
    pub shape: MaskShape,
    /// Radius of the morphological closing and opening of the SR300 mask, pixels (0 = none).
    pub morphology_radius_px: u8,
    /// The same for the DSLR still.
    pub still_morphology_radius_px: u8,
    /// In [`MaskShape::Holes`], holes smaller than this are filled, pixels at 640×480 (scaled
    /// by area for the still).
    pub min_hole_px: u32,
    /// A largest component smaller than this (pixels at 640×480, scaled for the still) is
    /// noise: the mask is empty.
    pub min_object_px: u32,
    /// Radius of the platter; `None` = measured from the background's depth.
    pub turntable_radius_m: Option<f64>,
    /// A depth point this far above the platter plane (or the background) is object, at least;
    /// the sensor noise raises it (`depth_noise_per_m2`).
    pub min_height_m: f64,
    /// Depth noise of the RGB-D camera: σ = `depth_noise_per_m2 · z²` metres.
    pub depth_noise_per_m2: f64,
    /// Largest share of depth-certain background pixels an automatic threshold may call object.
    pub max_false_positive_rate: f64,
    /// Frames (spread over the capture) the automatic thresholds are estimated from.
    pub sample_frames: usize,
}

impl Default for MaskSettings {
    fn default() -> Self {
        MaskSettings {
            threshold: None,
            still_threshold: None,
            shape: MaskShape::Holes,
            morphology_radius_px: 1,
            still_morphology_radius_px: 2,
            min_hole_px: 40,
            min_object_px: 150,
            turntable_radius_m: None,
            min_height_m: 0.004,
            depth_noise_per_m2: 0.0025,
            max_false_positive_rate: 0.01,
            sample_frames: 8,
        }
    }
}

impl MaskSettings {
    /// Checks the values; the error names the field.
    pub fn validate(&self) -> Result<()> {
        for (name, t) in [
            ("threshold", self.threshold),
            ("still_threshold", self.still_threshold),
        ] {
            if let Some(t) = t {
                if !(t.is_finite() && (0.0..=255.0).contains(&t)) {
                    return Err(TrainError::invalid(name, format!("{t} is not in 0..=255")));
                }
            }
        }
        if let Some(r) = self.turntable_radius_m {
            if !(r.is_finite() && r > 0.0 && r < 5.0) {
                return Err(TrainError::invalid(
                    "turntable_radius_m",
                    format!("{r} is not a radius in metres"),
                ));
            }
        }
        for (name, v) in [
            ("min_height_m", self.min_height_m),
            ("depth_noise_per_m2", self.depth_noise_per_m2),
        ] {
            if !(v.is_finite() && (0.0..1.0).contains(&v)) {
                return Err(TrainError::invalid(name, format!("{v} is out of range")));
            }
        }
        if !(self.max_false_positive_rate.is_finite()
            && (0.0..1.0).contains(&self.max_false_positive_rate))
        {
            return Err(TrainError::invalid(
                "max_false_positive_rate",
                format!("{} is not a rate", self.max_false_positive_rate),
            ));
        }
        if self.sample_frames == 0 {
            return Err(TrainError::invalid("sample_frames", "must be at least 1"));
        }
        Ok(())
    }

    /// Reads and validates a settings file; errors name the file and the field.
    pub fn load(path: &Path) -> Result<Self> {
        let s: MaskSettings = read_json(path)?;
        s.validate().map_err(|e| TrainError::within(path, e))?;
        Ok(s)
    }

    /// Validates and writes the settings atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.validate()?;
        Ok(write_json_atomic(path, self)?)
    }
}

/// Where a threshold came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ThresholdSource {
    /// The operator gave it.
    Operator,
    /// Otsu's threshold, and the depth check agreed (or had too few pixels to judge).
    Otsu,
    /// Otsu's threshold failed the depth check; the threshold that best separates the
    /// depth-certain object and background pixels was taken instead.
    DepthChecked,
}

/// The threshold one camera's masks were made with, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThresholdChoice {
    /// The threshold used: colour difference > value is object.
    pub value: f32,
    /// Where it came from.
    pub source: ThresholdSource,
    /// Otsu's threshold of the sampled frames (automatic only).
    pub otsu: Option<f32>,
    /// The threshold best separating depth-certain object and background (automatic only).
    pub depth_best: Option<f32>,
    /// Share of depth-certain background pixels above `value`.
    pub false_positive_rate: Option<f64>,
    /// Share of depth-certain object pixels above `value` (colour alone; depth adds the rest).
    pub object_recall: Option<f64>,
    /// Depth-certain background and object pixels the check had.
    pub checked_pixels: [u64; 2],
}

impl ThresholdChoice {
    /// A threshold the operator gave.
    pub fn operator(value: f32) -> Self {
        ThresholdChoice {
            value,
            source: ThresholdSource::Operator,
            otsu: None,
            depth_best: None,
            false_positive_rate: None,
            object_recall: None,
            checked_pixels: [0, 0],
        }
    }
}

/// `masks/settings.json`: the settings a capture's masks were made with, and what was chosen
/// automatically.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MaskRecord {
    /// The settings as given.
    pub settings: MaskSettings,
    /// The SR300's threshold.
    pub rgbd_threshold: ThresholdChoice,
    /// The DSLR's threshold.
    pub still_threshold: ThresholdChoice,
    /// The platter radius used, metres.
    pub turntable_radius_m: f64,
    /// Whether the radius was measured from the background depth (else the operator's).
    pub turntable_radius_measured: bool,
    /// Frames the automatic thresholds were estimated from (`seq_XX/stop_YYY`).
    pub sample_frames: Vec<String>,
}

impl MaskRecord {
    /// Reads a record written by [`MaskRecord::save`].
    pub fn load(path: &Path) -> Result<Self> {
        let r: MaskRecord = read_json(path)?;
        r.settings
            .validate()
            .map_err(|e| TrainError::bad_file(path, format!("settings: {e}")))?;
        Ok(r)
    }

    /// Writes the record atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        Ok(write_json_atomic(path, self)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_files_round_trip_and_name_the_bad_field() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("mask_settings.json");
        let s = MaskSettings {
            threshold: Some(12.5),
            shape: MaskShape::Convex,
            ..MaskSettings::default()
        };
        s.save(&p).unwrap();
        assert_eq!(MaskSettings::load(&p).unwrap(), s);
        // An empty object is the defaults.
        std::fs::write(&p, b"{}").unwrap();
        assert_eq!(MaskSettings::load(&p).unwrap(), MaskSettings::default());
        std::fs::write(&p, br#"{"threshold": 300}"#).unwrap();
        let e = crate::error::chain(&MaskSettings::load(&p).unwrap_err());
        assert!(
            e.contains("mask_settings.json") && e.contains("threshold"),
            "{e}"
        );
        std::fs::write(&p, br#"{"shape": "round"}"#).unwrap();
        let e = crate::error::chain(&MaskSettings::load(&p).unwrap_err());
        assert!(
            e.contains("mask_settings.json") && e.contains("round"),
            "{e}"
        );
        std::fs::write(&p, br#"{"treshold": 3}"#).unwrap();
        let e = crate::error::chain(&MaskSettings::load(&p).unwrap_err());
        assert!(e.contains("treshold"), "{e}");
        std::fs::write(&p, br#"{"turntable_radius_m": -1}"#).unwrap();
        let e = crate::error::chain(&MaskSettings::load(&p).unwrap_err());
        assert!(e.contains("turntable_radius_m"), "{e}");
    }
}
