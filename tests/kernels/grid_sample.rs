use ndvg_core::data::Aabb;
use ndvg_core::kernels::{DenseGrid, GridGrads, GridSample, MatrixView};
use ndvg_core::reference::finite_difference;
use ndvg_core::reference::grid::{grid_sample, grid_sample_backward, GridShape};
use ndvg_core::GpuContext;
use ndvg_tests::*;
use rand::Rng;

const MIN: [f32; 3] = [-1.0, -0.5, 0.25];
const MAX: [f32; 3] = [1.0, 1.5, 1.0];

/// Points inside, exactly on every face and corner, on voxel planes, and outside the box.
fn test_points(rng: &mut rand::rngs::StdRng, res: [u32; 3], n_random: usize) -> Vec<f32> {
    let mut p = Vec::new();
    for _ in 0..n_random {
        for a in 0..3 {
            p.push(rng.random_range(MIN[a]..MAX[a]));
        }
    }
    for k in 0..8 {
        for a in 0..3 {
            p.push(if (k >> a) & 1 == 1 { MAX[a] } else { MIN[a] });
        }
    }
    for a in 0..3 {
        // On a face, with the other coordinates random.
        for face in [MIN[a], MAX[a]] {
            for b in 0..3 {
                p.push(if a == b {
                    face
                } else {
                    rng.random_range(MIN[b]..MAX[b])
                });
            }
        }
        // On an interior voxel plane.
        let v = MIN[a] + (MAX[a] - MIN[a]) * 2.0 / (res[a] - 1) as f32;
        for b in 0..3 {
            p.push(if a == b {
                v
            } else {
                rng.random_range(MIN[b]..MAX[b])
            });
        }
    }
    // Outside: slightly and far, and a NaN.
    for q in [
        [-1.05, 0.0, 0.5],
        [1.2, 1.6, 1.1],
        [100.0, -100.0, 0.5],
        [0.3, 0.2, 1.0 + 1e-3],
        [f32::NAN, 0.0, 0.5],
    ] {
        p.extend(q);
    }
    p
}

fn make_grid(
    ctx: &GpuContext,
    channels: u32,
    res: [u32; 3],
    data: &[f32],
    chunk_bytes: Option<u64>,
) -> DenseGrid {
    DenseGrid::from_data(
        ctx,
        "grid",
        channels,
        res,
        Aabb::new(MIN, MAX),
        Some(data),
        chunk_bytes,
    )
    .expect("grid")
}

fn forward_matches_reference(ctx: &GpuContext, c: u32, chunk_bytes: Option<u64>) {
    let mut r = rng(1);
    let res = [7u32, 6, 5];
    let data = noise(&mut r, (c * 210) as usize, -2.0, 2.0);
    let grid = make_grid(ctx, c, res, &data, chunk_bytes);
    let pts = test_points(&mut r, res, 200);
    let n = (pts.len() / 3) as u32;
    let points = upload(ctx, "points", &pts);
    // Write into columns 3..3+c of rows of 11 to check strided output.
    assert!(c <= 8);
    let out = noisy(ctx, &mut r, "values", n as usize * 11);
    let before = read(ctx, &out);
    let k = GridSample::new(ctx).unwrap();
    run(ctx, "grid forward", |e| {
        k.forward(
            ctx,
            e,
            &grid,
            MatrixView::dense(&points, 3),
            n,
            MatrixView::columns(&out, 11, 3),
        )
    });
    let got = read(ctx, &out);
    let want = grid_sample(&grid.shape(), &f64s(&data), &f64s(&pts));
    let mut expect = f64s(&before);
    for i in 0..n as usize {
        for ch in 0..c as usize {
            let v = want[i * c as usize + ch];
            // NaN points give 0 on both sides.
            expect[i * 11 + 3 + ch] = if v.is_nan() { 0.0 } else { v };
        }
    }
    assert_close("grid_sample forward", &got, &expect, 1e-5, 1e-5);
}

#[test]
fn forward_matches_reference_on_faces_and_outside() {
    forward_matches_reference(ctx(), 5, None);
}

#[test]
fn forward_split_into_channel_chunks() {
    // 210 voxels * 4 bytes = 840 bytes per channel: 2 channels per chunk gives 3 chunks.
    let grid_bytes = 2 * 210 * 4;
    forward_matches_reference(ctx(), 5, Some(grid_bytes));
}

