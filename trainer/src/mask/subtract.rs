//! Background subtraction with the turntable's rotation handled.
//!
//! The capture has one background frame, taken with the platter at its background angle. At
//! any other angle the platter's pixels (its tag ring) have moved, so the background image of
//! the platter at angle θ is the background warped by the plane-induced homography of the
//! platter top: a pixel whose ray meets the platter top (base z = 0) within the platter radius
//! at base point `X` shows the texture point that sat at `Rz(θ_bg − θ)·X` in the background.
//! The warp is done per pixel with the calibrated camera (distortion included), which is the
//! homography for an undistorted camera. The light does not turn with the platter, so the
//! warped platter is corrected by a smooth gain fitted per frame on pixels known to be
//! background. Off the platter (backdrop, table, platter side) the background is static.
//!
//! Depth (SR300 only) decides where it can: a point above the platter plane within the
//! turntable's cylinder, or in front of the background's depth, is object; a point on the
//! platter plane or on the background's depth is background. Colour decides the rest.

use crate::error::{Result, TrainError};
use image::{GrayImage, Luma, RgbImage};
use kreisel_hal::frame::DepthImage;
use kreisel_hal::geometry::{Intrinsics, Pose};
use nalgebra::{Point3, Rotation3, Vector3};

/// Depth label: no depth or undecided.
pub const DEPTH_UNKNOWN: u8 = 0;
/// Depth label: background for certain.
pub const DEPTH_BACKGROUND: u8 = 1;
/// Depth label: object for certain.
pub const DEPTH_OBJECT: u8 = 2;

/// How far beyond the platter radius an object may overhang and still count as object by
/// its height above the platter plane, metres.
const OVERHANG_M: f64 = 0.05;

/// The warp stops this far inside the platter radius: the rim (and the platter side below
/// it) looks the same at every angle, so the static background serves it better than a warp
/// that a slightly long measured radius would push onto the side, metres.
pub const RIM_MARGIN_M: f64 = 0.003;

/// A calibrated camera looking at the turntable, with each pixel's ray hit on the platter top.
#[derive(Debug, Clone)]
pub struct PlatterView {
    /// The camera's intrinsics.
    pub intrinsics: Intrinsics,
    /// The turntable base in camera coordinates.
    pub camera_from_base: Pose,
    /// The platter radius, metres.
    pub radius_m: f64,
    /// Per pixel (row-major) the base (x, y) where its ray meets the platter top, NaN where it
    /// misses the platter disk (shrunk by [`RIM_MARGIN_M`]).
    hits: Vec<[f32; 2]>,
}

impl PlatterView {
    /// Casts every pixel centre's ray onto the platter top (base z = 0, within `radius_m`
    /// less [`RIM_MARGIN_M`]).
    pub fn new(intrinsics: Intrinsics, camera_from_base: Pose, radius_m: f64) -> Self {
        let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
        let base_from_camera = camera_from_base.inverse();
        let origin = base_from_camera.translation.vector;
        let mut hits = vec![[f32::NAN; 2]; w * h];
        for v in 0..h {
            for u in 0..w {
                let p = intrinsics.backproject(u as f64 + 0.5, v as f64 + 0.5, 1.0);
                let dir = base_from_camera.rotation * p.coords;
                if dir.z.abs() < 1e-12 {
                    continue;
                }
                let t = -origin.z / dir.z;
                if t <= 0.0 {
                    continue;
                }
                let x = origin + dir * t;
                if x.x.hypot(x.y) < radius_m - RIM_MARGIN_M {
                    hits[v * w + u] = [x.x as f32, x.y as f32];
                }
            }
        }
        PlatterView {
            intrinsics,
            camera_from_base,
            radius_m,
            hits,
        }
    }

    /// The base (x, y) the ray of pixel `(u, v)` meets on the platter, if it does.
    pub fn platter_hit(&self, u: u32, v: u32) -> Option<[f32; 2]> {
        let i = v as usize * self.intrinsics.width as usize + u as usize;
        self.hits.get(i).copied().filter(|h| !h[0].is_nan())
    }

