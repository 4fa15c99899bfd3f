//! The `bench kernels` cases for the rest of a training step: ray sampling (generation,
//! filtering, compaction, gather, segments), NDVG's glue between the modules
//! (`shaders/ndvg.wgsl`), compositing forward and backward, the loss terms, and the device
//! row counts (`shaders/counts.wgsl`).
//!
//! Sizes follow one step: `n_rays` rays of `samples_per_ray` surviving samples each, a
//! quarter of them above the colour threshold. Byte counts are what each kernel reads and
//! writes per item, from its shader (cached re-reads of a ray's record counted once).

use anyhow::Result;
use glam::Vec3;
use ndvg_core::data::{Aabb, Camera};
use ndvg_core::gpu::{DeviceRows, GpuContext};
use ndvg_core::kernels::composite::{CompositeGrads, CompositeInput, Composited};
use ndvg_core::kernels::rays::upload_cameras;
use ndvg_core::kernels::{
    CompositeSettings, Compositor, MatrixView, OccupancyMask, RaySampler, RowCounter, SampleBatch,
    SampleSettings,
};
use ndvg_core::model::{
    CanonicalRegion, ColumnCopy, DeformRegBuffers, DeformRegTerms, DeformRows, Glue, IndexedRows,
    LossScope, Losses, PtcBuffers, PtcTerm, RayLossBuffers, RayLossWeights, TotalsSlot, WarpGrads,
    WarpOutput,
};
use ndvg_core::shared::rows::{
    RAY_FLOATS, RAY_GRAD, RAY_LOSS, RAY_OUT, RAY_TARGET, SAMPLE_GRAD, SAMPLE_IN, SAMPLE_OUT,
};
use ndvg_core::GpuTensor;

use crate::bench::{noise, Bench};

/// Floats to bytes.
const F: f64 = 4.0;

