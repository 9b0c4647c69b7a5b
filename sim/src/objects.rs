//! The objects the simulated rig captures: procedural stand-ins for the thesis's ARC 2017 items
//! and user meshes from object files or Wavefront OBJ.
//!
//! Why this module exists: the pipeline is tested end to end on objects whose geometry,
//! symmetry and resting poses are known exactly. The procedural items mirror the thesis's
//! objects (a printed box, a paper roll, a spray bottle, a dumbbell, a brush and five drills of
//! different shapes and colours, some with shiny metal and one dark) so that segmentation and
//! pose estimation meet the same difficulties: texture, holes, thin parts, symmetry, dark and
//! specular surfaces.
//!
//! Every object's frame has its origin at the centre of its bounding box. Resting poses are
//! `turntable_from_object` poses that put the object on `z = 0` on one of its faces, centred
//! on the origin in xy.

use super::mesh::{Material, Mesh};
use kreisel_hal::geometry::Pose;
use kreisel_hal::{HalError, Result};
use kreisel_models::symmetry::{DiscreteGenerator, Symmetry};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::f64::consts::{FRAC_PI_2, PI};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// An object file (TOML): a name, the object's extent, its symmetry and an optional OBJ mesh.
///
/// ```toml
/// name = "mug"
/// size_m = [0.12, 0.09, 0.1]
/// symmetry = { continuous_axis = [0, 0, 1] }   # omit for none
/// mesh = "mug.obj"   # relative to this file; omit for a procedural object named `name`
/// ```
/// The symmetry is a continuous axis and/or discrete rotations
/// ([`kreisel_models::symmetry`]); the older `{ kind = "none" | "continuous" | "discrete" }`
/// form is read too.
/// The mesh is scaled uniformly so that its largest extent equals the largest of `size_m`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectFile {
    /// Object name (also the procedural object used when `mesh` is absent).
    pub name: String,
    /// Bounding-box extent in metres (x, y, z).
    pub size_m: [f64; 3],
    /// Symmetry; none when omitted.
    #[serde(default)]
    pub symmetry: Symmetry,
    /// Wavefront OBJ path relative to the object file.
    #[serde(default)]
    pub mesh: Option<String>,
}

/// An object ready for the simulator.
#[derive(Debug, Clone)]
pub struct SimObject {
    /// Object name.
    pub name: String,
    /// The mesh in the object frame (origin at the bounding-box centre).
    pub mesh: Arc<Mesh>,
    /// Bounding-box extent in metres (x, y, z) of `mesh`.
    pub size_m: [f64; 3],
    /// Symmetry.
    pub symmetry: Symmetry,
    /// `turntable_from_object` poses resting on `z = 0`, one per face it can lie on (≥ 2),
    /// centred on the origin in xy.
    pub resting_poses: Vec<Pose>,
    /// The object file or mesh it was loaded from, as given; `None` for a procedural object.
    pub source: Option<PathBuf>,
    /// Problems met loading it that did not stop it (a missing material library or texture:
    /// rendered with the material's colour or a default one), each naming the file; also
    /// logged as warnings. A capture records them.
    pub warnings: Vec<String>,
}

const PROCEDURAL: [&str; 10] = [
    "epsom_salts",
    "paper_roll",
    "spray_bottle",
    "dumbbell",
    "brush",
    "drill_1",
    "drill_2",
    "drill_3",
    "drill_4",
    "drill_5",
];

/// Names of the built-in procedural objects.
pub fn procedural_names() -> &'static [&'static str] {
    &PROCEDURAL
}

/// Loads an object: a procedural name (see [`procedural_names`]), an object file (`.toml`) or
/// a Wavefront OBJ (`.obj`, with its MTL and textures). A bare OBJ is named by its file stem,
/// scaled so that its largest extent is 0.15 m and treated as asymmetric; an object file's
/// object is named by its `name`. A missing material library or texture is a warning
/// ([`SimObject::warnings`]), a mesh that cannot be rendered an error.
pub fn load_object(name_or_path: &str) -> Result<SimObject> {
    if let Some(obj) = procedural(name_or_path) {
        return Ok(obj);
    }
    let path = Path::new(name_or_path);
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    match ext.as_deref() {
        Some("toml") => load_object_file(path),
        Some("obj") => {
            let (mut mesh, warnings) = load_obj_mesh(path)?;
            scale_to_largest_extent(&mut mesh, 0.15);
            let name = path
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("object")
                .to_string();
            let mut object = finish(name, mesh, Symmetry::none(), &all_faces());
            object.source = Some(path.to_path_buf());
            object.warnings = warnings;
            Ok(object)
        }
        _ => Err(HalError::invalid(
            "object",
            format!(
                "`{name_or_path}` is neither a procedural object ({}) nor a .toml or .obj file",
                PROCEDURAL.join(", ")
            ),
        )),
    }
}

