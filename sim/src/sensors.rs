//! Sensor models: what the SR300 and the D3400 make of a rendered image.
//!
//! The renderer gives exact colour, depth and surface properties; these functions add what a
//! real sensor adds: colour noise, depth noise growing with z², the SR300's depth range and its
//! holes (at depth edges, on dark or shiny surfaces, at grazing angles), depth quantisation,
//! and the DSLR's JPEG. They are pure functions of a render and a seeded random stream, so a
//! frame's bytes depend only on the seed and the frame's number.

use crate::raster::RenderOutput;
use image::{GrayImage, RgbImage};
use kreisel_hal::frame::{DepthImage, FrameTruth};
use kreisel_hal::geometry::{Intrinsics, Pose};
use rand::{Rng, RngCore, SeedableRng};
use rand_pcg::Pcg64Mcg;
use std::time::Duration;

/// The Intel RealSense SR300 as simulated.
#[derive(Debug, Clone)]
pub struct Sr300Model {
    /// Colour intrinsics; depth is registered to colour.
    pub intrinsics: Intrinsics,
    /// Frame period (30 Hz).
    pub frame_period: Duration,
    /// Delay between exposure and the frame being available on the host.
    pub latency: Duration,
    /// Frames kept in the host-side queue (a consumer polling late loses the oldest).
    pub queue_frames: usize,
    /// Depth range, metres; outside it depth is 0.
    pub min_depth_m: f64,
    pub max_depth_m: f64,
    /// Depth noise standard deviation = `depth_noise_per_m2 · z²` (metres).
    pub depth_noise_per_m2: f64,
    /// Metres per depth unit.
    pub depth_scale_m: f64,
    /// A depth step larger than this to a neighbour (relative to z) makes an edge hole.
    pub edge_jump_rel: f64,
    /// Probability that an edge pixel is a hole.
    pub edge_hole_probability: f64,
    /// Albedo luminance (0–255) below which the IR pattern is too weak: a hole.
    pub dark_albedo: u8,
    /// Probability that a dark pixel is a hole.
    pub dark_hole_probability: f64,
    /// Shiny surfaces seen nearly head-on (cos > this) saturate the IR camera: a hole.
    pub specular_cos: f32,
    /// Surfaces seen at grazing angles (cos < this) return no depth.
    pub grazing_cos: f32,
    /// Colour noise standard deviation (0–255 units).
    pub colour_noise: f32,
    /// Probability that a frame is dropped (USB), and that a burst of drops starts.
    pub drop_probability: f64,
    pub burst_probability: f64,
    /// Frames lost in a burst.
    pub burst_frames: u64,
    /// Device clock = sim time · (1 + drift) + offset.
    pub clock_offset_ns: i64,
    pub clock_drift_ppm: f64,
    /// Error of the driver's mapping of device time to host time (standard deviation).
    pub host_time_error: Duration,
}

impl Default for Sr300Model {
    fn default() -> Self {
        Sr300Model {
            intrinsics: Intrinsics {
                width: 640,
                height: 480,
                fx: 617.2,
                fy: 617.2,
                cx: 318.6,
                cy: 243.1,
                distortion: Default::default(),
            },
            frame_period: Duration::from_nanos(33_333_333),
            latency: Duration::from_millis(35),
            queue_frames: 90,
            min_depth_m: 0.2,
            max_depth_m: 1.5,
            depth_noise_per_m2: 0.0025,
            depth_scale_m: 1.0 / 8000.0,
            edge_jump_rel: 0.03,
            edge_hole_probability: 0.7,
            dark_albedo: 28,
            dark_hole_probability: 0.85,
            specular_cos: 0.97,
            grazing_cos: 0.12,
            colour_noise: 2.0,
            drop_probability: 0.01,
            burst_probability: 0.004,
            burst_frames: 12,
            clock_offset_ns: 7_342_000_000,
            clock_drift_ppm: 25.0,
            host_time_error: Duration::from_micros(400),
        }
    }
}

