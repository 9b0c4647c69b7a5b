//! One frame's masks: the SR300 (colour + depth) and the DSLR still (colour, seeded by the
//! SR300's depth mapped through the calibration).

use super::morph::{clean_mask, dilate_diamond, dilate_square, erode_diamond, OBJECT};
use super::settings::MaskSettings;
use super::subtract::*;
use super::threshold::Histogram;
use crate::error::{Result, TrainError};
use image::{GrayImage, Luma, RgbImage};
use kreisel_capture::calibration::format::Calibration;
use kreisel_hal::frame::DepthImage;
use kreisel_hal::geometry::Pose;

/// The background frame of a capture: turntable empty.
#[derive(Debug, Clone)]
pub struct Background {
    /// SR300 colour.
    pub colour: RgbImage,
    /// SR300 depth registered to colour.
    pub depth: DepthImage,
    /// The DSLR still.
    pub still: RgbImage,
    /// The platter's angle when it was taken, radians.
    pub turntable_angle_rad: f64,
}

/// One stop's images.
#[derive(Debug, Clone)]
pub struct StopImages {
    /// SR300 colour.
    pub colour: RgbImage,
    /// SR300 depth registered to colour.
    pub depth: DepthImage,
    /// The DSLR still.
    pub still: RgbImage,
    /// The platter's angle, radians.
    pub turntable_angle_rad: f64,
}

/// What subtraction found in one SR300 frame, before thresholding.
#[derive(Debug, Clone)]
pub struct RgbdAnalysis {
    /// Colour difference from the rotated background, 0–255.
    pub difference: GrayImage,
    /// Depth labels ([`DEPTH_OBJECT`], [`DEPTH_BACKGROUND`], [`DEPTH_UNKNOWN`]).
    pub depth: GrayImage,
}

/// What subtraction found in one DSLR still, before thresholding.
#[derive(Debug, Clone)]
pub struct StillAnalysis {
    /// Colour difference from the rotated background, 0–255.
    pub difference: GrayImage,
    /// Pixels where an SR300 depth-certain object point lands (255).
    pub seed_object: GrayImage,
    /// Pixels where an SR300 depth-certain background point lands, away from the object (255).
    pub seed_background: GrayImage,
}

/// Everything needed to mask a capture's frames: the calibrated views of both cameras with
/// their platter rays, the background, the settings.
#[derive(Debug, Clone)]
pub struct Masker {
    /// The settings.
    pub settings: MaskSettings,
    /// The SR300's view.
    pub rgbd_view: PlatterView,
    /// The DSLR's view.
    pub still_view: PlatterView,
    /// `still_from_rgbd`.
    pub still_from_rgbd: Pose,
    /// Metres per depth unit.
    pub depth_scale_m: f64,
    /// The background frame.
    pub background: Background,
}

/// Where depth is certain of background, a colour difference must exceed this many times the
/// threshold to count as object (shadows, reflections and sensor noise on the platter are not).
pub const VETO_FACTOR: f32 = 3.0;

/// Depth tolerance for the radius measurement (on-plane points), metres.
const PLANE_TOL_M: f64 = 0.004;

/// Object seed pixels closer than this to a background seed in the still make the background
/// seed doubtful (the still may see the object there from its other viewpoint), pixels.
const SEED_CLEARANCE_PX: u32 = 12;

impl Masker {
    /// Sets up the views from `calibration` (which must have the still camera) for images the
    /// size of `background`'s; the platter radius is the settings' or measured from the
    /// background depth. Returns the masker and whether the radius was measured.
    pub fn new(
        calibration: &Calibration,
        background: Background,
        depth_scale_m: f64,
        settings: &MaskSettings,
    ) -> Result<(Self, bool)> {
        settings.validate()?;
        let rgbd = &calibration.rgbd;
        let still = calibration.still.as_ref().ok_or_else(|| {
            TrainError::invalid(
                "calibration.still",
                "no still camera: cannot mask the stills",
            )
        })?;
        let rgbd_from_base = rgbd.camera_from_base()?;
        let still_from_base = still.camera_from_base()?;
        let still_from_rgbd = match calibration.still_from_rgbd()? {
            Some(p) => p,
            None => still_from_base * rgbd_from_base.inverse(),
        };
        check_size(
            "background rgb",
            &background.colour,
            rgbd.intrinsics.width,
            rgbd.intrinsics.height,
        )?;
        check_size(
            "background depth",
            &background.depth,
            rgbd.intrinsics.width,
            rgbd.intrinsics.height,
        )?;
        check_size(
            "background still",
            &background.still,
            still.intrinsics.width,
            still.intrinsics.height,
        )?;
        if !(depth_scale_m.is_finite() && depth_scale_m > 0.0) {
            return Err(TrainError::invalid(
                "depth_scale_m",
                format!("{depth_scale_m} is not a scale"),
            ));
        }
        let (radius_m, measured) = match settings.turntable_radius_m {
            Some(r) => (r, false),
            None => {
                let r = measure_platter_radius(
                    &background.depth,
                    depth_scale_m,
                    &rgbd.intrinsics,
                    &rgbd_from_base,
                    PLANE_TOL_M,
                )
                .ok_or_else(|| {
                    TrainError::invalid(
                        "turntable_radius_m",
                        "the background depth shows no platter around the calibrated axis; give the radius",
                    )
                })?;
                (r, true)
            }
        };
        Ok((
            Masker {
                settings: settings.clone(),
                rgbd_view: PlatterView::new(rgbd.intrinsics, rgbd_from_base, radius_m),
                still_view: PlatterView::new(still.intrinsics, still_from_base, radius_m),
                still_from_rgbd,
                depth_scale_m,
                background,
            },
            measured,
        ))
    }

