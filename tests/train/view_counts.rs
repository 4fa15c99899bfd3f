//! The view-count learning rate (`pervoxel_lr`): the counts against a host twin that
//! marches and splats the same samples in f64, and a stage that applies them.

use glam::DVec3;
use ndvg_core::data::{Aabb, Camera};
use ndvg_core::kernels::rays::upload_cameras;
use ndvg_core::kernels::SampleSettings;
use ndvg_core::train::empty_space::EMPTY_DENSITY;
use ndvg_core::train::view_counts::{count_sampling, count_views};
use ndvg_core::train::Stage;
use ndvg_tests::ctx;

/// Per voxel (z fastest), the views whose samples' trilinear weights there add up to more
/// than `threshold`: the reference's count, marched on the host.
fn host_counts(
    cameras: &[Camera],
    s: &SampleSettings,
    res: [u32; 3],
    downrate: u32,
    threshold: f64,
) -> Vec<u32> {
    let n = res.iter().map(|&r| r as usize).product::<usize>();
    let (lo, hi) = (s.bounds.min.as_dvec3(), s.bounds.max.as_dvec3());
    let mut counts = vec![0u32; n];
    for cam in cameras {
        let mut acc = vec![0.0f64; n];
        for j in (0..cam.height).step_by(downrate as usize) {
            for i in (0..cam.width).step_by(downrate as usize) {
                let (o, d) = cam.ray(i, j);
                let (o, d) = (o.as_dvec3(), d.as_dvec3());
                let v = DVec3::select(d.cmpeq(DVec3::ZERO), DVec3::splat(1e-6), d);
                let (ra, rb) = ((hi - o) / v, (lo - o) / v);
                let t_min = ra.min(rb).max_element().clamp(s.near as f64, s.far as f64);
                let t_max = ra.max(rb).min_element().clamp(s.near as f64, s.far as f64);
                if t_max <= t_min {
                    continue;
                }
                for k in 0..s.steps_per_ray {
                    let p = o + d * (t_min + s.step_dist as f64 * k as f64 / d.length());
                    if p.cmplt(lo).any() || p.cmpgt(hi).any() {
                        continue;
                    }
                    let u = (p - lo) / (hi - lo)
                        * DVec3::new(
                            res[0] as f64 - 1.0,
                            res[1] as f64 - 1.0,
                            res[2] as f64 - 1.0,
                        );
                    let base = [0, 1, 2].map(|a| (u[a].floor() as u32).min(res[a] - 2));
                    let f = [0, 1, 2].map(|a| u[a] - base[a] as f64);
                    for corner in 0..8u32 {
                        let mut w = 1.0;
                        let mut idx = [0u32; 3];
                        for a in 0..3 {
                            let up = (corner >> (2 - a)) & 1;
                            idx[a] = base[a] + up;
                            w *= if up == 1 { f[a] } else { 1.0 - f[a] };
                        }
                        let flat = ((idx[0] * res[1] + idx[1]) * res[2] + idx[2]) as usize;
                        acc[flat] += w;
                    }
                }
            }
        }
        for (c, a) in counts.iter_mut().zip(acc) {
            *c += (a > threshold) as u32;
        }
    }
    counts
}

/// The device's count equals the host's wherever no view's weight lies within 1e-3 of 1
/// (there float order may tip it either way).
#[test]
fn view_counts_match_the_host_twin() {
    let _turn = super::one_run_at_a_time();
    let ctx = ctx();
    let scene = super::scene();
    let cameras: Vec<Camera> = scene.train.cameras().into_iter().take(12).collect();
    let gpu_cameras = upload_cameras(ctx, &cameras).expect("cameras");
    let bounds: Aabb = scene.frustum_box();
    let res = [14, 12, 10];
    let s = count_sampling(&bounds, res, scene.near, scene.far, 0.5);
    let got = count_views(ctx, &cameras, &gpu_cameras, &s, res, 2).expect("count");
    let low = host_counts(&cameras, &s, res, 2, 1.0 + 1e-3);
    let high = host_counts(&cameras, &s, res, 2, 1.0 - 1e-3);
    let off: Vec<usize> = (0..got.counts.len())
        .filter(|&i| got.counts[i] < low[i] || got.counts[i] > high[i])
        .collect();
    assert!(
        off.is_empty(),
        "{} of {} voxels counted outside the host's range, e.g. voxel {}: {} against {}..={}",
        off.len(),
        got.counts.len(),
        off[0],
        got.counts[off[0]],
        low[off[0]],
        high[off[0]]
    );
    // A test that can fail: some voxels are seen by every view, some by none.
    assert_eq!(got.max(), cameras.len() as u32);
    assert!(
        got.counts.contains(&0),
        "every voxel is seen: {:?}",
        got.counts
    );
    let scale = got.lr_scale();
    assert!(scale.iter().all(|&x| (0.0..=1.0).contains(&x)) && scale.contains(&1.0));
}

/// A stage with `pervoxel_lr` starts the voxels seen by two views or fewer empty, on top of
/// what it holds empty without it, and trains on.
#[test]
fn a_stage_with_the_view_count_rate_starts_unseen_voxels_empty() {
    let _turn = super::one_run_at_a_time();
    let ctx = ctx();
    let scene = super::scene();
    let mut cfg = super::config().coarse;
    let density_of = |stage: &Stage| {
        let model = stage.snapshot("coarse").expect("snapshot").model;
        (
            model.density.read(ctx).expect("density"),
            model.density.res,
            model.bounds,
        )
    };
    let (plain, _, _) =
        density_of(&Stage::new(ctx, &scene, &cfg, 3, &Default::default()).expect("coarse stage"));
    cfg.pervoxel_lr = true;
    cfg.pervoxel_lr_downrate = 4;
    let mut stage = Stage::new(ctx, &scene, &cfg, 3, &Default::default()).expect("coarse stage");
    let (density, res, bounds) = density_of(&stage);
    let cameras = scene.train.cameras();
    let gpu_cameras = upload_cameras(ctx, &cameras).expect("cameras");
    let s = count_sampling(&bounds, res, scene.near, scene.far, cfg.stepsize);
    let counts = count_views(ctx, &cameras, &gpu_cameras, &s, res, 4).expect("count");
    let few = (0..density.len())
        .filter(|&i| counts.seen_by_few(i) && plain[i] != EMPTY_DENSITY)
        .count();
    assert!(few > 0, "no voxel is emptied by the view count alone");
    for (i, &d) in density.iter().enumerate() {
        let expected = counts.seen_by_few(i) || plain[i] == EMPTY_DENSITY;
        assert_eq!(
            d == EMPTY_DENSITY,
            expected,
            "voxel {i}: density {d} ({} without the count), seen by {} views",
            plain[i],
            counts.counts[i]
        );
    }
    for _ in 0..3 {
        stage.step(false).expect("a step");
    }
}