/// The Nikon D3400 as simulated.
#[derive(Debug, Clone)]
pub struct D3400Model {
    /// Sensor resolution and focal length in pixels of the full sensor (6000×4000, 23.5 mm wide).
    pub sensor: Intrinsics,
    /// Width the still is rendered and delivered at (height keeps the 3:2 aspect).
    pub width: u32,
    /// Shutter lag after the trigger, uniform in this range.
    pub shutter_lag_min: Duration,
    pub shutter_lag_max: Duration,
    /// What the driver assumes the lag to be (host_time = trigger + nominal lag).
    pub nominal_shutter_lag: Duration,
    /// Capture + download time after the exposure, uniform in this range.
    pub download_min: Duration,
    pub download_max: Duration,
    pub jpeg_quality: u8,
    pub colour_noise: f32,
    /// Camera clock = sim time · (1 + drift) + offset, truncated to 10 ms (EXIF SubSecTime).
    pub clock_offset_ns: i64,
    pub clock_drift_ppm: f64,
}

/// Focal length of the simulated D3400's lens, millimetres.
pub const D3400_FOCAL_MM: f64 = 35.0;
/// Width of the D3400's sensor, millimetres.
pub const D3400_SENSOR_WIDTH_MM: f64 = 23.5;

impl Default for D3400Model {
    fn default() -> Self {
        let fx = D3400_FOCAL_MM / D3400_SENSOR_WIDTH_MM * 6000.0;
        D3400Model {
            sensor: Intrinsics {
                width: 6000,
                height: 4000,
                fx,
                fy: fx,
                cx: 3004.0,
                cy: 1996.0,
                distortion: Default::default(),
            },
            width: 1200,
            shutter_lag_min: Duration::from_millis(50),
            shutter_lag_max: Duration::from_millis(120),
            nominal_shutter_lag: Duration::from_millis(85),
            download_min: Duration::from_millis(900),
            download_max: Duration::from_millis(1900),
            jpeg_quality: 92,
            colour_noise: 1.0,
            clock_offset_ns: -3_217_000_000,
            clock_drift_ppm: -40.0,
        }
    }
}

impl D3400Model {
    /// Intrinsics at the delivered resolution.
    pub fn intrinsics(&self) -> Intrinsics {
        let height =
            ((self.width as u64 * self.sensor.height as u64) / self.sensor.width as u64) as u32;
        self.sensor.scaled_to(self.width, height)
    }
}

/// Gaussian noise from a table: the sensor models need millions of samples per frame, and a
/// table lookup is ~10× faster than Box–Muller while being exactly as repeatable.
struct NoiseTable {
    values: Vec<f32>,
}

impl NoiseTable {
    fn new() -> Self {
        // Inverse CDF at evenly spaced probabilities: an exact standard-normal sample set.
        let n = 4096;
        let values = (0..n)
            .map(|i| inverse_normal_cdf((i as f64 + 0.5) / n as f64) as f32)
            .collect();
        NoiseTable { values }
    }
    #[inline]
    fn sample(&self, rng: &mut impl RngCore) -> f32 {
        self.values[(rng.next_u32() >> 20) as usize]
    }
}

/// Acklam's rational approximation of the standard normal quantile (|error| < 1.2e-9).
#[allow(clippy::excessive_precision)]
fn inverse_normal_cdf(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383577518672690e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    let pl = 0.02425;
    if p < pl {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p <= 1.0 - pl {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        -inverse_normal_cdf(1.0 - p)
    }
}

fn noise_table() -> &'static NoiseTable {
    static TABLE: std::sync::OnceLock<NoiseTable> = std::sync::OnceLock::new();
    TABLE.get_or_init(NoiseTable::new)
}

/// A random stream for one frame of one device, independent of every other frame.
pub fn frame_rng(seed: u64, device: u64, frame: u64) -> Pcg64Mcg {
    let mix = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(device.wrapping_mul(0xC2B2_AE3D_27D4_EB4F))
        .wrapping_add(frame.wrapping_mul(0x1656_67B1_9E37_79F9));
    Pcg64Mcg::seed_from_u64(mix)
}

