use glam::{Mat3, Vec2, Vec3};
use ndvg_core::data::lens::Distortion;
use ndvg_core::data::{Aabb, Camera, Lens};
use ndvg_core::kernels::rays::{upload_cameras, RAY_FLOATS};
use ndvg_core::kernels::{OccupancyMask, RaySampler, SampleBatch, SampleSettings};
use ndvg_core::reference::render::{camera_ray, slab};
use ndvg_core::train::fine_prep::OccupancyGrid;
use ndvg_tests::*;
use rand::Rng;

fn look_at_origin(eye: Vec3, w: u32, h: u32, focal: f32) -> Camera {
    let back = eye.normalize(); // camera +z points away from the target
    let right = Vec3::Y.cross(back).normalize();
    let up = back.cross(right);
    Camera {
        rotation: Mat3::from_cols(right, up, back),
        origin: eye,
        width: w,
        height: h,
        focal,
        lens: None,
    }
}

pub fn test_cameras() -> Vec<Camera> {
    vec![
        look_at_origin(Vec3::new(0.0, 0.5, 4.0), 20, 16, 25.0),
        look_at_origin(Vec3::new(3.0, -1.0, 2.5), 20, 16, 25.0),
        // Axis-aligned view: direction components exactly zero at the centre pixel column.
        Camera {
            rotation: Mat3::IDENTITY,
            origin: Vec3::new(0.0, 0.0, 4.0),
            width: 21,
            height: 21,
            focal: 30.0,
            lens: None,
        },
    ]
}

const BOX: Aabb = Aabb {
    min: Vec3::new(-1.0, -0.8, -1.2),
    max: Vec3::new(1.1, 0.9, 1.0),
};

fn settings(steps: u32, seed: Option<u32>) -> SampleSettings {
    SampleSettings {
        bounds: BOX,
        near: 2.0,
        far: 6.0,
        step_dist: 0.05,
        steps_per_ray: steps,
        jitter_seed: seed,
    }
}

fn all_pixels(cams: &[Camera]) -> Vec<[u32; 2]> {
    cams.iter()
        .enumerate()
        .flat_map(|(k, c)| (0..c.width * c.height).map(move |p| [k as u32, p]))
        .collect()
}

fn cam64(c: &Camera) -> ([[f64; 3]; 3], [f64; 3]) {
    let rot = [0, 1, 2].map(|r| c.rotation.row(r).to_array().map(|v| v as f64));
    (rot, c.origin.to_array().map(|v| v as f64))
}

/// Every pixel of `cams` sampled at 8 steps without jitter: the requests, the batch and its
/// ray records.
fn every_pixel_ray(
    ctx: &ndvg_core::gpu::GpuContext,
    cams: &[Camera],
) -> (Vec<[u32; 2]>, SampleBatch, Vec<f32>) {
    let cam_buf = upload_cameras(ctx, cams).unwrap();
    let req = all_pixels(cams);
    let sampler = RaySampler::new(ctx).unwrap();
    let mut batch = SampleBatch::new(ctx, req.len() as u32, 8).unwrap();
    sampler
        .sample(ctx, &mut batch, &cam_buf, &req, &settings(8, None), None)
        .unwrap();
    let rays = read(ctx, &batch.rays);
    (req, batch, rays)
}

#[test]
fn rays_and_slab_match_reference() {
    let ctx = ctx();
    let cams = test_cameras();
    let (req, _batch, rays) = every_pixel_ray(ctx, &cams);
    let (bmin, bmax) = (
        BOX.min.to_array().map(|v| v as f64),
        BOX.max.to_array().map(|v| v as f64),
    );
    for (n, r) in req.iter().enumerate() {
        let c = &cams[r[0] as usize];
        let (rot, o) = cam64(c);
        let (o, d) = camera_ray(
            rot,
            o,
            c.focal as f64,
            c.width,
            c.height,
            r[1] % c.width,
            r[1] / c.width,
        );
        let (t0, t1) = slab(o, d, bmin, bmax, 2.0, 6.0);
        let g = &rays[n * RAY_FLOATS..(n + 1) * RAY_FLOATS];
        for a in 0..3 {
            assert!(
                (g[a] as f64 - o[a]).abs() < 1e-6 && (g[4 + a] as f64 - d[a]).abs() < 1e-5,
                "ray {n}: {g:?} vs {o:?} {d:?}"
            );
        }
        assert!(
            (g[3] as f64 - t0).abs() < 1e-4 && (g[7] as f64 - t1).abs() < 1e-4,
            "ray {n} t: {} {} vs {t0} {t1}",
            g[3],
            g[7]
        );
        assert_eq!(g[8], 0.0, "no jitter at render time");
    }
}

