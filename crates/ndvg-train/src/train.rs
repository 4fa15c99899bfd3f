//! `ndvg-train train`: coarse stage, fine-stage preparation, fine stage, then evaluation.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use ndvg_core::data::{load_dnerf, LoadOptions, Scene, SplitKind};
use ndvg_core::model::CoarseKernels;
use ndvg_core::reference::render::alpha_shift;
use ndvg_core::train::fine_prep::prepare_fine;
use ndvg_core::train::{Stage, StageConfig, TrainConfig};
use ndvg_core::GpuContext;

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Scene folder in the D-NeRF format.
    #[arg(long)]
    data: PathBuf,
    /// Output folder (config, log, checkpoints, evaluation).
    #[arg(long)]
    out: PathBuf,
    /// Schedule preset: tiny, small, fast or paper.
    #[arg(long, default_value = "tiny")]
    preset: String,
    /// A JSON file with the full configuration (the structure the run writes to OUT/config.json).
    #[arg(long, conflicts_with = "preset")]
    config: Option<PathBuf>,
    #[arg(long)]
    downscale: Option<u32>,
    #[arg(long)]
    coarse_iters: Option<u32>,
    #[arg(long)]
    fine_iters: Option<u32>,
    /// Rays per batch in both stages.
    #[arg(long)]
    rays: Option<u32>,
    #[arg(long)]
    seed: Option<u64>,
    /// Split rendered and scored after training (test, val, train), or `none`.
    #[arg(long, default_value = "test")]
    eval_split: String,
    /// Time every kernel of one iteration per stage with GPU timestamps (at iteration 10 or
    /// the last) and write the breakdown to OUT/profile.json.
    #[arg(long)]
    profile: bool,
}

fn resolve_config(args: &TrainArgs) -> Result<TrainConfig> {
    let mut cfg = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?;
            serde_json::from_str(&text).with_context(|| format!("config {} is not a valid training configuration", path.display()))?
        }
        None => TrainConfig::preset(&args.preset).with_context(|| format!("unknown preset '{}' (choose one of {:?})", args.preset, TrainConfig::PRESETS))?,
    };
    if let Some(d) = args.downscale {
        cfg.downscale = d;
    }
    if let Some(n) = args.coarse_iters {
        cfg.coarse.iters = n;
    }
    if let Some(n) = args.fine_iters {
        cfg.fine.iters = n;
    }
    if let Some(r) = args.rays {
        cfg.coarse.rays = r;
        cfg.fine.rays = r;
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    for (name, s) in [("coarse", &cfg.coarse), ("fine", &cfg.fine)] {
        if s.rays == 0 || s.radiance_voxels < 8 || s.deform_voxels < 8 || !(s.stepsize > 0.0) {
            bail!("config: the {name} stage needs rays > 0, voxel budgets >= 8 and a positive stepsize");
        }
    }
    Ok(cfg)
}

/// Progress on a terminal (one rewritten line) or plain lines elsewhere, plus OUT/log.jsonl.
struct Progress {
    log: std::fs::File,
    started: Instant,
    tty: bool,
}

impl Progress {
    fn report(&mut self, stage: &str, cfg: &StageConfig, s: &ndvg_core::train::StepStats, stage_started: Instant) -> Result<()> {
        let wall = self.started.elapsed().as_secs_f64();
        let row = serde_json::json!({
            "stage": stage, "iteration": s.step, "wall_s": wall,
            "loss": {"photo": s.photo, "bg": s.bg, "deform_reg": s.deform_reg},
            "psnr": s.psnr, "samples": s.samples, "kept_fraction": s.kept_fraction,
        });
        writeln!(self.log, "{row}")?;
        let el = stage_started.elapsed().as_secs_f64();
        let rate = s.step as f64 / el.max(1e-9);
        let eta = (cfg.iters - s.step) as f64 / rate.max(1e-9);
        let rays_s = rate * cfg.rays as f64;
        let line = format!(
            "{stage:>6} {:>6}/{:<6} loss {:.5} psnr {:5.2} | {:>8.0} rays/s | elapsed {:>6.0}s eta {:>6.0}s",
            s.step, cfg.iters, s.photo + s.bg + s.deform_reg, s.psnr, rays_s, wall, eta
        );
        if self.tty {
            eprint!("\r{line}");
            if s.step == cfg.iters {
                eprintln!();
            }
        } else {
            eprintln!("{line}");
        }
        Ok(())
    }
}

