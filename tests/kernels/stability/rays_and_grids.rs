//! Stability of ray generation and grid accumulation: degenerate rays against the slab
//! reference, and every sample of a batch in one voxel.

use super::*;

pub(super) fn look_from(eye: Vec3, target: Vec3, w: u32, h: u32, focal: f32) -> Camera {
    let back = (eye - target).normalize();
    let up_hint = if back.y.abs() > 0.99 {
        Vec3::Z
    } else {
        Vec3::Y
    };
    let right = up_hint.cross(back).normalize();
    Camera {
        rotation: Mat3::from_cols(right, back.cross(right), back),
        origin: eye,
        width: w,
        height: h,
        focal,
        lens: None,
    }
}

/// Property: degenerate rays (direction components exactly zero, rays along a box face and
/// edge, a camera inside the box, a camera nearer the box than the near plane) give finite
/// ray bounds that match the f64 slab reference (t within 1e-4), and samples inside the box.
#[test]
fn degenerate_rays_match_the_slab_reference() {
    let ctx = ctx();
    let b = Aabb {
        min: Vec3::new(-1.0, -1.0, -1.0),
        max: Vec3::new(1.0, 1.0, 1.0),
    };
    let cams = vec![
        // Axis-aligned: the centre pixel's direction is (0, 0, -1) exactly.
        Camera {
            rotation: Mat3::IDENTITY,
            origin: Vec3::new(0.0, 0.0, 4.0),
            width: 21,
            height: 21,
            focal: 30.0,
            lens: None,
        },
        // On the plane of the top face, looking along it; and along the edge y = 1, x = 1.
        Camera {
            rotation: Mat3::IDENTITY,
            origin: Vec3::new(0.0, 1.0, 4.0),
            width: 21,
            height: 21,
            focal: 30.0,
            lens: None,
        },
        Camera {
            rotation: Mat3::IDENTITY,
            origin: Vec3::new(1.0, 1.0, 4.0),
            width: 21,
            height: 21,
            focal: 30.0,
            lens: None,
        },
        // Inside the box.
        look_from(
            Vec3::new(0.2, -0.1, 0.3),
            Vec3::new(1.0, 0.5, -2.0),
            16,
            12,
            10.0,
        ),
        // Nearer the box than the near plane (0.5): its rays start at t = near, inside the box.
        look_from(Vec3::new(0.0, 0.0, 1.1), Vec3::ZERO, 16, 12, 12.0),
    ];
    let cam_buf = upload_cameras(ctx, &cams).unwrap();
    let req: Vec<[u32; 2]> = cams
        .iter()
        .enumerate()
        .flat_map(|(k, c)| (0..c.width * c.height).map(move |p| [k as u32, p]))
        .collect();
    let steps = 64;
    let near = 0.5;
    let settings = SampleSettings {
        bounds: b,
        near,
        far: 8.0,
        step_dist: 0.05,
        steps_per_ray: steps,
        jitter_seed: None,
    };
    let sampler = RaySampler::new(ctx).unwrap();
    let mut batch = SampleBatch::new(ctx, req.len() as u32, steps).unwrap();
    sampler
        .sample(ctx, &mut batch, &cam_buf, &req, &settings, None)
        .unwrap();
    let rays = read(ctx, &batch.rays);
    let (bmin, bmax) = ([-1.0; 3], [1.0; 3]);
    let mut worst_t = 0.0f64;
    let mut hits = vec![0usize; cams.len()];
    for (n, q) in req.iter().enumerate() {
        let c = &cams[q[0] as usize];
        let rot = [0, 1, 2].map(|r| c.rotation.row(r).to_array().map(|v| v as f64));
        let (o, d) = camera_ray(
            rot,
            c.origin.to_array().map(|v| v as f64),
            c.focal as f64,
            c.width,
            c.height,
            q[1] % c.width,
            q[1] / c.width,
        );
        let (t0, t1) = slab(o, d, bmin, bmax, near as f64, 8.0);
        let g = &rays[n * RAY_FLOATS..(n + 1) * RAY_FLOATS];
        assert!(
            g.iter().all(|v| v.is_finite()),
            "ray {n} of camera {}: {g:?}",
            q[0]
        );
        if t1 > t0 + 1e-3 {
            hits[q[0] as usize] += 1;
            let err = (g[3] as f64 - t0).abs().max((g[7] as f64 - t1).abs());
            assert!(
                err < 1e-4,
                "camera {} ray {n}: t {} {} against {t0} {t1}",
                q[0],
                g[3],
                g[7]
            );
            worst_t = nan_max(worst_t, err);
            assert!(
                g[3] as f64 >= near as f64 - 1e-6,
                "a ray starts before the near plane"
            );
        }
    }
    assert!(
        hits.iter().all(|&h| h > 0),
        "every camera sees the box: {hits:?}"
    );
    let geom = read(ctx, &batch.sample_geom);
    let n = batch.n_samples as usize;
    assert!(n > 0);
    for i in 0..n {
        let p = &geom[4 * i..4 * i + 4];
        assert!(
            p.iter().all(|v| v.is_finite()) && (0..3).all(|a| p[a].abs() <= 1.0),
            "sample {i} at {p:?}"
        );
    }
    println!(
        "degenerate rays: {} rays, {n} samples, worst |t - reference| {worst_t:.2e}",
        req.len()
    );
}

