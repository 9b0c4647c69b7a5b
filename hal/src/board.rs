//! AprilTag 36h11 patterns and the layout of the tag board on the turntable.
//!
//! Why this module exists: the rig calibrates the turntable pose from the AprilTags on its
//! board (thesis: nine tags on the turntable). The simulator has to print tags that a real
//! detector decodes, at positions the calibration can be checked against, so the bit layout
//! here follows the AprilTag C library exactly and the board layout is a validated file.
//!
//! The code words and the bit layout are copied from `tag36h11.c` of the AprilTag 3 C library
//! (as bundled in `apriltag-sys` 0.4.0, `apriltag-src/tag36h11.c`), Copyright (C) 2013-2016,
//! The Regents of The University of Michigan, BSD 2-clause licence: "Redistribution and use in
//! source and binary forms, with or without modification, are permitted provided that the
//! following conditions are met: 1. Redistributions of source code must retain the above
//! copyright notice, this list of conditions and the following disclaimer. 2. Redistributions
//! in binary form must reproduce the above copyright notice, this list of conditions and the
//! following disclaimer in the documentation and/or other materials provided with the
//! distribution." (full text in that file).
//!
//! Tag geometry (AprilTag's own definitions): a tag is `total_width = 10` cells square: a
//! one-cell white ring, a one-cell black ring and 6×6 data cells. The tag *size* is the edge
//! of the black square (`width_at_border = 8` cells). Data bit `i` (most significant first)
//! lies at cell `(x, y) = (BIT_X[i] + 1, BIT_Y[i] + 1)` of the 10×10 grid (x right, y down in
//! the tag image) and is white when set; this is what `apriltag_to_image` draws and what the
//! detector samples.

