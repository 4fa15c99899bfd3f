//! `ndvg-train bench kernels`: every kernel at NDVG's real sizes (or a fraction of them),
//! timed with GPU timestamps, reported as time, items/s and GFLOP/s or GB/s.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use ndvg_core::gpu::GpuContext;
use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::kernels::{Adam, AdamHyper, DenseGrid, GridOps, GridSample, InputEncoding, MatrixView, Mlp, MlpOptions, PositionalEncoding, Scan, TotalVariation};
use ndvg_core::GpuTensor;
use serde::Serialize;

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

#[derive(Serialize)]
struct CaseResult {
    kernel: String,
    size: String,
    items: u64,
    gpu_ms: f64,
    items_per_s: f64,
    gflops: Option<f64>,
    gbytes_per_s: Option<f64>,
}

#[derive(Serialize)]
struct Report {
    adapter: String,
    backend: String,
    device_type: String,
    timer: &'static str,
    shrink: u32,
    cases: Vec<CaseResult>,
}

/// Deterministic noise without pulling a RNG crate into the binary.
fn noise(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            lo + (hi - lo) * ((s >> 40) as f32 / (1u64 << 24) as f32)
        })
        .collect()
}

struct Bench<'a> {
    ctx: &'a GpuContext,
    reps: u32,
    only: Option<String>,
    results: Vec<CaseResult>,
}

impl Bench<'_> {
    /// Runs `record` once to warm up (pipeline compilation), then `reps` times timed; the
    /// case's time is the sum of its dispatches' GPU timestamps (wall time without them).
    fn case(&mut self, kernel: &str, size: String, items: u64, flops: Option<f64>, bytes: Option<f64>, record: &mut dyn FnMut(&mut wgpu::CommandEncoder) -> ndvg_core::Result<()>) -> Result<()> {
        if self.only.as_deref().is_some_and(|o| !kernel.contains(o)) {
            return Ok(());
        }
        let ctx = self.ctx;
        let mut once = |profile: bool| -> Result<f64> {
            if profile {
                ctx.begin_profiling(256);
            }
            let start = Instant::now();
            let mut enc = ctx.encoder(kernel);
            record(&mut enc).with_context(|| format!("recording {kernel}"))?;
            ctx.submit(kernel, enc)?;
            ctx.wait()?;
            let wall = start.elapsed().as_secs_f64();
            let timings = if profile { ctx.end_profiling()? } else { Vec::new() };
            Ok(if timings.is_empty() { wall } else { timings.iter().map(|t| t.nanos).sum::<f64>() * 1e-9 })
        };
        once(false)?;
        let mut times: Vec<f64> = (0..self.reps.max(1)).map(|_| once(true)).collect::<Result<_>>()?;
        times.sort_by(f64::total_cmp);
        let t = times[times.len() / 2];
        let r = CaseResult { kernel: kernel.to_string(), size, items, gpu_ms: t * 1e3, items_per_s: items as f64 / t, gflops: flops.map(|f| f / t * 1e-9), gbytes_per_s: bytes.map(|b| b / t * 1e-9) };
        let rate = match (r.gflops, r.gbytes_per_s) {
            (Some(g), _) => format!("{g:8.2} GFLOP/s"),
            (_, Some(b)) => format!("{b:8.2} GB/s"),
            _ => String::new(),
        };
        println!("{:<28} {:<26} {:>10.3} ms {:>12.3e} items/s {rate}", r.kernel, r.size, r.gpu_ms, r.items_per_s);
        self.results.push(r);
        Ok(())
    }
}

/// Rows of `width` floats per dispatch so one buffer fits a storage binding (at most 2^18).
fn rows_per_binding(ctx: &GpuContext, width: u32, rows: u32) -> u32 {
    ((ctx.max_binding_bytes() / (width as u64 * 4)) as u32).min(1 << 18).min(rows).max(1)
}