/// GPU time per kernel over one profiled iteration, largest first.
fn kernel_breakdown(timings: &[ndvg_core::gpu::KernelTiming]) -> Vec<(String, f64, u32)> {
    let mut by: std::collections::BTreeMap<String, (f64, u32)> = Default::default();
    for t in timings {
        // Group instantiations of one kernel (their constants follow in brackets).
        let name = t.kernel.split('[').next().unwrap_or(&t.kernel).to_string();
        let e = by.entry(name).or_default();
        e.0 += t.nanos * 1e-6;
        e.1 += 1;
    }
    let mut v: Vec<(String, f64, u32)> = by.into_iter().map(|(k, (ms, n))| (k, ms, n)).collect();
    v.sort_by(|a, b| b.1.total_cmp(&a.1));
    v
}

fn run_stage(ctx: &GpuContext, stage: &mut Stage, name: &str, cfg: &StageConfig, log_every: u32, progress: &mut Progress, profile: &mut Option<Vec<serde_json::Value>>) -> Result<()> {
    let started = Instant::now();
    let profile_at = cfg.iters.min(10);
    for it in 1..=cfg.iters {
        let measure = it % log_every.max(1) == 0 || it == cfg.iters;
        let profiling = profile.is_some() && it == profile_at;
        if profiling {
            ctx.begin_profiling(2048);
        }
        let stats = stage.step(measure)?;
        if profiling {
            ctx.wait()?;
            let rows = kernel_breakdown(&ctx.end_profiling()?);
            let total: f64 = rows.iter().map(|r| r.1).sum();
            eprintln!("{name} iteration {it}: {total:.1} ms of GPU time");
            for (k, ms, n) in &rows {
                eprintln!("  {k:<32} {ms:9.2} ms {:5.1}%  ({n} dispatches)", 100.0 * ms / total.max(1e-12));
            }
            if let Some(p) = profile.as_mut() {
                p.push(serde_json::json!({"stage": name, "iteration": it, "adapter": ctx.adapter_name(), "total_ms": total,
                    "kernels": rows.iter().map(|(k, ms, n)| serde_json::json!({"kernel": k, "ms": ms, "dispatches": n})).collect::<Vec<_>>()}));
            }
        }
        if let Some(s) = stats {
            if !s.photo.is_finite() {
                bail!("{name} stage diverged at iteration {it}: loss {}", s.photo);
            }
            progress.report(name, cfg, &s, started)?;
        }
    }
    Ok(())
}

fn save_png(path: &Path, w: u32, h: u32, rgb: &[f32]) -> Result<()> {
    let bytes: Vec<u8> = rgb.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    let img = image::RgbImage::from_raw(w, h, bytes).context("image buffer size")?;
    img.save(path).with_context(|| format!("writing {}", path.display()))
}

fn evaluate(ctx: &GpuContext, stage: &mut Stage, scene: &Scene, kind: SplitKind, out: &Path) -> Result<()> {
    let split = scene.split(kind);
    let dir = out.join("eval").join(kind.name());
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let started = Instant::now();
    let mut views = Vec::new();
    for (i, f) in split.frames.iter().enumerate() {
        let t0 = Instant::now();
        let v = stage.render(&f.camera, f.time)?;
        let secs = t0.elapsed().as_secs_f64();
        let psnr = ndvg_core::metrics::psnr(&v.rgb, &f.rgb);
        let ssim = if v.width >= 11 && v.height >= 11 { ndvg_core::metrics::ssim(&v.rgb, &f.rgb, v.width as usize, v.height as usize) } else { f64::NAN };
        save_png(&dir.join(format!("r_{i:03}.png")), v.width, v.height, &v.rgb)?;
        eprintln!("eval {} {:>3}/{}: PSNR {psnr:6.2} SSIM {ssim:.4} ({secs:.1}s)", kind.name(), i + 1, split.frames.len());
        views.push(serde_json::json!({"view": i, "image": f.image_path, "time": f.time, "psnr": psnr, "ssim": ssim, "render_s": secs}));
    }
    let n = views.len().max(1) as f64;
    let mean = |k: &str| views.iter().map(|v| v[k].as_f64().unwrap_or(f64::NAN)).sum::<f64>() / n;
    let metrics = serde_json::json!({
        "split": kind.name(), "adapter": ctx.adapter_name(), "views": views,
        "mean_psnr": mean("psnr"), "mean_ssim": mean("ssim"), "render_s_per_view": started.elapsed().as_secs_f64() / n,
    });
    let path = out.join("metrics.json");
    std::fs::write(&path, serde_json::to_string_pretty(&metrics)?).with_context(|| format!("writing {}", path.display()))?;
    println!("{} split: PSNR {:.2} dB, SSIM {:.4} over {} views -> {}", kind.name(), mean("psnr"), mean("ssim"), views.len(), path.display());
    Ok(())
}