impl SimObject {
    /// An object from a mesh built elsewhere (for example the surfels of a captured cloud):
    /// centred on its bounding box, resting on each of its six bounding-box faces, with no
    /// source file. The mesh is checked ([`Mesh::validate`], naming `name`).
    pub fn from_mesh(name: &str, mesh: Mesh, symmetry: Symmetry) -> Result<SimObject> {
        mesh.validate(name)?;
        Ok(finish(name.to_string(), mesh, symmetry, &all_faces()))
    }
}

fn load_object_file(path: &Path) -> Result<SimObject> {
    let text = std::fs::read_to_string(path).map_err(|e| HalError::file("read", path, e))?;
    let file: ObjectFile =
        toml::from_str(&text).map_err(|e| HalError::bad_file(path, format!("object file: {e}")))?;
    if !file.size_m.iter().all(|v| v.is_finite() && *v > 0.0) {
        return Err(HalError::bad_file(
            path,
            format!("size_m {:?} must be three positive lengths", file.size_m),
        ));
    }
    let largest = file.size_m.iter().cloned().fold(0.0, f64::max) as f32;
    let (mut mesh, warnings) = match &file.mesh {
        Some(rel) => {
            let dir = path.parent().unwrap_or(Path::new("."));
            load_obj_mesh(&dir.join(rel))?
        }
        None => match procedural(&file.name) {
            Some(p) => ((*p.mesh).clone(), Vec::new()),
            None => {
                return Err(HalError::bad_file(
                    path,
                    format!(
                        "mesh: missing, and `{}` is not a procedural object",
                        file.name
                    ),
                ))
            }
        },
    };
    scale_to_largest_extent(&mut mesh, largest);
    let mut object = finish(file.name, mesh, file.symmetry, &all_faces());
    object.source = Some(path.to_path_buf());
    object.warnings = warnings;
    Ok(object)
}

fn scale_to_largest_extent(mesh: &mut Mesh, extent_m: f32) {
    if let Some((lo, hi)) = mesh.bounding_box() {
        let e = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(hi[2] - lo[2]);
        if e > 0.0 {
            mesh.scale(extent_m / e);
        }
    }
}

