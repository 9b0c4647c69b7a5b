//! The scenes the simulator renders: the capture rig (turntable with its tag board, backdrop,
//! table, LED panel) and bin scenes (a tote of objects in random resting poses).
//!
//! Why this module exists: the simulated cameras, the capture tests and the accuracy figures
//! all need the same rig, with the same frames and label scheme, and the perception side needs
//! cluttered bins with exact ground truth; building both here keeps them consistent.
//!
//! Frames: the world of [`rig_scene`] is the turntable *base* frame: origin at the turntable
//! centre on the top surface of the platter (the tag board), z up, fixed. The *turntable* frame
//! rotates with the platter: `world_from_turntable` is a rotation by the turntable angle about
//! base z. Objects are placed by `turntable_from_object`.
//!
//! Labels ([`super::raster::RenderOutput::label`]):
//! - rig: 0 nothing / background, 1 object, 2 turntable (platter), 3 tag board,
//!   4 backdrop and table;
//! - bin: 0 nothing, 4 tote, `10 + i` for an instance of `objects[i]` (capped at 255).
//!
//! Instance ids: objects 1..=n; rig and tote parts use the fixed ids `*_INSTANCE_ID` ≥ 1000.

use super::mesh::{Instance, Material, Mesh, Scene};
use super::objects::SimObject;
use kreisel_hal::board::BoardLayout;
use kreisel_hal::geometry::Pose;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Label of pixels where nothing is hit.
pub const LABEL_NOTHING: u8 = 0;
/// Label of the object on the turntable.
pub const LABEL_OBJECT: u8 = 1;
/// Label of the turntable platter.
pub const LABEL_TURNTABLE: u8 = 2;
/// Label of the tag board on the platter.
pub const LABEL_TAG_BOARD: u8 = 3;
/// Label of the backdrop panel, the table and the tote.
pub const LABEL_BACKDROP: u8 = 4;
/// Bin scenes label an instance of `objects[i]` with `LABEL_BIN_OBJECT_BASE + i`.
pub const LABEL_BIN_OBJECT_BASE: u8 = 10;

/// Instance id of the object on the turntable.
pub const OBJECT_INSTANCE_ID: u16 = 1;
/// Instance id of the tote in bin scenes.
pub const TOTE_INSTANCE_ID: u16 = 1000;
/// Instance id of the platter.
pub const TURNTABLE_INSTANCE_ID: u16 = 1001;
/// Instance id of the tag board.
pub const TAG_BOARD_INSTANCE_ID: u16 = 1002;
/// Instance id of the backdrop panel.
pub const BACKDROP_INSTANCE_ID: u16 = 1003;
/// Instance id of the table.
pub const TABLE_INSTANCE_ID: u16 = 1004;

/// Inner size of the tote (x, y, wall height) in metres; its floor's top is world z = 0,
/// centred on the origin.
pub const TOTE_INNER_M: [f64; 3] = [0.56, 0.36, 0.2];
/// Wall and floor thickness of the tote.
pub const TOTE_WALL_M: f64 = 0.012;

/// The physical layout of the capture rig. Colours of surfaces are linear albedo.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RigGeometry {
    /// Radius of the platter and of the tag board on it.
    pub turntable_radius_m: f64,
    /// Height of the platter's top above the table.
    pub turntable_height_m: f64,
    /// Platter side colour.
    pub turntable_colour: [f32; 3],
    /// sRGB colour of the board where no tag is printed.
    pub board_colour: [u8; 3],
    /// Texture resolution of the tag board (pixels across its diameter). The default 512
    /// (0.78 mm texels, 7 per tag cell) suits 640×480 views; raise it for high-resolution
    /// stills.
    pub board_texture_px: u32,
    /// Distance from the turntable axis to the front of the backdrop panel, along base +y.
    pub backdrop_distance_m: f64,
    /// Backdrop panel width (along x) and height (from the table up).
    pub backdrop_size_m: [f64; 2],
    /// Backdrop colour (monochrome panel).
    pub backdrop_colour: [f32; 3],
    /// Table top extent (x, y), centred on the turntable axis.
    pub table_size_m: [f64; 2],
    /// Table colour.
    pub table_colour: [f32; 3],
    /// Position of the LED panel (point light) in the base frame.
    pub light_position_m: [f64; 3],
    /// Light irradiance at 1 m (fraction of full white).
    pub light_intensity: f32,
    /// Ambient light (fraction of full white).
    pub ambient: f32,
    /// sRGB colour where nothing is hit (the room behind).
    pub background: [u8; 3],
}