use crate::fsutil;
use crate::{HalError, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The tag family this module knows.
pub const FAMILY_36H11: &str = "tag36h11";
/// Cells across the whole tag, white ring included (`total_width`).
pub const TOTAL_WIDTH_CELLS: u32 = 10;
/// Cells across the black square, the edge AprilTag calls the tag size (`width_at_border`).
pub const WIDTH_AT_BORDER_CELLS: u32 = 8;
/// Number of data bits.
pub const NBITS: usize = 36;

/// The first 32 code words of tag36h11 (`codedata[0..32]` of `tag36h11.c`); index = tag id.
pub const TAG36H11_CODES: [u64; 32] = [
    0x0000000d7e00984b,
    0x0000000dda664ca7,
    0x0000000dc4a1c821,
    0x0000000e17b470e9,
    0x0000000ef91d01b1,
    0x0000000f429cdd73,
    0x000000005da29225,
    0x00000001106cba43,
    0x0000000223bed79d,
    0x000000021f51213c,
    0x000000033eb19ca6,
    0x00000003f76eb0f8,
    0x0000000469a97414,
    0x000000045dcfe0b0,
    0x00000004a6465f72,
    0x000000051801db96,
    0x00000005eb946b4e,
    0x000000068a7cc2ec,
    0x00000006f0ba2652,
    0x000000078765559d,
    0x000000087b83d129,
    0x000000086cc4a5c5,
    0x00000008b64df90f,
    0x00000009c577b611,
    0x0000000a3810f2f5,
    0x0000000af4d75b83,
    0x0000000b59a03fef,
    0x0000000bb1096f85,
    0x0000000d1b92fc76,
    0x0000000d0dd509d2,
    0x0000000e2cfda160,
    0x00000002ff497c63,
];

/// `tf->bit_x[i]` of `tag36h11_create()`: the data cell column of bit `i`, counted inside the
/// black square (0 = black ring).
pub const BIT_X: [u32; NBITS] = [
    1, 2, 3, 4, 5, 2, 3, 4, 3, 6, 6, 6, 6, 6, 5, 5, 5, 4, 6, 5, 4, 3, 2, 5, 4, 3, 4, 1, 1, 1, 1, 1,
    2, 2, 2, 3,
];
/// `tf->bit_y[i]` of `tag36h11_create()`: the data cell row of bit `i` (y down).
pub const BIT_Y: [u32; NBITS] = [
    1, 1, 1, 1, 1, 2, 2, 2, 3, 1, 2, 3, 4, 5, 2, 3, 4, 3, 6, 6, 6, 6, 6, 5, 5, 5, 4, 6, 5, 4, 3, 2,
    5, 4, 3, 4,
];

/// The tag's cells as a `10 × 10` grid, row-major (`[y][x]`, y down), `true` = white.
/// `None` when `id` is outside the embedded table.
pub fn tag_cells(id: u32) -> Option<[[bool; 10]; 10]> {
    let code = *TAG36H11_CODES.get(id as usize)?;
    let mut cells = [[false; 10]; 10];
    cells[0] = [true; 10];
    cells[9] = [true; 10];
    for row in cells.iter_mut() {
        row[0] = true;
        row[9] = true;
    }
    for i in 0..NBITS {
        if code & (1u64 << (NBITS - 1 - i)) != 0 {
            cells[(BIT_Y[i] + 1) as usize][(BIT_X[i] + 1) as usize] = true;
        }
    }
    Some(cells)
}

/// The tag as a grey image of `10 × pixels_per_cell` pixels square (255 white, 0 black),
/// white ring included, as `apriltag_to_image` draws it scaled up.
pub fn tag_image(id: u32, pixels_per_cell: u32) -> Option<image::GrayImage> {
    let cells = tag_cells(id)?;
    let p = pixels_per_cell.max(1);
    Some(image::GrayImage::from_fn(10 * p, 10 * p, |x, y| {
        image::Luma([if cells[(y / p) as usize][(x / p) as usize] {
            255
        } else {
            0
        }])
    }))
}

/// Reads a code word back from a 10×10 cell grid the way the detector samples it (bit `i` from
/// cell `(BIT_X[i] + 1, BIT_Y[i] + 1)`, most significant first).
pub fn read_code(cells: &[[bool; 10]; 10]) -> u64 {
    let mut code = 0u64;
    for i in 0..NBITS {
        code = (code << 1) | u64::from(cells[(BIT_Y[i] + 1) as usize][(BIT_X[i] + 1) as usize]);
    }
    code
}

/// One tag on the board.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TagPlacement {
    /// Tag id (index into the family's code table).
    pub id: u32,
    /// Edge length of the black square in metres (AprilTag's definition of tag size); the
    /// white ring adds `size_m / 8` on each side.
    pub size_m: f64,
    /// Tag centre in turntable coordinates (x, y) on the board surface z = 0, metres.
    pub centre_m: [f64; 2],
    /// Rotation of the tag about the turntable z axis: 0 puts the tag image's x axis (its
    /// columns, left to right) along turntable +x and the image's top towards turntable +y.
    pub rotation_rad: f64,
}

/// The tags on the turntable board, in turntable coordinates (z up, origin at the turntable
/// centre on the board surface). Stored as JSON (`hal/data/board.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoardLayout {
    /// Tag family name; only [`FAMILY_36H11`] is known.
    pub family: String,
    /// The tags.
    pub tags: Vec<TagPlacement>,
}

impl Default for BoardLayout {
    /// Nine 36h11 tags (ids 0–8) of 45 mm on a ring of radius 0.145 m, each turned to face the
    /// centre, so an object in the middle never hides all of them (the thesis's nine tags).
    fn default() -> Self {
        BoardLayout::ring(9, 0.045, 0.145)
    }
}

impl BoardLayout {
    /// `count` tags (ids `0..count`) of edge `size_m` evenly spaced on a ring of `radius_m`,
    /// each rotated so its image's top points away from the centre.
    pub fn ring(count: u32, size_m: f64, radius_m: f64) -> Self {
        let tags = (0..count)
            .map(|i| {
                let a = std::f64::consts::TAU * f64::from(i) / f64::from(count.max(1));
                TagPlacement {
                    id: i,
                    size_m,
                    centre_m: [radius_m * a.cos(), radius_m * a.sin()],
                    // Image top (+y of the tag at rotation 0) along the radial direction.
                    rotation_rad: a - std::f64::consts::FRAC_PI_2,
                }
            })
            .collect();
        BoardLayout {
            family: FAMILY_36H11.to_string(),
            tags,
        }
    }

