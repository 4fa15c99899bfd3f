//! Twin of `shaders/grid_sample.wgsl` and `shaders/grid_ops.wgsl`.

pub use crate::shared::GridShape;

/// One corner of a point's cell: flat voxel index, trilinear weight, d weight / d voxel coordinate.
pub type Corner = (usize, f64, [f64; 3]);

/// For one point: the 8 corners as (flat voxel index, weight, d weight / d voxel coordinate),
/// corners outside the grid omitted. Also d voxel coordinate / d world coordinate.
pub fn cell(shape: &GridShape, p: [f64; 3]) -> (Vec<Corner>, [f64; 3]) {
    let mut scale = [0.0; 3];
    let mut i0 = [0i64; 3];
    let mut t = [0.0; 3];
    for a in 0..3 {
        scale[a] = (shape.res[a] as f64 - 1.0) / (shape.xyz_max[a] - shape.xyz_min[a]);
        let u = ((p[a] - shape.xyz_min[a]) * scale[a]).clamp(-2.0, shape.res[a] as f64 + 1.0);
        let f = u.floor();
        i0[a] = f as i64;
        t[a] = u - f;
    }
    let mut corners = Vec::with_capacity(8);
    if !p.iter().all(|v| v.is_finite()) {
        return (corners, scale);
    }
    for k in 0..8 {
        let o = [k & 1, (k >> 1) & 1, (k >> 2) & 1];
        let c: Vec<i64> = (0..3).map(|a| i0[a] + o[a] as i64).collect();
        if (0..3).any(|a| c[a] < 0 || c[a] >= shape.res[a] as i64) {
            continue;
        }
        let w: Vec<f64> = (0..3)
            .map(|a| if o[a] == 1 { t[a] } else { 1.0 - t[a] })
            .collect();
        let s: Vec<f64> = (0..3).map(|a| if o[a] == 1 { 1.0 } else { -1.0 }).collect();
        let idx = shape.index(0, c[0] as usize, c[1] as usize, c[2] as usize);
        corners.push((
            idx,
            w[0] * w[1] * w[2],
            [s[0] * w[1] * w[2], s[1] * w[0] * w[2], s[2] * w[0] * w[1]],
        ));
    }
    (corners, scale)
}

/// Values [n][channels] of the grid at `points` [n][3].
pub fn grid_sample(shape: &GridShape, grid: &[f64], points: &[f64]) -> Vec<f64> {
    let nvox = shape.voxels();
    let mut out = Vec::with_capacity(points.len() / 3 * shape.channels);
    for p in points.chunks_exact(3) {
        let (corners, _) = cell(shape, [p[0], p[1], p[2]]);
        for c in 0..shape.channels {
            out.push(corners.iter().map(|(i, w, _)| w * grid[c * nvox + i]).sum());
        }
    }
    out
}

/// Gradients of sum(grad_values * values) with respect to the grid and the points.
pub fn grid_sample_backward(
    shape: &GridShape,
    grid: &[f64],
    points: &[f64],
    grad_values: &[f64],
) -> (Vec<f64>, Vec<f64>) {
    let nvox = shape.voxels();
    let mut grad_grid = vec![0.0; shape.len()];
    let mut grad_points = vec![0.0; points.len()];
    for (n, p) in points.chunks_exact(3).enumerate() {
        let (corners, scale) = cell(shape, [p[0], p[1], p[2]]);
        for c in 0..shape.channels {
            let g = grad_values[n * shape.channels + c];
            for (i, w, dw) in &corners {
                grad_grid[c * nvox + i] += w * g;
                for a in 0..3 {
                    grad_points[3 * n + a] += dw[a] * g * grid[c * nvox + i] * scale[a];
                }
            }
        }
    }
    (grad_grid, grad_points)
}

/// Trilinear resampling with corners aligned to `dst_res`.
pub fn resample(
    channels: usize,
    src_res: [usize; 3],
    src: &[f64],
    dst_res: [usize; 3],
) -> Vec<f64> {
    let s = GridShape {
        channels,
        res: src_res,
        xyz_min: [0.0; 3],
        xyz_max: [1.0; 3],
    };
    let mut out = Vec::with_capacity(channels * dst_res.iter().product::<usize>());
    for c in 0..channels {
        for x in 0..dst_res[0] {
            for y in 0..dst_res[1] {
                for z in 0..dst_res[2] {
                    let d = [x, y, z];
                    let mut u = [0.0; 3];
                    for a in 0..3 {
                        let den = (dst_res[a].max(2) - 1) as f64;
                        u[a] = d[a] as f64 * (src_res[a] - 1) as f64 / den;
                    }
                    let mut acc = 0.0;
                    for k in 0..8 {
                        let o = [k & 1, (k >> 1) & 1, (k >> 2) & 1];
                        let mut w = 1.0;
                        let mut v = [0usize; 3];
                        for a in 0..3 {
                            let i0 = (u[a].floor() as usize).min(src_res[a] - 1);
                            let t = u[a] - i0 as f64;
                            v[a] = if o[a] == 1 {
                                (i0 + 1).min(src_res[a] - 1)
                            } else {
                                i0
                            };
                            w *= if o[a] == 1 { t } else { 1.0 - t };
                        }
                        acc += w * src[s.index(c, v[0], v[1], v[2])];
                    }
                    out.push(acc);
                }
            }
        }
    }
    out
}

/// 3x3x3 max-pooling, stride 1, padding 1.
pub fn max_pool3(channels: usize, res: [usize; 3], src: &[f64]) -> Vec<f64> {
    let s = GridShape {
        channels,
        res,
        xyz_min: [0.0; 3],
        xyz_max: [1.0; 3],
    };
    let mut out = vec![0.0; src.len()];
    for c in 0..channels {
        for x in 0..res[0] {
            for y in 0..res[1] {
                for z in 0..res[2] {
                    let mut best = f64::NEG_INFINITY;
                    for dx in -1i64..=1 {
                        for dy in -1i64..=1 {
                            for dz in -1i64..=1 {
                                let n = [x as i64 + dx, y as i64 + dy, z as i64 + dz];
                                if (0..3).all(|a| n[a] >= 0 && n[a] < res[a] as i64) {
                                    best = best.max(
                                        src[s.index(
                                            c,
                                            n[0] as usize,
                                            n[1] as usize,
                                            n[2] as usize,
                                        )],
                                    );
                                }
                            }
                        }
                    }
                    out[s.index(c, x, y, z)] = best;
                }
            }
        }
    }
    out
}
