//! PLY files of coloured point clouds with normals (`x y z nx ny nz red green blue`), readable by
//! MeshLab and Open3D. Written as binary little-endian (floats for coordinates and normals,
//! uchar colours), atomically; read back from binary little-endian or ASCII.

use super::cloud::PointCloud;
use crate::error::{Result, TrainError};
use kreisel_hal::fsutil::write_atomic;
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
    Ok(write_atomic(path, &encode_ply(cloud)?)?)
}

/// Reads a PLY file (see [`decode_ply`]).
pub fn read_ply(path: &Path) -> Result<PointCloud> {
    let bytes = std::fs::read(path).map_err(|e| TrainError::file("read", path, e))?;
    decode_ply(&bytes).map_err(|reason| TrainError::bad_file(path, reason))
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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cloud_strategy() -> impl Strategy<Value = PointCloud> {
        prop::collection::vec(
            (
                prop::array::uniform3(-10.0f64..10.0),
                prop::array::uniform3(-1.0f64..1.0),
                prop::array::uniform3(any::<u8>()),
            ),
            0..200,
        )
        .prop_map(|v| PointCloud {
            points_m: v.iter().map(|(p, _, _)| Point3::from(*p)).collect(),
            normals: v.iter().map(|(_, n, _)| Vector3::from(*n)).collect(),
            colours_rgb: v.iter().map(|(_, _, c)| *c).collect(),
        })
    }

    proptest! {
        #[test]
        fn binary_ply_round_trips(cloud in cloud_strategy()) {
            let back = decode_ply(&encode_ply(&cloud).unwrap()).unwrap();
            prop_assert_eq!(back.len(), cloud.len());
            prop_assert_eq!(&back.colours_rgb, &cloud.colours_rgb);
            for i in 0..cloud.len() {
                // Stored as f32.
                prop_assert!((back.points_m[i] - cloud.points_m[i]).norm() < 1e-5);
                prop_assert!((back.normals[i] - cloud.normals[i]).norm() < 1e-6);
            }
        }

        #[test]
        fn truncated_files_are_refused(cloud in cloud_strategy(), cut in 1usize..27) {
            prop_assume!(!cloud.is_empty());
            let bytes = encode_ply(&cloud).unwrap();
            let err = decode_ply(&bytes[..bytes.len() - cut]).unwrap_err();
            prop_assert!(err.contains("bytes"), "{}", err);
        }
    }

    #[test]
    fn ascii_ply_with_extra_properties_is_read() {
        let text =
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\n\
                    property double z\nproperty float confidence\nproperty uchar red\n\
                    property uchar green\nproperty uchar blue\nelement face 0\n\
                    property list uchar int vertex_indices\nend_header\n\
                    0.1 0.2 0.3 0.9 255 0 10\n-1 -2 -3 0.5 1 2 3\n";
        let c = decode_ply(text.as_bytes()).unwrap();
        assert_eq!(c.len(), 2);
        assert_eq!(c.points_m[1], Point3::new(-1.0, -2.0, -3.0));
        assert_eq!(c.colours_rgb, vec![[255, 0, 10], [1, 2, 3]]);
        assert!(c.normals.is_empty());
    }

    #[test]
    fn bad_headers_say_what_is_wrong() {
        assert!(decode_ply(b"plyx\n").unwrap_err().contains("end_header"));
        let e = decode_ply(b"ply\nformat binary_big_endian 1.0\nend_header\n").unwrap_err();
        assert!(e.contains("binary_big_endian"), "{e}");
        let e = decode_ply(
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n",
        )
        .unwrap_err();
        assert!(e.contains("x, y, z"), "{e}");
        let e = decode_ply(
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
              property float z\nend_header\n1 2 3\n",
        )
        .unwrap_err();
        assert!(e.contains("2 vertices declared, 1 found"), "{e}");
    }

    #[test]
    fn write_ply_is_atomic_and_readable() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.ply");
        let cloud = PointCloud {
            points_m: vec![Point3::new(0.01, 0.02, 0.03)],
            normals: vec![Vector3::z()],
            colours_rgb: vec![[1, 2, 3]],
        };
        write_ply(&path, &cloud).unwrap();
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1, "no temporary file left behind");
        assert_eq!(read_ply(&path).unwrap().colours_rgb, cloud.colours_rgb);
        let bad = dir.path().join("bad.ply");
        std::fs::write(&bad, b"ply\n").unwrap();
        let e = read_ply(&bad).unwrap_err().to_string();
        assert!(e.contains("bad.ply") && e.contains("end_header"), "{e}");
    }
}