    /// The pixel count of the platter disk in this view.
    pub fn platter_pixels(&self) -> usize {
        self.hits.iter().filter(|h| !h[0].is_nan()).count()
    }
}

/// The background as the camera would see it with the platter turned by `delta_rad` from the
/// background angle: per pixel the bilinear value and the range (min, max) of the four pixels
/// it interpolates, so sub-pixel misregistration at texture edges is not a difference.
#[derive(Debug, Clone)]
pub struct WarpedBackground {
    /// Bilinear value, row-major RGB.
    pub value: Vec<[f32; 3]>,
    /// Smallest of the interpolated pixels per channel.
    pub min: Vec<[f32; 3]>,
    /// Largest of the interpolated pixels per channel.
    pub max: Vec<[f32; 3]>,
}

/// Warps `background` (seen by `view` at the background angle) to the platter turned by
/// `delta_rad` about base z. Pixels off the platter keep the background's own values. The
/// background must be the size of the view's camera.
pub fn warp_background(
    background: &RgbImage,
    view: &PlatterView,
    delta_rad: f64,
) -> Result<WarpedBackground> {
    let (w, h) = background.dimensions();
    check_view_size("background", w, h, view)?;
    let n = (w * h) as usize;
    let mut out = WarpedBackground {
        value: Vec::with_capacity(n),
        min: Vec::with_capacity(n),
        max: Vec::with_capacity(n),
    };
    let to_bg = Rotation3::from_axis_angle(&Vector3::z_axis(), -delta_rad);
    let px = |x: i64, y: i64| -> [f32; 3] {
        let x = x.clamp(0, w as i64 - 1) as u32;
        let y = y.clamp(0, h as i64 - 1) as u32;
        let p = background.get_pixel(x, y).0;
        [p[0] as f32, p[1] as f32, p[2] as f32]
    };
    for v in 0..h {
        for u in 0..w {
            let own = px(u as i64, v as i64);
            let source = view.platter_hit(u, v).and_then(|[x, y]| {
                let x0 = to_bg * Point3::new(x as f64, y as f64, 0.0);
                view.intrinsics.project(&(view.camera_from_base * x0))
            });
            match source {
                Some((su, sv)) if view.intrinsics.contains(su, sv) => {
                    let (fx, fy) = (su - 0.5, sv - 0.5);
                    let (x0, y0) = (fx.floor() as i64, fy.floor() as i64);
                    let (ax, ay) = ((fx - x0 as f64) as f32, (fy - y0 as f64) as f32);
                    let c = [
                        px(x0, y0),
                        px(x0 + 1, y0),
                        px(x0, y0 + 1),
                        px(x0 + 1, y0 + 1),
                    ];
                    let mut val = [0f32; 3];
                    let mut lo = [f32::MAX; 3];
                    let mut hi = [f32::MIN; 3];
                    for k in 0..3 {
                        val[k] = (c[0][k] * (1.0 - ax) + c[1][k] * ax) * (1.0 - ay)
                            + (c[2][k] * (1.0 - ax) + c[3][k] * ax) * ay;
                        for q in &c {
                            lo[k] = lo[k].min(q[k]);
                            hi[k] = hi[k].max(q[k]);
                        }
                    }
                    out.value.push(val);
                    out.min.push(lo);
                    out.max.push(hi);
                }
                _ => {
                    out.value.push(own);
                    out.min.push(own);
                    out.max.push(own);
                }
            }
        }
    }
    Ok(out)
}

/// A gain over the platter: `exp(q(x, y))` with `q` quadratic in base coordinates (metres).
/// The light stays put while the platter turns, so a platter point is lit differently than
/// where the background saw it; this is the ratio, fitted per frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlatterGain {
    /// Coefficients of `1, x, y, x², xy, y²`.
    pub coefficients: [f64; 6],
}

impl PlatterGain {
    /// No correction.
    pub const ONE: PlatterGain = PlatterGain {
        coefficients: [0.0; 6],
    };

    fn features(x: f64, y: f64) -> [f64; 6] {
        [1.0, x, y, x * x, x * y, y * y]
    }

