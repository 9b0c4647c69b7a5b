//! Coloured point clouds: back-projection of masked RGB-D views into the sequence (turntable)
//! frame, fusion of the views of a sequence (voxel grid), normals by PCA of the k nearest
//! neighbours and statistical outlier removal.

use super::kdtree::PointIndex;
use crate::error::{Result, TrainError};
use kreisel_hal::geometry::base_from_turntable;
use kreisel_hal::geometry::{Intrinsics, Pose};
use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};
use std::collections::HashMap;

/// A coloured point cloud with (optional) unit normals. Three parallel arrays: `normals` is
/// either empty or as long as `points_m`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// Point positions, metres.
    pub points_m: Vec<Point3<f64>>,
    /// Unit surface normals (pointing out of the object, towards the cameras that saw them).
    pub normals: Vec<Vector3<f64>>,
    /// 8-bit RGB colour per point.
    pub colours_rgb: Vec<[u8; 3]>,
}

impl PointCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.points_m.len()
    }

    /// True when the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.points_m.is_empty()
    }

    /// True when every point has a normal.
    pub fn has_normals(&self) -> bool {
        !self.points_m.is_empty() && self.normals.len() == self.points_m.len()
    }

    /// The cloud moved by `to_from_cloud` (normals rotated).
    pub fn transformed(&self, to_from_cloud: &Pose) -> PointCloud {
        PointCloud {
            points_m: self.points_m.iter().map(|p| to_from_cloud * p).collect(),
            normals: self
                .normals
                .iter()
                .map(|n| to_from_cloud.rotation * n)
                .collect(),
            colours_rgb: self.colours_rgb.clone(),
        }
    }

    /// Appends another cloud (normals kept only when both have them).
    pub fn extend(&mut self, other: &PointCloud) {
        let keep_normals = (self.is_empty() || self.has_normals()) && other.has_normals();
        self.points_m.extend_from_slice(&other.points_m);
        self.colours_rgb.extend_from_slice(&other.colours_rgb);
        if keep_normals {
            self.normals.extend_from_slice(&other.normals);
        } else {
            self.normals.clear();
        }
    }

    /// Centroid of the points (origin for an empty cloud).
    pub fn centroid(&self) -> Point3<f64> {
        if self.is_empty() {
            return Point3::origin();
        }
        let s = self
            .points_m
            .iter()
            .fold(Vector3::zeros(), |a, p| a + p.coords);
        Point3::from(s / self.len() as f64)
    }

    /// Checks the arrays agree and every number is finite; `what` names the cloud in the error.
    pub fn validate(&self, what: &str) -> Result<()> {
        if self.colours_rgb.len() != self.points_m.len() {
            return Err(TrainError::invalid(
                format!("{what}.colours_rgb"),
                format!(
                    "{} colours for {} points",
                    self.colours_rgb.len(),
                    self.points_m.len()
                ),
            ));
        }
        if !self.normals.is_empty() && self.normals.len() != self.points_m.len() {
            return Err(TrainError::invalid(
                format!("{what}.normals"),
                format!(
                    "{} normals for {} points",
                    self.normals.len(),
                    self.points_m.len()
                ),
            ));
        }
        if let Some(i) = self
            .points_m
            .iter()
            .position(|p| !p.coords.iter().all(|v| v.is_finite()))
        {
            return Err(TrainError::invalid(
                format!("{what}.points_m[{i}]"),
                "not finite",
            ));
        }
        Ok(())
    }
}

/// One RGB-D view of a sequence with its object mask, as read from a capture folder.
#[derive(Debug, Clone)]
pub struct MaskedView {
    /// Colour image, 8-bit RGB.
    pub rgb: image::RgbImage,
    /// Depth registered to colour, raw units (× `depth_scale_m` = metres, 0 = no depth).
    pub depth: image::ImageBuffer<image::Luma<u16>, Vec<u16>>,
    /// Object mask, nonzero = object.
    pub mask: image::GrayImage,
    /// The turntable angle the turntable reported for this view, radians.
    pub turntable_angle_rad: f64,
}

