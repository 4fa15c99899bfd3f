//! The coarse model's whole forward/backward chain against central differences of its f64 twin.
use glam::Vec3;
use ndvg_core::data::Aabb;
use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::kernels::rays::upload_cameras;
use ndvg_core::kernels::{CompositeSettings, RaySampler, SampleBatch, SampleSettings};
use ndvg_core::model::{Canonical, LossScope, LossWeights, Model, ModelKernels};
use ndvg_core::reference::grid::GridShape;
use ndvg_core::reference::model::{model_loss, sample_weights, ModelBatch, ModelParams, Weights};
use ndvg_core::reference::render::alpha_shift;
use ndvg_tests::*;
use rand::Rng;

pub(crate) fn he_init(shape: &MlpShape, r: &mut rand::rngs::StdRng) -> Vec<f32> {
    let mut mlp = vec![0f32; shape.n_params()];
    for ((nin, nout), (w, b)) in shape.layers().into_iter().zip(shape.offsets()) {
        let s = (3.0 / nin as f32).sqrt();
        for v in &mut mlp[w..w + nin * nout] {
            *v = r.random_range(-s..s);
        }
        for v in &mut mlp[b..b + nout] {
            *v = r.random_range(-0.1..0.1);
        }
    }
    mlp
}

#[test]
fn coarse_chain_gradients_match_finite_differences() {
    check_chain(false);
}

#[test]
fn fine_chain_gradients_match_finite_differences() {
    check_chain(true);
}

