//! The renderer (windows of samples marched front to back, colour only where weighted)
//! against the training forward over the same rays, on random coarse and fine models.
use glam::Vec3;
use ndvg_core::data::{Aabb, Camera};
use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::kernels::rays::upload_cameras;
use ndvg_core::kernels::{CompositeSettings, RaySampler, SampleBatch, SampleSettings};
use ndvg_core::model::{
    HostColor, HostDeformation, LossScope, LossWeights, Model, ModelKernels, TrainingBatch,
};
use ndvg_core::reference::render::alpha_shift;
use ndvg_core::render::{RenderGeometry, RenderModel, RenderOptions, Renderer};
use ndvg_tests::*;

const BOUNDS: Aabb = Aabb {
    min: Vec3::new(-1.0, -0.8, -1.2),
    max: Vec3::new(1.1, 0.9, 1.0),
};
const TIME: f32 = 0.4;

fn model(fine: bool, deform_mlp: &[f32]) -> Model {
    let ctx = ctx();
    let mut r = rng(5);
    let (dres, rres) = ([5u32, 6, 4], [7u32, 6, 8]);
    let nd = 5 * 6 * 4;
    let nr = 7 * 6 * 8;
    let dgrid = noise(&mut r, 4 * nd, -1.0, 1.0);
    // Dense enough that many rays become opaque part-way.
    let density = noise(&mut r, nr, 2.0, 14.0);
    if fine {
        let features = noise(&mut r, 12 * nr, -2.0, 2.0);
        let color_mlp = crate::model::he_init(&MlpShape::COLOR, &mut r);
        Model::build(
            ctx,
            BOUNDS,
            Some(HostDeformation::new(dres, &dgrid, deform_mlp)),
            rres,
            &density,
            HostColor::FeatureMlp {
                features: &features,
                mlp: &color_mlp,
            },
        )
        .unwrap()
    } else {
        let color = noise(&mut r, 3 * nr, -2.0, 2.0);
        Model::build(
            ctx,
            BOUNDS,
            Some(HostDeformation::new(dres, &dgrid, deform_mlp)),
            rres,
            &density,
            HostColor::Grid(&color),
        )
        .unwrap()
    }
}

fn geometry(t_stop: f64, color_thres: f32) -> RenderGeometry {
    RenderGeometry {
        sampling: SampleSettings {
            bounds: BOUNDS,
            near: 2.0,
            far: 6.0,
            step_dist: 0.04,
            steps_per_ray: 150,
            jitter_seed: None,
        },
        composite: CompositeSettings {
            shift: alpha_shift(1e-2),
            interval: 0.5,
            bg: 1.0,
            far: 6.0,
            t_stop,
        },
        color_thres,
    }
}

fn camera() -> Camera {
    crate::rays::test_cameras()[1]
}

/// The training forward over every sample of the camera's rays: (rgb, depth, opacity).
fn training_forward(m: &Model, g: &RenderGeometry) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let ctx = ctx();
    let cam = camera();
    let n_rays = cam.width * cam.height;
    let requests: Vec<[u32; 2]> = (0..n_rays).map(|p| [0, p]).collect();
    let sampler = RaySampler::new(ctx).unwrap();
    let mut batch = SampleBatch::new(ctx, n_rays, g.sampling.steps_per_ray).unwrap();
    sampler
        .sample(
            ctx,
            &mut batch,
            &upload_cameras(ctx, &[cam]).unwrap(),
            &requests,
            &g.sampling,
            None,
        )
        .unwrap();
    let k = ModelKernels::new(ctx).unwrap();
    let bufs = k
        .buffers(
            ctx,
            batch.n_samples,
            n_rays,
            ndvg_core::model::BufferParts::ALL,
        )
        .unwrap();
    let times = vec![TIME; n_rays as usize];
    let (rt, tg) = (
        upload(ctx, "times", &times),
        upload(ctx, "targets", &vec![0.0; 4 * n_rays as usize]),
    );
    let w = LossWeights {
        bg: 0.0,
        alpha: 0.0,
        deform_tv: 0.0,
        deform_norm: 0.0,
        canonical: 0.0,
        bg_points: 0.0,
        ptc: 0.0,
        color_thres: g.color_thres,
        deform_grid: true,
    };
    run(ctx, "training forward", |e| {
        let t = TrainingBatch {
            model: m,
            composite: &g.composite,
            weights: &w,
            scope: &LossScope::of_times(&times),
            batch: &batch,
            ray_time: &rt,
            target: &tg,
        };
        k.forward(ctx, e, &t, &bufs)
    });
    let out = read(ctx, &bufs.composite.ray_out);
    let rays = out[..6 * n_rays as usize].chunks(6);
    (
        rays.clone().flat_map(|r| r[..3].to_vec()).collect(),
        rays.clone().map(|r| r[3]).collect(),
        rays.map(|r| 1.0 - r[4]).collect(),
    )
}

