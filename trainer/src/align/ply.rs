//! PLY files of coloured point clouds with normals (`x y z nx ny nz red green blue`), readable by
//! MeshLab and Open3D. Written as binary little-endian (floats for coordinates and normals,
//! uchar colours), atomically; read back from binary little-endian or ASCII.

use super::cloud::PointCloud;
use kreisel_hal::fsutil::write_atomic;
use kreisel_hal::{HalError, Result};
use nalgebra::{Point3, Vector3};
use std::path::Path;

/// The PLY bytes (binary little-endian) of `cloud`. Points without normals get `(0, 0, 0)`.
pub fn encode_ply(cloud: &PointCloud) -> Result<Vec<u8>> {
    cloud.validate("cloud")?;
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment kreisel object model\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n\
         property float nx\nproperty float ny\nproperty float nz\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        cloud.len()
    );
    let mut out = Vec::with_capacity(header.len() + cloud.len() * 27);
    out.extend_from_slice(header.as_bytes());
    for i in 0..cloud.len() {
        let p = cloud.points_m[i];
        let n = cloud.normals.get(i).copied().unwrap_or_else(Vector3::zeros);
        for v in [p.x, p.y, p.z, n.x, n.y, n.z] {
            out.extend_from_slice(&(v as f32).to_le_bytes());
        }
        out.extend_from_slice(&cloud.colours_rgb[i]);
    }
    Ok(out)
}

/// Writes `cloud` to `path` as binary little-endian PLY, atomically.
pub fn write_ply(path: &Path, cloud: &PointCloud) -> Result<()> {
    write_atomic(path, &encode_ply(cloud)?)
}

/// Reads a PLY file (see [`decode_ply`]).
pub fn read_ply(path: &Path) -> Result<PointCloud> {
    let bytes = std::fs::read(path).map_err(|e| HalError::file("read", path, e))?;
    decode_ply(&bytes).map_err(|reason| HalError::bad_file(path, reason))
}

#[derive(Clone, Copy, PartialEq)]
enum Scalar {
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Scalar> {
        Some(match s {
            "uchar" | "uint8" => Scalar::U8,
            "char" | "int8" => Scalar::I8,
            "ushort" | "uint16" => Scalar::U16,
            "short" | "int16" => Scalar::I16,
            "uint" | "uint32" => Scalar::U32,
            "int" | "int32" => Scalar::I32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Scalar::U8 | Scalar::I8 => 1,
            Scalar::U16 | Scalar::I16 => 2,
            Scalar::U32 | Scalar::I32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
    fn read_le(self, b: &[u8]) -> f64 {
        match self {
            Scalar::U8 => b[0] as f64,
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        }
    }
}

/// Decodes a PLY point cloud (format `ascii 1.0` or `binary_little_endian 1.0`) whose first
/// element is `vertex` with scalar properties including `x y z`, optionally `nx ny nz` and
/// `red green blue`; other vertex properties are skipped, later elements ignored. The error
/// says what in the file is wrong.
pub fn decode_ply(bytes: &[u8]) -> std::result::Result<PointCloud, String> {
    let end = b"end_header\n";
    let header_len = bytes
        .windows(end.len())
        .position(|w| w == end)
        .ok_or("no `end_header` line")?
        + end.len();
    let header = std::str::from_utf8(&bytes[..header_len]).map_err(|_| "header is not UTF-8")?;
    let mut lines = header.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err("does not start with `ply`".into());
    }
    let mut binary = None;
    let mut vertices: Option<usize> = None;
    let mut props: Vec<(String, Scalar)> = Vec::new();
    let mut in_vertex = false;
    for line in lines {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["format", "ascii", "1.0"] => binary = Some(false),
            ["format", "binary_little_endian", "1.0"] => binary = Some(true),
            ["format", other, ..] => return Err(format!("format `{other}` is not supported")),
            ["element", name, count] => {
                if vertices.is_none() && *name == "vertex" {
                    vertices = Some(
                        count
                            .parse()
                            .map_err(|_| format!("vertex count `{count}` is not a number"))?,
                    );
                    in_vertex = true;
                } else if vertices.is_none() {
                    return Err(format!("first element is `{name}`, not `vertex`"));
                } else {
                    in_vertex = false;
                }
            }
            ["property", "list", ..] if in_vertex => {
                return Err("list properties on vertices are not supported".into())
            }
            ["property", ty, name] if in_vertex => {
                let s = Scalar::parse(ty)
                    .ok_or_else(|| format!("property `{name}` has unknown type `{ty}`"))?;
                props.push((name.to_string(), s));
            }
            _ => {}
        }
    }
    let binary = binary.ok_or("no `format` line")?;
    let count = vertices.ok_or("no `element vertex` line")?;
    let find = |n: &str| props.iter().position(|(p, _)| p == n);
    let (Some(ix), Some(iy), Some(iz)) = (find("x"), find("y"), find("z")) else {
        return Err("vertex lacks one of x, y, z".into());
    };
    let normal_idx = match (find("nx"), find("ny"), find("nz")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    let colour_idx = match (find("red"), find("green"), find("blue")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    let body = &bytes[header_len..];
    let mut values = vec![0.0f64; props.len()];
    let mut cloud = PointCloud::default();
    let push = |values: &[f64], cloud: &mut PointCloud| {
        cloud
            .points_m
            .push(Point3::new(values[ix], values[iy], values[iz]));
        if let Some([a, b, c]) = normal_idx {
            cloud
                .normals
                .push(Vector3::new(values[a], values[b], values[c]));
        }
        let colour = colour_idx
            .map(|[a, b, c]| [values[a], values[b], values[c]].map(|v| v.clamp(0.0, 255.0) as u8))
            .unwrap_or([255; 3]);
        cloud.colours_rgb.push(colour);
    };
    if binary {
        let stride: usize = props.iter().map(|(_, s)| s.size()).sum();
        let need = stride
            .checked_mul(count)
            .ok_or("vertex count is too large")?;
        if body.len() < need {
            return Err(format!(
                "{count} vertices need {need} bytes, the file has {}",
                body.len()
            ));
        }
        for v in 0..count {
            let mut off = v * stride;
            for (k, (_, s)) in props.iter().enumerate() {
                values[k] = s.read_le(&body[off..off + s.size()]);
                off += s.size();
            }
            push(&values, &mut cloud);
        }
    } else {
        let text = std::str::from_utf8(body).map_err(|_| "ASCII body is not UTF-8")?;
        let mut rows = text.lines().filter(|l| !l.trim().is_empty());
        for v in 0..count {
            let row = rows
                .next()
                .ok_or_else(|| format!("{count} vertices declared, {v} found"))?;
            let mut words = row.split_whitespace();
            for (k, (name, _)) in props.iter().enumerate() {
                let w = words
                    .next()
                    .ok_or_else(|| format!("vertex {v} lacks `{name}`"))?;
                values[k] = w
                    .parse()
                    .map_err(|_| format!("vertex {v} `{name}` = `{w}` is not a number"))?;
            }
            push(&values, &mut cloud);
        }
    }
    if let Some(i) = cloud
        .points_m
        .iter()
        .position(|p| !p.coords.iter().all(|v| v.is_finite()))
    {
        return Err(format!("vertex {i} is not finite"));
    }
    Ok(cloud)
}