/// Chunks whose channels are a multiple of 4 are read with vec4 loads, the others with
/// scalar loads; a grid split 4 + 2 has one of each.
#[test]
fn vec4_and_scalar_chunks_in_one_grid() {
    let ctx = ctx();
    // Room for 5 channels of 210 voxels: a split chunk keeps whole vec4s, so 4 + 2.
    let grid = DenseGrid::zeros(ctx, "g", 6, [7, 6, 5], Aabb::new(MIN, MAX)).unwrap();
    assert_eq!(grid.chunks.len(), 1);
    let split = DenseGrid::from_data(
        ctx,
        "g",
        6,
        [7, 6, 5],
        Aabb::new(MIN, MAX),
        None,
        Some(5 * 210 * 4),
    )
    .unwrap();
    assert_eq!(
        split.chunks.iter().map(|c| c.channels).collect::<Vec<_>>(),
        vec![4, 2]
    );
    forward_matches_reference(ctx, 6, Some(5 * 210 * 4));
    forward_matches_reference(ctx, 8, None);
    for merged in [false, true] {
        backward_matches_reference(ctx, 6, Some(5 * 120 * 4), merged);
        backward_matches_reference(ctx, 4, None, merged);
    }
}

fn backward_matches_reference(ctx: &GpuContext, c: u32, chunk_bytes: Option<u64>, merged: bool) {
    let mut r = rng(2);
    let res = [5u32, 4, 6];
    let nvox = 120usize;
    let data = noise(&mut r, c as usize * nvox, -2.0, 2.0);
    let grid = make_grid(ctx, c, res, &data, chunk_bytes);
    // First 100 points along a line, about 8 per cell, as a ray's samples come: the merged
    // backward sums their shares before its atomics. Then random and special points.
    let mut pts: Vec<f32> = (0..100)
        .flat_map(|i| {
            (0..3).map(move |a| {
                MIN[a] + (MAX[a] - MIN[a]) * (0.07 + 0.0087 * i as f32 * [1.0, 0.9, 1.05][a])
            })
        })
        .collect();
    pts.extend(test_points(&mut r, res, 300));
    let n = pts.len() / 3;
    let gv = noise(&mut r, n * c as usize, -1.0, 1.0);
    let points = upload(ctx, "points", &pts);
    let grad_values = upload(ctx, "grad values", &gv);
    let grad_init = noise(&mut r, c as usize * nvox, -1.0, 1.0);
    let grad_grid = make_grid(ctx, c, res, &grad_init, chunk_bytes);
    let gp_init = noise(&mut r, n * 3, -1.0, 1.0);
    let grad_points = upload(ctx, "grad points", &gp_init);
    let k = GridSample::with_merged_atomics(ctx, merged).unwrap();
    run(ctx, "grid backward", |e| {
        k.backward(
            ctx,
            e,
            &grid,
            MatrixView::dense(&points, 3),
            n as u32,
            GridGrads {
                values: MatrixView::dense(&grad_values, c),
                grid: &grad_grid,
                points: Some(&grad_points),
            },
        )
    });
    let shape = grid.shape();
    let (want_g, want_p) = grid_sample_backward(&shape, &f64s(&data), &f64s(&pts), &f64s(&gv));
    let got_g: Vec<f64> = grad_grid
        .read(ctx)
        .unwrap()
        .iter()
        .zip(&grad_init)
        .map(|(a, b)| (*a - *b) as f64)
        .collect();
    assert_rel("grid gradient vs reference", &got_g, &want_g, 1e-5);
    let got_p: Vec<f64> = read(ctx, &grad_points)
        .iter()
        .zip(&gp_init)
        .map(|(a, b)| (*a - *b) as f64)
        .collect();
    // Point gradients are one-sided on voxel planes and faces, where f32 and f64 rounding may
    // pick different cells; compare the random points, and require zero for the far-away ones.
    let n_interior = 400;
    assert_rel(
        "point gradient vs reference",
        &got_p[..n_interior * 3],
        &want_p[..n_interior * 3],
        1e-4,
    );
    let far = n - 3;
    assert!(
        got_p[far * 3..far * 3 + 3].iter().all(|&v| v == 0.0),
        "a point far outside has no gradient"
    );
    assert!(
        got_p[(n - 1) * 3..].iter().all(|&v| v == 0.0),
        "a NaN point has no gradient"
    );

    // Finite differences of the f64 forward: the grid gradient (the loss is linear in the
    // grid) and the point gradient of random interior points (away from voxel planes, where
    // trilinear interpolation has kinks).
    let loss_of_grid = |g: &[f64]| -> f64 {
        grid_sample(&shape, g, &f64s(&pts))
            .iter()
            .zip(&gv)
            .filter(|(v, _)| !v.is_nan())
            .map(|(v, w)| v * *w as f64)
            .sum()
    };
    let fd_g = finite_difference(&f64s(&data), 1e-3, loss_of_grid);
    assert_rel("grid gradient vs finite differences", &got_g, &fd_g, 1e-3);
    let sub: Vec<f64> = f64s(&pts[..n_interior * 3]);
    let loss_of_points = |p: &[f64]| -> f64 {
        grid_sample(&shape, &f64s(&data), p)
            .iter()
            .zip(&gv)
            .map(|(v, w)| v * *w as f64)
            .sum()
    };
    let fd_p = finite_difference(&sub, 1e-5, loss_of_points);
    assert_rel(
        "point gradient vs finite differences",
        &got_p[..n_interior * 3],
        &fd_p,
        1e-3,
    );
}

