//! Vertex positions from a PLY file, as COLMAP and nerfstudio write sparse points: ASCII or
//! binary little-endian, any numeric type for x, y and z, other properties and elements
//! skipped. Every defect names the file and the field.

use std::path::Path;

use glam::Vec3;

use super::error::{bad_value as bad, DataError};

/// The vertex positions of a PLY file (ASCII or binary little-endian, any numeric type for
/// x, y and z; other properties and elements are skipped), as COLMAP and nerfstudio write
/// sparse points.
pub fn read_ply_points(path: &Path) -> Result<Vec<Vec3>, DataError> {
    let bytes = std::fs::read(path).map_err(|e| DataError::UnreadableJson {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let end = b"end_header\n";
    let split = bytes
        .windows(end.len())
        .position(|w| w == end)
        .ok_or_else(|| bad(path, "header", "no end_header line"))?;
    let header = String::from_utf8_lossy(&bytes[..split]);
    let body = &bytes[split + end.len()..];
    let (mut binary, mut vertices, mut in_vertex) = (None, None, false);
    let mut props: Vec<(String, usize)> = Vec::new();
    for line in header.lines() {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["format", "ascii", ..] => binary = Some(false),
            ["format", "binary_little_endian", ..] => binary = Some(true),
            ["format", other, ..] => {
                return Err(bad(
                    path,
                    "format",
                    format!("'{other}' is not read here (ascii or binary_little_endian)"),
                ))
            }
            ["element", name, n] => {
                in_vertex = *name == "vertex";
                if in_vertex {
                    vertices = Some(n.parse::<usize>().map_err(|_| {
                        bad(path, "element vertex", format!("'{n}' is not a count"))
                    })?);
                } else if vertices.is_none() {
                    return Err(bad(
                        path,
                        "element",
                        format!("'{name}' comes before the vertices"),
                    ));
                }
            }
            ["property", "list", ..] if in_vertex => {
                return Err(bad(path, "property", "a list property in the vertices"))
            }
            ["property", kind, name] if in_vertex => {
                let size = match *kind {
                    "char" | "uchar" | "int8" | "uint8" => 1,
                    "short" | "ushort" | "int16" | "uint16" => 2,
                    "int" | "uint" | "float" | "int32" | "uint32" | "float32" => 4,
                    "double" | "float64" => 8,
                    other => {
                        return Err(bad(
                            path,
                            &format!("property {name}"),
                            format!("type '{other}' is not read here"),
                        ))
                    }
                };
                props.push((format!("{kind} {name}"), size));
            }
            _ => {}
        }
    }
    let binary = binary.ok_or_else(|| bad(path, "format", "missing"))?;
    let n = vertices.ok_or_else(|| bad(path, "element vertex", "missing"))?;
    let index = |axis: &str| {
        props
            .iter()
            .position(|(p, _)| p.ends_with(&format!(" {axis}")))
            .ok_or_else(|| bad(path, &format!("property {axis}"), "missing"))
    };
    let axes = [index("x")?, index("y")?, index("z")?];
    let mut points = Vec::with_capacity(n);
    if binary {
        let stride: usize = props.iter().map(|p| p.1).sum();
        if body.len() < n * stride {
            return Err(bad(
                path,
                "vertex",
                format!(
                    "{n} vertices of {stride} bytes need {} bytes, the file has {}",
                    n * stride,
                    body.len()
                ),
            ));
        }
        let offsets: Vec<usize> = props
            .iter()
            .scan(0, |o, p| {
                let at = *o;
                *o += p.1;
                Some(at)
            })
            .collect();
        for v in 0..n {
            let value = |k: usize| -> f32 {
                let b = &body[v * stride + offsets[k]..v * stride + offsets[k] + props[k].1];
                match props[k].0.split(' ').next().unwrap_or("") {
                    "float" | "float32" => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
                    "double" | "float64" => {
                        f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
                    }
                    "int" | "int32" => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
                    "uint" | "uint32" => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
                    "short" | "int16" => i16::from_le_bytes([b[0], b[1]]) as f32,
                    "ushort" | "uint16" => u16::from_le_bytes([b[0], b[1]]) as f32,
                    "char" | "int8" => b[0] as i8 as f32,
                    _ => b[0] as f32,
                }
            };
            points.push(Vec3::new(value(axes[0]), value(axes[1]), value(axes[2])));
        }
    } else {
        let text = String::from_utf8_lossy(body);
        for (v, line) in text.lines().take(n).enumerate() {
            let values: Vec<f32> = line
                .split_whitespace()
                .filter_map(|w| w.parse().ok())
                .collect();
            if values.len() < props.len() {
                return Err(bad(
                    path,
                    &format!("vertex {v}"),
                    format!(
                        "'{line}' has {} numbers, the header {} properties",
                        values.len(),
                        props.len()
                    ),
                ));
            }
            points.push(Vec3::new(values[axes[0]], values[axes[1]], values[axes[2]]));
        }
        if points.len() < n {
            return Err(bad(
                path,
                "vertex",
                format!("{} of {n} vertices", points.len()),
            ));
        }
    }
    if points.iter().any(|p| !p.is_finite()) {
        return Err(bad(path, "vertex", "a position is not finite"));
    }
    Ok(points)
}
