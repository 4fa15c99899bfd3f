//! The coarse model's whole forward/backward chain against central differences of its f64 twin.
use glam::Vec3;
use ndvg_core::data::Aabb;
use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::kernels::rays::upload_cameras;
use ndvg_core::kernels::{
    CompositeSettings, OccupancyMask, RaySampler, SampleBatch, SampleSettings,
};
use ndvg_core::model::{
    Canonical, HostColor, HostDeformation, LossScope, LossWeights, Model, ModelKernels,
    TrainingBatch,
};
use ndvg_core::reference::grid::GridShape;
use ndvg_core::reference::model::{
    model_loss, sample_weights, CanonicalMask, ModelBatch, ModelParams, Weights,
};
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

/// One configuration of the chain check.
pub(crate) struct ChainCase {
    /// With the deformation module (false: a static model, x' = x and w_occ = 1).
    pub motion: bool,
    /// With motion: w_occ = sigmoid(logit) (false: w_occ = 1, the logit unused).
    pub occlusion: bool,
    pub fine: bool,
    pub seed: u64,
    pub weights: LossWeights,
    /// Compare the gradient of `weights`' loss minus this one's (one loss term on its own).
    pub minus: Option<LossWeights>,
    /// The sampler's deformation mask and the model's canonical mask, each 70% occupied.
    pub masks: bool,
    /// Per element |gpu - fd| <= abs max|fd| + rel |fd| (besides the norm check), the max
    /// over the group's checked elements.
    pub per_element: Option<(f64, f64)>,
}