#[test]
fn backward_matches_reference_and_finite_differences() {
    backward_matches_reference(ctx(), 3, None, false);
}

#[test]
fn backward_with_merged_atomics() {
    // The GPU backward, forced on this adapter: the same gradients.
    backward_matches_reference(ctx(), 3, None, true);
    backward_matches_reference(ctx(), 3, Some(2 * 120 * 4), true);
}

#[test]
fn backward_with_compare_exchange_atomics() {
    let c = ctx_fallback();
    assert!(!c.native_f32_atomics());
    backward_matches_reference(c, 3, Some(2 * 120 * 4), false);
}

/// 190^3 x 12 channels is 316 MiB: more than one storage binding on lavapipe (128 MiB).
#[test]
fn grid_larger_than_one_binding() {
    let ctx = ctx();
    let mut r = rng(3);
    let (c, res) = (12u32, [190u32, 190, 190]);
    let nvox = 190usize * 190 * 190;
    let data = noise(&mut r, c as usize * nvox, -1.0, 1.0);
    let grid = make_grid(ctx, c, res, &data, None);
    assert!(
        grid.chunks.len() >= 2 || ctx.max_binding_bytes() >= (c as u64 * nvox as u64 * 4),
        "expected a split grid"
    );
    let pts = test_points(&mut r, res, 500);
    let n = pts.len() / 3;
    let points = upload(ctx, "points", &pts);
    let out = noisy(ctx, &mut r, "values", n * c as usize);
    let k = GridSample::new(ctx).unwrap();
    run(ctx, "big forward", |e| {
        k.forward(
            ctx,
            e,
            &grid,
            MatrixView::dense(&points, 3),
            n as u32,
            MatrixView::dense(&out, c),
        )
    });
    let shape = GridShape {
        channels: 12,
        res: [190; 3],
        xyz_min: MIN.map(|v| v as f64),
        xyz_max: MAX.map(|v| v as f64),
    };
    let want: Vec<f64> = grid_sample(&shape, &f64s(&data), &f64s(&pts))
        .into_iter()
        .map(|v| if v.is_nan() { 0.0 } else { v })
        .collect();
    // At 190 voxels per axis the f32 voxel coordinate carries ~1e-5 absolute error (189 * 2^-24 * a
    // few operations), which the grid's value differences (up to 2) turn into ~2e-5.
    assert_close("big grid forward", &read(ctx, &out), &want, 1e-4, 1e-5);

    // Backward into a zeroed gradient grid; check the touched voxels of the last channel chunk.
    let grad_grid = grid.zeros_like(ctx, "grad").unwrap();
    let gv = noise(&mut r, n * c as usize, -1.0, 1.0);
    let grad_values = upload(ctx, "grad values", &gv);
    run(ctx, "big backward", |e| {
        k.backward(
            ctx,
            e,
            &grid,
            MatrixView::dense(&points, 3),
            n as u32,
            GridGrads {
                values: MatrixView::dense(&grad_values, c),
                grid: &grad_grid,
                points: None,
            },
        )
    });
    let (want_g, _) = grid_sample_backward(&shape, &f64s(&data), &f64s(&pts), &f64s(&gv));
    let got_g = f64s(&grad_grid.read(ctx).unwrap());
    assert_rel("big grid gradient", &got_g, &want_g, 1e-4);
}