/// Loads a Wavefront OBJ (triangulated) with its materials: diffuse colour `Kd` and diffuse
/// texture `map_Kd`; a material with `illum >= 3` or `Ns >= 200` counts as shiny. Missing
/// normals are computed.
///
/// As Blender, MeshLab and trimesh do, a material library (`mtllib`) that cannot be read
/// leaves its materials at a default grey, and a texture that cannot be read leaves its
/// material at its colour (`Kd`): each is logged as a warning and returned, naming the OBJ and
/// the missing file. What cannot be rendered is an error naming the file and the fault: no
/// faces, non-finite vertices, all vertices at one point, faces referring to missing vertices.
pub fn load_obj_mesh(path: &Path) -> Result<(Mesh, Vec<String>)> {
    let file = std::fs::File::open(path).map_err(|e| HalError::file("read", path, e))?;
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ..Default::default()
    };
    let dir = path.parent().unwrap_or(Path::new("."));
    let warnings = std::cell::RefCell::new(Vec::new());
    let warn = |message: String| {
        tracing::warn!("{message}");
        warnings.borrow_mut().push(message);
    };
    let (models, materials) = tobj::load_obj_buf(
        &mut std::io::BufReader::new(file),
        &options,
        |library: &Path| {
            let library_path = dir.join(library);
            let loaded = std::fs::metadata(&library_path)
                .map_err(|e| e.to_string())
                .and_then(|_| tobj::load_mtl(&library_path).map_err(|e| e.to_string()));
            match loaded {
                Ok(materials) => Ok(materials),
                Err(e) => {
                    warn(format!(
                        "{}: material library (mtllib) `{}` cannot be read ({e}): its materials \
                         are rendered in a default grey",
                        path.display(),
                        library_path.display()
                    ));
                    Ok(Default::default())
                }
            }
        },
    )
    .map_err(|e| HalError::bad_file(path, format!("OBJ: {e}")))?;
    let materials = materials
        .map_err(|e| HalError::bad_file(path, format!("material library (mtllib): {e}")))?;
    let mut mesh = Mesh::new();
    for m in &materials {
        let texture = match &m.diffuse_texture {
            Some(t) if !t.trim().is_empty() => {
                let tex_path: PathBuf = dir.join(t.trim());
                match image::open(&tex_path) {
                    Ok(img) => Some(Arc::new(img.to_rgb8())),
                    Err(e) => {
                        warn(format!(
                            "{}: material `{}`: texture (map_Kd) `{}` cannot be read ({e}): \
                             rendered in the material's colour",
                            path.display(),
                            m.name,
                            tex_path.display()
                        ));
                        None
                    }
                }
            }
            _ => None,
        };
        let colour = m.diffuse.unwrap_or(if texture.is_some() {
            [1.0; 3]
        } else {
            [0.7; 3]
        });
        let shiny = m.illumination_model.unwrap_or(0) >= 3 || m.shininess.unwrap_or(0.0) >= 200.0;
        mesh.add_material(Material {
            colour,
            texture,
            shiny,
        });
    }
    let default_material = mesh.add_material(Material::matte([0.7; 3]));
    let mut any_without_normals = false;
    for model in &models {
        let mm = &model.mesh;
        if mm.positions.len() % 3 != 0 {
            return Err(HalError::bad_file(
                path,
                format!("object `{}`: malformed positions", model.name),
            ));
        }
        let n = mm.positions.len() / 3;
        let base = mesh.positions.len() as u32;
        let has_normals = mm.normals.len() == mm.positions.len();
        let has_uvs = mm.texcoords.len() == 2 * n;
        any_without_normals |= !has_normals;
        for i in 0..n {
            mesh.positions.push([
                mm.positions[3 * i],
                mm.positions[3 * i + 1],
                mm.positions[3 * i + 2],
            ]);
            mesh.normals.push(if has_normals {
                [
                    mm.normals[3 * i],
                    mm.normals[3 * i + 1],
                    mm.normals[3 * i + 2],
                ]
            } else {
                [0.0, 0.0, 1.0]
            });
            mesh.uvs.push(if has_uvs {
                [mm.texcoords[2 * i], mm.texcoords[2 * i + 1]]
            } else {
                [0.0, 0.0]
            });
        }
        let material = match mm.material_id {
            Some(id) if id < materials.len() => id as u16,
            Some(id) => {
                return Err(HalError::bad_file(
                    path,
                    format!(
                        "object `{}` uses material {id}, but the library has {}",
                        model.name,
                        materials.len()
                    ),
                ))
            }
            None => default_material,
        };
        if mm.indices.len() % 3 != 0 {
            return Err(HalError::bad_file(
                path,
                format!("object `{}`: faces are not triangles", model.name),
            ));
        }
        for t in mm.indices.chunks_exact(3) {
            if let Some(&bad) = t.iter().find(|&&i| i as usize >= n) {
                return Err(HalError::bad_file(
                    path,
                    format!(
                        "object `{}`: face refers to vertex {bad}, but there are {n}",
                        model.name
                    ),
                ));
            }
            mesh.triangles.push([base + t[0], base + t[1], base + t[2]]);
            mesh.triangle_material.push(material);
        }
    }
    if any_without_normals {
        mesh.compute_vertex_normals();
    } else {
        for n in &mut mesh.normals {
            let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if l > 0.0 {
                *n = [n[0] / l, n[1] / l, n[2] / l];
            }
        }
    }
    mesh.validate(&path.display().to_string())
        .map_err(|e| HalError::bad_file(path, e.to_string()))?;
    let extent = mesh
        .bounding_box()
        .map(|(lo, hi)| (hi[0] - lo[0]).max(hi[1] - lo[1]).max(hi[2] - lo[2]))
        .unwrap_or(0.0);
    if extent <= 0.0 {
        return Err(HalError::bad_file(
            path,
            "zero extent: every vertex is at the same point, nothing to scale or render",
        ));
    }
    let warnings = warnings.into_inner();
    Ok((mesh, warnings))
}

/// Downward directions (object frame) of the six bounding-box faces.
fn all_faces() -> Vec<[f64; 3]> {
    vec![
        [0.0, 0.0, -1.0],
        [0.0, 0.0, 1.0],
        [1.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0],
    ]
}

/// The rotation that turns object direction `down` into turntable −z.
fn rotation_putting_down(down: [f64; 3]) -> UnitQuaternion<f64> {
    let d = Vector3::new(down[0], down[1], down[2]).normalize();
    let target = -Vector3::z();
    UnitQuaternion::rotation_between(&d, &target)
        .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI))
}