/// The worst relative difference (NaN where a NaN appears, so every check on it fails).
fn worst(a: &[f32], b: &[f32]) -> f64 {
    worst_difference(a, b)
}

fn render(m: &Model, g: RenderGeometry, opts: RenderOptions) -> ndvg_core::render::RenderedView {
    let mut renderer = Renderer::new(ctx()).unwrap();
    renderer
        .render(
            ctx(),
            &RenderModel {
                model: m,
                deform_mask: None,
                time_masks: None,
                geometry: g,
                camera_gains: None,
            },
            &camera(),
            &opts,
        )
        .unwrap()
}

fn check(fine: bool) {
    let deform_mlp = crate::model::he_init(&MlpShape::DEFORMATION, &mut rng(6));
    let m = model(fine, &deform_mlp);
    // The colour threshold drops samples only in the fine stage.
    let thres = if fine { 1e-3 } else { 0.0 };
    for t_stop in [0.0, 1e-3] {
        let g = geometry(t_stop, thres);
        let (rgb, depth, opacity) = training_forward(&m, &g);
        // Windows of 7 steps: many windows, with rays stopping inside one.
        let mut opts = RenderOptions::at(TIME);
        opts.t_stop = t_stop as f32;
        opts.window = 7;
        let v = render(&m, g, opts);
        let (e_rgb, e_depth, e_opacity) = (
            worst(&v.rgb, &rgb),
            worst(&v.depth, &depth),
            worst(&v.opacity, &opacity),
        );
        println!("fine {fine}, t_stop {t_stop}: {} samples in {} windows; worst differences rgb {e_rgb:.1e} depth {e_depth:.1e} opacity {e_opacity:.1e}", v.samples, v.parts);
        assert!(
            e_rgb < 1e-5 && e_depth < 1e-5 && e_opacity < 1e-5,
            "renderer vs training forward (t_stop {t_stop})"
        );
        assert!(v.motion.iter().all(|d| d.is_finite() && *d >= 0.0));
        assert!(
            v.motion.iter().any(|&d| d > 0.0),
            "the random deformation moves points"
        );
    }
    // Stopping at T < 1e-3 skips samples and changes no pixel by more than about 1e-3.
    let full = render(
        &m,
        geometry(0.0, thres),
        RenderOptions {
            t_stop: 0.0,
            ..RenderOptions::at(TIME)
        },
    );
    let stopped = render(&m, geometry(0.0, thres), RenderOptions::at(TIME));
    println!(
        "early stop: {} of {} samples",
        stopped.samples, full.samples
    );
    assert!(
        stopped.samples < full.samples * 9 / 10,
        "opaque rays stop early: {} of {} samples",
        stopped.samples,
        full.samples
    );
    let e = worst(&stopped.rgb, &full.rgb);
    assert!(e < 2e-3, "early stop changed a pixel by {e}");

    // Deformation off equals a model whose deformation is the identity with no occlusion
    // (last layer zero, occlusion logit 30).
    let shape = MlpShape::DEFORMATION;
    let mut identity = deform_mlp.clone();
    let (w_last, b_last) = *shape.offsets().last().unwrap();
    identity[w_last..].iter_mut().for_each(|v| *v = 0.0);
    identity[b_last + 3] = 30.0;
    let canonical = render(
        &m,
        geometry(1e-3, thres),
        RenderOptions {
            deformation: false,
            ..RenderOptions::at(TIME)
        },
    );
    let still = render(
        &model(fine, &identity),
        geometry(1e-3, thres),
        RenderOptions::at(TIME),
    );
    let deformed = render(&m, geometry(1e-3, thres), RenderOptions::at(TIME));
    assert!(
        worst(&canonical.rgb, &still.rgb) < 1e-5,
        "deformation off vs identity deformation"
    );
    assert!(
        canonical.motion.iter().all(|&d| d == 0.0),
        "no motion with deformation off"
    );
    assert!(
        worst(&canonical.rgb, &deformed.rgb) > 1e-2,
        "the deformation changes the image"
    );
}

#[test]
fn renderer_matches_the_training_forward_coarse() {
    check(false);
}

#[test]
fn renderer_matches_the_training_forward_fine() {
    check(true);
}