    /// The gain at base `(x, y)`.
    pub fn at(&self, x: f64, y: f64) -> f64 {
        let f = Self::features(x, y);
        f.iter()
            .zip(&self.coefficients)
            .map(|(a, b)| a * b)
            .sum::<f64>()
            .exp()
    }

    /// Fits the gain from the platter pixels `usable` says are background, robustly (two
    /// trimmed refits); `ONE` when fewer than 200 pixels qualify. Images wider than 640 pixels
    /// are sampled every `width / 640` pixels each way (a smooth gain needs no more).
    pub fn fit(
        frame: &RgbImage,
        warped: &WarpedBackground,
        view: &PlatterView,
        usable: &dyn Fn(u32, u32) -> bool,
    ) -> PlatterGain {
        let (w, h) = frame.dimensions();
        if check_view_size("frame", w, h, view).is_err() || warped.value.len() != (w * h) as usize {
            return PlatterGain::ONE;
        }
        let mut samples: Vec<([f64; 6], f64)> = Vec::new();
        let stride = (w / 640).max(1) as usize;
        for v in (0..h).step_by(stride) {
            for u in (0..w).step_by(stride) {
                let Some([x, y]) = view.platter_hit(u, v) else {
                    continue;
                };
                let i = (v * w + u) as usize;
                let (lo, hi) = (warped.min[i], warped.max[i]);
                // Flat texture only (no edge inside the interpolation cell), bright enough.
                let flat = (0..3).all(|k| hi[k] - lo[k] < 6.0);
                let b = lum(warped.value[i]);
                let p = frame.get_pixel(u, v).0;
                let f = lum([p[0] as f32, p[1] as f32, p[2] as f32]);
                if !flat || b < 40.0 || f < 10.0 || !usable(u, v) {
                    continue;
                }
                let r = (f / b).ln();
                if r.abs() > 0.5 {
                    continue;
                }
                samples.push((Self::features(x as f64, y as f64), r as f64));
            }
        }
        let mut gain = PlatterGain::ONE;
        let mut keep: Vec<bool> = vec![true; samples.len()];
        for _pass in 0..3 {
            let used = keep.iter().filter(|&&k| k).count();
            if used < 200 {
                return PlatterGain::ONE;
            }
            let mut ata = nalgebra::SMatrix::<f64, 6, 6>::zeros();
            let mut atb = nalgebra::SVector::<f64, 6>::zeros();
            for ((f, r), _) in samples.iter().zip(&keep).filter(|(_, &k)| k) {
                let fv = nalgebra::SVector::<f64, 6>::from_row_slice(f);
                ata += fv * fv.transpose();
                atb += fv * *r;
            }
            // A little ridge keeps a fit over a small patch of the platter tame.
            for k in 1..6 {
                ata[(k, k)] += 1e-3 * used as f64;
            }
            let Some(c) = ata.lu().solve(&atb) else {
                return PlatterGain::ONE;
            };
            gain = PlatterGain {
                coefficients: [c[0], c[1], c[2], c[3], c[4], c[5]],
            };
            let residuals: Vec<f64> = samples
                .iter()
                .map(|(f, r)| (r - f.iter().zip(c.iter()).map(|(a, b)| a * b).sum::<f64>()).abs())
                .collect();
            let mut sorted: Vec<f64> = residuals
                .iter()
                .zip(&keep)
                .filter(|(_, &k)| k)
                .map(|(r, _)| *r)
                .collect();
            sorted.sort_by(f64::total_cmp);
            let mad = sorted[sorted.len() / 2].max(1e-3);
            for (k, r) in keep.iter_mut().zip(&residuals) {
                *k = *r < 4.0 * mad;
            }
        }
        gain
    }
}

/// Checks that an image (or the warped background) is the size of the view's camera.
fn check_view_size(what: &str, width: u32, height: u32, view: &PlatterView) -> Result<()> {
    let (w, h) = (view.intrinsics.width, view.intrinsics.height);
    if (width, height) != (w, h) {
        return Err(TrainError::invalid(
            what,
            format!("{width}×{height} image, the camera is {w}×{h}"),
        ));
    }
    Ok(())
}