/// Adds Gaussian colour noise.
pub fn noisy_colour(colour: &RgbImage, sigma: f32, rng: &mut impl RngCore) -> RgbImage {
    let table = noise_table();
    let mut out = colour.clone();
    if sigma > 0.0 {
        for v in out.iter_mut() {
            let n = table.sample(rng) * sigma;
            *v = (*v as f32 + n).round().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// The SR300's depth image of a render.
pub fn sr300_depth(render: &RenderOutput, model: &Sr300Model, rng: &mut impl Rng) -> DepthImage {
    let (w, h) = (render.width as usize, render.height as usize);
    let table = noise_table();
    let z = &render.depth_m;
    let mut out = DepthImage::new(render.width, render.height);
    let buf: &mut [u16] = &mut out;
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let zi = z[i] as f64;
            if zi <= 0.0 || zi < model.min_depth_m || zi > model.max_depth_m {
                continue;
            }
            // Depth edges: the IR pattern is occluded or mixed at discontinuities.
            let mut edge = false;
            for (dx, dy) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                    continue;
                }
                let zn = z[ny as usize * w + nx as usize] as f64;
                if zn <= 0.0 || (zn - zi).abs() > model.edge_jump_rel * zi {
                    edge = true;
                    break;
                }
            }
            let u: f64 = rng.random();
            if edge && u < model.edge_hole_probability {
                continue;
            }
            if render.albedo_luma[i] < model.dark_albedo && u < model.dark_hole_probability {
                continue;
            }
            let cos = render.normal_dot_view[i];
            if cos < model.grazing_cos || (render.shiny[i] && cos > model.specular_cos) {
                continue;
            }
            let sigma = model.depth_noise_per_m2 * zi * zi;
            let noisy = zi + table.sample(rng) as f64 * sigma;
            let units = (noisy / model.depth_scale_m).round();
            buf[i] = units.clamp(1.0, u16::MAX as f64) as u16;
        }
    }
    out
}

/// Exact ground truth of a render: masks and labels, with the poses the caller knows.
pub fn truth_of(
    render: &RenderOutput,
    camera_from_object: Option<Pose>,
    camera_from_base: Pose,
    turntable_angle_rad: f64,
) -> FrameTruth {
    let labels = GrayImage::from_raw(render.width, render.height, render.label.clone())
        .unwrap_or_else(|| GrayImage::new(render.width, render.height));
    let mask_pixels: Vec<u8> = render
        .label
        .iter()
        .map(|&l| {
            if l == crate::scene::LABEL_OBJECT {
                255
            } else {
                0
            }
        })
        .collect();
    let mask = GrayImage::from_raw(render.width, render.height, mask_pixels)
        .unwrap_or_else(|| GrayImage::new(render.width, render.height));
    FrameTruth {
        camera_from_object,
        camera_from_base,
        turntable_angle_rad,
        mask,
        labels,
    }
}

/// Encodes a still as the camera would write it.
pub fn encode_jpeg(image: &RgbImage, quality: u8) -> kreisel_hal::Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality);
    enc.encode_image(image)
        .map_err(|e| kreisel_hal::HalError::invalid("jpeg", e.to_string()))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_table_is_standard_normal() {
        let t = noise_table();
        let n = t.values.len() as f64;
        let mean: f64 = t.values.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var: f64 = t
            .values
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n;
        assert!(mean.abs() < 1e-6, "{mean}");
        assert!((var - 1.0).abs() < 0.01, "{var}");
    }

    #[test]
    fn d3400_intrinsics_scale_from_the_sensor() {
        let m = D3400Model::default();
        let k = m.intrinsics();
        assert_eq!((k.width, k.height), (1200, 800));
        assert!((k.fx - m.sensor.fx / 5.0).abs() < 1e-9);
    }

    #[test]
    fn frame_rngs_differ_per_frame_and_repeat_per_seed() {
        let a: u64 = frame_rng(1, 0, 5).next_u64();
        assert_eq!(a, frame_rng(1, 0, 5).next_u64());
        assert_ne!(a, frame_rng(1, 0, 6).next_u64());
        assert_ne!(a, frame_rng(2, 0, 5).next_u64());
        assert_ne!(a, frame_rng(1, 1, 5).next_u64());
    }
}
