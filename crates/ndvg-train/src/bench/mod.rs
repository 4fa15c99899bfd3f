//! `ndvg-train bench kernels`: every kernel a training step dispatches, at NDVG's real sizes
//! (or a fraction of them), timed with GPU timestamps, reported as time, items/s and GFLOP/s
//! or GB/s, as a share of the adapter's peak where the adapter is known. A case that
//! dispatches several kernels (the MLP backward's transposes and slot reduction, the scan's
//! passes) lists each one's time under it. The step's sampling, glue, compositing and loss
//! kernels are in [`crate::bench_step`].

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use ndvg_core::data::Aabb;
use ndvg_core::gpu::{GpuContext, KernelTiming};
use ndvg_core::kernels::encoding::{EncodingGrads, EncodingShape};
use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::kernels::{
    Adam, AdamGroup, AdamHyper, Compaction, DenseGrid, GridGrads, GridOps, GridSample,
    InputEncoding, MatrixView, Mlp, MlpGrads, MlpOptions, PositionalEncoding, Scan, TotalVariation,
};
use ndvg_core::GpuTensor;
use serde::Serialize;

mod harness;

pub use harness::adapter_peak;
use harness::Report;
pub(crate) use harness::{noise, ray_points, Bench};

#[derive(clap::Args)]
pub struct KernelBenchArgs {
    /// Write the results as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Divide every problem size by this factor (sizes are NDVG's at 1; software adapters
    /// such as lavapipe take minutes there). Throughput figures stay comparable.
    #[arg(long, default_value_t = 1)]
    shrink: u32,
    /// Timed repetitions per kernel (the median is reported).
    #[arg(long, default_value_t = 3)]
    reps: u32,
    /// Run only the kernels whose name contains this text (e.g. `mlp`, `grid_sample`).
    #[arg(long)]
    only: Option<String>,
}

/// Rows of `width` floats per dispatch so one buffer fits a storage binding (at most 2^18).
fn rows_per_binding(ctx: &GpuContext, width: u32, rows: u32) -> u32 {
    ((ctx.max_binding_bytes() / (width as u64 * 4)) as u32)
        .min(1 << 18)
        .min(rows)
        .max(1)
}