    /// Checks a stop's image sizes against the calibration.
    pub fn check_stop(&self, stop: &StopImages) -> Result<()> {
        let (ri, si) = (&self.rgbd_view.intrinsics, &self.still_view.intrinsics);
        check_size("rgb", &stop.colour, ri.width, ri.height)?;
        check_size("depth", &stop.depth, ri.width, ri.height)?;
        check_size("still", &stop.still, si.width, si.height)?;
        if !stop.turntable_angle_rad.is_finite() {
            return Err(TrainError::invalid("turntable_angle", "not finite"));
        }
        Ok(())
    }

    /// Subtracts the rotated background from an SR300 frame.
    pub fn analyse_rgbd(&self, stop: &StopImages) -> Result<RgbdAnalysis> {
        self.check_stop(stop)?;
        let s = &self.settings;
        let depth = depth_labels(
            &stop.depth,
            &self.background.depth,
            self.depth_scale_m,
            &self.rgbd_view,
            s.min_height_m,
            s.depth_noise_per_m2,
        )?;
        let delta = stop.turntable_angle_rad - self.background.turntable_angle_rad;
        let warped = warp_background(&self.background.colour, &self.rgbd_view, delta)?;
        let gain = PlatterGain::fit(&stop.colour, &warped, &self.rgbd_view, &|u, v| {
            depth.get_pixel(u, v)[0] == DEPTH_BACKGROUND
        });
        let difference = colour_difference(&stop.colour, &warped, &self.rgbd_view, &gain)?;
        Ok(RgbdAnalysis { difference, depth })
    }

    /// Subtracts the rotated background from the still, seeded by the SR300 frame: the depth
    /// points of its mask `rgbd_mask` (as made by [`Masker::rgbd_mask`]) mapped into the still
    /// are object, its depth-certain background points away from the mask are background.
    pub fn analyse_still(
        &self,
        stop: &StopImages,
        rgbd: &RgbdAnalysis,
        rgbd_mask: &GrayImage,
    ) -> Result<StillAnalysis> {
        self.check_stop(stop)?;
        if rgbd_mask.dimensions() != rgbd.depth.dimensions() {
            return Err(TrainError::invalid(
                "rgbd_mask",
                "not the SR300 frame's size",
            ));
        }
        let si = &self.still_view.intrinsics;
        let ri = &self.rgbd_view.intrinsics;
        let mut seed_object = GrayImage::new(si.width, si.height);
        let mut seed_background = GrayImage::new(si.width, si.height);
        let near_mask = dilate_square(rgbd_mask, 2);
        for (u, v, raw) in stop.depth.enumerate_pixels() {
            let in_mask = rgbd_mask.get_pixel(u, v)[0] != 0;
            let background = near_mask.get_pixel(u, v)[0] == 0
                && rgbd.depth.get_pixel(u, v)[0] == DEPTH_BACKGROUND;
            if raw[0] == 0 || !(in_mask || background) {
                continue;
            }
            let d = raw[0] as f64 * self.depth_scale_m;
            let p = self.still_from_rgbd * ri.backproject(u as f64 + 0.5, v as f64 + 0.5, d);
            let Some((su, sv)) = si.project(&p) else {
                continue;
            };
            let target = if in_mask {
                &mut seed_object
            } else {
                &mut seed_background
            };
            splat(target, su, sv);
        }
        let near_object = dilate_square(&seed_object, SEED_CLEARANCE_PX);
        for (b, n) in seed_background.pixels_mut().zip(near_object.pixels()) {
            if n[0] != 0 {
                b[0] = 0;
            }
        }
        let delta = stop.turntable_angle_rad - self.background.turntable_angle_rad;
        let warped = warp_background(&self.background.still, &self.still_view, delta)?;
        let gain = PlatterGain::fit(&stop.still, &warped, &self.still_view, &|u, v| {
            seed_background.get_pixel(u, v)[0] != 0
        });
        let difference = colour_difference(&stop.still, &warped, &self.still_view, &gain)?;
        Ok(StillAnalysis {
            difference,
            seed_object,
            seed_background,
        })
    }