/// How views become clouds and clouds are cleaned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CloudConfig {
    /// Pixels this close (in pixels) to the mask border are dropped (mixed depth at silhouettes).
    pub mask_erosion_px: u32,
    /// A pixel whose depth differs from a valid 4-neighbour by more than this is dropped
    /// (flying pixels at depth edges), metres.
    pub max_depth_step_m: f64,
    /// Voxel edge of the downsampling grid, metres.
    pub voxel_m: f64,
    /// Neighbours for normals and outlier statistics.
    pub neighbours: usize,
    /// Points whose mean neighbour distance exceeds mean + this × standard deviation are
    /// removed as outliers.
    pub outlier_sigma: f64,
}

impl Default for CloudConfig {
    fn default() -> Self {
        CloudConfig {
            mask_erosion_px: 2,
            max_depth_step_m: 0.006,
            voxel_m: 0.002,
            neighbours: 16,
            outlier_sigma: 2.5,
        }
    }
}

/// A back-projected view: points in the sequence frame with colours, and the viewing camera's
/// centre in that frame (to orient normals).
#[derive(Debug, Clone)]
pub struct ViewCloud {
    /// Points and colours (no normals yet).
    pub cloud: PointCloud,
    /// The camera centre in the sequence frame, metres.
    pub camera_centre_m: Point3<f64>,
}

/// Back-projects the masked depth pixels of `view` into the sequence frame (the turntable
/// frame): `p_turntable = turntable_from_base(θ) · base_from_camera · p_camera`, with
/// `base_from_turntable(θ)` a rotation about z by the reported angle θ.
pub fn backproject_view(
    view: &MaskedView,
    intrinsics: &Intrinsics,
    camera_from_base: &Pose,
    depth_scale_m: f64,
    config: &CloudConfig,
) -> Result<ViewCloud> {
    let (w, h) = (intrinsics.width, intrinsics.height);
    for (name, dims) in [
        ("rgb", view.rgb.dimensions()),
        ("depth", view.depth.dimensions()),
        ("mask", view.mask.dimensions()),
    ] {
        if dims != (w, h) {
            return Err(TrainError::invalid(
                format!("view.{name}"),
                format!("image is {}×{}, the intrinsics say {w}×{h}", dims.0, dims.1),
            ));
        }
    }
    if !(depth_scale_m.is_finite() && depth_scale_m > 0.0) {
        return Err(TrainError::invalid(
            "depth_scale_m",
            format!("{depth_scale_m} is not a positive scale"),
        ));
    }
    if !view.turntable_angle_rad.is_finite() {
        return Err(TrainError::invalid(
            "view.turntable_angle_rad",
            "not finite",
        ));
    }
    let turntable_from_camera =
        base_from_turntable(view.turntable_angle_rad).inverse() * camera_from_base.inverse();
    let keep = eroded_mask(&view.mask, config.mask_erosion_px);
    let depth_m = |x: u32, y: u32| view.depth.get_pixel(x, y)[0] as f64 * depth_scale_m;
    let mut cloud = PointCloud::default();
    for y in 0..h {
        for x in 0..w {
            if !keep[(y * w + x) as usize] {
                continue;
            }
            let z = depth_m(x, y);
            if z <= 0.0 {
                continue;
            }
            let mut edge = false;
            for (dx, dy) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                    continue;
                }
                let zn = depth_m(nx as u32, ny as u32);
                // A hole beside a pixel says nothing (dark surfaces are mostly holes); a valid
                // neighbour far away in depth marks a mixed (flying) pixel at a depth edge.
                if zn > 0.0 && (zn - z).abs() > config.max_depth_step_m {
                    edge = true;
                    break;
                }
            }
            if edge {
                continue;
            }
            let p_camera = intrinsics.backproject(x as f64 + 0.5, y as f64 + 0.5, z);
            cloud.points_m.push(turntable_from_camera * p_camera);
            let c = view.rgb.get_pixel(x, y).0;
            cloud.colours_rgb.push(c);
        }
    }
    Ok(ViewCloud {
        cloud,
        camera_centre_m: turntable_from_camera * Point3::origin(),
    })
}