/// The `turntable_from_object` pose with rotation `rotation` that rests `mesh` on `z = 0`,
/// centred in xy.
pub fn resting_pose(mesh: &Mesh, rotation: UnitQuaternion<f64>) -> Pose {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in &mesh.positions {
        let q = rotation * Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        for k in 0..3 {
            lo[k] = lo[k].min(q[k]);
            hi[k] = hi[k].max(q[k]);
        }
    }
    if !lo[0].is_finite() {
        return Isometry3::from_parts(Translation3::identity(), rotation);
    }
    let t = Translation3::new(-(lo[0] + hi[0]) / 2.0, -(lo[1] + hi[1]) / 2.0, -lo[2]);
    Isometry3::from_parts(t, rotation)
}

fn finish(name: String, mut mesh: Mesh, symmetry: Symmetry, downs: &[[f64; 3]]) -> SimObject {
    mesh.centre_on_bounding_box();
    let (lo, hi) = mesh.bounding_box().unwrap_or(([0.0; 3], [0.0; 3]));
    let size_m = [
        f64::from(hi[0] - lo[0]),
        f64::from(hi[1] - lo[1]),
        f64::from(hi[2] - lo[2]),
    ];
    let resting_poses = downs
        .iter()
        .map(|&d| resting_pose(&mesh, rotation_putting_down(d)))
        .collect();
    SimObject {
        name,
        mesh: Arc::new(mesh),
        size_m,
        symmetry,
        resting_poses,
        source: None,
        warnings: Vec::new(),
    }
}

fn pose(t: [f64; 3], roll: f64, pitch: f64, yaw: f64) -> Pose {
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_euler_angles(roll, pitch, yaw),
    )
}

/// A solid cylinder along z, centred on the origin.
fn cylinder(radius: f32, length: f32, segments: u32, material: Material) -> Mesh {
    let h = length / 2.0;
    Mesh::lathe(
        &[(0.0, -h), (radius, -h), (radius, h), (0.0, h)],
        segments,
        material,
    )
}

/// Rotation taking the lathe axis (z) to +x.
fn along_x(t: [f64; 3]) -> Pose {
    pose(t, 0.0, FRAC_PI_2, 0.0)
}

fn procedural(name: &str) -> Option<SimObject> {
    Some(match name {
        "epsom_salts" => epsom_salts(),
        "paper_roll" => paper_roll(),
        "spray_bottle" => spray_bottle(),
        "dumbbell" => dumbbell(),
        "brush" => brush(),
        "drill_1" => drill(&DRILLS[0]),
        "drill_2" => drill(&DRILLS[1]),
        "drill_3" => drill(&DRILLS[2]),
        "drill_4" => drill(&DRILLS[3]),
        "drill_5" => drill(&DRILLS[4]),
        _ => return None,
    })
}

/// A printed carton (0.15 × 0.055 × 0.095 m) with a procedurally painted label: coloured
/// panels and "EPSOM SALT" in block letters on the front.
fn epsom_salts() -> SimObject {
    let texture = Arc::new(epsom_texture());
    // Atlas regions [u0, v0, u1, v1] in BOX_FACES order (+x, -x, +y, -y, +z, -z).
    let rects = [
        [0.6, 0.5, 0.8, 1.0],
        [0.8, 0.5, 1.0, 1.0],
        [0.0, 0.0, 0.6, 0.5],
        [0.0, 0.5, 0.6, 1.0],
        [0.6, 0.25, 1.0, 0.5],
        [0.6, 0.0, 1.0, 0.25],
    ];
    let mesh = Mesh::cuboid_with_uv_rects([0.15, 0.055, 0.095], Material::textured(texture), rects);
    finish("epsom_salts".into(), mesh, Symmetry::none(), &all_faces())
}

const EPSOM_TEXTURE_PX: u32 = 1024;