fn lum(c: [f32; 3]) -> f32 {
    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
}

/// The colour difference of `frame` from the warped background, per pixel the largest channel
/// distance outside the background's interpolation range (gain-corrected on the platter),
/// rounded and clipped to 0–255. The frame and the warp must be the view camera's size.
pub fn colour_difference(
    frame: &RgbImage,
    warped: &WarpedBackground,
    view: &PlatterView,
    gain: &PlatterGain,
) -> Result<GrayImage> {
    let (w, h) = frame.dimensions();
    check_view_size("frame", w, h, view)?;
    if warped.value.len() != (w * h) as usize {
        return Err(TrainError::invalid(
            "warped background",
            "not the frame's size",
        ));
    }
    let mut out = GrayImage::new(w, h);
    for v in 0..h {
        for u in 0..w {
            let i = (v * w + u) as usize;
            let g = match view.platter_hit(u, v) {
                Some([x, y]) => gain.at(x as f64, y as f64) as f32,
                None => 1.0,
            };
            let p = frame.get_pixel(u, v).0;
            let mut d = 0f32;
            for (k, &c) in p.iter().enumerate() {
                let c = c as f32;
                let lo = warped.min[i][k] * g;
                let hi = warped.max[i][k] * g;
                d = d.max(c - hi).max(lo - c);
            }
            out.put_pixel(u, v, Luma([d.round().clamp(0.0, 255.0) as u8]));
        }
    }
    Ok(out)
}

/// What depth says about each pixel of an SR300 frame: [`DEPTH_OBJECT`] (more than
/// `tol = max(min_height_m, 4σ)` above the platter plane within the turntable's cylinder, or
/// more than `max(tol, 6σ)` in front of the background's depth), [`DEPTH_BACKGROUND`] (within
/// `tol / 2` of the platter plane on the platter, or of the background's depth), else
/// [`DEPTH_UNKNOWN`]; σ = `depth_noise_per_m2 · z²`.
#[allow(clippy::too_many_arguments)]
pub fn depth_labels(
    depth: &DepthImage,
    background_depth: &DepthImage,
    depth_scale_m: f64,
    view: &PlatterView,
    min_height_m: f64,
    depth_noise_per_m2: f64,
) -> Result<GrayImage> {
    let (w, h) = depth.dimensions();
    check_view_size("depth", w, h, view)?;
    check_view_size(
        "background depth",
        background_depth.width(),
        background_depth.height(),
        view,
    )?;
    let base_from_camera = view.camera_from_base.inverse();
    let mut out = GrayImage::new(w, h);
    for v in 0..h {
        for u in 0..w {
            let d = depth.get_pixel(u, v)[0] as f64 * depth_scale_m;
            if d <= 0.0 {
                continue;
            }
            let p = view
                .intrinsics
                .backproject(u as f64 + 0.5, v as f64 + 0.5, d);
            let x = base_from_camera * p;
            let r = x.x.hypot(x.y);
            let sigma = depth_noise_per_m2 * d * d;
            let tol = min_height_m.max(4.0 * sigma);
            let bd = background_depth.get_pixel(u, v)[0] as f64 * depth_scale_m;
            let above = x.z > tol && r < view.radius_m + OVERHANG_M;
            // Two noisy depths: their difference has √2 σ.
            let in_front = bd > 0.0 && d < bd - tol.max(6.0 * sigma);
            let label = if above || in_front {
                DEPTH_OBJECT
            } else if (x.z.abs() < tol / 2.0 && r < view.radius_m)
                || (bd > 0.0 && (d - bd).abs() < tol / 2.0)
            {
                // Half the object tolerance: the bottom millimetres of an object standing on
                // the platter stay undecided (colour decides) rather than certain background.
                DEPTH_BACKGROUND
            } else {
                DEPTH_UNKNOWN
            };
            out.put_pixel(u, v, Luma([label]));
        }
    }
    Ok(out)
}