impl Default for RigGeometry {
    fn default() -> Self {
        RigGeometry {
            turntable_radius_m: 0.2,
            turntable_height_m: 0.06,
            turntable_colour: [0.05, 0.05, 0.055],
            board_colour: [225, 225, 220],
            board_texture_px: 512,
            backdrop_distance_m: 0.45,
            backdrop_size_m: [1.2, 0.9],
            backdrop_colour: [0.12, 0.3, 0.16],
            table_size_m: [1.4, 1.0],
            table_colour: [0.35, 0.26, 0.17],
            light_position_m: [0.0, -0.55, 0.75],
            light_intensity: 0.75,
            ambient: 0.25,
            background: [70, 70, 75],
        }
    }
}

/// The rig's meshes, built once for a geometry and board (the board texture takes a few
/// milliseconds to paint), then placed for any turntable angle and object.
#[derive(Debug, Clone)]
pub struct RigAssets {
    geometry: RigGeometry,
    platter: Arc<Mesh>,
    board: Arc<Mesh>,
    backdrop: Arc<Mesh>,
    table: Arc<Mesh>,
}

impl RigAssets {
    /// Builds the meshes of `geometry` with `board` painted on the platter.
    pub fn new(geometry: &RigGeometry, board: &BoardLayout) -> Self {
        let g = geometry;
        let r = g.turntable_radius_m as f32;
        let h = g.turntable_height_m as f32;
        let segments = 128;
        let platter = Mesh::lathe(
            &[(0.0, -h), (r, -h), (r, 0.0)],
            segments,
            Material::matte(g.turntable_colour),
        );
        let texture = board.paint_texture(
            g.turntable_radius_m,
            g.board_texture_px.max(16),
            g.board_colour,
        );
        let board_mesh = Mesh::disk_planar(r, 0.0, segments, Material::textured(Arc::new(texture)));
        let [bw, bh] = g.backdrop_size_m;
        let thickness = 0.01;
        let mut backdrop = Mesh::new();
        backdrop.merge(
            &Mesh::cuboid(
                [bw as f32, thickness as f32, bh as f32],
                Material::matte(g.backdrop_colour),
            ),
            &Isometry3::translation(
                0.0,
                g.backdrop_distance_m + thickness / 2.0,
                -g.turntable_height_m + bh / 2.0,
            ),
        );
        let [tw, td] = g.table_size_m;
        let table_thickness = 0.03;
        let mut table = Mesh::new();
        table.merge(
            &Mesh::cuboid(
                [tw as f32, td as f32, table_thickness as f32],
                Material::matte(g.table_colour),
            ),
            &Isometry3::translation(0.0, 0.0, -g.turntable_height_m - table_thickness / 2.0),
        );
        RigAssets {
            geometry: g.clone(),
            platter: Arc::new(platter),
            board: Arc::new(board_mesh),
            backdrop: Arc::new(backdrop),
            table: Arc::new(table),
        }
    }

    /// The rig scene at `turntable_angle_rad` with an optional object at
    /// `turntable_from_object` (see [`rig_scene`]).
    pub fn scene(&self, turntable_angle_rad: f64, object: Option<(&SimObject, &Pose)>) -> Scene {
        let g = &self.geometry;
        let world_from_turntable = world_from_turntable(turntable_angle_rad);
        let mut instances = vec![
            Instance {
                mesh: self.platter.clone(),
                world_from_object: world_from_turntable,
                instance_id: TURNTABLE_INSTANCE_ID,
                label: LABEL_TURNTABLE,
            },
            Instance {
                mesh: self.board.clone(),
                world_from_object: world_from_turntable,
                instance_id: TAG_BOARD_INSTANCE_ID,
                label: LABEL_TAG_BOARD,
            },
            Instance {
                mesh: self.backdrop.clone(),
                world_from_object: Pose::identity(),
                instance_id: BACKDROP_INSTANCE_ID,
                label: LABEL_BACKDROP,
            },
            Instance {
                mesh: self.table.clone(),
                world_from_object: Pose::identity(),
                instance_id: TABLE_INSTANCE_ID,
                label: LABEL_BACKDROP,
            },
        ];
        if let Some((obj, turntable_from_object)) = object {
            instances.push(Instance {
                mesh: obj.mesh.clone(),
                world_from_object: world_from_turntable * turntable_from_object,
                instance_id: OBJECT_INSTANCE_ID,
                label: LABEL_OBJECT,
            });
        }
        Scene {
            instances,
            light_position_world: g.light_position_m,
            light_intensity: g.light_intensity,
            ambient: g.ambient,
            background: g.background,
        }
    }
}