fn epsom_texture() -> image::RgbImage {
    let s = EPSOM_TEXTURE_PX;
    let mut img = image::RgbImage::from_pixel(s, s, image::Rgb([240, 240, 236]));
    let white = [245, 245, 240];
    let blue = [20, 60, 150];
    let green = [40, 150, 70];
    let dark = [15, 30, 80];
    // Region in pixels from uv rectangle: (x0, y0, x1, y1), y0 at the top (v1).
    let region = |r: [f32; 4]| {
        let sf = s as f32;
        (
            (r[0] * sf) as u32,
            ((1.0 - r[3]) * sf) as u32,
            (r[2] * sf) as u32,
            ((1.0 - r[1]) * sf) as u32,
        )
    };
    let fill = |img: &mut image::RgbImage, x0: u32, y0: u32, x1: u32, y1: u32, c: [u8; 3]| {
        for y in y0..y1.min(s) {
            for x in x0..x1.min(s) {
                img.put_pixel(x, y, image::Rgb(c));
            }
        }
    };
    // Front (-y) and back (+y): white with a blue band on top and a green band at the bottom.
    for (rect, text) in [
        ([0.0, 0.5, 0.6, 1.0], "EPSOM SALT"),
        ([0.0, 0.0, 0.6, 0.5], "SALT"),
    ] {
        let (x0, y0, x1, y1) = region(rect);
        let h = y1 - y0;
        fill(&mut img, x0, y0, x1, y1, white);
        fill(&mut img, x0, y0, x1, y0 + h / 5, blue);
        fill(&mut img, x0, y1 - h / 6, x1, y1, green);
        draw_text(
            &mut img,
            text,
            x0 + (x1 - x0) / 12,
            y0 + h * 2 / 5,
            (x1 - x0) * 5 / 6,
            dark,
        );
        // A thin stripe under the text.
        fill(
            &mut img,
            x0 + (x1 - x0) / 12,
            y0 + h * 7 / 10,
            x1 - (x1 - x0) / 12,
            y0 + h * 7 / 10 + h / 40,
            blue,
        );
    }
    // Sides: blue with a white panel; top and bottom: green with a white stripe.
    for rect in [[0.6, 0.5, 0.8, 1.0], [0.8, 0.5, 1.0, 1.0]] {
        let (x0, y0, x1, y1) = region(rect);
        fill(&mut img, x0, y0, x1, y1, blue);
        let (w, h) = (x1 - x0, y1 - y0);
        fill(
            &mut img,
            x0 + w / 6,
            y0 + h / 3,
            x1 - w / 6,
            y0 + h * 2 / 3,
            white,
        );
        draw_text(
            &mut img,
            "EPSOM",
            x0 + w / 5,
            y0 + h * 5 / 12,
            w * 3 / 5,
            dark,
        );
    }
    for rect in [[0.6, 0.25, 1.0, 0.5], [0.6, 0.0, 1.0, 0.25]] {
        let (x0, y0, x1, y1) = region(rect);
        fill(&mut img, x0, y0, x1, y1, green);
        let h = y1 - y0;
        fill(&mut img, x0, y0 + h * 2 / 5, x1, y0 + h * 3 / 5, white);
    }
    img
}

/// Draws `text` in block letters starting at `(x, y)` (top-left), scaled to `width` pixels.
fn draw_text(img: &mut image::RgbImage, text: &str, x: u32, y: u32, width: u32, colour: [u8; 3]) {
    let n = text.chars().count() as u32;
    if n == 0 {
        return;
    }
    let cell = (width / (kreisel_hal::draw::GLYPH_ADVANCE * n)).max(1);
    kreisel_hal::draw::text(img, i64::from(x), i64::from(y), text, colour, cell);
}

/// The symmetry of a shape that is round about z and the same end over end (a lathe profile
/// mirrored in z): every turn about z, and the flip about x.
fn rod_symmetry() -> Symmetry {
    Symmetry::new(
        Some([0.0, 0.0, 1.0]),
        &[DiscreteGenerator {
            axis: [1.0, 0.0, 0.0],
            order: 2,
        }],
    )
    .unwrap_or_default()
}

/// A paper towel roll: a tube with a hole (outer radius 0.06 m, core 0.022 m, 0.11 m tall),
/// white paper outside and a brown cardboard core; round about its axis (z) and the same end
/// over end.
fn paper_roll() -> SimObject {
    let (ro, ri, h) = (0.06f32, 0.022f32, 0.055f32);
    let paper = Mesh::lathe(
        &[(ri, -h), (ro, -h), (ro, h), (ri, h)],
        72,
        Material::matte([0.82, 0.82, 0.78]),
    );
    let core = Mesh::lathe(&[(ri, h), (ri, -h)], 72, Material::matte([0.45, 0.3, 0.15]));
    let mesh = paper.with(&core, &Pose::identity());
    finish(
        "paper_roll".into(),
        mesh,
        rod_symmetry(),
        &[[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]],
    )
}

