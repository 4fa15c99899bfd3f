//! `ndvg-train bench train`: one training step of each stage, timed per module of the model
//! from GPU timestamps (a table like the paper's Table 2), with the host's per-step counts.
//!
//! It trains the coarse stage of the preset (the fine stage's box and masks come from it),
//! then a few fine steps at the preset's full grid sizes (no progressive scaling), and
//! profiles step 10 of each. The JSON lists the step's time per module and per kernel.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use ndvg_core::data::synth::ensure_demo_scene;
use ndvg_core::data::{load_scene, LoadOptions};
use ndvg_core::gpu::KernelTiming;
use ndvg_core::train::process::{run_training, Control, RunOptions, StageKind, TrainEvent};
use ndvg_core::train::Preset;
use ndvg_core::GpuContext;

#[derive(clap::Args)]
pub struct TrainBenchArgs {
    /// Scene folder (default: a procedural scene of moving balls, written to a temporary folder).
    #[arg(long)]
    data: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = Preset::Tiny)]
    preset: Preset,
    /// Image downscale (default: the preset's; 1 for the procedural scene).
    #[arg(long)]
    downscale: Option<u32>,
    /// Coarse iterations before the fine stage (default: the preset's).
    #[arg(long)]
    coarse_iters: Option<u32>,
    /// Write the table as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// The deformation module (default: decided from the data, as `train` does): `off`
    /// shows what a static model's step costs.
    #[arg(long, value_enum)]
    motion: Option<ndvg_core::train::effects::Switch>,
    /// The occlusion weights (default: decided from the data).
    #[arg(long, value_enum)]
    occlusion: Option<ndvg_core::train::effects::Switch>,
    /// View-dependent colour (default: decided from the data): `off` shows what a fine step
    /// without the colour MLP costs.
    #[arg(long, value_enum)]
    view_dependent: Option<ndvg_core::train::effects::Switch>,
}

pub fn run(args: &TrainBenchArgs, gpu: &ndvg_core::gpu::GpuOptions) -> Result<()> {
    let tmp = std::env::temp_dir().join(format!("ndvg-bench-train-{}", std::process::id()));
    let (data, default_downscale) = match &args.data {
        Some(d) => (d.clone(), None),
        None => {
            let dir = tmp.join("scene");
            ensure_demo_scene(&dir)?;
            (dir, Some(1))
        }
    };
    let mut cfg = args.preset.config();
    if let Some(d) = args.downscale.or(default_downscale) {
        cfg.downscale = d;
    }
    if let Some(n) = args.coarse_iters {
        cfg.coarse.iters = n;
    }
    // The fine stage at its full grids from the first step, profiled at step 10.
    cfg.fine.scaling_steps.clear();
    cfg.fine.iters = 12;
    cfg.checkpoint_every = 0;
    cfg.validate(None)?;
    let scene = load_scene(
        &data,
        &LoadOptions {
            downscale: cfg.downscale,
        },
    )?;
    if let Some(m) = args.motion {
        cfg.effects.motion = m;
    }
    if let Some(s) = args.occlusion {
        cfg.effects.occlusion = s;
    }
    if let Some(s) = args.view_dependent {
        cfg.effects.view_dependent = s;
    }
    for d in cfg.resolve_effects(&scene) {
        eprintln!("  {}", d.line());
    }
    let scene = scene.with_background(cfg.effects.background.level());
    let ctx = Arc::new(GpuContext::new(gpu.clone())?);
    let opts = RunOptions {
        out: tmp.join("run"),
        data: data.clone(),
        eval_split: None,
        eval_limit: None,
        profile: true,
        resume: None,
        snapshot_every: 0,
        time_masks: None,
        test_every: 0,
        test_views: 0,
    };
    eprintln!(
        "bench train: {} at {}x{} with the {} schedule's grids on {} (coarse {} iterations, then fine steps at full size)",
        scene.name,
        scene.width,
        scene.height,
        cfg.preset,
        ctx.adapter_name(),
        cfg.coarse.iters
    );
    let mut profiles: Vec<(StageKind, u32, Vec<KernelTiming>)> = Vec::new();
    let mut counts = Vec::new();
    let control = Control::default();
    // View-dependent colour on `auto` is decided after the coarse stage.
    let mut view_dependent = cfg.effects.view_dependent_on();
    run_training(&ctx, &scene, &cfg, &opts, &control, &mut |e| match e {
        TrainEvent::EffectDecided { line, effects, .. } => {
            eprintln!("  {line}");
            view_dependent = effects.view_dependent_on();
        }
        TrainEvent::Profiled {
            stage,
            iteration,
            timings,
        } => profiles.push((stage, iteration, timings)),
        TrainEvent::StepCounts {
            stage, counts: c, ..
        } => counts.push((stage, c)),
        TrainEvent::StageStarted { stage, .. } => eprintln!("  {stage} stage..."),
        _ => {}
    })?;
    let mut report = Vec::new();
    for (stage, iteration, timings) in &profiles {
        let rows = crate::profile::module_breakdown(timings);
        let total: f64 = rows.iter().map(|r| r.1).sum();
        println!("{stage} stage, step {iteration}: {total:.1} ms of GPU time");
        println!(
            "  {:<28} {:>10} {:>7} {:>11}",
            "module", "ms", "share", "dispatches"
        );
        for (m, ms, n) in &rows {
            println!(
                "  {m:<28} {ms:>10.2} {:>6.1}% {n:>11}",
                100.0 * ms / total.max(1e-12)
            );
        }
        let step_counts = counts.iter().find(|(s, _)| s == stage).map(|(_, c)| *c);
        if let Some(c) = step_counts {
            println!(
                "  per step on the host: {} buffers and {} bind groups created, {} submits, {} blocking waits ({} for steps several behind), {} dispatches",
                c.buffers_created, c.bind_groups_created, c.submits, c.blocking_waits, c.in_flight_waits, c.dispatches
            );
        }
        report.push(serde_json::json!({
            "stage": stage.name(), "iteration": iteration, "total_ms": total,
            "modules": rows.iter().map(|(m, ms, n)| serde_json::json!({"module": m, "ms": ms, "share": ms / total.max(1e-12), "dispatches": n})).collect::<Vec<_>>(),
            "per_step": step_counts,
            "kernels": crate::profile::kernel_breakdown(timings).iter().map(|(k, ms, n)| serde_json::json!({"kernel": k, "ms": ms, "dispatches": n})).collect::<Vec<_>>(),
        }));
    }
    let peak_mib = ctx.tensor_bytes().1 as f64 / (1 << 20) as f64;
    println!("peak device memory in tensors: {peak_mib:.1} MiB");
    if profiles.is_empty() {
        eprintln!(
            "warning: adapter '{}' has no timestamp queries: no per-module times",
            ctx.adapter_name()
        );
    }
    if let Some(path) = &args.json {
        let doc = serde_json::json!({"adapter": ctx.adapter_name(), "scene": scene.name, "size": [scene.width, scene.height], "preset": cfg.preset, "motion": cfg.effects.motion_on(), "occlusion": cfg.effects.occlusion_on(), "view_dependent": view_dependent, "peak_gpu_mib": peak_mib, "stages": report});
        std::fs::write(path, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    std::fs::remove_dir_all(&tmp).ok();
    Ok(())
}