pub(crate) fn run(
    b: &mut Bench,
    ctx: &GpuContext,
    n_rays: u32,
    samples_per_ray: u32,
) -> Result<()> {
    sampling(b, ctx, n_rays, samples_per_ray)?;
    let n = n_rays * samples_per_ray;
    let k = n / 4;
    let nf = n as f64;
    let (rays_f, kf) = (n_rays as f64, k as f64);
    let zeros = |label: &str, len: usize| GpuTensor::zeros(ctx, label, len);
    let filled = |label: &str, len: usize, seed: u64, lo: f32, hi: f32| {
        GpuTensor::from_slice(ctx, label, &noise(len, seed, lo, hi))
    };

    // Per-sample tensors with the widths the step's buffers have.
    let sample_ray: Vec<u32> = (0..n).map(|s| s / samples_per_ray).collect();
    let sample_ray = GpuTensor::from_slice(ctx, "sample ray", &sample_ray)?;
    let geom: Vec<f32> = noise(n as usize * 4, 21, -1.0, 1.0)
        .chunks(4)
        .enumerate()
        .flat_map(|(s, p)| {
            [
                p[0],
                p[1],
                p[2],
                2.0 + (s as u32 % samples_per_ray) as f32 * 0.02,
            ]
        })
        .collect();
    let geom = GpuTensor::from_slice(ctx, "sample geometry", &geom)?;
    let rays = filled("rays", n_rays as usize * RAY_FLOATS as usize, 22, -1.0, 1.0)?;
    let ray_time = filled("ray time", n_rays as usize, 23, 0.0, 1.0)?;
    let sample_time = zeros("sample time", n as usize)?;
    let deform = filled("deformation output", n as usize * 4, 24, -0.1, 0.1)?;
    let warped = zeros("warped", n as usize * 3)?;
    let comp = filled(
        "compositor input",
        n as usize * SAMPLE_IN as usize,
        25,
        -1.0,
        1.0,
    )?;
    let comp_grad = filled(
        "compositor input grad",
        n as usize * SAMPLE_GRAD as usize,
        26,
        -1.0,
        1.0,
    )?;
    let grad_warped = filled("warped grad", n as usize * 3, 27, -1.0, 1.0)?;
    let grad_deform = zeros("deformation output grad", n as usize * 4)?;
    let grad_color_raw = zeros("raw colour grad", n as usize * 3)?;
    let view_dir = zeros("view directions", n as usize * 3)?;
    let sample_out = filled(
        "compositor sample output",
        n as usize * SAMPLE_OUT as usize,
        28,
        0.0,
        1.0,
    )?;
    let flags = zeros("colour flags", n as usize)?;
    // The colour branch's packed rows: every fourth sample.
    let color_idx: Vec<u32> = (0..k).map(|j| 4 * j).collect();
    let color_idx = GpuTensor::from_slice(ctx, "colour rows", &color_idx)?;
    let raw_k = filled("packed raw colour", k as usize * 3, 29, -2.0, 2.0)?;
    let packed = zeros("packed rows", k as usize * 3)?;

    let glue = Glue::new(ctx)?;
    let size = format!("{n} samples");
    b.case(
        "ndvg.gather_time",
        size.clone(),
        n as u64,
        None,
        Some(nf * 3.0 * F),
        &mut |e| glue.gather_time(ctx, e, n, &sample_ray, &ray_time, &sample_time),
    )?;
    b.case(
        "ndvg.warp_forward",
        size.clone(),
        n as u64,
        None,
        Some(nf * 14.0 * F),
        &mut |e| {
            glue.warp_forward(
                ctx,
                e,
                n,
                &geom,
                DeformRows {
                    sample_time: &sample_time,
                    deform: &deform,
                    occlusion: true,
                },
                WarpOutput {
                    warped: &warped,
                    comp: &comp,
                },
            )
        },
    )?;
    b.case(
        "ndvg.identity_warp",
        size.clone(),
        n as u64,
        None,
        Some(nf * 9.0 * F),
        &mut |e| glue.identity_warp(ctx, e, n, &geom, &warped, &comp),
    )?;
    b.case(
        "ndvg.warp_backward",
        size.clone(),
        n as u64,
        None,
        Some(nf * 17.0 * F),
        &mut |e| {
            glue.warp_backward(
                ctx,
                e,
                n,
                DeformRows {
                    sample_time: &sample_time,
                    deform: &deform,
                    occlusion: true,
                },
                WarpGrads {
                    warped: &grad_warped,
                    comp: &comp_grad,
                    deform: &grad_deform,
                },
            )
        },
    )?;
    let bounds = Aabb {
        min: Vec3::splat(-1.0),
        max: Vec3::splat(1.0),
    };
    let occupied: Vec<bool> = noise(32 * 32 * 32, 30, 0.0, 1.0)
        .iter()
        .map(|&x| x < 0.5)
        .collect();
    let mask = OccupancyMask::from_host(ctx, [32; 3], bounds, &occupied)?;
    b.case(
        "ndvg.mask_canonical",
        format!("{size}, 32^3 mask"),
        n as u64,
        None,
        Some(nf * 5.0 * F),
        &mut |e| {
            glue.mask_canonical(
                ctx,
                e,
                n,
                CanonicalRegion {
                    bounds: &bounds,
                    mask: Some(&mask),
                },
                &warped,
                &comp,
            )
        },
    )?;
    b.case(
        "ndvg.view_dirs",
        size.clone(),
        n as u64,
        None,
        Some((nf * 4.0 + rays_f * 3.0) * F),
        &mut |e| glue.view_dirs(ctx, e, n, &sample_ray, &rays, &view_dir),
    )?;
    b.case(
        "ndvg.color_forward",
        size.clone(),
        n as u64,
        None,
        Some(nf * 6.0 * F),
        &mut |e| glue.color_forward(ctx, e, n, &comp),
    )?;
    b.case(
        "ndvg.color_backward",
        size.clone(),
        n as u64,
        None,
        Some(nf * 9.0 * F),
        &mut |e| glue.color_backward(ctx, e, n, &comp, &comp_grad, &grad_color_raw),
    )?;
    b.case(
        "ndvg.color_keep_flags",
        size.clone(),
        n as u64,
        None,
        Some(nf * 2.0 * F),
        &mut |e| glue.color_keep_flags(ctx, e, n, 0.5, &sample_out, &flags),
    )?;
    let packed_size = format!("{k} of {n} rows x 3");
    b.case(
        "ndvg.copy_columns",
        format!("{packed_size}, gathered"),
        k as u64,
        None,
        Some(kf * 7.0 * F),
        &mut |e| {
            glue.copy_columns(
                ctx,
                e,
                k,
                3,
                ColumnCopy::gathered(
                    &color_idx,
                    MatrixView::dense(&warped, 3),
                    MatrixView::dense(&packed, 3),
                ),
            )
        },
    )?;
    b.case(
        "ndvg.gather_rows",
        packed_size.clone(),
        k as u64,
        None,
        Some(kf * 7.0 * F),
        &mut |e| {
            glue.gather_rows(
                ctx,
                e,
                k,
                3,
                IndexedRows {
                    idx: &color_idx,
                    src: &grad_color_raw,
                    dst: &packed,
                },
            )
        },
    )?;
    b.case(
        "ndvg.scatter_add_rows",
        packed_size.clone(),
        k as u64,
        None,
        Some(kf * 10.0 * F),
        &mut |e| {
            glue.scatter_add_rows(
                ctx,
                e,
                k,
                3,
                IndexedRows {
                    idx: &color_idx,
                    src: &packed,
                    dst: &grad_warped,
                },
            )
        },
    )?;
    // Clears every sample's colour, then writes the packed rows'.
    b.case(
        "ndvg.scatter_color",
        packed_size,
        n as u64,
        None,
        Some((nf * 3.0 + kf * 7.0) * F),
        &mut |e| {
            glue.scatter_color(
                ctx,
                e,
                n,
                k,
                IndexedRows {
                    idx: &color_idx,
                    src: &raw_k,
                    dst: &comp,
                },
            )
        },
    )?;

    // Compositing: contiguous segments of `samples_per_ray` samples, distances increasing.
    let segments: Vec<u32> = (0..n_rays)
        .flat_map(|r| [r * samples_per_ray, (r + 1) * samples_per_ray])
        .collect();
    let segments = GpuTensor::from_slice(ctx, "segments", &segments)?;
    let ray_out = zeros("ray output", n_rays as usize * RAY_OUT as usize)?;
    let ray_grad = filled(
        "ray grad",
        n_rays as usize * RAY_GRAD as usize,
        31,
        -1.0,
        1.0,
    )?;
    let compositor = Compositor::new(ctx)?;
    let settings = CompositeSettings {
        shift: -4.0,
        interval: 0.5,
        bg: 1.0,
        far: 6.0,
        t_stop: 0.0,
    };
    let input = CompositeInput {
        settings: &settings,
        n_rays,
        n_samples: n,
        samples: &comp,
        segments: &segments,
    };
    let out = Composited {
        samples: &sample_out,
        rays: &ray_out,
    };
    let comp_size = format!("{n_rays} rays x {samples_per_ray} samples");
    let per_ray = rays_f * (2 + RAY_OUT) as f64 * F;
    b.case(
        "composite.forward",
        comp_size.clone(),
        n as u64,
        None,
        Some(nf * (SAMPLE_IN + SAMPLE_OUT) as f64 * F + per_ray),
        &mut |e| compositor.forward(ctx, e, input, out),
    )?;
    let sample_grad = zeros("sample grad", n as usize * SAMPLE_GRAD as usize)?;
    b.case(
        "composite.backward",
        comp_size,
        n as u64,
        None,
        Some(
            nf * (SAMPLE_IN + SAMPLE_OUT + SAMPLE_GRAD) as f64 * F
                + per_ray
                + rays_f * RAY_GRAD as f64 * F,
        ),
        &mut |e| {
            let grads = CompositeGrads {
                rays: &ray_grad,
                weights: None,
                samples: &sample_grad,
            };
            compositor.backward(ctx, e, input, out, grads)
        },
    )?;

    // Losses.
    let losses = Losses::new(ctx)?;
    let scope = LossScope {
        rays: n_rays,
        canonical_rays: n_rays / 50,
    };
    let target = filled(
        "ray targets",
        n_rays as usize * RAY_TARGET as usize,
        32,
        0.0,
        1.0,
    )?;
    let ray_loss = zeros("ray loss", n_rays as usize * RAY_LOSS as usize)?;
    b.case(
        "losses.ray_losses",
        format!("{n_rays} rays"),
        n_rays as u64,
        None,
        Some(rays_f * (RAY_OUT + RAY_TARGET + RAY_GRAD + RAY_LOSS) as f64 * F),
        &mut |e| {
            losses.ray_losses(
                ctx,
                e,
                n_rays,
                &scope,
                RayLossWeights {
                    background: 0.001,
                    alpha: 0.0,
                },
                RayLossBuffers {
                    ray_out: &ray_out,
                    target: &target,
                    ray_grad: &ray_grad,
                    ray_loss: &ray_loss,
                },
            )
        },
    )?;
    let reg_loss = zeros("regulariser loss", n as usize)?;
    b.case(
        "losses.deform_reg_backward",
        size.clone(),
        n as u64,
        None,
        Some(nf * 14.0 * F),
        &mut |e| {
            losses.deform_regularizers(
                ctx,
                e,
                n,
                &scope,
                DeformRegTerms {
                    slots_per_ray: samples_per_ray,
                    norm_weight: 1.0,
                    canonical_weight: 0.01,
                },
                DeformRegBuffers {
                    sample_time: &sample_time,
                    deform: &deform,
                    grad_deform: &grad_deform,
                    reg_loss: &reg_loss,
                },
            )
        },
    )?;
    let ptc_loss = zeros("point-colour loss", n as usize)?;
    b.case(
        "losses.ptc_backward",
        size,
        n as u64,
        None,
        Some(nf * 17.0 * F),
        &mut |e| {
            losses.ptc_backward(
                ctx,
                e,
                n,
                &scope,
                PtcTerm {
                    weight: 0.01,
                    threshold: 0.5,
                },
                PtcBuffers {
                    sample_ray: &sample_ray,
                    target: &target,
                    comp: &comp,
                    sample_out: &sample_out,
                    comp_grad: &comp_grad,
                    loss: &ptc_loss,
                },
            )
        },
    )?;
    // The colour branch's count kept on the device: clamped, flagged and turned into the
    // dispatch records of its consumers, then (a logging step) tallied.
    let counter = RowCounter::new(ctx)?;
    let raw_count = GpuTensor::from_slice(ctx, "raw count", &[k])?;
    let device_rows =
        DeviceRows::new(ctx, "coloured samples", n, &[Glue::ROWS_PER_GROUP, 16, 256])?;
    let tally = zeros("tally", 1)?;
    b.case(
        "counts.row_args",
        "1 count, 3 records".into(),
        1,
        None,
        Some(13.0 * F),
        &mut |e| {
            counter.record(ctx, e, &raw_count, &device_rows)?;
            counter.add_count(ctx, e, &device_rows, &tally, 0)
        },
    )?;

    // A logging step's totals: every share summed on the device.
    let totals = zeros("loss totals", 5)?;
    b.case(
        "losses.sum_columns",
        format!("{n_rays} rays x 3, 2 x {n} samples"),
        (3 * n_rays + 2 * n) as u64,
        None,
        Some((rays_f * 3.0 + nf * 2.0) * F),
        &mut |e| {
            losses.sum_columns(
                ctx,
                e,
                n_rays,
                RAY_LOSS,
                &ray_loss,
                TotalsSlot {
                    totals: &totals,
                    slot: 0,
                },
            )?;
            losses.sum_columns(
                ctx,
                e,
                n,
                1,
                &reg_loss,
                TotalsSlot {
                    totals: &totals,
                    slot: 3,
                },
            )?;
            losses.sum_columns(
                ctx,
                e,
                n,
                1,
                &ptc_loss,
                TotalsSlot {
                    totals: &totals,
                    slot: 4,
                },
            )
        },
    )?;
    Ok(())
}