pub fn run_kernels(args: &KernelBenchArgs, gpu: &ndvg_core::gpu::GpuOptions) -> Result<()> {
    let ctx = GpuContext::new(gpu.clone())?;
    let s = args.shrink.max(1);
    let timer = if ctx.has_timestamps() { "gpu-timestamps" } else { "wall-clock" };
    println!("adapter: {} ({:?}, {:?}); timer: {timer}; sizes / {s}", ctx.adapter_name(), ctx.adapter_info.device_type, ctx.adapter_info.backend);
    let mut b = Bench { ctx: &ctx, reps: args.reps, only: args.only.clone(), results: Vec::new() };

    // Sizes from the reference schedule: 8192 rays x ~128 samples = 2^20 samples per step,
    // a 190^3 x 4 deformation grid, a 160^3 x 12 feature grid.
    let n_samples = (1u32 << 20) / s;
    let scale_res = |r: u32| ((r as f64 / (s as f64).cbrt()).round() as u32).max(4);
    let (deform_res, feat_res) = (scale_res(190), scale_res(160));

    // Grid sampling.
    let gs = GridSample::new(&ctx)?;
    let lo = [-1.0f32; 3];
    let hi = [1.0f32; 3];
    let points = GpuTensor::from_slice(&ctx, "points", &noise(n_samples as usize * 3, 1, -1.0, 1.0))?;
    for (channels, res, label) in [(4u32, deform_res, "deformation"), (12, feat_res, "feature")] {
        let nvox = (res as usize).pow(3);
        let grid = DenseGrid::from_data(&ctx, label, channels, [res; 3], lo, hi, Some(&noise(nvox * channels as usize, 2, -1.0, 1.0)), None)?;
        let grad = grid.zeros_like(&ctx, "grad")?;
        let values = GpuTensor::empty(&ctx, "values", n_samples as usize * channels as usize)?;
        let gv = GpuTensor::from_slice(&ctx, "grad values", &noise(n_samples as usize * channels as usize, 3, -1.0, 1.0))?;
        let gp = GpuTensor::empty(&ctx, "grad points", n_samples as usize * 3)?;
        let size = format!("{n_samples} pts, {res}^3x{channels}");
        // Per point: 3 coords, 8 corners x C gathered, C written (gathers mostly hit cache).
        let bytes = n_samples as f64 * 4.0 * (3.0 + 9.0 * channels as f64);
        b.case("grid_sample.forward", size.clone(), n_samples as u64, None, Some(bytes), &mut |e| {
            gs.forward(&ctx, e, &grid, MatrixView::dense(&points, 3), n_samples, MatrixView::dense(&values, channels))
        })?;
        b.case("grid_sample.backward", size, n_samples as u64, None, Some(bytes * 2.0), &mut |e| {
            gs.backward(&ctx, e, &grid, MatrixView::dense(&points, 3), n_samples, MatrixView::dense(&gv, channels), &grad, Some(&gp))
        })?;
    }

    // The backward of the positional encoding of positions (33 -> 3), in row chunks that fit
    // one binding (the forward is fused into the MLPs' input loads).
    let pe = PositionalEncoding::new(&ctx)?;
    let pe_chunk = rows_per_binding(&ctx, 33, n_samples);
    let pe_chunks = n_samples.div_ceil(pe_chunk);
    let enc_out = GpuTensor::from_slice(&ctx, "pe grad out", &noise(pe_chunk as usize * 33, 3, -1.0, 1.0))?;
    let pe_bytes = n_samples as f64 * 4.0 * 36.0;
    let gpe = GpuTensor::empty(&ctx, "pe grad", n_samples as usize * 3)?;
    b.case("encoding.backward", format!("{n_samples} x 33 -> 3"), n_samples as u64, None, Some(pe_bytes), &mut |e| {
        for c in 0..pe_chunks {
            let n = pe_chunk.min(n_samples - c * pe_chunk);
            pe.backward(&ctx, e, n, 3, 5, MatrixView::dense(&points, 3), MatrixView::dense(&enc_out, 33), MatrixView::dense(&gpe, 3), false)?;
        }
        Ok(())
    })?;
    drop((enc_out, gpe));

    // MLPs as a step runs them: raw rows encoded as they load, the input gradient of the
    // columns that lead to a parameter. All samples go through the deformation net; a
    // quarter reach the colour net.
    let nets = [(MlpShape::DEFORMATION, InputEncoding::DEFORMATION, 44, n_samples, "88-64-64-64-4"), (MlpShape::COLOR, InputEncoding::COLOR, 45, n_samples / 4, "72-128-128-3")];
    for (shape, encoding, grad_cols, rows, label) in nets {
        let mlp = Mlp::with_options(&ctx, shape, MlpOptions { encoding: Some(encoding), ..Default::default() })?.with_input_grad_columns(grad_cols)?;
        let (raw_w, grad_w) = (encoding.raw_width() as u32, grad_cols.div_ceil(4) as u32 * 4);
        // Rows per dispatch so every buffer fits one storage binding.
        let chunk = rows_per_binding(&ctx, grad_w, rows);
        let params = GpuTensor::from_slice(&ctx, "params", &noise(shape.n_params(), 4, -0.1, 0.1))?;
        let gparams = GpuTensor::zeros(&ctx, "grad params", shape.n_params())?;
        let input = GpuTensor::from_slice(&ctx, "input", &noise(chunk as usize * raw_w as usize, 5, -1.0, 1.0))?;
        let output = GpuTensor::empty(&ctx, "output", chunk as usize * shape.out_dim)?;
        let ginput = GpuTensor::empty(&ctx, "grad input", chunk as usize * grad_w as usize)?;
        let ws = mlp.workspace(&ctx)?;
        let n_chunks = rows.div_ceil(chunk);
        let flops = rows as f64 * shape.flops_forward() as f64;
        let size = format!("{rows} rows, {label} from {raw_w} raw columns, {:?} kernels", mlp.kernels);
        b.case(&format!("mlp.forward {label}"), size.clone(), rows as u64, Some(flops), None, &mut |e| {
            for c in 0..n_chunks {
                let n = chunk.min(rows - c * chunk);
                mlp.forward(&ctx, e, &params, n, MatrixView::dense(&input, raw_w), MatrixView::dense(&output, shape.out_dim as u32))?;
            }
            Ok(())
        })?;
        // Backward: recomputed forward + input gradient + weight gradient = 3x the forward FLOPs.
        b.case(&format!("mlp.backward {label}"), size, rows as u64, Some(3.0 * flops), None, &mut |e| {
            for c in 0..n_chunks {
                let n = chunk.min(rows - c * chunk);
                mlp.backward(&ctx, e, &params, n, MatrixView::dense(&input, raw_w), MatrixView::dense(&output, shape.out_dim as u32), Some(MatrixView::dense(&ginput, grad_w)), &gparams, &ws)?;
            }
            Ok(())
        })?;
    }

    // Grid-sized kernels on the deformation grid.
    let nvox = (deform_res as usize).pow(3);
    let grid = DenseGrid::from_data(&ctx, "deformation grid", 4, [deform_res; 3], lo, hi, Some(&noise(nvox * 4, 6, -1.0, 1.0)), None)?;
    let grad = DenseGrid::from_data(&ctx, "grad", 4, [deform_res; 3], lo, hi, Some(&noise(nvox * 4, 7, -1.0, 1.0)), None)?;
    let m = grid.zeros_like(&ctx, "m")?;
    let v = grid.zeros_like(&ctx, "v")?;
    let adam = Adam::new(&ctx)?;
    let n = grid.len();
    let size = format!("{deform_res}^3x4 = {n}");
    let h = AdamHyper { lr: 0.1, beta1: 0.9, beta2: 0.99, eps: 1e-8, skip_zero_grad: true };
    b.case("adam.step", size.clone(), n as u64, None, Some(n as f64 * 28.0), &mut |e| {
        for (((p, g), m), v) in grid.chunks.iter().zip(&grad.chunks).zip(&m.chunks).zip(&v.chunks) {
            adam.step(&ctx, e, &h, 1, &p.data, &g.data, &m.data, &v.data)?;
        }
        Ok(())
    })?;
    let tv = TotalVariation::new(&ctx)?;
    b.case("total_variation.add_grad", size.clone(), n as u64, None, Some(n as f64 * 8.0), &mut |e| tv.add_grad(&ctx, e, &grid, &grad, 1.0))?;

    let ops = GridOps::new(&ctx)?;
    let half = DenseGrid::from_data(&ctx, "half", 4, [deform_res / 2; 3], lo, hi, Some(&noise((deform_res as usize / 2).pow(3) * 4, 8, -1.0, 1.0)), None)?;
    let upsampled = DenseGrid::zeros(&ctx, "upsampled", 4, [deform_res; 3], lo, hi)?;
    b.case("grid_ops.resample", format!("{}^3 -> {deform_res}^3 x4", deform_res / 2), n as u64, None, Some(n as f64 * 4.0 * 9.0), &mut |e| ops.resample_into(&ctx, e, &half, &upsampled))?;
    b.case("grid_ops.max_pool3", size.clone(), n as u64, None, Some(n as f64 * 4.0 * 28.0), &mut |e| ops.max_pool3_into(&ctx, e, &grid, &upsampled))?;
    drop(upsampled);
    drop((grid, grad, m, v, half));

    // Compaction of 4x the per-step samples (the candidate samples before filtering).
    let scan = Scan::new(&ctx)?;
    let n_flags = 4 * n_samples;
    let flags: Vec<u32> = noise(n_flags as usize, 9, 0.0, 1.0).iter().map(|&x| (x < 0.3) as u32).collect();
    let flags = GpuTensor::from_slice(&ctx, "flags", &flags)?;
    let prefix = GpuTensor::empty(&ctx, "prefix", n_flags as usize)?;
    let indices = GpuTensor::empty(&ctx, "indices", n_flags as usize)?;
    let count = GpuTensor::empty(&ctx, "count", 1)?;
    b.case("scan.compact", format!("{n_flags} flags, 30% kept"), n_flags as u64, None, Some(n_flags as f64 * 20.0), &mut |e| scan.compact(&ctx, e, &flags, n_flags, &prefix, &indices, &count))?;

    if let Some(path) = &args.json {
        let report = Report {
            adapter: ctx.adapter_name().to_string(),
            backend: format!("{:?}", ctx.adapter_info.backend),
            device_type: format!("{:?}", ctx.adapter_info.device_type),
            timer,
            shrink: s,
            cases: b.results,
        };
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