    /// The SR300 mask at `threshold`: colour difference above it (unless depth is certain of
    /// background and the difference below [`VETO_FACTOR`] × the threshold) or depth-certain
    /// object, cleaned up ([`clean_mask`]).
    pub fn rgbd_mask(&self, a: &RgbdAnalysis, threshold: f32) -> GrayImage {
        let mut raw = GrayImage::new(a.difference.width(), a.difference.height());
        for ((o, d), l) in raw
            .pixels_mut()
            .zip(a.difference.pixels())
            .zip(a.depth.pixels())
        {
            let d = d[0] as f32;
            let vetoed = l[0] == DEPTH_BACKGROUND && d < VETO_FACTOR * threshold;
            if (d > threshold && !vetoed) || l[0] == DEPTH_OBJECT {
                o[0] = OBJECT;
            }
        }
        let s = &self.settings;
        clean_mask(
            &raw,
            s.morphology_radius_px,
            s.min_object_px,
            s.shape,
            s.min_hole_px,
        )
    }

    /// The still mask at `threshold`: colour difference above it (unless an SR300 background
    /// point lands there and the difference is below [`VETO_FACTOR`] × the threshold) or the
    /// (closed) object seed,
    /// cleaned up; pixel counts of the settings scale with the image area.
    pub fn still_mask(&self, a: &StillAnalysis, threshold: f32) -> GrayImage {
        let seed = erode_diamond(&dilate_diamond(&a.seed_object, 2), 2);
        let mut raw = GrayImage::new(a.difference.width(), a.difference.height());
        for (((o, d), sd), bg) in raw
            .pixels_mut()
            .zip(a.difference.pixels())
            .zip(seed.pixels())
            .zip(a.seed_background.pixels())
        {
            let d = d[0] as f32;
            let vetoed = bg[0] != 0 && d < VETO_FACTOR * threshold;
            if (d > threshold && !vetoed) || sd[0] != 0 {
                o[0] = OBJECT;
            }
        }
        let s = &self.settings;
        let area = (self.still_view.intrinsics.width as f64
            * self.still_view.intrinsics.height as f64)
            / (self.rgbd_view.intrinsics.width as f64 * self.rgbd_view.intrinsics.height as f64);
        let scale = |n: u32| (n as f64 * area).round().min(u32::MAX as f64) as u32;
        clean_mask(
            &raw,
            s.still_morphology_radius_px,
            scale(s.min_object_px),
            s.shape,
            scale(s.min_hole_px),
        )
    }
}

/// Adds an SR300 frame's colour differences to the histograms for the automatic threshold:
/// all pixels, depth-certain background, depth-certain object.
pub fn add_rgbd_histograms(a: &RgbdAnalysis, hists: &mut [Histogram; 3]) {
    for (d, l) in a.difference.pixels().zip(a.depth.pixels()) {
        let d = d[0] as usize;
        hists[0][d] += 1;
        match l[0] {
            DEPTH_BACKGROUND => hists[1][d] += 1,
            DEPTH_OBJECT => hists[2][d] += 1,
            _ => {}
        }
    }
}

/// The same for a still, with the SR300's seeds as the certain pixels.
pub fn add_still_histograms(a: &StillAnalysis, hists: &mut [Histogram; 3]) {
    for ((d, b), o) in a
        .difference
        .pixels()
        .zip(a.seed_background.pixels())
        .zip(a.seed_object.pixels())
    {
        let d = d[0] as usize;
        hists[0][d] += 1;
        if b[0] != 0 {
            hists[1][d] += 1;
        }
        if o[0] != 0 {
            hists[2][d] += 1;
        }
    }
}

/// Marks the 3×3 pixels around the pixel containing `(u, v)`.
fn splat(img: &mut GrayImage, u: f64, v: f64) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (cu, cv) = (u.floor() as i64, v.floor() as i64);
    for y in cv - 1..=cv + 1 {
        for x in cu - 1..=cu + 1 {
            if x >= 0 && y >= 0 && x < w && y < h {
                img.put_pixel(x as u32, y as u32, Luma([OBJECT]));
            }
        }
    }
}

fn check_size<P: image::Pixel>(
    what: &str,
    img: &image::ImageBuffer<P, Vec<P::Subpixel>>,
    width: u32,
    height: u32,
) -> Result<()> {
    if img.dimensions() != (width, height) {
        return Err(TrainError::invalid(
            what,
            format!(
                "{}×{} image, the calibration's camera is {width}×{height}",
                img.width(),
                img.height()
            ),
        ));
    }
    Ok(())
}
