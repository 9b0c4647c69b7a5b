//! A captured object model as something the simulator can render: one small square (a surfel)
//! per point of its `cloud.ply`, facing along the point's normal, in the point's captured
//! colour.
//!
//! Why this module exists: the segmentation net sees its objects in bins, lying any way up, lit
//! by the bin's light and hidden in part by the objects around them. Pasting the captured views
//! onto bin pictures gives the first two only roughly and the third not at all, and the
//! simulator's mesh of a newly captured object is not something a real rig has (rendering it
//! would put the evaluation's own ground truth into the training). The capture's cloud is: a
//! heap of bin scenes with the cloud dropped into it ([`super::background::BackgroundConfig::bin_models`])
//! shows the new object as the known objects' meshes are shown.
//!
//! The surfels: point `i` becomes a square of side `SIDE_OVER_SPACING` × its mean distance to
//! its `NEIGHBOURS` nearest neighbours (clamped to 0.5–2× the cloud's median, so a stray point
//! does not become a wall), in the plane of its normal, two triangles wound counter-clockwise
//! seen along the normal. A surfel's colour is the mean of its point's and those neighbours'
//! captured colours: the capture's sensor noise, baked into single points, would otherwise
//! sparkle on a surface the bin camera sees as smooth. Colours go through a texture with one
//! texel per point, each square's four corners at its texel's centre, so the rasteriser's
//! bilinear lookup returns that colour exactly. The captured colour already holds the rig's light; the bin's light is put on
//! it again (the simulator shades every surface), which darkens the surfels somewhat against a
//! mesh of the same object: a brightness change the colour jitter of the pasted views covers too.

use crate::align::cloud::PointCloud;
use crate::align::ply::read_ply;
use crate::error::{Result, TrainError};
use crate::object_model::ObjectModelRecord;
use kreisel_hal::fsutil::read_json;
use kreisel_runtime::kdtree::PointIndex;
use kreisel_sim::mesh::{Material, Mesh};
use kreisel_sim::objects::SimObject;
use nalgebra::Vector3;
use std::path::Path;
use std::sync::Arc;

/// Neighbours whose mean distance sets a surfel's size.
pub const NEIGHBOURS: usize = 4;
/// A surfel's side over its point's neighbour spacing (> 1: neighbours overlap, no holes).
pub const SIDE_OVER_SPACING: f64 = 1.5;

/// The surfel mesh of `cloud` (see the module documentation). Errors on an empty cloud or one
/// whose points or normals are not finite.
pub fn surfel_mesh(cloud: &PointCloud, what: &str) -> Result<Mesh> {
    let n = cloud.points_m.len();
    if n < NEIGHBOURS + 1 {
        return Err(TrainError::invalid(
            what,
            format!(
                "{n} points: a surfel mesh needs at least {}",
                NEIGHBOURS + 1
            ),
        ));
    }
    if cloud.normals.len() != n || cloud.colours_rgb.len() != n {
        return Err(TrainError::invalid(
            what,
            format!(
                "{n} points but {} normals and {} colours",
                cloud.normals.len(),
                cloud.colours_rgb.len()
            ),
        ));
    }
    if let Some(i) = (0..n).find(|&i| {
        !(cloud.points_m[i].iter().all(|v| v.is_finite())
            && cloud.normals[i].iter().all(|v| v.is_finite())
            && cloud.normals[i].norm() > 1e-9)
    }) {
        return Err(TrainError::invalid(
            what,
            format!("point {i}: non-finite position or no normal"),
        ));
    }
    let index = PointIndex::new(&cloud.points_m);
    let (spacing, colours): (Vec<f64>, Vec<[u8; 3]>) = cloud
        .points_m
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let (nn, spacing) = index.neighbours_of_member(p, NEIGHBOURS);
            let mut c = [0.0f64; 3];
            for j in nn.iter().map(|(j, _)| *j).chain([i]) {
                for (ck, v) in c.iter_mut().zip(cloud.colours_rgb[j]) {
                    *ck += f64::from(v);
                }
            }
            let m = (nn.len() + 1) as f64;
            (spacing, c.map(|v| (v / m).round().clamp(0.0, 255.0) as u8))
        })
        .unzip();
    let mut sorted = spacing.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[n / 2].max(1e-6);

    let width = (n as f64).sqrt().ceil() as u32;
    let height = (n as u32).div_ceil(width);
    let mut texture = image::RgbImage::new(width, height);
    let mut mesh = Mesh::new();
    mesh.materials.push(Material::matte([1.0; 3]));
    mesh.positions.reserve(4 * n);
    mesh.normals.reserve(4 * n);
    mesh.uvs.reserve(4 * n);
    mesh.triangles.reserve(2 * n);
    for i in 0..n {
        let (col, row) = (i as u32 % width, i as u32 / width);
        texture.put_pixel(col, row, image::Rgb(colours[i]));
        let uv = [
            (col as f32 + 0.5) / width as f32,
            1.0 - (row as f32 + 0.5) / height as f32,
        ];
        let normal = cloud.normals[i].normalize();
        // Any direction across the normal, then the one completing a right-handed frame.
        let helper = if normal.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let t1 = normal.cross(&helper).normalize();
        let t2 = normal.cross(&t1);
        let half = 0.5 * SIDE_OVER_SPACING * spacing[i].clamp(0.5 * median, 2.0 * median);
        let p = cloud.points_m[i].coords;
        let base = mesh.positions.len() as u32;
        for (a, b) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            let c = p + (t1 * a + t2 * b) * half;
            mesh.positions.push([c.x as f32, c.y as f32, c.z as f32]);
            mesh.normals
                .push([normal.x as f32, normal.y as f32, normal.z as f32]);
            mesh.uvs.push(uv);
        }
        mesh.triangles.push([base, base + 1, base + 2]);
        mesh.triangles.push([base, base + 2, base + 3]);
    }
    mesh.triangle_material = vec![0; mesh.triangles.len()];
    mesh.materials[0] = Material::textured(Arc::new(texture));
    Ok(mesh)
}