/// A trigger spray bottle: lathed body and neck, a trigger head with nozzle and trigger.
fn spray_bottle() -> SimObject {
    let body = Mesh::lathe(
        &[
            (0.0, 0.0),
            (0.033, 0.0),
            (0.036, 0.008),
            (0.036, 0.13),
            (0.03, 0.15),
            (0.014, 0.165),
            (0.014, 0.185),
            (0.0, 0.185),
        ],
        48,
        Material::matte([0.25, 0.5, 0.75]),
    );
    let cap = cylinder(0.017, 0.02, 32, Material::matte([0.8, 0.8, 0.8]));
    let head = Mesh::cuboid([0.07, 0.03, 0.04], Material::matte([0.8, 0.8, 0.8]));
    let nozzle = cylinder(0.007, 0.02, 24, Material::matte([0.05, 0.05, 0.05]));
    let trigger = Mesh::cuboid([0.012, 0.022, 0.05], Material::matte([0.7, 0.06, 0.05]));
    let mesh = body
        .with(&cap, &pose([0.0, 0.0, 0.195], 0.0, 0.0, 0.0))
        .with(&head, &pose([0.015, 0.0, 0.225], 0.0, 0.0, 0.0))
        .with(&nozzle, &along_x([0.058, 0.0, 0.232]))
        .with(&trigger, &pose([0.038, 0.0, 0.19], 0.0, -0.25, 0.0));
    finish(
        "spray_bottle".into(),
        mesh,
        Symmetry::none(),
        &[[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]],
    )
}

/// A dumbbell: chrome bar and two equal rubber plates, rotationally symmetric about its bar
/// (z) and the same end over end.
fn dumbbell() -> SimObject {
    let plate_profile = |z0: f32, z1: f32| {
        vec![
            (0.0, z0),
            (0.045, z0),
            (0.05, z0 + 0.004),
            (0.05, z1 - 0.004),
            (0.045, z1),
            (0.0, z1),
        ]
    };
    let rubber = Material::matte([0.04, 0.04, 0.05]);
    let bar = cylinder(0.014, 0.2, 32, Material::shiny([0.6, 0.6, 0.62]));
    let mesh = bar
        .with(
            &Mesh::lathe(&plate_profile(-0.085, -0.045), 48, rubber.clone()),
            &Pose::identity(),
        )
        .with(
            &Mesh::lathe(&plate_profile(0.045, 0.085), 48, rubber),
            &Pose::identity(),
        );
    finish(
        "dumbbell".into(),
        mesh,
        rod_symmetry(),
        &[[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]],
    )
}