/// A lens camera's record (every pixel undistorted on the host) is uploaded once for views
/// of the same camera: the second view of it creates no buffer, the same image comes back,
/// and another camera is uploaded anew.
#[test]
fn the_same_lens_camera_again_is_not_uploaded_again() {
    let ctx = ctx();
    let deform_mlp = crate::model::he_init(&MlpShape::DEFORMATION, &mut rng(6));
    let m = model(false, &deform_mlp);
    let cams = crate::rays::lens_cameras();
    let (lens, other) = (cams[1], cams[0]);
    assert!(lens.lens.is_some() && lens != other);
    let mut renderer = Renderer::new(ctx).unwrap();
    let mut view = |camera: &Camera| {
        let before = ctx.host_counts();
        let v = renderer
            .render(
                ctx,
                &RenderModel {
                    model: &m,
                    deform_mask: None,
                    time_masks: None,
                    geometry: geometry(0.0, 0.0),
                    camera_gains: None,
                },
                camera,
                &RenderOptions::at(TIME),
            )
            .unwrap();
        (v.rgb, ctx.host_counts().since(&before).buffers_created)
    };
    let (first, _) = view(&lens);
    let (again, created) = view(&lens);
    assert_eq!(first, again, "the same view");
    assert_eq!(created, 0, "the same camera again creates no buffer");
    let (_, created) = view(&other);
    assert!(created >= 1, "another camera is uploaded");
}

/// Render-time occupancy masks (`TimeMasks`) skip samples where the model has no density at
/// any time of their bucket and change no pixel there: a model whose density is empty over
/// the lower-x half of its box (and dense elsewhere), with a moving deformation, renders the
/// same image from far fewer samples with the masks as without them.
#[test]
fn time_masks_skip_empty_space_and_keep_the_image() {
    use ndvg_core::render::{TimeMaskSettings, TimeMasks};
    let ctx = ctx();
    let mut r = rng(7);
    // A deformation grid (and so mask) finer than the density grid: one voxel of dilation.
    let (dres, rres) = ([12u32, 10, 10], [9u32, 7, 8]);
    let dgrid = noise(&mut r, 4 * 12 * 10 * 10, -1.0, 1.0);
    let mut density = noise(&mut r, 9 * 7 * 8, 2.0, 14.0);
    // Vertices with x index below 4 of 9: empty (the EMPTY_DENSITY prior of training).
    for (i, d) in density.iter_mut().enumerate() {
        if i / (7 * 8) < 4 {
            *d = -100.0;
        }
    }
    let color = noise(&mut r, 3 * 9 * 7 * 8, -2.0, 2.0);
    // A small deformation that changes with time (its last layer scaled down).
    let shape = MlpShape::DEFORMATION;
    let mut mlp = crate::model::he_init(&shape, &mut r);
    let (w_last, _) = *shape.offsets().last().unwrap();
    mlp[w_last..].iter_mut().for_each(|v| *v *= 0.05);
    let m = Model::build(
        ctx,
        BOUNDS,
        Some(HostDeformation::new(dres, &dgrid, &mlp)),
        rres,
        &density,
        HostColor::Grid(&color),
    )
    .unwrap();
    let g = geometry(0.0, 0.0);
    let settings = TimeMaskSettings {
        buckets: 4,
        times_per_bucket: 2,
        alpha_thres: 1e-6,
    };
    let masks = TimeMasks::build(
        ctx,
        &ModelKernels::new(ctx).unwrap(),
        &RenderModel {
            model: &m,
            deform_mask: None,
            time_masks: None,
            geometry: g,
            camera_gains: None,
        },
        &settings,
    )
    .unwrap();
    println!("time masks occupied: {:?}", masks.occupied);
    assert_eq!(masks.buckets.len(), 4);
    assert!(
        masks.occupied.iter().all(|&o| o > 0.2 && o < 0.9),
        "about half the box is empty: {:?}",
        masks.occupied
    );
    let mut renderer = Renderer::new(ctx).unwrap();
    for time in [0.0, 0.4, 1.0] {
        let opts = RenderOptions {
            t_stop: 0.0,
            ..RenderOptions::at(time)
        };
        let plain = renderer
            .render(
                ctx,
                &RenderModel {
                    model: &m,
                    deform_mask: None,
                    time_masks: None,
                    geometry: g,
                    camera_gains: None,
                },
                &camera(),
                &opts,
            )
            .unwrap();
        let masked = renderer
            .render(
                ctx,
                &RenderModel {
                    model: &m,
                    deform_mask: None,
                    time_masks: Some(&masks),
                    geometry: g,
                    camera_gains: None,
                },
                &camera(),
                &opts,
            )
            .unwrap();
        let e = [
            worst(&masked.rgb, &plain.rgb),
            worst(&masked.depth, &plain.depth),
            worst(&masked.opacity, &plain.opacity),
        ]
        .into_iter()
        .fold(0.0, nan_max);
        println!(
            "t = {time}: {} of {} samples with the masks, worst difference {e:.1e}",
            masked.samples, plain.samples
        );
        assert!(
            masked.samples < plain.samples * 3 / 4,
            "the masks skip the empty half: {} of {} samples",
            masked.samples,
            plain.samples
        );
        assert!(e < 1e-5, "the masks changed the image by {e} at t = {time}");
    }
}
