//! The background-points term (`use_bg_points`) against central differences of its f64 twin.
use glam::Vec3;
use ndvg_core::data::Aabb;
use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::model::losses::totals;
use ndvg_core::model::{
    BackgroundBatch, BufferParts, HostColor, HostDeformation, LossWeights, Model, ModelKernels,
};
use ndvg_core::reference::model::{background_points_loss, ModelParams};
use ndvg_tests::*;
use rand::Rng;

use crate::model::{all_terms, box_shape, fd_pairs, he_init, Field};

#[test]
fn background_points_gradients_match_finite_differences() {
    let ctx = ctx();
    let mut r = rng(41);
    let bounds = Aabb {
        min: Vec3::new(-1.0, -0.8, -1.2),
        max: Vec3::new(1.1, 0.9, 1.0),
    };
    // Points inside the box and some beyond it (a capture's background lies outside the
    // grids: there the MLP alone sees them), at times that include 0 and 1.
    let n = 40u32;
    let mut geom = Vec::new();
    for i in 0..n {
        let beyond = if i % 4 == 0 { 1.6 } else { 0.9 };
        for a in 0..3 {
            let (lo, hi) = (bounds.min[a], bounds.max[a]);
            let mid = 0.5 * (lo + hi);
            geom.push(mid + beyond * r.random_range(-0.5..0.5) * (hi - lo));
        }
        geom.push(0.0);
    }
    let mut time = noise(&mut r, n as usize, 0.0, 1.0);
    time[3] = 0.0;
    time[7] = 1.0;

    let (dres, rres) = ([5u32, 6, 4], [6u32, 5, 7]);
    let nr = 6 * 5 * 7;
    let mlp = he_init(&MlpShape::DEFORMATION, &mut r);
    let dgrid = noise(&mut r, 4 * 5 * 6 * 4, -1.0, 1.0);
    let density = noise(&mut r, nr, 0.0, 6.0);
    let color = noise(&mut r, 3 * nr, -2.0, 2.0);
    let deformation = HostDeformation::new(dres, &dgrid, &mlp);
    let model = Model::build(
        ctx,
        bounds,
        Some(deformation),
        rres,
        &density,
        HostColor::Grid(&color),
    )
    .unwrap();
    let weight = 0.7f32;
    // Every other term's weight stays on: the call adds this term alone.
    let w = LossWeights {
        bg_points: weight,
        ..all_terms(false)
    };
    let k = ModelKernels::new(ctx).unwrap();
    let bufs = k
        .buffers(
            ctx,
            256,
            16,
            BufferParts {
                motion: true,
                color_mlp: false,
            },
        )
        .unwrap();
    let (geom_t, time_t) = (upload(ctx, "points", &geom), upload(ctx, "times", &time));
    let sums = upload(ctx, "totals", &[0.0; totals::LEN]);
    run(ctx, "background points", |e| {
        k.clear_gradients(e, &model)?;
        let points = BackgroundBatch {
            geom: &geom_t,
            time: &time_t,
            n,
            totals: Some(&sums),
        };
        k.add_background_points(ctx, e, &model, &w, points, &bufs)
    });

    let params = ModelParams {
        motion: true,
        occlusion: true,
        deform_shape: box_shape(4, dres, &bounds),
        radiance_shape: box_shape(1, rres, &bounds),
        deform_grid: f64s(&dgrid),
        deform_mlp: f64s(&mlp),
        density: f64s(&density),
        color: f64s(&color),
        color_mlp: None,
        canonical_mask: None,
    };
    let xyz: Vec<f64> = geom
        .chunks_exact(4)
        .flat_map(|g| [g[0], g[1], g[2]].map(f64::from))
        .collect();
    let t = f64s(&time);
    let loss = |p: &ModelParams| background_points_loss(p, &xyz, &t, weight as f64);
    let want = loss(&params);
    let got = read(ctx, &sums)[totals::BG_POINTS as usize] as f64;
    assert!(
        want > 0.0 && (got - want).abs() <= 1e-5 * want,
        "term {got} vs the twin's {want}"
    );

    let grads = model.gradients().unwrap();
    let deform = grads.deformation.as_ref().expect("a deformation gradient");
    // The term reaches the deformation module only.
    for (name, g) in [
        ("density", grads.density.read(ctx).unwrap()),
        ("colour grid", grads.canonical_grid.read(ctx).unwrap()),
    ] {
        assert!(g.iter().all(|&v| v == 0.0), "{name} got a gradient");
    }
    let groups: [(&str, Vec<f32>, Field); 2] = [
        ("deformation grid", deform.grid.read(ctx).unwrap(), |p| {
            &mut p.deform_grid
        }),
        ("deformation MLP", read(ctx, &deform.mlp), |p| {
            &mut p.deform_mlp
        }),
    ];
    for (name, grad, field) in groups {
        let (gpu, fd) = fd_pairs(name, &grad, &params, field, &loss, &mut r);
        assert!(gpu.iter().any(|&g| g != 0.0), "{name}: no gradient");
        assert_rel(
            &format!("{name} gradient vs finite differences"),
            &gpu,
            &fd,
            1e-3,
        );
    }
}