pub fn run(args: &TrainArgs) -> Result<()> {
    let cfg = resolve_config(args)?;
    let eval_split = match args.eval_split.as_str() {
        "none" => None,
        s => Some(s.parse::<SplitKind>().map_err(anyhow::Error::msg)?),
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let config_json = serde_json::to_string_pretty(&cfg)?;
    std::fs::write(args.out.join("config.json"), &config_json).context("writing config.json")?;
    let scene = load_dnerf(&args.data, &LoadOptions { downscale: cfg.downscale })?;
    let ctx = GpuContext::new(Default::default())?;
    let log = std::fs::File::create(args.out.join("log.jsonl")).context("creating log.jsonl")?;
    let mut progress = Progress { log, started: Instant::now(), tty: std::io::stderr().is_terminal() };
    eprintln!("training '{}' ({}x{}, {} images) with the {} schedule on {}", scene.name, scene.width, scene.height, scene.train.frames.len(), cfg.preset, ctx.adapter_name());

    let mut profile = args.profile.then(Vec::new);
    let mut coarse = Stage::new(&ctx, &scene, &cfg.coarse, cfg.seed)?;
    run_stage(&ctx, &mut coarse, "coarse", &cfg.coarse, cfg.log_every, &mut progress, &mut profile)?;
    coarse.checkpoint("coarse", &config_json)?.save(&args.out.join("coarse.safetensors"))?;

    let t0 = Instant::now();
    let kernels = CoarseKernels::new(&ctx)?;
    let times = scene.train.distinct_times();
    let prep = prepare_fine(&ctx, &kernels, &coarse.model, coarse.deform_res, &times, alpha_shift(cfg.coarse.alpha_init), cfg.coarse.stepsize as f64, 1e-3)?;
    eprintln!(
        "fine box {:?}..{:?} ({:.0}% of the coarse box), deformation mask {:.1}% / canonical mask {:.1}% occupied ({:.1}s)",
        prep.bounds.min, prep.bounds.max, 100.0 * prep.bounds.volume() / coarse.model.bounds.volume(), 100.0 * prep.deform_mask.fraction(), 100.0 * prep.canonical_mask.fraction(), t0.elapsed().as_secs_f64()
    );
    let mut fine = Stage::new_fine(&coarse, &prep, &cfg.fine, cfg.seed.wrapping_add(1))?;
    drop(coarse);
    run_stage(&ctx, &mut fine, "fine", &cfg.fine, cfg.log_every, &mut progress, &mut profile)?;
    if let Some(p) = &profile {
        let path = args.out.join("profile.json");
        std::fs::write(&path, serde_json::to_string_pretty(p)?).with_context(|| format!("writing {}", path.display()))?;
    }
    fine.checkpoint("fine", &config_json)?.save(&args.out.join("fine.safetensors"))?;
    eprintln!("trained in {:.1}s; checkpoints in {}", progress.started.elapsed().as_secs_f64(), args.out.display());
    if let Some(kind) = eval_split {
        evaluate(&ctx, &mut fine, &scene, kind, &args.out)?;
    }
    Ok(())
}