fn check_chain(fine: bool) {
    let ctx = ctx();
    let mut r = rng(90);
    let bounds = Aabb { min: Vec3::new(-1.0, -0.8, -1.2), max: Vec3::new(1.1, 0.9, 1.0) };
    let cams = crate::rays::test_cameras();
    let cam_buf = upload_cameras(ctx, &cams).unwrap();
    let n_rays = 48;
    let requests: Vec<[u32; 2]> = (0..n_rays)
        .map(|_| {
            let c = r.random_range(0..cams.len());
            [c as u32, r.random_range(0..cams[c].width * cams[c].height)]
        })
        .collect();
    let steps = 40;
    let settings = SampleSettings { bounds, near: 2.0, far: 6.0, step_dist: 0.1, steps_per_ray: steps, jitter_seed: Some(7) };
    let sampler = RaySampler::new(ctx).unwrap();
    let mut batch = SampleBatch::new(ctx, n_rays, steps).unwrap();
    sampler.sample(ctx, &mut batch, &cam_buf, &requests, &settings, None).unwrap();
    assert!(batch.n_samples > 100, "the test needs samples, got {}", batch.n_samples);

    let (dres, rres) = ([5u32, 6, 4], [6u32, 5, 7]);
    let nd = 5 * 6 * 4;
    let nr = 6 * 5 * 7;
    let mlp = he_init(&MlpShape::DEFORMATION, &mut r);
    let dgrid = noise(&mut r, 4 * nd, -1.0, 1.0);
    let density = noise(&mut r, nr, 0.0, 6.0);
    let color_channels = if fine { 12 } else { 3 };
    let color = noise(&mut r, color_channels * nr, -2.0, 2.0);
    let color_mlp = he_init(&MlpShape::COLOR, &mut r);
    let model = if fine {
        Model::fine_from_host(ctx, bounds, dres, rres, &dgrid, &mlp, &density, &color, &color_mlp).unwrap()
    } else {
        Model::from_host(ctx, bounds, dres, rres, &dgrid, &mlp, &density, &color).unwrap()
    };
    let mut ray_time: Vec<f32> = noise(&mut r, n_rays as usize, 0.0, 1.0);
    for t in ray_time.iter_mut().step_by(5) {
        *t = 0.0; // canonical time: no deformation
    }
    let target = noise(&mut r, n_rays as usize * 3, 0.0, 1.0);
    let (rt, tg) = (upload(ctx, "ray time", &ray_time), upload(ctx, "target", &target));
    let s = CompositeSettings { shift: alpha_shift(1e-2), interval: 0.5, bg: 1.0, far: 6.0, t_stop: 0.0 };
    // A colour threshold that drops a good share of the fine model's samples.
    let w = LossWeights { bg: 0.01, deform_tv: 0.5, deform_norm: 3.0, canonical: 2.0, ptc: 0.1, color_thres: if fine { 0.03 } else { 0.0 } };
    let scope = LossScope::of_times(&ray_time);
    let k = ModelKernels::new(ctx).unwrap();
    let bufs = k.buffers(ctx, batch.n_samples, n_rays).unwrap();
    run(ctx, "coarse step", |e| {
        k.forward(ctx, e, &model, &s, &w, &scope, &batch, &rt, &tg, &bufs)?;
        k.backward(ctx, e, &model, &s, &w, &scope, &batch, &tg, &bufs)
    });
    let n_coloured = bufs.color_rows();
    if fine {
        assert!(n_coloured > 20 && n_coloured < batch.n_samples * 9 / 10, "the colour threshold should drop some samples: {n_coloured} of {} coloured", batch.n_samples);
    }

    // The same batch on the host.
    let n = batch.n_samples as usize;
    let geom = f64s(&read(ctx, &batch.sample_geom)[..n * 4]);
    let sample_ray = batch.sample_ray.read_u32(ctx).unwrap()[..n].to_vec();
    let segments = batch.segments.read_u32(ctx).unwrap()[..2 * n_rays as usize].to_vec();
    let rays = read(ctx, &batch.rays);
    let view_dir: Vec<f64> = sample_ray
        .iter()
        .flat_map(|&ray| {
            let d = &rays[ray as usize * 12 + 4..ray as usize * 12 + 7];
            let len = (d.iter().map(|&v| (v as f64).powi(2)).sum::<f64>()).sqrt();
            [d[0] as f64 / len, d[1] as f64 / len, d[2] as f64 / len]
        })
        .collect();
    let hb =
        ModelBatch { geom: &geom, sample_ray: &sample_ray, segments: &segments, ray_time: &f64s(&ray_time), target: &f64s(&target), view_dir: &view_dir, slots_per_ray: batch.steps_per_ray as usize };
    let bmin = bounds.min.to_array().map(|v| v as f64);
    let bmax = bounds.max.to_array().map(|v| v as f64);
    let params = ModelParams {
        deform_shape: GridShape { channels: 4, res: [5, 6, 4], xyz_min: bmin, xyz_max: bmax },
        radiance_shape: GridShape { channels: 1, res: [6, 5, 7], xyz_min: bmin, xyz_max: bmax },
        deform_grid: f64s(&dgrid),
        deform_mlp: f64s(&mlp),
        density: f64s(&density),
        color: f64s(&color),
        color_mlp: fine.then(|| f64s(&color_mlp)),
    };
    let hw = Weights { bg: w.bg as f64, tv: w.deform_tv as f64, norm: w.deform_norm as f64, can: w.canonical as f64, ptc: w.ptc as f64, color_thres: w.color_thres as f64 };
    let frozen = sample_weights(&params, &hb, &s, &hw);
    let thres = if fine { hw.color_thres } else { 0.0 };
    // f32 and f64 weights may fall on either side of the threshold for a sample or two.
    let host_coloured = frozen.iter().filter(|&&v| v > thres).count() as i64;
    assert!((host_coloured - n_coloured as i64).abs() <= 2, "coloured samples: GPU {n_coloured}, host {host_coloured}");
    let loss = |p: &ModelParams| model_loss(p, &hb, &s, &hw, Some(&frozen));
    let gpu_loss: f64 = read(ctx, &bufs.ray_loss).iter().take(2 * n_rays as usize).map(|&v| v as f64).sum::<f64>()
        + read(ctx, &bufs.reg_loss).iter().take(batch.n_samples as usize).map(|&v| v as f64).sum::<f64>()
        + read(ctx, &bufs.ptc_loss).iter().take(batch.n_samples as usize).map(|&v| v as f64).sum::<f64>()
        + k_tv(ctx, &model, w.deform_tv);
    let want_loss = loss(&params);
    assert!((gpu_loss - want_loss).abs() < 1e-4 * want_loss.abs().max(1.0), "loss {gpu_loss} vs {want_loss}");

    type Field = fn(&mut ModelParams) -> &mut Vec<f64>;
    let grads = model.gradients().unwrap();
    let mut groups: Vec<(&str, Vec<f32>, Field)> = vec![
        ("deformation grid", grads.deform_grid.read(ctx).unwrap(), |p| &mut p.deform_grid),
        ("deformation MLP", read(ctx, &grads.deform_mlp), |p| &mut p.deform_mlp),
        ("density", grads.density.read(ctx).unwrap(), |p| &mut p.density),
    ];
    match &model.canonical {
        Canonical::ColorGrid { .. } => groups.push(("colour grid", grads.canonical_grid.read(ctx).unwrap(), |p| &mut p.color)),
        Canonical::FeatureMlp { .. } => {
            groups.push(("feature grid", grads.canonical_grid.read(ctx).unwrap(), |p| &mut p.color));
            groups.push(("colour MLP", read(ctx, grads.color_mlp.as_ref().expect("fine")), |p| p.color_mlp.as_mut().expect("fine")));
        }
    }
    for (name, grad, field) in groups {
        // The 12 largest gradients and 6 random entries of each parameter group.
        let mut order: Vec<usize> = (0..grad.len()).collect();
        order.sort_by(|&a, &b| grad[b].abs().total_cmp(&grad[a].abs()));
        let mut picks: Vec<usize> = order[..12.min(order.len())].to_vec();
        picks.extend((0..6).map(|_| r.random_range(0..grad.len())));
        // The loss has kinks (ReLU, |dx|, voxel faces). A pick whose central differences at h
        // and at h/4 disagree sits on one; it is left out (at most three per group).
        let fd_at = |i: usize, h: f64| {
            let mut p = params.clone();
            field(&mut p)[i] += h;
            let a = loss(&p);
            field(&mut p)[i] -= 2.0 * h;
            (a - loss(&p)) / (2.0 * h)
        };
        let mut got = Vec::new();
        let mut fd = Vec::new();
        let mut on_kink = 0;
        for &i in &picks {
            let (a, b) = (fd_at(i, 1e-6), fd_at(i, 2.5e-7));
            if (a - b).abs() > 1e-4 * a.abs().max(1e-3) {
                on_kink += 1;
                continue;
            }
            if std::env::var_os("NDVG_DEBUG_FD").is_some() {
                println!("{name} idx {i}: gpu {:.6e} fd {a:.6e}", grad[i]);
            }
            got.push(grad[i] as f64);
            fd.push(a);
        }
        assert!(on_kink <= 3, "{name}: {on_kink} of {} picks on kinks", picks.len());
        assert!(got.iter().any(|&g| g != 0.0), "{name}: no gradient reached it");
        assert_rel(&format!("{name} gradient vs finite differences"), &got, &fd, 1e-3);
    }
}

fn k_tv(ctx: &ndvg_core::GpuContext, m: &Model, weight: f32) -> f64 {
    ndvg_core::kernels::TotalVariation::new(ctx).unwrap().value(ctx, &m.deform_grid, weight).unwrap()
}