/// `world_from_turntable` at a turntable angle: the world is the base frame, so this is
/// [`kreisel_hal::geometry::base_from_turntable`].
pub fn world_from_turntable(turntable_angle_rad: f64) -> Pose {
    kreisel_hal::geometry::base_from_turntable(turntable_angle_rad)
}

/// The capture rig with the turntable at `turntable_angle_rad` and optionally an object at
/// `turntable_from_object`. World = base frame (see the module doc). Builds the meshes on every
/// call; use [`RigAssets`] to build them once.
pub fn rig_scene(
    geometry: &RigGeometry,
    board: &BoardLayout,
    turntable_angle_rad: f64,
    object: Option<(&SimObject, &Pose)>,
) -> Scene {
    RigAssets::new(geometry, board).scene(turntable_angle_rad, object)
}

/// A bin scene: the scene and where each object went.
#[derive(Debug, Clone)]
pub struct BinScene {
    /// Tote plus objects; object `k` of `placements` has instance id `k + 1`.
    pub scene: Scene,
    /// `(index into objects, world_from_object)` per placed instance, in instance-id order.
    pub placements: Vec<(usize, Pose)>,
}

/// The tote: an open box, floor top at z = 0, centred on the origin (closed walls, so every
/// part is a closed mesh).
pub fn tote_mesh() -> Mesh {
    let [ix, iy, ih] = TOTE_INNER_M;
    let w = TOTE_WALL_M;
    let m = Material::matte([0.08, 0.12, 0.2]);
    let mut tote = Mesh::new();
    let parts: [([f64; 3], [f64; 3]); 5] = [
        ([ix + 2.0 * w, iy + 2.0 * w, w], [0.0, 0.0, -w / 2.0]),
        ([w, iy + 2.0 * w, ih], [(ix + w) / 2.0, 0.0, ih / 2.0]),
        ([w, iy + 2.0 * w, ih], [-(ix + w) / 2.0, 0.0, ih / 2.0]),
        ([ix, w, ih], [0.0, (iy + w) / 2.0, ih / 2.0]),
        ([ix, w, ih], [0.0, -(iy + w) / 2.0, ih / 2.0]),
    ];
    for (size, centre) in parts {
        tote.merge(
            &Mesh::cuboid(size.map(|v| v as f32), m.clone()),
            &Isometry3::translation(centre[0], centre[1], centre[2]),
        );
    }
    tote
}

/// Axis-aligned bounds of `mesh` under `pose`.
fn bounds(mesh: &Mesh, pose: &Pose) -> ([f64; 3], [f64; 3]) {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in &mesh.positions {
        let q = pose * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        for k in 0..3 {
            lo[k] = lo[k].min(q[k]);
            hi[k] = hi[k].max(q[k]);
        }
    }
    (lo, hi)
}

/// Edge of a height-map cell for stacking objects in the tote.
const HEIGHT_CELL_M: f64 = 0.004;

/// The tote's height map: for each cell of its floor, the highest surface placed so far.
struct HeightMap {
    nx: usize,
    ny: usize,
    height_m: Vec<f64>,
}

impl HeightMap {
    fn new() -> Self {
        let nx = (TOTE_INNER_M[0] / HEIGHT_CELL_M).ceil() as usize;
        let ny = (TOTE_INNER_M[1] / HEIGHT_CELL_M).ceil() as usize;
        HeightMap {
            nx,
            ny,
            height_m: vec![0.0; nx * ny],
        }
    }

    fn cell(&self, x: f64, y: f64) -> usize {
        let cx = ((x + TOTE_INNER_M[0] / 2.0) / HEIGHT_CELL_M).floor();
        let cy = ((y + TOTE_INNER_M[1] / 2.0) / HEIGHT_CELL_M).floor();
        let cx = (cx.max(0.0) as usize).min(self.nx - 1);
        let cy = (cy.max(0.0) as usize).min(self.ny - 1);
        cy * self.nx + cx
    }
}

/// Points on the surface of `mesh` under `pose`, about one height-map cell apart (each
/// triangle sampled on a barycentric grid).
fn surface_samples(mesh: &Mesh, pose: &Pose) -> Vec<[f64; 3]> {
    let world: Vec<Point3<f64>> = mesh
        .positions
        .iter()
        .map(|p| pose * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
        .collect();
    let mut out = Vec::new();
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| world[i as usize]);
        let longest = (b - a).norm().max((c - b).norm()).max((a - c).norm());
        let n = ((longest / HEIGHT_CELL_M).ceil() as usize).clamp(1, 100);
        for i in 0..=n {
            for j in 0..=n - i {
                let (u, v) = (i as f64 / n as f64, j as f64 / n as f64);
                let p = a + (b - a) * u + (c - a) * v;
                out.push([p.x, p.y, p.z]);
            }
        }
    }
    out
}