/// The mask (nonzero) eroded by `radius_px` with a square structuring element.
fn eroded_mask(mask: &image::GrayImage, radius_px: u32) -> Vec<bool> {
    let (w, h) = mask.dimensions();
    let mut m: Vec<bool> = mask.pixels().map(|p| p[0] > 0).collect();
    for _ in 0..radius_px {
        let prev = m.clone();
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) as usize;
                if !prev[i] {
                    continue;
                }
                let border = x == 0 || y == 0 || x + 1 == w || y + 1 == h;
                if border
                    || !prev[i - 1]
                    || !prev[i + 1]
                    || !prev[i - w as usize]
                    || !prev[i + w as usize]
                {
                    m[i] = false;
                }
            }
        }
    }
    m
}

/// Fuses the views of one sequence into one cloud in the sequence frame: voxel downsampling
/// (mean position and colour per occupied voxel), statistical outlier removal, then normals by
/// PCA of the `config.neighbours` nearest points, oriented towards the cameras that saw them.
pub fn fuse_views(views: &[ViewCloud], config: &CloudConfig) -> Result<PointCloud> {
    if !(config.voxel_m.is_finite() && config.voxel_m > 0.0) {
        return Err(TrainError::invalid(
            "cloud.voxel_m",
            format!("{} is not a positive length", config.voxel_m),
        ));
    }
    if config.neighbours < 3 {
        return Err(TrainError::invalid(
            "cloud.neighbours",
            format!(
                "{} neighbours cannot give a plane (at least 3)",
                config.neighbours
            ),
        ));
    }
    struct Acc {
        sum: Vector3<f64>,
        colour: [f64; 3],
        towards_camera: Vector3<f64>,
        n: u32,
    }
    let mut voxels: HashMap<[i64; 3], Acc> = HashMap::new();
    let mut order: Vec<[i64; 3]> = Vec::new();
    for v in views {
        for (p, c) in v.cloud.points_m.iter().zip(&v.cloud.colours_rgb) {
            let key = [
                (p.x / config.voxel_m).floor() as i64,
                (p.y / config.voxel_m).floor() as i64,
                (p.z / config.voxel_m).floor() as i64,
            ];
            let towards = (v.camera_centre_m - p).normalize();
            let acc = voxels.entry(key).or_insert_with(|| {
                order.push(key);
                Acc {
                    sum: Vector3::zeros(),
                    colour: [0.0; 3],
                    towards_camera: Vector3::zeros(),
                    n: 0,
                }
            });
            acc.sum += p.coords;
            for (sum, v) in acc.colour.iter_mut().zip(c) {
                *sum += *v as f64;
            }
            acc.towards_camera += towards;
            acc.n += 1;
        }
    }
    let mut points = Vec::with_capacity(order.len());
    let mut colours = Vec::with_capacity(order.len());
    let mut towards = Vec::with_capacity(order.len());
    for key in &order {
        let a = &voxels[key];
        let n = a.n as f64;
        points.push(Point3::from(a.sum / n));
        colours.push([
            (a.colour[0] / n).round() as u8,
            (a.colour[1] / n).round() as u8,
            (a.colour[2] / n).round() as u8,
        ]);
        towards.push(a.towards_camera);
    }
    let keep = inliers(&points, config.neighbours, config.outlier_sigma);
    let mut cloud = PointCloud::default();
    let mut toward_kept = Vec::new();
    for i in 0..points.len() {
        if keep[i] {
            cloud.points_m.push(points[i]);
            cloud.colours_rgb.push(colours[i]);
            toward_kept.push(towards[i]);
        }
    }
    cloud.normals = estimate_normals(&cloud.points_m, config.neighbours, Some(&toward_kept));
    Ok(cloud)
}