/// The platter radius measured from the background depth: the platter top is the set of
/// points on the base plane around the axis; the radius is where that set ends (the first gap
/// of 15 mm in the radial histogram of on-plane points), `None` if no platter is seen.
pub fn measure_platter_radius(
    background_depth: &DepthImage,
    depth_scale_m: f64,
    intrinsics: &Intrinsics,
    camera_from_base: &Pose,
    tol_m: f64,
) -> Option<f64> {
    const BIN_M: f64 = 0.005;
    const BINS: usize = 400; // 2 m
    let base_from_camera = camera_from_base.inverse();
    let mut hist = vec![0u32; BINS];
    let mut max_r = vec![0f64; BINS];
    for (u, v, p) in background_depth.enumerate_pixels() {
        let d = p[0] as f64 * depth_scale_m;
        if d <= 0.0 {
            continue;
        }
        let x = base_from_camera * intrinsics.backproject(u as f64 + 0.5, v as f64 + 0.5, d);
        if x.z.abs() < tol_m {
            let r = x.x.hypot(x.y);
            let b = (r / BIN_M) as usize;
            if b < BINS {
                hist[b] += 1;
                max_r[b] = max_r[b].max(r);
            }
        }
    }
    let mut last = None;
    let mut empty = 0;
    for (b, &c) in hist.iter().enumerate() {
        if c >= 3 {
            last = Some(b);
            empty = 0;
        } else if last.is_some() {
            empty += 1;
            if empty >= 3 {
                break;
            }
        } else if b >= 4 {
            // Nothing on the plane near the axis: no platter in view.
            return None;
        }
    }
    last.map(|b| max_r[b])
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;
    use kreisel_hal::geometry::look_at;
    use proptest::prelude::*;

    /// A smooth texture on the platter (turntable coordinates), and a static value elsewhere.
    fn texture(x: f64, y: f64) -> f64 {
        128.0 + 60.0 * (25.0 * x).sin() * (18.0 * y + 0.3).cos() + 300.0 * x * y
    }

    /// Renders the platter at `angle_rad` by ray casting: what a camera would see.
    fn render(view: &PlatterView, angle_rad: f64) -> RgbImage {
        let (w, h) = (view.intrinsics.width, view.intrinsics.height);
        let base_from_camera = view.camera_from_base.inverse();
        let o = base_from_camera.translation.vector;
        RgbImage::from_fn(w, h, |u, v| {
            let p = view
                .intrinsics
                .backproject(u as f64 + 0.5, v as f64 + 0.5, 1.0);
            let d = base_from_camera.rotation * p.coords;
            let t = -o.z / d.z;
            let x = o + d * t;
            let value = if t > 0.0 && x.x.hypot(x.y) < view.radius_m {
                // Turntable coordinates of the base point.
                let (s, c) = (-angle_rad).sin_cos();
                texture(c * x.x - s * x.y, s * x.x + c * x.y)
            } else {
                40.0 + (u % 7) as f64
            };
            let g = value.round().clamp(0.0, 255.0) as u8;
            Rgb([g, g / 2, 255 - g])
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn warped_background_is_the_platter_at_the_new_angle(
            angle in -3.1f64..3.1, eye_x in -0.3f64..0.3, eye_y in -0.7f64..-0.4,
            eye_z in 0.25f64..0.6,
        ) {
            let intrinsics = Intrinsics::from_hfov(160, 120, 1.0);
            let camera_from_base = look_at(
                &Point3::new(eye_x, eye_y, eye_z),
                &Point3::new(0.0, 0.0, 0.0),
                &Vector3::z(),
            );
            let view = PlatterView::new(intrinsics, camera_from_base, 0.2);
            prop_assume!(view.platter_pixels() > 2000);
            let background = render(&view, 0.0);
            let frame = render(&view, angle);
            let warped = warp_background(&background, &view, angle).unwrap();
            let diff = colour_difference(&frame, &warped, &view, &PlatterGain::ONE).unwrap();
            // Within the interpolation range (plus rounding) nearly everywhere on the platter
            // (at the rim the interpolated pixels straddle the platter's edge).
            let mut bad = 0;
            for (u, v, d) in diff.enumerate_pixels() {
                if view.platter_hit(u, v).is_some() && d[0] > 2 {
                    bad += 1;
                }
            }
            prop_assert!(bad * 100 < view.platter_pixels(), "{bad} of {}", view.platter_pixels());
            // Without the warp the platter differs a lot (the test would catch a no-op warp).
            let unwarped = warp_background(&background, &view, 0.0).unwrap();
            let plain = colour_difference(&frame, &unwarped, &view, &PlatterGain::ONE).unwrap();
            let moved = plain.pixels().filter(|d| d[0] > 2).count();
            prop_assume!(angle.abs() > 0.2);
            prop_assert!(moved > view.platter_pixels() / 4, "{moved}");
        }
    }

    #[test]
    fn gain_fit_recovers_a_smooth_lighting_change() {
        let intrinsics = Intrinsics::from_hfov(160, 120, 1.0);
        let camera_from_base = look_at(
            &Point3::new(0.0, -0.5, 0.4),
            &Point3::new(0.0, 0.0, 0.0),
            &Vector3::z(),
        );
        let view = PlatterView::new(intrinsics, camera_from_base, 0.2);
        let background = RgbImage::from_pixel(160, 120, Rgb([200, 180, 160]));
        let truth = PlatterGain {
            coefficients: [0.05, 0.4, -0.3, 0.0, 0.0, 0.0],
        };
        let mut frame = background.clone();
        for (u, v, p) in frame.enumerate_pixels_mut() {
            if let Some([x, y]) = view.platter_hit(u, v) {
                let g = truth.at(x as f64, y as f64);
                for c in &mut p.0 {
                    *c = (*c as f64 * g).round().min(255.0) as u8;
                }
            }
        }
        let warped = warp_background(&background, &view, 0.0).unwrap();
        let fitted = PlatterGain::fit(&frame, &warped, &view, &|_, _| true);
        for (x, y) in [(0.0, 0.0), (0.1, -0.1), (-0.15, 0.05)] {
            assert!(
                (fitted.at(x, y) - truth.at(x, y)).abs() < 0.01,
                "{x} {y}: {} vs {}",
                fitted.at(x, y),
                truth.at(x, y)
            );
        }
        let diff = colour_difference(&frame, &warped, &view, &fitted).unwrap();
        // A frame of another size is refused, not a panic.
        assert!(colour_difference(&RgbImage::new(10, 10), &warped, &view, &fitted).is_err());
        assert!(warp_background(&RgbImage::new(10, 10), &view, 0.1).is_err());
        assert!(diff.pixels().all(|d| d[0] <= 2));
    }

    #[test]
    fn platter_radius_is_measured_from_depth() {
        let intrinsics = Intrinsics::from_hfov(160, 120, 1.2);
        let camera_from_base = look_at(
            &Point3::new(0.05, -0.5, 0.45),
            &Point3::new(0.0, 0.0, 0.0),
            &Vector3::z(),
        );
        let scale = 1.0 / 8000.0;
        let base_from_camera = camera_from_base.inverse();
        let o = base_from_camera.translation.vector;
        // Platter top (radius 0.17) over a table 6 cm lower.
        let depth = DepthImage::from_fn(160, 120, |u, v| {
            let p = intrinsics.backproject(u as f64 + 0.5, v as f64 + 0.5, 1.0);
            let d = base_from_camera.rotation * p.coords;
            let t0 = -o.z / d.z;
            let x0 = o + d * t0;
            let t = if x0.x.hypot(x0.y) < 0.17 {
                t0
            } else {
                (-0.06 - o.z) / d.z
            };
            Luma([(t * p.z / scale).round() as u16])
        });
        let r =
            measure_platter_radius(&depth, scale, &intrinsics, &camera_from_base, 0.004).unwrap();
        assert!((r - 0.17).abs() < 0.004, "{r}");
        let flat = DepthImage::new(160, 120);
        assert_eq!(
            measure_platter_radius(&flat, scale, &intrinsics, &camera_from_base, 0.004),
            None
        );
    }
}