pub fn run_kernels(args: &KernelBenchArgs, gpu: &ndvg_core::gpu::GpuOptions) -> Result<()> {
    let ctx = GpuContext::new(gpu.clone())?;
    let s = args.shrink.max(1);
    let timer = if ctx.has_timestamps() {
        "gpu-timestamps"
    } else {
        "wall-clock"
    };
    println!(
        "adapter: {} ({:?}, {:?}); timer: {timer}; sizes / {s}",
        ctx.adapter_name(),
        ctx.adapter_info.device_type,
        ctx.adapter_info.backend
    );
    let peak = adapter_peak(ctx.adapter_name());
    match &peak {
        Some(p) => println!(
            "peak: {:.0} GFLOP/s, {} ({})",
            p.gflops,
            p.gbytes_per_s
                .map_or("memory bandwidth unknown".to_string(), |b| format!(
                    "{b:.0} GB/s"
                )),
            p.source
        ),
        None => println!("peak: unknown for this adapter (no share of peak is given)"),
    }
    let mut b = Bench {
        ctx: &ctx,
        reps: args.reps,
        only: args.only.clone(),
        peak: peak.clone(),
        results: Vec::new(),
    };

    // Sizes from the reference schedule: 8192 rays x ~128 samples = 2^20 samples per step,
    // a 190^3 x 4 deformation grid, a 160^3 x 12 feature grid.
    let n_samples = (1u32 << 20) / s;
    let scale_res = |r: u32| ((r as f64 / (s as f64).cbrt()).round() as u32).max(4);
    let (deform_res, feat_res) = (scale_res(190), scale_res(160));

    // Grid sampling.
    let gs = GridSample::new(&ctx)?;
    let bounds = Aabb::new([-1.0; 3], [1.0; 3]);
    // The deformation and feature grids, and the density and (coarse, or view-independent)
    // colour grids, whose chunks are read with scalar loads.
    for (channels, res, label) in [
        (4u32, deform_res, "deformation"),
        (12, feat_res, "feature"),
        (1, feat_res, "density"),
        (3, feat_res, "colour"),
    ] {
        let points =
            GpuTensor::from_slice(&ctx, "points", &ray_points(n_samples as usize, 128, res, 1))?;
        let nvox = (res as usize).pow(3);
        let grid = DenseGrid::from_data(
            &ctx,
            label,
            channels,
            [res; 3],
            bounds,
            Some(&noise(nvox * channels as usize, 2, -1.0, 1.0)),
            None,
        )?;
        let grad = grid.zeros_like(&ctx, "grad")?;
        let values = GpuTensor::empty(&ctx, "values", n_samples as usize * channels as usize)?;
        let gv = GpuTensor::from_slice(
            &ctx,
            "grad values",
            &noise(n_samples as usize * channels as usize, 3, -1.0, 1.0),
        )?;
        let gp = GpuTensor::empty(&ctx, "grad points", n_samples as usize * 3)?;
        let size = format!("{n_samples} pts along rays, {res}^3x{channels}");
        // Per point: 3 coords, 8 corners x C gathered, C written (gathers mostly hit cache).
        let bytes = n_samples as f64 * 4.0 * (3.0 + 9.0 * channels as f64);
        b.case(
            "grid_sample.forward",
            size.clone(),
            n_samples as u64,
            None,
            Some(bytes),
            &mut |e| {
                gs.forward(
                    &ctx,
                    e,
                    &grid,
                    MatrixView::dense(&points, 3),
                    n_samples,
                    MatrixView::dense(&values, channels),
                )
            },
        )?;
        b.case(
            "grid_sample.backward",
            size,
            n_samples as u64,
            None,
            Some(bytes * 2.0),
            &mut |e| {
                gs.backward(
                    &ctx,
                    e,
                    &grid,
                    MatrixView::dense(&points, 3),
                    n_samples,
                    GridGrads {
                        values: MatrixView::dense(&gv, channels),
                        grid: &grad,
                        points: Some(&gp),
                    },
                )
            },
        )?;
    }

    // The backward of the positional encoding of positions (33 -> 3), in row chunks that fit
    // one binding (the forward is fused into the MLPs' input loads).
    let points =
        GpuTensor::from_slice(&ctx, "points", &noise(n_samples as usize * 3, 1, -1.0, 1.0))?;
    let pe = PositionalEncoding::new(&ctx)?;
    let pe_chunk = rows_per_binding(&ctx, 33, n_samples);
    let pe_chunks = n_samples.div_ceil(pe_chunk);
    let enc_out = GpuTensor::from_slice(
        &ctx,
        "pe grad out",
        &noise(pe_chunk as usize * 33, 3, -1.0, 1.0),
    )?;
    let pe_bytes = n_samples as f64 * 4.0 * 36.0;
    let gpe = GpuTensor::empty(&ctx, "pe grad", n_samples as usize * 3)?;
    b.case(
        "encoding.backward",
        format!("{n_samples} x 33 -> 3"),
        n_samples as u64,
        None,
        Some(pe_bytes),
        &mut |e| {
            for c in 0..pe_chunks {
                let n = pe_chunk.min(n_samples - c * pe_chunk);
                let shape = EncodingShape {
                    dims: 3,
                    n_freqs: 5,
                };
                let grads = EncodingGrads {
                    output: MatrixView::dense(&enc_out, 33),
                    input: MatrixView::dense(&gpe, 3),
                    accumulate: false,
                };
                pe.backward(&ctx, e, n, shape, MatrixView::dense(&points, 3), grads)?;
            }
            Ok(())
        },
    )?;
    drop((enc_out, gpe));

    // MLPs as a step runs them: raw rows encoded as they load, the input gradient of the
    // columns that lead to a parameter. All samples go through the deformation net; a
    // quarter reach the colour net.
    let nets = [
        (
            MlpShape::DEFORMATION,
            InputEncoding::DEFORMATION,
            44,
            n_samples,
            "88-64-64-64-4",
        ),
        (
            MlpShape::COLOR,
            InputEncoding::COLOR,
            45,
            n_samples / 4,
            "72-128-128-3",
        ),
    ];
    for (shape, encoding, grad_cols, rows, label) in nets {
        let mlp = Mlp::with_options(
            &ctx,
            shape,
            MlpOptions {
                encoding: Some(encoding),
                ..Default::default()
            },
        )?
        .with_input_grad_columns(grad_cols)?;
        let (raw_w, grad_w) = (
            encoding.raw_width() as u32,
            grad_cols.div_ceil(4) as u32 * 4,
        );
        // Rows per dispatch so every buffer fits one storage binding.
        let chunk = rows_per_binding(&ctx, grad_w, rows);
        let params = GpuTensor::from_slice(&ctx, "params", &noise(shape.n_params(), 4, -0.1, 0.1))?;
        let gparams = GpuTensor::zeros(&ctx, "grad params", shape.n_params())?;
        let input = GpuTensor::from_slice(
            &ctx,
            "input",
            &noise(chunk as usize * raw_w as usize, 5, -1.0, 1.0),
        )?;
        let output = GpuTensor::empty(&ctx, "output", chunk as usize * shape.out_dim)?;
        let ginput = GpuTensor::empty(&ctx, "grad input", chunk as usize * grad_w as usize)?;
        let ws = mlp.workspace(&ctx)?;
        let n_chunks = rows.div_ceil(chunk);
        let flops = rows as f64 * shape.flops_forward() as f64;
        let size = format!(
            "{rows} rows, {label} from {raw_w} raw columns, {:?} kernels",
            mlp.kernels
        );
        b.case(
            &format!("mlp.forward {label}"),
            size.clone(),
            rows as u64,
            Some(flops),
            None,
            &mut |e| {
                for c in 0..n_chunks {
                    let n = chunk.min(rows - c * chunk);
                    mlp.forward(
                        &ctx,
                        e,
                        &params,
                        n,
                        MatrixView::dense(&input, raw_w),
                        MatrixView::dense(&output, shape.out_dim as u32),
                    )?;
                }
                Ok(())
            },
        )?;
        // Backward: recomputed forward + input gradient + weight gradient = 3x the forward FLOPs.
        b.case(
            &format!("mlp.backward {label}"),
            size,
            rows as u64,
            Some(3.0 * flops),
            None,
            &mut |e| {
                for c in 0..n_chunks {
                    let n = chunk.min(rows - c * chunk);
                    mlp.backward(
                        &ctx,
                        e,
                        &params,
                        n,
                        MatrixView::dense(&input, raw_w),
                        MlpGrads {
                            output: MatrixView::dense(&output, shape.out_dim as u32),
                            input: Some(MatrixView::dense(&ginput, grad_w)),
                            params: &gparams,
                            workspace: &ws,
                        },
                    )?;
                }
                Ok(())
            },
        )?;
    }

    // Grid-sized kernels on the deformation grid.
    let nvox = (deform_res as usize).pow(3);
    let grid = DenseGrid::from_data(
        &ctx,
        "deformation grid",
        4,
        [deform_res; 3],
        bounds,
        Some(&noise(nvox * 4, 6, -1.0, 1.0)),
        None,
    )?;
    let grad = DenseGrid::from_data(
        &ctx,
        "grad",
        4,
        [deform_res; 3],
        bounds,
        Some(&noise(nvox * 4, 7, -1.0, 1.0)),
        None,
    )?;
    let m = grid.zeros_like(&ctx, "m")?;
    let v = grid.zeros_like(&ctx, "v")?;
    let adam = Adam::new(&ctx)?;
    let n = grid.len();
    let size = format!("{deform_res}^3x4 = {n}");
    let h = AdamHyper {
        lr: 0.1,
        beta1: 0.9,
        beta2: 0.99,
        eps: 1e-8,
        skip_zero_grad: true,
    };
    b.case(
        "adam.step",
        size.clone(),
        n as u64,
        None,
        Some(n as f64 * 28.0),
        &mut |e| {
            for (((p, g), m), v) in grid
                .chunks
                .iter()
                .zip(&grad.chunks)
                .zip(&m.chunks)
                .zip(&v.chunks)
            {
                adam.step(
                    &ctx,
                    e,
                    &h,
                    1,
                    AdamGroup::new(&p.data, &g.data, &m.data, &v.data),
                )?;
            }
            Ok(())
        },
    )?;
    // The optimiser's guard: every gradient checked for NaN and infinities, then tallied.
    let guard = GpuTensor::zeros(&ctx, "guard", 2)?;
    let totals = GpuTensor::zeros(&ctx, "guard totals", 2)?;
    b.case(
        "adam.check_finite",
        size.clone(),
        n as u64,
        None,
        Some(n as f64 * 4.0),
        &mut |e| {
            for g in &grad.chunks {
                adam.check_finite(&ctx, e, &g.data, &guard, 0)?;
            }
            adam.tally(&ctx, e, &guard, &totals, 1)
        },
    )?;
    let tv = TotalVariation::new(&ctx)?;
    b.case(
        "total_variation.add_grad",
        size.clone(),
        n as u64,
        None,
        Some(n as f64 * 8.0),
        &mut |e| tv.add_grad(&ctx, e, &grid, &grad, 1.0),
    )?;

    let ops = GridOps::new(&ctx)?;
    let half = DenseGrid::from_data(
        &ctx,
        "half",
        4,
        [deform_res / 2; 3],
        bounds,
        Some(&noise((deform_res as usize / 2).pow(3) * 4, 8, -1.0, 1.0)),
        None,
    )?;
    let upsampled = DenseGrid::zeros(&ctx, "upsampled", 4, [deform_res; 3], bounds)?;
    b.case(
        "grid_ops.resample",
        format!("{}^3 -> {deform_res}^3 x4", deform_res / 2),
        n as u64,
        None,
        Some(n as f64 * 4.0 * 9.0),
        &mut |e| ops.resample_into(&ctx, e, &half, &upsampled),
    )?;
    b.case(
        "grid_ops.max_pool3",
        size.clone(),
        n as u64,
        None,
        Some(n as f64 * 4.0 * 28.0),
        &mut |e| ops.max_pool3_into(&ctx, e, &grid, &upsampled),
    )?;
    drop(upsampled);
    drop((grid, grad, m, v, half));

    // Compaction of 4x the per-step samples (the candidate samples before filtering).
    let scan = Scan::new(&ctx)?;
    let n_flags = 4 * n_samples;
    let flags: Vec<u32> = noise(n_flags as usize, 9, 0.0, 1.0)
        .iter()
        .map(|&x| (x < 0.3) as u32)
        .collect();
    let flags = GpuTensor::from_slice(&ctx, "flags", &flags)?;
    let prefix = GpuTensor::empty(&ctx, "prefix", n_flags as usize)?;
    let indices = GpuTensor::empty(&ctx, "indices", n_flags as usize)?;
    let count = GpuTensor::empty(&ctx, "count", 1)?;
    b.case(
        "scan.compact",
        format!("{n_flags} flags, 30% kept"),
        n_flags as u64,
        None,
        Some(n_flags as f64 * 20.0),
        &mut |e| {
            scan.compact(
                &ctx,
                e,
                n_flags,
                Compaction {
                    flags: &flags,
                    prefix: &prefix,
                    indices: &indices,
                    count: &count,
                },
            )
        },
    )?;
    drop((flags, prefix, indices, count));

    // The rest of a step: ray sampling, the glue between the modules, compositing, losses
    // and the optimiser's guard, over a step's 8192 rays of 128 samples (divided likewise).
    crate::bench_step::run(&mut b, &ctx, (8192 / s).max(1), 128)?;

    if let Some(path) = &args.json {
        let report = Report {
            adapter: ctx.adapter_name().to_string(),
            backend: format!("{:?}", ctx.adapter_info.backend),
            device_type: format!("{:?}", ctx.adapter_info.device_type),
            timer,
            shrink: s,
            peak,
            cases: b.results,
        };
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