/// A scrubbing brush: wooden handle on a blue bristle block with white bristles.
fn brush() -> SimObject {
    let handle = Mesh::cuboid([0.2, 0.03, 0.02], Material::matte([0.45, 0.25, 0.1]));
    let block = Mesh::cuboid([0.09, 0.05, 0.02], Material::matte([0.05, 0.2, 0.6]));
    let bristles = Mesh::cuboid([0.085, 0.045, 0.025], Material::matte([0.8, 0.8, 0.74]));
    let mesh = handle
        .with(&block, &pose([0.045, 0.0, -0.02], 0.0, 0.0, 0.0))
        .with(&bristles, &pose([0.045, 0.0, -0.0425], 0.0, 0.0, 0.0));
    finish(
        "brush".into(),
        mesh,
        Symmetry::none(),
        &[[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    )
}

/// Shape and colour parameters of a cordless drill.
struct DrillSpec {
    name: &'static str,
    body_radius_m: f32,
    body_length_m: f32,
    handle_length_m: f32,
    handle_tilt_rad: f64,
    battery_m: [f32; 3],
    body: [f32; 3],
    grip: [f32; 3],
    battery: [f32; 3],
    chuck_shiny: bool,
}

const DRILLS: [DrillSpec; 5] = [
    DrillSpec {
        name: "drill_1",
        body_radius_m: 0.032,
        body_length_m: 0.16,
        handle_length_m: 0.11,
        handle_tilt_rad: 0.25,
        battery_m: [0.1, 0.075, 0.05],
        body: [0.75, 0.48, 0.02],
        grip: [0.03, 0.03, 0.03],
        battery: [0.03, 0.03, 0.03],
        chuck_shiny: true,
    },
    DrillSpec {
        name: "drill_2",
        body_radius_m: 0.03,
        body_length_m: 0.18,
        handle_length_m: 0.12,
        handle_tilt_rad: 0.15,
        battery_m: [0.09, 0.07, 0.045],
        body: [0.05, 0.3, 0.22],
        grip: [0.02, 0.02, 0.02],
        battery: [0.04, 0.12, 0.09],
        chuck_shiny: false,
    },
    DrillSpec {
        name: "drill_3",
        body_radius_m: 0.035,
        body_length_m: 0.15,
        handle_length_m: 0.1,
        handle_tilt_rad: 0.3,
        battery_m: [0.11, 0.08, 0.06],
        body: [0.55, 0.03, 0.02],
        grip: [0.03, 0.03, 0.03],
        battery: [0.45, 0.03, 0.02],
        chuck_shiny: true,
    },
    DrillSpec {
        name: "drill_4",
        body_radius_m: 0.031,
        body_length_m: 0.17,
        handle_length_m: 0.115,
        handle_tilt_rad: 0.2,
        battery_m: [0.095, 0.07, 0.055],
        body: [0.03, 0.03, 0.035],
        grip: [0.08, 0.08, 0.09],
        battery: [0.02, 0.02, 0.02],
        chuck_shiny: true,
    },
    DrillSpec {
        name: "drill_5",
        body_radius_m: 0.037,
        body_length_m: 0.2,
        handle_length_m: 0.125,
        handle_tilt_rad: 0.1,
        battery_m: [0.12, 0.085, 0.065],
        body: [0.0, 0.35, 0.42],
        grip: [0.06, 0.06, 0.06],
        battery: [0.03, 0.03, 0.03],
        chuck_shiny: true,
    },
];

/// A cordless drill: motor body along +x, chuck and bit in front, tilted grip below, battery
/// pack at the bottom of the grip.
fn drill(spec: &DrillSpec) -> SimObject {
    let (r, l) = (spec.body_radius_m, spec.body_length_m);
    let h = l / 2.0;
    let body = Mesh::lathe(
        &[
            (0.0, -h),
            (r * 0.75, -h),
            (r, -h + 0.012),
            (r, h - 0.01),
            (r * 0.8, h),
            (0.0, h),
        ],
        40,
        Material::matte(spec.body),
    );
    let metal = if spec.chuck_shiny {
        Material::shiny([0.55, 0.55, 0.57])
    } else {
        Material::matte([0.04, 0.04, 0.04])
    };
    let collar = cylinder(r * 0.65, 0.02, 32, Material::matte(spec.grip));
    let chuck = Mesh::lathe(
        &[
            (0.0, 0.0),
            (0.019, 0.0),
            (0.019, 0.03),
            (0.012, 0.045),
            (0.0, 0.045),
        ],
        32,
        metal,
    );
    let bit = cylinder(0.004, 0.035, 16, Material::shiny([0.5, 0.5, 0.52]));
    let grip = Mesh::cuboid(
        [0.04, 0.045, spec.handle_length_m + 0.02],
        Material::matte(spec.grip),
    );
    let battery = Mesh::cuboid(spec.battery_m, Material::matte(spec.battery));
    let tilt = spec.handle_tilt_rad;
    // Grip centre below the body, leaning back (towards −x) at the bottom.
    let gx = -0.2 * f64::from(l) - 0.5 * f64::from(spec.handle_length_m) * tilt.sin();
    let gz = -f64::from(r) - 0.5 * f64::from(spec.handle_length_m) * tilt.cos() + 0.01;
    let bottom_x = gx - 0.5 * f64::from(spec.handle_length_m) * tilt.sin();
    let bottom_z = gz - 0.5 * f64::from(spec.handle_length_m) * tilt.cos();
    let mut drill = Mesh::new();
    drill.merge(&body, &along_x([0.0, 0.0, 0.0]));
    drill.merge(&collar, &along_x([f64::from(h) + 0.01, 0.0, 0.0]));
    drill.merge(&chuck, &along_x([f64::from(h) + 0.02, 0.0, 0.0]));
    drill.merge(
        &bit,
        &along_x([f64::from(h) + 0.065 + 0.0175 - 0.002, 0.0, 0.0]),
    );
    drill.merge(&grip, &pose([gx, 0.0, gz], 0.0, -tilt, 0.0));
    drill.merge(
        &battery,
        &pose(
            [
                bottom_x + 0.01,
                0.0,
                bottom_z - f64::from(spec.battery_m[2]) / 2.0 + 0.005,
            ],
            0.0,
            0.0,
            0.0,
        ),
    );
    finish(
        spec.name.into(),
        drill,
        Symmetry::none(),
        &[[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_procedural_object_is_valid_centred_and_rests_on_z0() {
        for name in procedural_names() {
            let o = load_object(name).unwrap();
            o.mesh.validate(name).unwrap();
            let (lo, hi) = o.mesh.bounding_box().unwrap();
            for k in 0..3 {
                assert!((lo[k] + hi[k]).abs() < 1e-5, "{name} not centred");
                assert!(((hi[k] - lo[k]) as f64 - o.size_m[k]).abs() < 1e-6);
            }
            assert!(
                o.size_m.iter().all(|&s| s > 0.005 && s < 0.35),
                "{name} {:?}",
                o.size_m
            );
            assert!(o.resting_poses.len() >= 2, "{name}");
            let mut downs = Vec::new();
            for p in &o.resting_poses {
                let mut min_z = f64::INFINITY;
                let (mut lo_x, mut hi_x) = (f64::INFINITY, f64::NEG_INFINITY);
                for v in &o.mesh.positions {
                    let q = p * nalgebra::Point3::new(v[0] as f64, v[1] as f64, v[2] as f64);
                    min_z = min_z.min(q.z);
                    lo_x = lo_x.min(q.x);
                    hi_x = hi_x.max(q.x);
                }
                assert!(min_z.abs() < 1e-9, "{name} floats: {min_z}");
                assert!((lo_x + hi_x).abs() < 1e-9, "{name} not centred in x");
                // The object direction that points down.
                let down = p.rotation.inverse() * -Vector3::z();
                assert!(
                    downs
                        .iter()
                        .all(|d: &Vector3<f64>| (d - down).norm() > 1e-6),
                    "{name}: two resting poses on the same face"
                );
                downs.push(down);
            }
        }
    }

    /// Every part of every procedural object is a closed surface: with positions welded, each
    /// directed edge is matched by its reverse exactly once (watertight, consistently wound).
    #[test]
    fn procedural_objects_are_watertight() {
        use std::collections::HashMap;
        for name in procedural_names() {
            let o = load_object(name).unwrap();
            let key = |p: [f32; 3]| p.map(|v| (v + 0.0).to_bits());
            let mut weld: HashMap<[u32; 3], usize> = HashMap::new();
            let ids: Vec<usize> = o
                .mesh
                .positions
                .iter()
                .map(|&p| {
                    let n = weld.len();
                    *weld.entry(key(p)).or_insert(n)
                })
                .collect();
            let mut edges: HashMap<(usize, usize), i32> = HashMap::new();
            for t in &o.mesh.triangles {
                for k in 0..3 {
                    let e = (ids[t[k] as usize], ids[t[(k + 1) % 3] as usize]);
                    *edges.entry(e).or_default() += 1;
                }
            }
            for (&(a, b), &n) in &edges {
                assert_eq!(n, 1, "{name}: edge used {n} times");
                assert_eq!(edges.get(&(b, a)), Some(&1), "{name}: open edge");
            }
        }
    }

    /// The declared discrete symmetries of the procedural objects really map their meshes onto
    /// themselves (every vertex lands on a vertex).
    #[test]
    fn declared_flips_map_the_meshes_onto_themselves() {
        let mut checked = 0;
        for name in procedural_names() {
            let o = load_object(name).unwrap();
            for s in o.symmetry.discrete_elements() {
                let points: Vec<Vector3<f64>> = o
                    .mesh
                    .positions
                    .iter()
                    .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
                    .collect();
                for p in &points {
                    let q = s * p;
                    let nearest = points
                        .iter()
                        .map(|v| (v - q).norm())
                        .fold(f64::INFINITY, f64::min);
                    assert!(
                        nearest < 1e-6,
                        "{name}: {p:?} maps to {q:?}, {nearest} m off"
                    );
                }
                checked += 1;
            }
        }
        assert_eq!(
            checked, 2,
            "the paper roll and the dumbbell flip end over end"
        );
    }

    #[test]
    fn unknown_names_are_errors() {
        let e = load_object("not_an_object").unwrap_err().to_string();
        assert!(e.contains("not_an_object") && e.contains("drill_1"), "{e}");
    }

    #[test]
    fn symmetry_round_trips_through_toml() {
        let f = ObjectFile {
            name: "paper_roll".into(),
            size_m: [0.12, 0.12, 0.11],
            symmetry: rod_symmetry(),
            mesh: None,
        };
        let text = toml::to_string(&f).unwrap();
        let back: ObjectFile = toml::from_str(&text).unwrap();
        assert_eq!(back, f);
        let none: ObjectFile = toml::from_str("name = \"x\"\nsize_m = [0.1, 0.1, 0.1]\n").unwrap();
        assert_eq!(none.symmetry, Symmetry::none());
    }

    #[test]
    fn epsom_texture_has_the_letters() {
        let t = epsom_texture();
        // The front text row holds dark-blue letter pixels.
        // Front panel: rows 0..512, text from row 512·2/5 = 204 in cells of 8 px.
        let y = 204 + 3 * 8 + 4;
        let dark = (0..(EPSOM_TEXTURE_PX * 6 / 10))
            .filter(|&x| t.get_pixel(x, y).0 == [15, 30, 80])
            .count();
        assert!(dark > 20, "{dark}");
    }
}