/// Cameras with lenses: a phone-like radial-tangential lens off centre (two cameras share
/// it, so one table serves both), a fisheye strong enough that its corners have no ray.
pub fn lens_cameras() -> Vec<Camera> {
    let phone = Lens {
        principal_point: Vec2::new(11.3, 7.1),
        aspect: 1.02,
        skew: 0.1,
        distortion: Distortion::RadialTangential {
            k1: -0.12,
            k2: 0.05,
            k3: -0.01,
            k4: 0.0,
            p1: 0.002,
            p2: -0.001,
        },
    };
    let fisheye = Lens {
        principal_point: Vec2::new(10.0, 8.0),
        aspect: 1.0,
        skew: 0.0,
        distortion: Distortion::Fisheye {
            k1: -0.3,
            k2: 0.0,
            k3: 0.0,
            k4: 0.0,
        },
    };
    let mut cams = vec![
        look_at_origin(Vec3::new(0.0, 0.5, 4.0), 20, 16, 25.0),
        look_at_origin(Vec3::new(3.0, -1.0, 2.5), 20, 16, 25.0),
        look_at_origin(Vec3::new(-2.0, 1.0, 3.0), 20, 16, 6.0),
    ];
    cams[0].lens = Some(phone);
    cams[1].lens = Some(phone);
    cams[2].lens = Some(fisheye);
    cams
}

#[test]
fn lens_rays_match_the_host_undistortion() {
    let ctx = ctx();
    let cams = lens_cameras();
    let records = ndvg_core::kernels::rays::camera_records(&cams).unwrap();
    // Three records, then one table per distinct lens: 20x16 pixels, two to a vec4.
    assert_eq!(
        records.len(),
        3 * 16 + 2 * 20 * 16 * 2,
        "the two cameras of one lens share a table"
    );
    let (req, batch, rays) = every_pixel_ray(ctx, &cams);
    let (mut with_ray, mut without) = (0, 0);
    for (n, r) in req.iter().enumerate() {
        let c = &cams[r[0] as usize];
        let g = &rays[n * RAY_FLOATS..(n + 1) * RAY_FLOATS];
        assert!(g.iter().all(|v| v.is_finite()), "ray {n}: {g:?}");
        match c.camera_direction(r[1] % c.width, r[1] / c.width) {
            Some(d_cam) => {
                with_ray += 1;
                let (rot, o) = cam64(c);
                let d = [0, 1, 2].map(|a| (0..3).map(|b| rot[a][b] * d_cam[b] as f64).sum::<f64>());
                let (t0, t1) = slab(
                    o,
                    d,
                    BOX.min.to_array().map(|v| v as f64),
                    BOX.max.to_array().map(|v| v as f64),
                    2.0,
                    6.0,
                );
                for a in 0..3 {
                    assert!(
                        (g[4 + a] as f64 - d[a]).abs() < 1e-5,
                        "ray {n}: {g:?} vs {d:?}"
                    );
                }
                assert!(
                    (g[3] as f64 - t0).abs() < 1e-4 && (g[7] as f64 - t1).abs() < 1e-4,
                    "ray {n} t: {} {} vs {t0} {t1}",
                    g[3],
                    g[7]
                );
            }
            None => {
                without += 1;
                assert_eq!(
                    g[3], g[7],
                    "ray {n}: a pixel the lens has no ray for gets an empty ray"
                );
            }
        }
    }
    assert!(
        with_ray > 0 && without > 0,
        "{with_ray} pixels with a ray, {without} without: the fisheye's corners should have none"
    );
    assert!(batch.n_samples > 0);
}

/// Host model of the filter: which candidates survive, in order.
fn reference_survivors(
    req: &[[u32; 2]],
    s: &SampleSettings,
    rays: &[f32],
    mask: Option<&OccupancyGrid>,
) -> Vec<(u32, [f64; 3])> {
    let mut out = Vec::new();
    for (n, _) in req.iter().enumerate() {
        let g = &rays[n * RAY_FLOATS..(n + 1) * RAY_FLOATS];
        let o = [g[0], g[1], g[2]].map(|v| v as f64);
        let d = [g[4], g[5], g[6]].map(|v| v as f64);
        let (t0, t1, u) = (g[3] as f64, g[7] as f64, g[8] as f64);
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        for k in 0..s.steps_per_ray {
            let t = t0 + s.step_dist as f64 * (k as f64 + u) / len;
            let p = [0, 1, 2].map(|a| o[a] + d[a] * t);
            let inside =
                t1 > t0 && (0..3).all(|a| p[a] >= BOX.min[a] as f64 && p[a] <= BOX.max[a] as f64);
            // The host lookup the fine stage's density prior uses: the shader must agree with it.
            let occupied = mask
                .is_none_or(|m| m.occupied_at(Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32)));
            if inside && occupied {
                out.push((n as u32, p));
            }
        }
    }
    out
}