/// Property: under the heaviest contention (every sample of a batch at one point inside one
/// voxel) the scattered grid gradient equals the f64 sum of the contributions within
/// n x 2^-24 of the sum of their magnitudes (f32 accumulation in any order).
#[test]
fn every_sample_in_one_voxel_accumulates_to_the_f64_sum() {
    let ctx = ctx();
    let mut r = rng(302);
    let (c, res) = (4u32, [6u32, 5, 7]);
    let n = 1usize << 14;
    let grid = DenseGrid::from_data(
        ctx,
        "grid",
        c,
        res,
        Aabb::new([-1.0; 3], [1.0; 3]),
        Some(&vec![0.0; c as usize * 210]),
        None,
    )
    .unwrap();
    let p = [0.13f32, -0.27, 0.41];
    let pts: Vec<f32> = (0..n).flat_map(|_| p).collect();
    let gv: Vec<f32> = (0..n * c as usize)
        .map(|_| r.random_range(-1.0..1.0))
        .collect();
    let grad_grid = DenseGrid::from_data(
        ctx,
        "grad grid",
        c,
        res,
        Aabb::new([-1.0; 3], [1.0; 3]),
        Some(&vec![0.0; c as usize * 210]),
        None,
    )
    .unwrap();
    let (points, grad_values) = (upload(ctx, "points", &pts), upload(ctx, "grad values", &gv));
    let k = GridSample::new(ctx).unwrap();
    run(ctx, "contended backward", |e| {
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
    let got = grad_grid.read(ctx).unwrap();
    let (want, _) = ndvg_core::reference::grid::grid_sample_backward(
        &grid.shape(),
        &vec![0.0; c as usize * 210],
        &f64s(&pts),
        &f64s(&gv),
    );
    // The bound per entry: n x 2^-24 x sum |contribution|, from the reference's magnitudes.
    let (abs_want, _) = ndvg_core::reference::grid::grid_sample_backward(
        &grid.shape(),
        &vec![0.0; c as usize * 210],
        &f64s(&pts),
        &gv.iter().map(|v| v.abs() as f64).collect::<Vec<_>>(),
    );
    let mut worst = 0.0f64;
    let touched = want.iter().filter(|v| **v != 0.0).count();
    assert_eq!(touched, 8 * c as usize, "one voxel's 8 corners per channel");
    for i in 0..got.len() {
        let err = (got[i] as f64 - want[i]).abs();
        let bound = n as f64 * 2f64.powi(-24) * abs_want[i];
        assert!(
            err <= bound + 1e-30,
            "entry {i}: {} against {} (bound {bound:.2e})",
            got[i],
            want[i]
        );
        if abs_want[i] > 0.0 {
            worst = nan_max(worst, err / abs_want[i]);
        }
    }
    println!("contention ({n} samples in one voxel): worst |error| / sum |contribution| {worst:.2e} (bound {:.2e})", n as f64 * 2f64.powi(-24));
}