/// Statistical outlier removal: keeps points whose mean distance to their `k` nearest
/// neighbours is at most mean + `sigma` × standard deviation over the cloud.
fn inliers(points: &[Point3<f64>], k: usize, sigma: f64) -> Vec<bool> {
    if points.len() <= k {
        return vec![true; points.len()];
    }
    let index = PointIndex::new(points);
    let mean_d: Vec<f64> = points
        .iter()
        .map(|p| index.neighbours_of_member(p, k).1)
        .collect();
    let n = mean_d.len() as f64;
    let mu = mean_d.iter().sum::<f64>() / n;
    let sd = (mean_d.iter().map(|d| (d - mu).powi(2)).sum::<f64>() / n).sqrt();
    let limit = mu + sigma * sd;
    mean_d.iter().map(|d| *d <= limit).collect()
}

/// Unit normals by PCA of the `k` nearest neighbours (eigenvector of the smallest eigenvalue of
/// the neighbourhood covariance). With `towards`, each normal is flipped to point along its
/// vector (e.g. towards the cameras that saw the point).
pub fn estimate_normals(
    points: &[Point3<f64>],
    k: usize,
    towards: Option<&[Vector3<f64>]>,
) -> Vec<Vector3<f64>> {
    let index = PointIndex::new(points);
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let nn = index.nearest_k(p, k.max(3));
            let mut n = plane_normal(points, &nn).unwrap_or_else(Vector3::z);
            if let Some(t) = towards.and_then(|t| t.get(i)) {
                if n.dot(t) < 0.0 {
                    n = -n;
                }
            }
            n
        })
        .collect()
}

fn plane_normal(points: &[Point3<f64>], nn: &[(usize, f64)]) -> Option<Vector3<f64>> {
    if nn.len() < 3 {
        return None;
    }
    let mean = nn
        .iter()
        .fold(Vector3::zeros(), |a, (j, _)| a + points[*j].coords)
        / nn.len() as f64;
    let mut cov = Matrix3::zeros();
    for (j, _) in nn {
        let d = points[*j].coords - mean;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov);
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let n = eig.eigenvectors.column(imin).into_owned();
    let norm = n.norm();
    (norm.is_finite() && norm > 1e-12).then(|| n / norm)
}