fn check_filter(mask_fill: Option<f64>) {
    let ctx = ctx();
    let mut r = rng(70);
    let cams = test_cameras();
    let cam_buf = upload_cameras(ctx, &cams).unwrap();
    let req = all_pixels(&cams);
    let steps = 96;
    let s = settings(steps, Some(12345));
    let sampler = RaySampler::new(ctx).unwrap();
    let mut batch = SampleBatch::new(ctx, req.len() as u32, steps).unwrap();
    let res = [6u32, 5, 7];
    let mask_bits: Vec<bool> = (0..210)
        .map(|_| r.random_bool(mask_fill.unwrap_or(1.0)))
        .collect();
    let mask = mask_fill.map(|_| OccupancyMask::from_host(ctx, res, BOX, &mask_bits).unwrap());
    sampler
        .sample(ctx, &mut batch, &cam_buf, &req, &s, mask.as_ref())
        .unwrap();
    let rays = read(ctx, &batch.rays);
    assert!(
        rays.chunks(RAY_FLOATS).all(|g| (0.0..1.0).contains(&g[8])),
        "jitter in [0, 1)"
    );
    let host_mask = OccupancyGrid {
        res,
        bounds: BOX,
        occupied: mask_bits.clone(),
    };
    let want = reference_survivors(&req, &s, &rays, mask_fill.map(|_| &host_mask));
    let n = batch.n_samples as usize;
    // Points on the box or mask-voxel boundary can round either way in f32 vs f64.
    assert!(
        (n as i64 - want.len() as i64).abs() <= 2 + want.len() as i64 / 500,
        "survivors {n} vs {}",
        want.len()
    );
    let ids = batch.sample_ray.read_u32(ctx).unwrap();
    let geom = read(ctx, &batch.sample_geom);
    assert!(
        ids[..n].windows(2).all(|w| w[0] <= w[1]),
        "samples stay ordered by ray"
    );
    let segs = batch.segments.read_u32(ctx).unwrap();
    for (ray, seg) in segs.chunks(2).take(req.len()).enumerate() {
        for s in seg[0]..seg[1] {
            assert_eq!(ids[s as usize], ray as u32);
        }
    }
    let covered: u32 = segs.chunks(2).take(req.len()).map(|s| s[1] - s[0]).sum();
    assert_eq!(covered as usize, n, "segments cover every sample once");
    // Every GPU sample is in the box and matches a reference sample of its ray.
    let mut by_ray: Vec<Vec<[f64; 3]>> = vec![Vec::new(); req.len()];
    for (ray, p) in &want {
        by_ray[*ray as usize].push(*p);
    }
    let mut matched = 0;
    for i in 0..n {
        let p = [geom[4 * i], geom[4 * i + 1], geom[4 * i + 2]];
        assert!(
            (0..3).all(|a| p[a] >= BOX.min[a] && p[a] <= BOX.max[a]),
            "sample {i} at {p:?} outside the box"
        );
        if by_ray[ids[i] as usize].iter().any(|q| dist(q, &p) < 1e-4) {
            matched += 1;
        }
    }
    assert!(
        n - matched <= 2 + n / 500,
        "{} of {n} GPU samples have no reference twin",
        n - matched
    );
    if mask_fill.is_some() {
        println!(
            "mask fill {:?}: kept {:.1}% of candidates",
            mask_fill,
            100.0 * batch.kept_fraction()
        );
    }
}

fn dist(a: &[f64; 3], b: &[f32; 3]) -> f64 {
    (0..3)
        .map(|k| (a[k] - b[k] as f64).powi(2))
        .sum::<f64>()
        .sqrt()
}

#[test]
fn box_filter_and_compaction_match_reference() {
    check_filter(None);
}

#[test]
fn mask_filter_matches_reference() {
    check_filter(Some(0.4));
}

#[test]
fn all_samples_filtered_gives_empty_batch() {
    let ctx = ctx();
    let cams = test_cameras();
    let cam_buf = upload_cameras(ctx, &cams).unwrap();
    let req = all_pixels(&cams);
    let sampler = RaySampler::new(ctx).unwrap();
    let mut batch = SampleBatch::new(ctx, req.len() as u32, 32).unwrap();
    let empty = OccupancyMask::from_host(ctx, [3, 3, 3], BOX, &[false; 27]).unwrap();
    sampler
        .sample(
            ctx,
            &mut batch,
            &cam_buf,
            &req,
            &settings(32, Some(1)),
            Some(&empty),
        )
        .unwrap();
    assert_eq!(batch.n_samples, 0);
    assert!(batch
        .segments
        .read_u32(ctx)
        .unwrap()
        .iter()
        .take(2 * req.len())
        .all(|&v| v == 0));
}