/// The object model in `dir` (`model.json`, `cloud.ply`) as a simulator object: its surfel
/// mesh, its name and symmetry.
pub fn object_of_model(dir: &Path) -> Result<SimObject> {
    let record: ObjectModelRecord = read_json(&dir.join("model.json"))?;
    let cloud_path = dir.join("cloud.ply");
    let cloud = read_ply(&cloud_path)?;
    let what = cloud_path.display().to_string();
    let mesh = surfel_mesh(&cloud, &what)?;
    SimObject::from_mesh(&record.name, mesh, record.symmetry.clone())
        .map_err(|e| TrainError::invalid(what, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    /// A 2 mm grid on the unit-normal plane z = 0, coloured by position.
    fn plane_cloud(n: usize) -> PointCloud {
        let mut c = PointCloud {
            points_m: Vec::new(),
            normals: Vec::new(),
            colours_rgb: Vec::new(),
        };
        for y in 0..n {
            for x in 0..n {
                c.points_m
                    .push(Point3::new(x as f64 * 0.002, y as f64 * 0.002, 0.0));
                c.normals.push(Vector3::z());
                c.colours_rgb.push([(x * 10) as u8, (y * 10) as u8, 7]);
            }
        }
        c
    }

    #[test]
    fn surfels_face_their_normals_carry_their_colour_and_close_the_gaps() {
        let cloud = plane_cloud(10);
        let mesh = surfel_mesh(&cloud, "plane").unwrap();
        mesh.validate("plane").unwrap();
        assert_eq!(mesh.triangles.len(), 200);
        let tex = mesh.materials[0].texture.as_ref().unwrap();
        for i in 0..cloud.len() {
            // The texel under the surfel's corner coordinates is the mean colour of the point
            // and its four nearest neighbours (inside the grid: the cross around it, whose
            // mean is its own colour, as the colours rise linearly across the grid).
            let uv = mesh.uvs[4 * i];
            let col = (uv[0] * tex.width() as f32) as u32;
            let row = ((1.0 - uv[1]) * tex.height() as f32) as u32;
            let (x, y) = (i % 10, i / 10);
            if (1..9).contains(&x) && (1..9).contains(&y) {
                assert_eq!(tex.get_pixel(col, row).0, cloud.colours_rgb[i], "point {i}");
            }
        }
        for t in &mesh.triangles {
            let [a, b, c] = t.map(|k| Vector3::from(mesh.positions[k as usize].map(f64::from)));
            let n = (b - a).cross(&(c - a));
            assert!(n.z > 0.0, "wound counter-clockwise seen along +z");
        }
        // Inner points: 4 neighbours at 2 mm → side 3 mm, wider than the grid's 2 mm.
        let inner = 4 * (5 * 10 + 5);
        let corner = |k: usize| Vector3::from(mesh.positions[inner + k].map(f64::from));
        let side = (corner(1) - corner(0)).norm();
        assert!((side - 0.003).abs() < 2e-4, "side {side}");
    }

    #[test]
    fn bad_clouds_are_refused_with_their_name() {
        let mut cloud = plane_cloud(3);
        cloud.normals[4] = Vector3::zeros();
        let e = surfel_mesh(&cloud, "cloud.ply").unwrap_err().to_string();
        assert!(e.contains("cloud.ply") && e.contains("point 4"), "{e}");
        let e = surfel_mesh(&plane_cloud(2), "tiny.ply")
            .unwrap_err()
            .to_string();
        assert!(e.contains("tiny.ply") && e.contains("4 points"), "{e}");
    }
}
