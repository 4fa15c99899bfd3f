//! Points from a NumPy `.npy` file, as Nerfies and HyperNeRF captures store their background
//! points (`points.npy`): format versions 1 to 3, a C-ordered `(N, 3)` array of little-endian
//! `f4` or `f8`. Every defect names the file and the field.

use std::path::Path;

use super::error::{bad_value as bad, DataError};

const MAGIC: &[u8] = b"\x93NUMPY";

/// The rows of an `(N, 3)` float array in an `.npy` file, in f64.
pub fn read_npy_points(path: &Path) -> Result<Vec<[f64; 3]>, DataError> {
    let bytes = std::fs::read(path).map_err(|e| DataError::UnreadableJson {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    parse_npy_points(path, &bytes)
}

/// [`read_npy_points`] of the file's bytes (`path` names it in errors).
pub fn parse_npy_points(path: &Path, bytes: &[u8]) -> Result<Vec<[f64; 3]>, DataError> {
    if !bytes.starts_with(MAGIC) || bytes.len() < MAGIC.len() + 4 {
        return Err(bad(path, "magic", "not a NumPy .npy file"));
    }
    let major = bytes[MAGIC.len()];
    let (header_len, header_start) = match major {
        1 => (
            u16::from_le_bytes([bytes[8], bytes[9]]) as usize,
            MAGIC.len() + 4,
        ),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            MAGIC.len() + 6,
        ),
        _ => {
            return Err(bad(
                path,
                "version",
                format!("format version {major} is not read here (1 to 3)"),
            ))
        }
    };
    let body_start = header_start + header_len;
    let header = bytes
        .get(header_start..body_start)
        .ok_or_else(|| bad(path, "header", "the file ends inside its header"))?;
    let header = String::from_utf8_lossy(header);
    let descr = header_value(&header, "descr").ok_or_else(|| bad(path, "descr", "missing"))?;
    let width = match descr.trim_matches(|c| c == '\'' || c == '"') {
        "<f4" => 4,
        "<f8" => 8,
        other => {
            return Err(bad(
                path,
                "descr",
                format!("{other} is not read here (little-endian f4 or f8)"),
            ))
        }
    };
    match header_value(&header, "fortran_order") {
        Some("False") => {}
        Some(other) => {
            return Err(bad(
                path,
                "fortran_order",
                format!("{other}: only C order is read"),
            ))
        }
        None => return Err(bad(path, "fortran_order", "missing")),
    }
    let shape = header_value(&header, "shape").ok_or_else(|| bad(path, "shape", "missing"))?;
    let dims: Vec<usize> = shape
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad(path, "shape", format!("{shape} is not a tuple of sizes")))?;
    let [n, 3] = dims[..] else {
        return Err(bad(
            path,
            "shape",
            format!("{shape}: points are an (N, 3) array"),
        ));
    };
    let body = &bytes[body_start..];
    if body.len() != n * 3 * width {
        return Err(bad(
            path,
            "data",
            format!(
                "{} bytes for {n} points of {width}-byte floats (want {})",
                body.len(),
                n * 3 * width
            ),
        ));
    }
    let value = |k: usize| -> f64 {
        let b = &body[k * width..(k + 1) * width];
        match width {
            4 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            _ => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        }
    };
    let points: Vec<[f64; 3]> = (0..n)
        .map(|i| [value(3 * i), value(3 * i + 1), value(3 * i + 2)])
        .collect();
    if let Some(i) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(bad(
            path,
            "data",
            format!("point {i} is not finite: {:?}", points[i]),
        ));
    }
    Ok(points)
}

/// An `.npy` file of `points` as `(N, 3)` little-endian f8 (version 1.0), as `numpy.save`
/// writes it.
pub fn npy_points_bytes(points: &[[f64; 3]]) -> Vec<u8> {
    let dict = format!(
        "{{'descr': '<f8', 'fortran_order': False, 'shape': ({}, 3), }}",
        points.len()
    );
    // The header (magic, version, length, dict, newline) pads to a multiple of 64 bytes.
    let unpadded = MAGIC.len() + 4 + dict.len() + 1;
    let header_len = dict.len() + 1 + (64 - unpadded % 64) % 64;
    let mut out = Vec::with_capacity(MAGIC.len() + 4 + header_len + points.len() * 24);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header_len as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.resize(MAGIC.len() + 4 + header_len - 1, b' ');
    out.push(b'\n');
    for v in points.iter().flatten() {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// The text of `key`'s value in the header's Python dict literal (up to the next top-level
/// comma or the closing brace).
fn header_value<'h>(header: &'h str, key: &str) -> Option<&'h str> {
    let at = header
        .find(&format!("'{key}'"))
        .or_else(|| header.find(&format!("\"{key}\"")))?;
    let rest = &header[at + key.len() + 2..];
    let rest = rest.trim_start().strip_prefix(':')?.trim_start();
    let mut depth = 0;
    let end = rest
        .char_indices()
        .find(|&(_, c)| {
            match c {
                '(' => depth += 1,
                ')' => depth -= 1,
                _ => {}
            }
            depth == 0 && (c == ',' || c == '}')
        })
        .map_or(rest.len(), |(i, _)| i);
    // A tuple's closing parenthesis belongs to it.
    Some(rest[..end].trim())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f4_file(points: &[[f32; 3]], shape: &str) -> Vec<u8> {
        let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}\n");
        let mut out = MAGIC.to_vec();
        out.extend_from_slice(&[1, 0]);
        out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        out.extend_from_slice(dict.as_bytes());
        for v in points.iter().flatten() {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out
    }

    #[test]
    fn f8_points_round_trip_through_the_writer() {
        let points = [[1.5, -2.0, 3.25], [0.0, 1e-3, -7.0]];
        let bytes = npy_points_bytes(&points);
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!(
            (10 + header_len) % 64,
            0,
            "numpy pads the header to 64 bytes"
        );
        let read = parse_npy_points(Path::new("p.npy"), &bytes).unwrap();
        assert_eq!(read, points);
    }

    #[test]
    fn f4_points_read_as_f64() {
        let bytes = f4_file(&[[0.5, 1.0, -1.5]], "(1, 3)");
        let read = parse_npy_points(Path::new("p.npy"), &bytes).unwrap();
        assert_eq!(read, vec![[0.5, 1.0, -1.5]]);
    }

    #[test]
    fn defects_name_the_file_and_field() {
        let p = Path::new("cap/points.npy");
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (b"PK\x03\x04 not numpy".to_vec(), "magic"),
            (f4_file(&[[0.0; 3]], "(3,)"), "shape"),
            (f4_file(&[[0.0; 3]], "(2, 3)"), "data"),
            (f4_file(&[[f32::NAN, 0.0, 0.0]], "(1, 3)"), "data"),
            (
                npy_points_bytes(&[[0.0; 3]])
                    .iter()
                    .map(|&b| if b == b'8' { b'2' } else { b })
                    .collect(),
                "descr",
            ),
        ];
        for (bytes, field) in cases {
            let e = parse_npy_points(p, &bytes).unwrap_err().to_string();
            assert!(
                e.contains("cap/points.npy") && e.contains(field),
                "{field}: {e}"
            );
        }
    }
}