    /// Reads and validates a board layout file.
    pub fn load(path: &Path) -> Result<Self> {
        let board: BoardLayout = fsutil::read_json(path)?;
        board
            .validate()
            .map_err(|e| HalError::bad_file(path, e.to_string()))?;
        Ok(board)
    }

    /// Writes the layout as JSON (atomically).
    pub fn save(&self, path: &Path) -> Result<()> {
        fsutil::write_json_atomic(path, self)
    }

    /// Checks the layout: known family, ids in the embedded table and unique, positive finite
    /// sizes, finite positions, and no two tags (white rings included) overlapping.
    pub fn validate(&self) -> Result<()> {
        if self.family != FAMILY_36H11 {
            return Err(HalError::invalid(
                "board.family",
                format!(
                    "unknown tag family `{}` (known: {FAMILY_36H11})",
                    self.family
                ),
            ));
        }
        if self.tags.is_empty() {
            return Err(HalError::invalid("board.tags", "no tags"));
        }
        for (i, t) in self.tags.iter().enumerate() {
            if t.id as usize >= TAG36H11_CODES.len() {
                return Err(HalError::invalid(
                    format!("board.tags[{i}].id"),
                    format!(
                        "id {} is outside the embedded table (0..{})",
                        t.id,
                        TAG36H11_CODES.len()
                    ),
                ));
            }
            if let Some(j) = self.tags[..i].iter().position(|o| o.id == t.id) {
                return Err(HalError::invalid(
                    format!("board.tags[{i}].id"),
                    format!("id {} already used by board.tags[{j}]", t.id),
                ));
            }
            if !(t.size_m.is_finite() && t.size_m > 0.0) {
                return Err(HalError::invalid(
                    format!("board.tags[{i}].size_m"),
                    format!("{} is not a positive size", t.size_m),
                ));
            }
            if !(t.centre_m.iter().all(|v| v.is_finite()) && t.rotation_rad.is_finite()) {
                return Err(HalError::invalid(
                    format!("board.tags[{i}].centre_m"),
                    "centre or rotation not finite",
                ));
            }
        }
        for i in 0..self.tags.len() {
            for j in 0..i {
                if squares_overlap(&self.tags[i], &self.tags[j]) {
                    return Err(HalError::invalid(
                        format!("board.tags[{i}]"),
                        format!(
                            "tag {} overlaps tag {} (board.tags[{j}]), white rings included",
                            self.tags[i].id, self.tags[j].id
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The four corners of the tag's black square in turntable coordinates (z = 0), in the
    /// order the AprilTag library reports `detection.p`: tag coordinates `(-1, 1)`, `(1, 1)`,
    /// `(1, -1)`, `(-1, -1)` with x right and y down in the tag image, i.e. bottom-left,
    /// bottom-right, top-right, top-left of the upright tag image — counter-clockwise as seen in
    /// an image. The tag frame of AprilTag's pose estimate (x right, y down, z into the tag)
    /// therefore has its z axis along turntable −z.
    pub fn corners_turntable(&self, tag: &TagPlacement) -> [[f64; 3]; 4] {
        let h = tag.size_m / 2.0;
        let (s, c) = tag.rotation_rad.sin_cos();
        // Tag image x axis and "down" axis in turntable coordinates.
        let right = [c, s];
        let down = [s, -c];
        [(-1.0, 1.0), (1.0, 1.0), (1.0, -1.0), (-1.0, -1.0)].map(|(tx, ty): (f64, f64)| {
            [
                tag.centre_m[0] + h * (tx * right[0] + ty * down[0]),
                tag.centre_m[1] + h * (tx * right[1] + ty * down[1]),
                0.0,
            ]
        })
    }

    /// The tag with `id`, if on the board.
    pub fn tag(&self, id: u32) -> Option<&TagPlacement> {
        self.tags.iter().find(|t| t.id == id)
    }

    /// Paints the board as an sRGB texture of `pixels × pixels` covering the square
    /// `[-half_extent_m, half_extent_m]²` of turntable xy (u along +x, v along +y, the mapping
    /// of `kreisel_sim::mesh::Mesh::disk_planar`). The board is `board_colour` where no tag is.
    pub fn paint_texture(
        &self,
        half_extent_m: f64,
        pixels: u32,
        board_colour: [u8; 3],
    ) -> image::RgbImage {
        let mut img = image::RgbImage::from_pixel(pixels, pixels, image::Rgb(board_colour));
        let texel_m = 2.0 * half_extent_m / f64::from(pixels);
        for tag in &self.tags {
            let Some(cells) = tag_cells(tag.id) else {
                continue;
            };
            let cell_m = tag.size_m / f64::from(WIDTH_AT_BORDER_CELLS);
            let half_total = cell_m * f64::from(TOTAL_WIDTH_CELLS) / 2.0;
            let reach = half_total * std::f64::consts::SQRT_2;
            let (s, c) = tag.rotation_rad.sin_cos();
            let to_px = |m: f64| ((m + half_extent_m) / texel_m).floor();
            // Image row 0 is the top of the texture = +y.
            let x0 = to_px(tag.centre_m[0] - reach).max(0.0) as u32;
            let x1 = (to_px(tag.centre_m[0] + reach) as i64).min(i64::from(pixels) - 1);
            let y_lo = tag.centre_m[1] - reach;
            let y_hi = tag.centre_m[1] + reach;
            let r0 = ((half_extent_m - y_hi) / texel_m).floor().max(0.0) as u32;
            let r1 = (((half_extent_m - y_lo) / texel_m).floor() as i64).min(i64::from(pixels) - 1);
            if x1 < 0 || r1 < 0 {
                continue;
            }
            for row in r0..=r1 as u32 {
                for col in x0..=x1 as u32 {
                    // Texel centre in turntable xy.
                    let px = -half_extent_m + (f64::from(col) + 0.5) * texel_m;
                    let py = half_extent_m - (f64::from(row) + 0.5) * texel_m;
                    let (dx, dy) = (px - tag.centre_m[0], py - tag.centre_m[1]);
                    // Tag image coordinates (x right, y down) in cells from the top-left.
                    let tx = (dx * c + dy * s) / cell_m + 5.0;
                    let ty = (dx * s - dy * c) / cell_m + 5.0;
                    if (0.0..10.0).contains(&tx) && (0.0..10.0).contains(&ty) {
                        let white = cells[ty as usize][tx as usize];
                        let v = if white { 255 } else { 0 };
                        img.put_pixel(col, row, image::Rgb([v, v, v]));
                    }
                }
            }
        }
        img
    }
}

/// Whether the white-ringed squares of two tags overlap (separating axis test on the two
/// rotated squares).
fn squares_overlap(a: &TagPlacement, b: &TagPlacement) -> bool {
    let corners = |t: &TagPlacement| {
        let h = t.size_m * f64::from(TOTAL_WIDTH_CELLS) / f64::from(WIDTH_AT_BORDER_CELLS) / 2.0;
        let (s, c) = t.rotation_rad.sin_cos();
        [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)].map(|(u, v): (f64, f64)| {
            [
                t.centre_m[0] + h * (u * c - v * s),
                t.centre_m[1] + h * (u * s + v * c),
            ]
        })
    };
    let (ca, cb) = (corners(a), corners(b));
    let axes = |t: &TagPlacement| {
        let (s, c) = t.rotation_rad.sin_cos();
        [[c, s], [-s, c]]
    };
    for axis in axes(a).into_iter().chain(axes(b)) {
        let proj = |cs: &[[f64; 2]; 4]| {
            cs.iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                    let d = p[0] * axis[0] + p[1] * axis[1];
                    (lo.min(d), hi.max(d))
                })
        };
        let (alo, ahi) = proj(&ca);
        let (blo, bhi) = proj(&cb);
        if ahi <= blo + 1e-12 || bhi <= alo + 1e-12 {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rotates a cell grid by 90° (clockwise in the image).
    fn rotate90(cells: &[[bool; 10]; 10]) -> [[bool; 10]; 10] {
        let mut out = [[false; 10]; 10];
        for (y, row) in out.iter_mut().enumerate() {
            for (x, v) in row.iter_mut().enumerate() {
                *v = cells[9 - x][y];
            }
        }
        out
    }

    #[test]
    fn tag_zero_matches_the_c_library_image() {
        // Tag 0 drawn by hand from the C library's layout: code 0xd7e00984b, bit 35 (MSB) at
        // cell (BIT_X[0]+1, BIT_Y[0]+1) = (2, 2). Bits 35..31 are 1,1,0,1,0 (0xd = 1101, then
        // 0x7 = 0111 starts at bit 31): row y=2 reads x=2..6 as 1,1,0,1,0.
        let cells = tag_cells(0).unwrap();
        let row2: Vec<bool> = (2..7).map(|x| cells[2][x]).collect();
        assert_eq!(row2, vec![true, true, false, true, false]);
        // Rings: outer white, inner black.
        assert!(cells[0].iter().chain(&cells[9]).all(|&c| c));
        assert!(cells.iter().all(|row| row[0] && row[9]));
        assert!(cells[1][1..9].iter().chain(&cells[8][1..9]).all(|&c| !c));
        assert!(cells[1..9].iter().all(|row| !row[1] && !row[8]));
        for id in 0..TAG36H11_CODES.len() as u32 {
            assert_eq!(
                read_code(&tag_cells(id).unwrap()),
                TAG36H11_CODES[id as usize]
            );
        }
    }

    #[test]
    fn layout_covers_the_data_grid_once() {
        let mut seen = [[false; 6]; 6];
        for i in 0..NBITS {
            let (x, y) = (BIT_X[i] as usize - 1, BIT_Y[i] as usize - 1);
            assert!(!seen[y][x], "cell ({x},{y}) twice");
            seen[y][x] = true;
        }
    }

    /// 36h11 guarantees a Hamming distance of at least 11 between any two codes under any of
    /// the four rotations. That only holds with the right bit layout: reading rotated tags
    /// through a wrong layout scrambles the bits and breaks the bound.
    #[test]
    fn codes_keep_hamming_distance_11_under_rotation() {
        let n = TAG36H11_CODES.len() as u32;
        for a in 0..n {
            let mut cells = tag_cells(a).unwrap();
            for rot in 0..4 {
                let code = read_code(&cells);
                for b in 0..n {
                    if rot == 0 && a == b {
                        continue;
                    }
                    let d = (code ^ TAG36H11_CODES[b as usize]).count_ones();
                    assert!(d >= 11, "tag {a} rotated {rot}×90° vs {b}: distance {d}");
                }
                cells = rotate90(&cells);
            }
        }
    }

    /// When the AprilTag C source that cargo downloaded is present, the embedded tables must
    /// equal it.
    #[test]
    fn tables_match_the_c_source_when_present() {
        let home = std::env::var("CARGO_HOME")
            .map(std::path::PathBuf::from)
            .or_else(|_| std::env::var("HOME").map(|h| Path::new(&h).join(".cargo")));
        let Ok(home) = home else { return };
        let Ok(dirs) = std::fs::read_dir(home.join("registry/src")) else {
            return;
        };
        for d in dirs.flatten() {
            let f = d.path().join("apriltag-sys-0.4.0/apriltag-src/tag36h11.c");
            let Ok(src) = std::fs::read_to_string(&f) else {
                continue;
            };
            let codes: Vec<u64> = src
                .split("0x")
                .skip(1)
                .filter_map(|s| s.split("UL").next())
                .filter_map(|h| u64::from_str_radix(h, 16).ok())
                .collect();
            assert_eq!(&codes[..32], &TAG36H11_CODES[..]);
            for i in 0..NBITS {
                assert!(src.contains(&format!("tf->bit_x[{i}] = {};", BIT_X[i])));
                assert!(src.contains(&format!("tf->bit_y[{i}] = {};", BIT_Y[i])));
            }
            assert!(
                src.contains("tf->width_at_border = 8;") && src.contains("tf->total_width = 10;")
            );
        }
    }

    #[test]
    fn default_board_is_valid_and_corners_are_ordered() {
        let b = BoardLayout::default();
        b.validate().unwrap();
        assert_eq!(b.tags.len(), 9);
        // Unrotated tag at the origin: bottom-left first, counter-clockwise seen from above.
        let t = TagPlacement {
            id: 0,
            size_m: 0.1,
            centre_m: [0.0, 0.0],
            rotation_rad: 0.0,
        };
        let c = b.corners_turntable(&t);
        assert_eq!(c[0], [-0.05, -0.05, 0.0]);
        assert_eq!(c[1], [0.05, -0.05, 0.0]);
        assert_eq!(c[2], [0.05, 0.05, 0.0]);
        assert_eq!(c[3], [-0.05, 0.05, 0.0]);
    }

    proptest::proptest! {
        /// Corners form a square of edge `size_m` around the centre, counter-clockwise seen from
        /// above (+z), whatever the placement; a JSON round trip keeps the layout (to an ulp).
        #[test]
        fn corners_are_a_ccw_square(x in -0.2f64..0.2, y in -0.2f64..0.2, rot in -7.0f64..7.0, size in 0.01f64..0.1) {
            let tag = TagPlacement { id: 3, size_m: size, centre_m: [x, y], rotation_rad: rot };
            let board = BoardLayout { family: FAMILY_36H11.into(), tags: vec![tag] };
            let c = board.corners_turntable(&tag);
            for i in 0..4 {
                let (a, b) = (c[i], c[(i + 1) % 4]);
                let edge = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
                proptest::prop_assert!((edge - size).abs() < 1e-12);
            }
            let area: f64 = (0..4).map(|i| c[i][0] * c[(i + 1) % 4][1] - c[(i + 1) % 4][0] * c[i][1]).sum::<f64>() / 2.0;
            proptest::prop_assert!((area - size * size).abs() < 1e-12, "area {}", area);
            let mx = c.iter().map(|p| p[0]).sum::<f64>() / 4.0;
            let my = c.iter().map(|p| p[1]).sum::<f64>() / 4.0;
            proptest::prop_assert!((mx - x).abs() < 1e-12 && (my - y).abs() < 1e-12);
            let json = serde_json::to_string(&board).unwrap();
            let back: BoardLayout = serde_json::from_str(&json).unwrap();
            // serde_json (without its `float_roundtrip` feature) may be one ulp off.
            let t = back.tags[0];
            proptest::prop_assert!((t.centre_m[0] - x).abs() <= 1e-15 && (t.centre_m[1] - y).abs() <= 1e-15);
            proptest::prop_assert!((t.rotation_rad - rot).abs() <= 1e-14 && t.id == 3);
        }
    }

    #[test]
    fn validation_names_the_field() {
        let b = BoardLayout {
            family: "tag16h5".into(),
            ..Default::default()
        };
        assert!(b
            .validate()
            .unwrap_err()
            .to_string()
            .contains("board.family"));
        let mut b = BoardLayout::default();
        b.tags[3].id = 1;
        assert!(b
            .validate()
            .unwrap_err()
            .to_string()
            .contains("board.tags[3].id"));
        let mut b = BoardLayout::default();
        b.tags[2].id = 500;
        assert!(b.validate().unwrap_err().to_string().contains("outside"));
        let mut b = BoardLayout::default();
        b.tags[4].centre_m = b.tags[5].centre_m;
        assert!(b.validate().unwrap_err().to_string().contains("overlaps"));
        let mut b = BoardLayout::default();
        b.tags[0].size_m = -1.0;
        assert!(b.validate().unwrap_err().to_string().contains("size_m"));
    }

    #[test]
    fn painted_texture_reads_back_the_code() {
        let board = BoardLayout {
            family: FAMILY_36H11.into(),
            tags: vec![TagPlacement {
                id: 7,
                size_m: 0.08,
                centre_m: [0.0, 0.0],
                rotation_rad: 0.0,
            }],
        };
        // 0.2 m square, 1000 px: 0.2 mm texels, 10 mm cells = 50 texels.
        let img = board.paint_texture(0.1, 1000, [200, 200, 200]);
        let mut cells = [[false; 10]; 10];
        for (y, row) in cells.iter_mut().enumerate() {
            for (x, v) in row.iter_mut().enumerate() {
                // Cell centre: tag top-left at (-0.05, +0.05) m.
                let px = -0.05 + (x as f64 + 0.5) * 0.01;
                let py = 0.05 - (y as f64 + 0.5) * 0.01;
                let col = ((px + 0.1) / 0.0002) as u32;
                let r = ((0.1 - py) / 0.0002) as u32;
                *v = img.get_pixel(col, r).0[0] > 128;
            }
        }
        assert_eq!(cells, tag_cells(7).unwrap());
    }
}