/// Random drops tried per bin object; the lowest resting one is kept.
const DROP_CANDIDATES: usize = 6;

/// `count` objects drawn from `objects` dropped into a tote: each gets a random resting pose
/// and yaw and a random position whose footprint lies inside the tote (of a few such drops the
/// one ending lowest). Objects are stacked: a height map of the tote records the highest
/// surface placed so far, and each new object is lifted until its underside clears it (resting
/// on what lies below, without physics), so objects occlude each other. Instance ids are `1..=count`, labels `10 + object index` (see
/// the module doc), the tote is [`TOTE_INSTANCE_ID`] with label 4. Deterministic in `seed`.
/// An empty `objects` gives an empty tote.
pub fn bin_scene(objects: &[SimObject], count: usize, seed: u64) -> BinScene {
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    let mut instances = vec![Instance {
        mesh: Arc::new(tote_mesh()),
        world_from_object: Pose::identity(),
        instance_id: TOTE_INSTANCE_ID,
        label: LABEL_BACKDROP,
    }];
    let mut placements = Vec::new();
    let mut heights = HeightMap::new();
    let count = if objects.is_empty() {
        0
    } else {
        count.min(999)
    };
    for k in 0..count {
        let oi = rng.random_range(0..objects.len());
        let obj = &objects[oi];
        // A dropped object comes to rest low: of a few random drops (resting face, yaw,
        // position), keep the one whose top ends lowest, so piles spread instead of towering.
        let mut best: Option<(f64, Pose, Vec<[f64; 3]>, f64)> = None;
        for _ in 0..DROP_CANDIDATES {
            let rest = if obj.resting_poses.is_empty() {
                Pose::identity()
            } else {
                obj.resting_poses[rng.random_range(0..obj.resting_poses.len())]
            };
            let yaw = rng.random_range(0.0..std::f64::consts::TAU);
            let rotated = Isometry3::from_parts(
                Translation3::identity(),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
            ) * rest;
            let (lo, hi) = bounds(&obj.mesh, &rotated);
            let half = [(hi[0] - lo[0]) / 2.0, (hi[1] - lo[1]) / 2.0];
            let mut centre = [0.0; 2];
            for a in 0..2 {
                let room = TOTE_INNER_M[a] / 2.0 - half[a];
                centre[a] = if room > 0.0 {
                    rng.random_range(-room..=room)
                } else {
                    0.0
                };
            }
            // On the floor first (lowest point at z = 0), then lifted onto what lies below.
            let on_floor = Isometry3::from_parts(
                Translation3::new(
                    centre[0] - (lo[0] + hi[0]) / 2.0,
                    centre[1] - (lo[1] + hi[1]) / 2.0,
                    -lo[2],
                ),
                UnitQuaternion::identity(),
            ) * rotated;
            let samples = surface_samples(&obj.mesh, &on_floor);
            let mut lift = 0.0f64;
            for p in &samples {
                lift = lift.max(heights.height_m[heights.cell(p[0], p[1])] - p[2]);
            }
            if lift > 0.0 {
                lift += 0.0005; // a hair of clearance: no coplanar contact faces
            }
            let top = lift + (hi[2] - lo[2]);
            if best.as_ref().is_none_or(|b| top < b.0) {
                best = Some((top, on_floor, samples, lift));
            }
        }
        let Some((_, on_floor, samples, lift)) = best else {
            continue;
        };
        for p in &samples {
            let c = heights.cell(p[0], p[1]);
            heights.height_m[c] = heights.height_m[c].max(p[2] + lift);
        }
        let world_from_object = Isometry3::translation(0.0, 0.0, lift) * on_floor;
        instances.push(Instance {
            mesh: obj.mesh.clone(),
            world_from_object,
            instance_id: (k + 1) as u16,
            label: LABEL_BIN_OBJECT_BASE.saturating_add(oi.min(255) as u8),
        });
        placements.push((oi, world_from_object));
    }
    BinScene {
        scene: Scene {
            instances,
            light_position_world: [0.1, -0.25, 1.3],
            light_intensity: 1.4,
            ambient: 0.25,
            background: [60, 60, 60],
        },
        placements,
    }
}
