//! The cameras as the ray kernels read them: one record per camera (camera-to-world rows,
//! focal length, size, lens table), then each lens's per-pixel ray directions.

use super::*;

/// Uploads cameras as [`camera_records`] lays them out.
pub fn upload_cameras(ctx: &GpuContext, cameras: &[Camera]) -> Result<GpuTensor> {
    GpuTensor::from_slice(ctx, "cameras", &camera_records(cameras)?)
}

/// A direction-table entry for a pixel the lens has no ray for (`generate` gives it an
/// empty ray).
pub const NO_RAY: f32 = f32::MAX;

/// Cameras as 4 vec4 each: camera-to-world rows (rotation | origin), then
/// (focal, width, height, table). `table` is 0 for an ideal pinhole; for a camera with a
/// lens it is 1 + the vec4 index, in the same buffer after the records, of its lens's
/// direction table: per pixel (row-major, two to a vec4) the camera-space x and y (z = -1)
/// of its ray, undistorted on the host in f64 ([`Camera::camera_direction`]), or [`NO_RAY`].
/// Cameras with the same lens and size share one table.
pub fn camera_records(cameras: &[Camera]) -> Result<Vec<f32>> {
    let mut data = Vec::with_capacity(cameras.len() * 16);
    let mut tables: Vec<f32> = Vec::new();
    let mut made: Vec<(Camera, usize)> = Vec::new();
    for c in cameras {
        for r in 0..3 {
            let row = c.rotation.row(r);
            data.extend([row.x, row.y, row.z, c.origin[r]]);
        }
        let table = match c.lens {
            None => 0.0,
            Some(lens) => {
                let same = |m: &Camera| {
                    m.lens == Some(lens)
                        && m.focal == c.focal
                        && (m.width, m.height) == (c.width, c.height)
                };
                let start = match made.iter().find(|(m, _)| same(m)) {
                    Some(&(_, start)) => start,
                    None => {
                        let start = tables.len() / 4;
                        for j in 0..c.height {
                            for i in 0..c.width {
                                let d = c
                                    .camera_direction(i, j)
                                    .unwrap_or(glam::Vec3::new(NO_RAY, NO_RAY, -1.0));
                                tables.extend([d.x, d.y]);
                            }
                        }
                        tables.resize(tables.len().next_multiple_of(4), 0.0);
                        made.push((*c, start));
                        start
                    }
                };
                let index = cameras.len() * 4 + start + 1;
                // The index travels as an f32, exact below 2^24.
                if index >= 1 << 24 {
                    return Err(NdvgError::invalid(
                        "rays::upload_cameras",
                        format!("the lens direction tables of {} cameras end at vec4 {index}, past the 2^24 a camera record can address", cameras.len()),
                    ));
                }
                index as f32
            }
        };
        data.extend([c.focal, c.width as f32, c.height as f32, table]);
    }
    data.extend(tables);
    Ok(data)
}