/// What a chain check measured: per group, the worst |gpu - fd| and the worst
/// |gpu - fd| / (abs + rel |fd|) over the checked elements.
pub(crate) type ChainReport = Vec<(&'static str, f64, f64)>;

/// The default weights of the coarse or fine check: every term on.
pub(crate) fn all_terms(fine: bool) -> LossWeights {
    // A colour threshold that drops a good share of the fine model's samples.
    LossWeights {
        bg: 0.01,
        alpha: 0.3,
        deform_tv: 0.5,
        deform_norm: 3.0,
        canonical: 2.0,
        bg_points: 0.0,
        ptc: 0.1,
        color_thres: if fine { 0.03 } else { 0.0 },
        deform_grid: true,
    }
}

#[test]
fn coarse_chain_gradients_match_finite_differences() {
    check_chain(&ChainCase {
        motion: true,
        occlusion: true,
        fine: false,
        seed: 90,
        weights: all_terms(false),
        minus: None,
        masks: false,
        per_element: None,
    });
}

/// A static model (motion off): no deformation module, x' = x and w_occ = 1; the gradients
/// of the canonical module alone against the f64 twin, per element, with the masks on.
#[test]
fn static_chain_gradients_match_finite_differences() {
    for fine in [false, true] {
        let report = check_chain(&ChainCase {
            motion: false,
            occlusion: true,
            fine,
            seed: 95,
            weights: all_terms(fine),
            minus: None,
            masks: true,
            per_element: Some((2e-5, 2e-4)),
        });
        assert!(
            report
                .iter()
                .all(|(group, _, _)| !group.starts_with("deformation")),
            "a static model has no deformation gradients: {report:?}"
        );
        for (group, abs, ratio) in report {
            println!(
                "static {} {group:<17}: worst |gpu - fd| {abs:.2e}, {ratio:.1e} of the bound",
                if fine { "fine" } else { "coarse" }
            );
        }
    }
}

/// The occlusion weights off (w_occ = 1): the gradients against the f64 twin, and the
/// deformation MLP's occlusion output (the last layer's fourth row and bias) gets none, so
/// it stays at its initial zeros; a checkpoint leaves it out and puts zeros back.
#[test]
fn chain_without_occlusion_weights_matches_finite_differences() {
    use ndvg_core::model::{
        with_zero_occlusion_output, without_occlusion_output, DEFORMATION_WITHOUT_OCCLUSION,
    };
    let report = check_chain(&ChainCase {
        motion: true,
        occlusion: false,
        fine: false,
        seed: 91,
        weights: all_terms(false),
        minus: None,
        masks: false,
        per_element: None,
    });
    assert!(
        report
            .iter()
            .any(|(group, _, _)| *group == "deformation MLP"),
        "{report:?}"
    );
    let shape = MlpShape::DEFORMATION;
    let (w, b) = shape.offsets()[shape.n_layers - 1];
    let params: Vec<f32> = (0..shape.n_params()).map(|i| i as f32 + 1.0).collect();
    let saved = without_occlusion_output(&params);
    assert_eq!(saved.len(), DEFORMATION_WITHOUT_OCCLUSION.n_params());
    assert_eq!(saved.len() + shape.hidden + 1, params.len());
    let restored = with_zero_occlusion_output(&saved);
    for (i, (&r, &p)) in restored.iter().zip(&params).enumerate() {
        let occlusion_param = (i >= w + 3 * shape.hidden && i < b) || i == b + 3;
        assert_eq!(r, if occlusion_param { 0.0 } else { p }, "parameter {i}");
    }
}

#[test]
fn fine_chain_gradients_match_finite_differences() {
    check_chain(&ChainCase {
        motion: true,
        occlusion: true,
        fine: true,
        seed: 90,
        weights: all_terms(true),
        minus: None,
        masks: false,
        per_element: None,
    });
}

pub(crate) fn check_chain(case: &ChainCase) -> ChainReport {
    let fine = case.fine;
    let ctx = ctx();
    let mut r = rng(case.seed);
    let bounds = Aabb {
        min: Vec3::new(-1.0, -0.8, -1.2),
        max: Vec3::new(1.1, 0.9, 1.0),
    };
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
    let settings = SampleSettings {
        bounds,
        near: 2.0,
        far: 6.0,
        step_dist: 0.1,
        steps_per_ray: steps,
        jitter_seed: Some(7),
    };
    let sampler = RaySampler::new(ctx).unwrap();
    let mut batch = SampleBatch::new(ctx, n_rays, steps).unwrap();
    let mask_res = [6u32, 5, 7];
    let mut mask_bits = || {
        (0..6 * 5 * 7)
            .map(|_| r.random_bool(0.7))
            .collect::<Vec<bool>>()
    };
    let (deform_bits, canonical_bits) = if case.masks {
        (Some(mask_bits()), Some(mask_bits()))
    } else {
        (None, None)
    };
    let deform_mask = deform_bits
        .as_ref()
        .map(|b| OccupancyMask::from_host(ctx, mask_res, bounds, b).unwrap());
    sampler
        .sample(
            ctx,
            &mut batch,
            &cam_buf,
            &requests,
            &settings,
            deform_mask.as_ref(),
        )
        .unwrap();
    assert!(
        batch.n_samples > 100,
        "the test needs samples, got {}",
        batch.n_samples
    );

    let (dres, rres) = ([5u32, 6, 4], [6u32, 5, 7]);
    let nd = 5 * 6 * 4;
    let nr = 6 * 5 * 7;
    let mlp = he_init(&MlpShape::DEFORMATION, &mut r);
    let dgrid = noise(&mut r, 4 * nd, -1.0, 1.0);
    let density = noise(&mut r, nr, 0.0, 6.0);
    let color_channels = if fine { 12 } else { 3 };
    let color = noise(&mut r, color_channels * nr, -2.0, 2.0);
    let color_mlp = he_init(&MlpShape::COLOR, &mut r);
    let deformation = case.motion.then_some(HostDeformation {
        res: dres,
        grid: &dgrid,
        mlp: &mlp,
        occlusion: case.occlusion,
    });
    let host_color = if fine {
        HostColor::FeatureMlp {
            features: &color,
            mlp: &color_mlp,
        }
    } else {
        HostColor::Grid(&color)
    };
    let mut model = Model::build(ctx, bounds, deformation, rres, &density, host_color).unwrap();
    model.canonical_mask = canonical_bits
        .as_ref()
        .map(|b| OccupancyMask::from_host(ctx, mask_res, bounds, b).unwrap());
    let mut ray_time: Vec<f32> = noise(&mut r, n_rays as usize, 0.0, 1.0);
    for t in ray_time.iter_mut().step_by(5) {
        *t = 0.0; // canonical time: no deformation
    }
    for t in ray_time.iter_mut().skip(2).step_by(7) {
        *t = 1.0; // the last time: the encoding's edge
    }
    // [rays][4]: colour and alpha.
    let target = noise(&mut r, n_rays as usize * 4, 0.0, 1.0);
    let (rt, tg) = (
        upload(ctx, "ray time", &ray_time),
        upload(ctx, "target", &target),
    );
    let s = CompositeSettings {
        shift: alpha_shift(1e-2),
        interval: 0.5,
        bg: 1.0,
        far: 6.0,
        t_stop: 0.0,
    };
    let w = case.weights;
    let scope = LossScope::of_times(&ray_time);
    let k = ModelKernels::new(ctx).unwrap();
    let bufs = k
        .buffers(
            ctx,
            batch.n_samples,
            n_rays,
            ndvg_core::model::BufferParts {
                motion: case.motion,
                color_mlp: fine,
            },
        )
        .unwrap();
    let step = |w: &LossWeights| {
        run(ctx, "model step", |e| {
            let t = TrainingBatch {
                model: &model,
                composite: &s,
                weights: w,
                scope: &scope,
                batch: &batch,
                ray_time: &rt,
                target: &tg,
            };
            k.forward(ctx, e, &t, &bufs)?;
            k.backward(ctx, e, &t, &bufs)
        })
    };
    // With a term on its own: the gradients without it first, subtracted below.
    let base_grads = case.minus.map(|m| {
        step(&m);
        gradient_groups(ctx, &model)
    });
    step(&w);
    // The colour MLP's batch size stayed on the device (no wait in the step): read it here.
    let n_coloured = bufs.read_color_rows(ctx).unwrap();
    if fine {
        assert!(
            n_coloured > 20 && n_coloured < batch.n_samples * 9 / 10,
            "the colour threshold should drop some samples: {n_coloured} of {} coloured",
            batch.n_samples
        );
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
    let hb = ModelBatch {
        geom: &geom,
        sample_ray: &sample_ray,
        segments: &segments,
        ray_time: &f64s(&ray_time),
        target: &f64s(&target),
        view_dir: &view_dir,
        slots_per_ray: batch.steps_per_ray as usize,
    };
    let params = ModelParams {
        motion: case.motion,
        occlusion: case.occlusion,
        deform_shape: box_shape(4, dres, &bounds),
        radiance_shape: box_shape(1, rres, &bounds),
        deform_grid: f64s(&dgrid),
        deform_mlp: f64s(&mlp),
        density: f64s(&density),
        color: f64s(&color),
        color_mlp: fine.then(|| f64s(&color_mlp)),
        canonical_mask: canonical_bits.map(|occupied| CanonicalMask {
            res: mask_res,
            bounds,
            occupied,
        }),
    };
    let host_weights = |w: &LossWeights| Weights {
        bg: w.bg as f64,
        alpha: w.alpha as f64,
        tv: w.deform_tv as f64,
        norm: w.deform_norm as f64,
        can: w.canonical as f64,
        ptc: w.ptc as f64,
        color_thres: w.color_thres as f64,
    };
    let hw = host_weights(&w);
    let frozen = sample_weights(&params, &hb, &s, &hw);
    // The fine model colours the samples above the threshold (the coarse one colours all):
    // f32 and f64 weights may fall on either side of it for a sample or two.
    if fine {
        let host_coloured = frozen.iter().filter(|&&v| v > hw.color_thres).count() as i64;
        assert!(
            (host_coloured - n_coloured as i64).abs() <= 2,
            "coloured samples: GPU {n_coloured}, host {host_coloured}"
        );
    }
    let hminus = case.minus.map(|m| host_weights(&m));
    let loss = |p: &ModelParams| {
        model_loss(p, &hb, &s, &hw, Some(&frozen))
            - hminus.map_or(0.0, |m| model_loss(p, &hb, &s, &m, Some(&frozen)))
    };
    let gpu_loss: f64 = read(ctx, &bufs.composite.ray_loss)
        .iter()
        .take(3 * n_rays as usize)
        .map(|&v| v as f64)
        .sum::<f64>()
        + read(ctx, &bufs.motion.reg_loss)
            .iter()
            .take(batch.n_samples as usize)
            .map(|&v| v as f64)
            .sum::<f64>()
        + read(ctx, &bufs.composite.ptc_loss)
            .iter()
            .take(batch.n_samples as usize)
            .map(|&v| v as f64)
            .sum::<f64>()
        + k_tv(ctx, &model, w.deform_tv);
    let want_loss = model_loss(&params, &hb, &s, &hw, Some(&frozen));
    assert!(
        (gpu_loss - want_loss).abs() < 1e-4 * want_loss.abs().max(1.0),
        "loss {gpu_loss} vs {want_loss}"
    );

    let mut fields: Vec<Field> = if case.motion {
        vec![|p| &mut p.deform_grid, |p| &mut p.deform_mlp]
    } else {
        Vec::new()
    };
    fields.extend([
        |p: &mut ModelParams| &mut p.density,
        |p: &mut ModelParams| &mut p.color,
    ] as [Field; 2]);
    if fine {
        fields.push(|p| p.color_mlp.as_mut().expect("fine"));
    }
    let mut groups: Vec<(&'static str, Vec<f32>, Field)> = gradient_groups(ctx, &model)
        .into_iter()
        .zip(fields)
        .map(|((name, g), f)| (name, g, f))
        .collect();
    if case.motion && !case.occlusion {
        // The occlusion output gets no gradient: its parameters stay at their zeros.
        let shape = MlpShape::DEFORMATION;
        let (w, b) = shape.offsets()[shape.n_layers - 1];
        let g = &groups
            .iter()
            .find(|(name, _, _)| *name == "deformation MLP")
            .expect("a deformation MLP gradient")
            .1;
        assert!(
            g[w + 3 * shape.hidden..b]
                .iter()
                .chain([&g[b + 3]])
                .all(|&v| v == 0.0),
            "the occlusion output has gradients without occlusion weights"
        );
        assert!(
            g[w..w + 3 * shape.hidden].iter().any(|&v| v != 0.0),
            "the offset outputs have gradients"
        );
    }
    if let Some(base) = &base_grads {
        for ((_, g, _), (_, b)) in groups.iter_mut().zip(base) {
            for (v, b) in g.iter_mut().zip(b) {
                *v -= b;
            }
        }
    }
    let mut report = Vec::new();
    for (name, grad, field) in groups {
        let (got, fd) = fd_pairs(name, &grad, &params, field, &loss, &mut r);
        // A term on its own may not reach every group (d_tv touches only the deformation
        // grid). Its GPU difference is then zero, up to the order of the float atomics in the
        // two runs' gradient scatters: at most 1e-5 of the group's gradient without the term.
        // (The differences of the two f64 losses carry rounding of about 1e-10 themselves.)
        let base_scale = base_grads
            .as_ref()
            .and_then(|b| b.iter().find(|(n, _)| *n == name))
            .map_or(0.0, |(_, g)| {
                g.iter().fold(0.0f64, |m, v| nan_max(m, v.abs() as f64))
            });
        if case.minus.is_some() && fd.iter().all(|&f| f.abs() <= 1e-6 * base_scale + 1e-9) {
            let worst = got.iter().fold(0.0f64, |m, g| nan_max(m, g.abs()));
            assert!(worst <= 1e-5 * base_scale + 1e-12, "{name}: the term does not reach it, yet its GPU gradient is {worst:.2e} (group's scale {base_scale:.2e})");
            report.push((name, worst, 0.0));
            continue;
        }
        assert!(
            got.iter().any(|&g| g != 0.0),
            "{name}: no gradient reached it"
        );
        assert_rel(
            &format!("{name} gradient vs finite differences"),
            &got,
            &fd,
            1e-3,
        );
        let (mut worst_abs, mut worst_ratio) = (0.0f64, 0.0f64);
        // The absolute part is relative to the group's largest checked gradient.
        let scale = fd.iter().fold(0.0f64, |m, f| nan_max(m, f.abs()));
        for (g, f) in got.iter().zip(&fd) {
            worst_abs = nan_max(worst_abs, (g - f).abs());
            if let Some((abs, rel)) = case.per_element {
                let ratio = (g - f).abs() / (abs * scale + rel * f.abs());
                assert!(ratio <= 1.0, "{name}: element gradient {g:.6e} against {f:.6e} (|diff| {:.2e} over {abs:.0e} x {scale:.2e} + {rel:.0e} |fd|)", (g - f).abs());
                worst_ratio = nan_max(worst_ratio, ratio);
            }
        }
        report.push((name, worst_abs, worst_ratio));
    }
    report
}

/// The f64 twin's shape of a grid of `channels` at `res` over `bounds`.
pub(crate) fn box_shape(channels: usize, res: [u32; 3], bounds: &Aabb) -> GridShape {
    GridShape {
        channels,
        res: res.map(|v| v as usize),
        xyz_min: bounds.min.to_array().map(f64::from),
        xyz_max: bounds.max.to_array().map(f64::from),
    }
}

/// A parameter group of [`ModelParams`], as a gradient check varies it.
pub(crate) type Field = fn(&mut ModelParams) -> &mut Vec<f64>;

/// The GPU gradient `grad` of group `name` (`field` of `params`) against central differences
/// of `loss`, at its 12 largest entries and 6 at random: the (GPU, difference) pairs. The
/// loss has kinks (ReLU, |dx|, voxel faces): a pick whose differences at h and at h/4
/// disagree sits on one and is left out, at most three per group.
pub(crate) fn fd_pairs(
    name: &str,
    grad: &[f32],
    params: &ModelParams,
    field: Field,
    loss: &dyn Fn(&ModelParams) -> f64,
    r: &mut rand::rngs::StdRng,
) -> (Vec<f64>, Vec<f64>) {
    let mut order: Vec<usize> = (0..grad.len()).collect();
    order.sort_by(|&a, &b| grad[b].abs().total_cmp(&grad[a].abs()));
    let mut picks: Vec<usize> = order[..12.min(order.len())].to_vec();
    picks.extend((0..6).map(|_| r.random_range(0..grad.len())));
    let fd_at = |i: usize, h: f64| {
        let mut p = params.clone();
        field(&mut p)[i] += h;
        let a = loss(&p);
        field(&mut p)[i] -= 2.0 * h;
        (a - loss(&p)) / (2.0 * h)
    };
    let (mut got, mut fd, mut on_kink) = (Vec::new(), Vec::new(), 0);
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
    assert!(
        on_kink <= 3,
        "{name}: {on_kink} of {} picks on kinks",
        picks.len()
    );
    (got, fd)
}

/// Every gradient buffer of the model, by group name, channel-major, in [`ModelParams`]' order.
fn gradient_groups(ctx: &ndvg_core::GpuContext, model: &Model) -> Vec<(&'static str, Vec<f32>)> {
    let grads = model.gradients().unwrap();
    let mut groups = Vec::new();
    if let Some(d) = &grads.deformation {
        groups.push(("deformation grid", d.grid.read(ctx).unwrap()));
        groups.push(("deformation MLP", read(ctx, &d.mlp)));
    }
    groups.push(("density", grads.density.read(ctx).unwrap()));
    match &model.canonical {
        Canonical::ColorGrid { .. } => {
            groups.push(("colour grid", grads.canonical_grid.read(ctx).unwrap()))
        }
        Canonical::FeatureMlp { .. } => {
            groups.push(("feature grid", grads.canonical_grid.read(ctx).unwrap()));
            groups.push((
                "colour MLP",
                read(ctx, grads.color_mlp.as_ref().expect("fine")),
            ));
        }
    }
    groups
}

fn k_tv(ctx: &ndvg_core::GpuContext, m: &Model, weight: f32) -> f64 {
    m.deformation.as_ref().map_or(0.0, |d| {
        ndvg_core::kernels::TotalVariation::new(ctx)
            .unwrap()
            .value(ctx, &d.grid, weight)
            .unwrap()
    })
}