/// Voxel-grid downsampling of a cloud with normals (mean position, renormalised mean normal,
/// mean colour per voxel). Used to thin clouds for the global search and to fuse sequences.
pub fn voxel_downsample(cloud: &PointCloud, voxel_m: f64) -> PointCloud {
    let with_normals = cloud.has_normals();
    let mut index: HashMap<[i64; 3], usize> = HashMap::new();
    // Per voxel: sum of positions, of normals, of colours, and the count.
    type Sums = (Vector3<f64>, Vector3<f64>, [f64; 3], u32);
    let mut sums: Vec<Sums> = Vec::new();
    for i in 0..cloud.len() {
        let p = cloud.points_m[i];
        let key = [
            (p.x / voxel_m).floor() as i64,
            (p.y / voxel_m).floor() as i64,
            (p.z / voxel_m).floor() as i64,
        ];
        let slot = *index.entry(key).or_insert_with(|| {
            sums.push((Vector3::zeros(), Vector3::zeros(), [0.0; 3], 0));
            sums.len() - 1
        });
        let s = &mut sums[slot];
        s.0 += p.coords;
        if with_normals {
            s.1 += cloud.normals[i];
        }
        let c = cloud.colours_rgb.get(i).copied().unwrap_or([0; 3]);
        for (sum, v) in s.2.iter_mut().zip(c) {
            *sum += v as f64;
        }
        s.3 += 1;
    }
    let mut out = PointCloud::default();
    for (p, n, c, count) in sums {
        let k = count as f64;
        out.points_m.push(Point3::from(p / k));
        if with_normals {
            out.normals
                .push(n.try_normalize(1e-12).unwrap_or_else(Vector3::z));
        }
        out.colours_rgb.push([
            (c[0] / k).round() as u8,
            (c[1] / k).round() as u8,
            (c[2] / k).round() as u8,
        ]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    fn intrinsics() -> Intrinsics {
        Intrinsics::from_hfov(64, 48, 60f64.to_radians())
    }

    /// A camera 0.5 m above the turntable centre looking straight down.
    fn camera_from_base() -> Pose {
        kreisel_hal::geometry::look_at(
            &Point3::new(0.0, 0.0, 0.5),
            &Point3::origin(),
            &Vector3::y(),
        )
    }

    /// A view of the platter plane z = 0.1 m (depth 0.4 m everywhere), mask = a square.
    fn plane_view(angle_rad: f64) -> MaskedView {
        let k = intrinsics();
        let depth_units = (0.4 / 0.000125) as u16;
        MaskedView {
            rgb: image::RgbImage::from_pixel(k.width, k.height, image::Rgb([10, 20, 30])),
            depth: image::ImageBuffer::from_pixel(k.width, k.height, image::Luma([depth_units])),
            mask: image::GrayImage::from_fn(k.width, k.height, |x, y| {
                image::Luma([if (16..48).contains(&x) && (8..40).contains(&y) {
                    255
                } else {
                    0
                }])
            }),
            turntable_angle_rad: angle_rad,
        }
    }

    #[test]
    fn backprojection_puts_points_in_the_turntable_frame() {
        let config = CloudConfig {
            mask_erosion_px: 1,
            ..CloudConfig::default()
        };
        let v0 = backproject_view(
            &plane_view(0.0),
            &intrinsics(),
            &camera_from_base(),
            0.000125,
            &config,
        )
        .unwrap();
        // 32×32 mask eroded by one pixel.
        assert_eq!(v0.cloud.len(), 30 * 30);
        assert!((v0.camera_centre_m - Point3::new(0.0, 0.0, 0.5)).norm() < 1e-12);
        for p in &v0.cloud.points_m {
            assert!((p.z - 0.1).abs() < 1e-9, "{p}");
        }
        // The same pixels with the platter turned by 90°: the points turn by −90° about z.
        let v1 = backproject_view(
            &plane_view(std::f64::consts::FRAC_PI_2),
            &intrinsics(),
            &camera_from_base(),
            0.000125,
            &config,
        )
        .unwrap();
        let turn =
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -std::f64::consts::FRAC_PI_2);
        for (a, b) in v0.cloud.points_m.iter().zip(&v1.cloud.points_m) {
            assert!((turn * a - b).norm() < 1e-9);
        }
        assert_eq!(v0.cloud.colours_rgb[0], [10, 20, 30]);
    }

    #[test]
    fn mismatched_images_are_refused_by_name() {
        let mut v = plane_view(0.0);
        v.mask = image::GrayImage::new(10, 10);
        let e = backproject_view(
            &v,
            &intrinsics(),
            &camera_from_base(),
            0.000125,
            &CloudConfig::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("view.mask"), "{e}");
    }

    #[test]
    fn fusion_downsamples_removes_outliers_and_orients_normals() {
        let mut cloud = PointCloud::default();
        for i in 0..60 {
            for j in 0..60 {
                cloud
                    .points_m
                    .push(Point3::new(i as f64 * 0.001, j as f64 * 0.001, 0.0));
                cloud.colours_rgb.push([100, 100, 100]);
            }
        }
        // A stray point far above the plane.
        cloud.points_m.push(Point3::new(0.03, 0.03, 0.05));
        cloud.colours_rgb.push([255, 0, 0]);
        let view = ViewCloud {
            cloud,
            camera_centre_m: Point3::new(0.03, 0.03, 0.5),
        };
        let fused = fuse_views(&[view], &CloudConfig::default()).unwrap();
        // 2 mm voxels over a 60 mm square: 30 × 30, the stray point gone.
        assert_eq!(fused.len(), 900);
        assert!(fused.points_m.iter().all(|p| p.z.abs() < 1e-12));
        assert!(fused
            .normals
            .iter()
            .all(|n| (n - Vector3::z()).norm() < 1e-6));
        let moved = fused.transformed(&Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 1.0),
            UnitQuaternion::identity(),
        ));
        assert!(moved.points_m.iter().all(|p| (p.z - 1.0).abs() < 1e-12));
    }
}