/// One step's ray sampling: `n_rays` rays from a camera 4 units from a box of side 3, with
/// the step distance that leaves about `samples_per_ray` samples of each ray inside it.
fn sampling(b: &mut Bench, ctx: &GpuContext, n_rays: u32, samples_per_ray: u32) -> Result<()> {
    let side = 256u32;
    let camera = Camera::look_at(
        Vec3::new(0.0, 0.0, 4.0),
        Vec3::ZERO,
        Vec3::Y,
        side,
        side,
        side as f32 * 1.2,
    );
    let cameras = upload_cameras(ctx, &[camera])?;
    let bounds = Aabb {
        min: Vec3::splat(-1.5),
        max: Vec3::splat(1.5),
    };
    let (near, far) = (2.0f32, 6.0f32);
    let step_dist = 3.0 / samples_per_ray as f32;
    let steps_per_ray = ((far - near) / step_dist).ceil() as u32;
    let settings = SampleSettings {
        bounds,
        near,
        far,
        step_dist,
        steps_per_ray,
        jitter_seed: Some(7),
    };
    // Rays spread over the image (every pixel where there are more rays than pixels).
    let pixels = side * side;
    let requests: Vec<[u32; 2]> = (0..n_rays)
        .map(|r| {
            [
                0,
                (r as u64 * pixels as u64 / n_rays.max(1) as u64) as u32 % pixels,
            ]
        })
        .collect();
    let sampler = RaySampler::new(ctx)?;
    let mut batch = SampleBatch::new(ctx, n_rays, steps_per_ray)?;
    let candidates = n_rays as u64 * steps_per_ray as u64;
    // Per candidate: its flag written and scanned (flag, prefix and block sums read and
    // written: about 5 words); per survivor: index, ray id, position and distance, segment.
    let survivors_guess = n_rays as f64 * samples_per_ray as f64;
    let bytes = candidates as f64 * 5.0 * F
        + survivors_guess * 7.0 * F
        + n_rays as f64 * (2 + RAY_FLOATS) as f64 * F;
    b.case(
        "rays.sample",
        format!("{n_rays} rays x {steps_per_ray} candidates"),
        candidates,
        None,
        Some(bytes),
        &mut |_| sampler.sample(ctx, &mut batch, &cameras, &requests, &settings, None),
    )?;
    if batch.n_rays > 0 {
        println!(
            "    (kept {:.1}% of the candidates: {} samples)",
            100.0 * batch.kept_fraction(),
            batch.n_samples
        );
    }
    Ok(())
}
