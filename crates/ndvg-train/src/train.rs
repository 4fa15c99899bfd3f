//! `ndvg-train train`: coarse stage, fine-stage preparation, fine stage, then evaluation.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use ndvg_core::checkpoint::Checkpoint;
use ndvg_core::data::{load_dnerf, LoadOptions, SplitKind};
use ndvg_core::model::CoarseKernels;
use ndvg_core::reference::render::alpha_shift;
use ndvg_core::train::fine_prep::prepare_fine;
use ndvg_core::train::{radiance_voxel_ratio, Stage, StageConfig, TrainConfig};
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
    /// d_norm weights: `large` lowers them tenfold so points can move further (the reference
    /// does this for hellwarrior, jumpingjacks and trex); `auto` picks `large` for scenes of
    /// those names when training from a preset.
    #[arg(long, default_value = "auto", value_parser = ["auto", "normal", "large"])]
    motion: String,
    /// Split rendered and scored after training (test, val, train), or `none`.
    #[arg(long, default_value = "test")]
    eval_split: String,
    /// Time every kernel of one iteration per stage with GPU timestamps (at iteration 10 or
    /// the last) and write the breakdown to OUT/profile.json.
    #[arg(long)]
    profile: bool,
    /// Continue the run in OUT from its newest checkpoint, with its saved configuration.
    #[arg(long)]
    resume: bool,
    /// Save the rolling checkpoint OUT/checkpoint.safetensors every N iterations (0 = only
    /// at the end of each stage and on Ctrl-C).
    #[arg(long)]
    checkpoint_every: Option<u32>,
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
    let scene_name = args.data.file_name().map(|n| n.to_string_lossy().to_lowercase()).unwrap_or_default();
    let large = match args.motion.as_str() {
        "large" => true,
        "auto" => args.config.is_none() && TrainConfig::LARGE_MOTION_SCENES.contains(&scene_name.as_str()),
        _ => false,
    };
    if large {
        cfg.set_large_motion();
        eprintln!("large-motion scene: d_norm weights {} (coarse) / {} (fine)", cfg.coarse.weights.deform_norm, cfg.fine.weights.deform_norm);
    }
    for (name, s) in [("coarse", &cfg.coarse), ("fine", &cfg.fine)] {
        if s.rays == 0 || s.radiance_voxels < 8 || s.deform_voxels < 8 || s.deform_voxels_base.is_some_and(|b| b < 8) || s.radiance_voxels_base.is_some_and(|b| b < 8) || !(s.stepsize > 0.0) {
            bail!("config: the {name} stage needs rays > 0, voxel budgets (deform_voxels_base included) >= 8 and a positive stepsize");
        }
    }
    Ok(cfg)
}

/// Progress on a terminal (one rewritten line) or plain lines elsewhere, plus OUT/log.jsonl.
struct Progress {
    log: std::fs::File,
    started: Instant,
    /// Wall seconds of the run before this process (when resumed).
    wall_offset: f64,
    tty: bool,
}

impl Progress {
    /// Seconds of the whole run so far, across resumes.
    fn wall(&self) -> f64 {
        self.wall_offset + self.started.elapsed().as_secs_f64()
    }

    fn report(&mut self, stage: &str, cfg: &StageConfig, s: &ndvg_core::train::StepStats, first_step: u32, stage_started: Instant) -> Result<()> {
        let wall = self.wall();
        let row = serde_json::json!({
            "stage": stage, "iteration": s.step, "wall_s": wall,
            "loss": {"photo": s.photo, "bg": s.bg, "deform_reg": s.deform_reg, "ptc": s.ptc},
            "psnr": s.psnr, "samples": s.samples, "kept_fraction": s.kept_fraction, "color_fraction": s.color_fraction,
        });
        writeln!(self.log, "{row}")?;
        let el = stage_started.elapsed().as_secs_f64();
        let rate = (s.step - first_step) as f64 / el.max(1e-9);
        let eta = (cfg.iters - s.step) as f64 / rate.max(1e-9);
        let rays_s = rate * cfg.rays as f64;
        let line = format!(
            "{stage:>6} {:>6}/{:<6} loss {:.5} psnr {:5.2} | {:>8.0} rays/s | elapsed {:>6.0}s eta {:>6.0}s",
            s.step, cfg.iters, s.photo + s.bg + s.deform_reg + s.ptc, s.psnr, rays_s, wall, eta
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

/// Set by Ctrl-C: the training loop saves a checkpoint and stops at the next iteration.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// The run stopped on Ctrl-C after saving its state (`main` exits with 130).
#[derive(Debug)]
pub struct Interrupted {
    pub checkpoint: PathBuf,
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "interrupted; the run's state is saved in {} (continue with --resume)", self.checkpoint.display())
    }
}

impl std::error::Error for Interrupted {}

fn install_interrupt_handler() {
    // A second Ctrl-C leaves at once: checkpoints are written to a temporary file and
    // renamed, so even that never leaves a broken one.
    let result = ctrlc::set_handler(|| {
        if INTERRUPTED.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!("\nCtrl-C: saving a checkpoint after this iteration (press again to quit at once)");
    });
    if let Err(e) = result {
        log::warn!("Ctrl-C will not save a checkpoint: {e}");
    }
}

/// Where and how the run saves its state.
struct Saver<'p> {
    out: &'p Path,
    config_json: String,
    data: PathBuf,
    every: u32,
}

impl Saver<'_> {
    /// The rolling checkpoint: the newest state of the run, for --resume.
    fn latest(&self) -> PathBuf {
        self.out.join(LATEST)
    }

    fn save(&self, stage: &Stage, name: &str, path: &Path, wall_s: f64) -> Result<()> {
        let mut c = stage.checkpoint(name, &self.config_json)?;
        c.meta.insert("wall_s".into(), format!("{wall_s:.3}"));
        c.meta.insert("data".into(), self.data.display().to_string());
        c.save(path)?;
        log::info!("saved {} ({name} stage, iteration {})", path.display(), stage.step);
        Ok(())
    }
}

const LATEST: &str = "checkpoint.safetensors";
const STAGE_FILES: [(&str, &str); 2] = [("coarse", "coarse.safetensors"), ("fine", "fine.safetensors")];

/// The most advanced checkpoint in `out` (fine before coarse, then the higher iteration).
fn newest_checkpoint(out: &Path) -> Result<Option<Checkpoint>> {
    let mut best: Option<((u32, u32), PathBuf)> = None;
    for file in [LATEST, STAGE_FILES[0].1, STAGE_FILES[1].1] {
        let path = out.join(file);
        if !path.exists() {
            continue;
        }
        let meta = Checkpoint::load_meta(&path)?;
        let stage = u32::from(meta.get("stage").map(|s| s.as_str()) == Some("fine"));
        let iteration: u32 = meta.get("iteration").and_then(|s| s.parse().ok()).with_context(|| format!("{}: metadata 'iteration' is missing or invalid", path.display()))?;
        if best.as_ref().is_none_or(|(k, _)| (stage, iteration) > *k) {
            best = Some(((stage, iteration), path));
        }
    }
    match best {
        Some((_, path)) => Ok(Some(Checkpoint::load(&path)?)),
        None => Ok(None),
    }
}

/// Runs `stage` from its current step to the end of its schedule, saving the rolling
/// checkpoint every `saver.every` steps and on Ctrl-C.
#[allow(clippy::too_many_arguments)]
fn run_stage(ctx: &GpuContext, stage: &mut Stage, name: &str, cfg: &StageConfig, log_every: u32, progress: &mut Progress, profile: &mut Option<Vec<serde_json::Value>>, saver: &Saver) -> Result<()> {
    let started = Instant::now();
    let first = stage.step;
    let profile_at = cfg.iters.min(first + 10);
    while stage.step < cfg.iters {
        if INTERRUPTED.load(Ordering::SeqCst) {
            saver.save(stage, name, &saver.latest(), progress.wall())?;
            return Err(Interrupted { checkpoint: saver.latest() }.into());
        }
        let it = stage.step + 1;
        let measure = it.is_multiple_of(log_every.max(1)) || it == cfg.iters;
        let profiling = profile.is_some() && it == profile_at;
        if profiling {
            ctx.begin_profiling(2048);
        }
        let stats = stage.step(measure)?;
        if profiling {
            ctx.wait()?;
            let rows = crate::profile::kernel_breakdown(&ctx.end_profiling()?);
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
            progress.report(name, cfg, &s, first, started)?;
        }
        if saver.every > 0 && stage.step.is_multiple_of(saver.every) && stage.step < cfg.iters {
            saver.save(stage, name, &saver.latest(), progress.wall())?;
        }
    }
    Ok(())
}

pub fn run(args: &TrainArgs) -> Result<()> {
    let eval_split = match args.eval_split.as_str() {
        "none" => None,
        s => Some(s.parse::<SplitKind>().map_err(anyhow::Error::msg)?),
    };
    let config_path = args.out.join("config.json");
    let mut cfg = if args.resume {
        let text = std::fs::read_to_string(&config_path).with_context(|| format!("--resume: reading {} (is {} the output folder of a run?)", config_path.display(), args.out.display()))?;
        serde_json::from_str::<TrainConfig>(&text).with_context(|| format!("--resume: {} is not a valid training configuration", config_path.display()))?
    } else {
        resolve_config(args)?
    };
    if let Some(n) = args.checkpoint_every {
        cfg.checkpoint_every = n;
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let config_json = serde_json::to_string_pretty(&cfg)?;
    std::fs::write(&config_path, &config_json).with_context(|| format!("writing {}", config_path.display()))?;
    install_interrupt_handler();
    let scene = load_dnerf(&args.data, &LoadOptions { downscale: cfg.downscale })?;
    let ctx = GpuContext::new(Default::default())?;
    let resume_from = if args.resume { newest_checkpoint(&args.out)? } else { None };
    let wall_offset: f64 = resume_from.as_ref().and_then(|c| c.meta.get("wall_s")).and_then(|s| s.parse().ok()).unwrap_or(0.0);
    let log_path = args.out.join("log.jsonl");
    let log = std::fs::OpenOptions::new().create(true).write(true).append(args.resume).truncate(!args.resume).open(&log_path).with_context(|| format!("opening {}", log_path.display()))?;
    let mut progress = Progress { log, started: Instant::now(), wall_offset, tty: std::io::stderr().is_terminal() };
    let data = args.data.canonicalize().unwrap_or_else(|_| args.data.clone());
    let saver = Saver { out: &args.out, config_json, data, every: cfg.checkpoint_every };
    eprintln!("training '{}' ({}x{}, {} images) with the {} schedule on {}", scene.name, scene.width, scene.height, scene.train.frames.len(), cfg.preset, ctx.adapter_name());
    match &resume_from {
        Some(c) => eprintln!("resuming from {} ({} stage, iteration {})", c.path.display(), c.get_meta("stage")?, c.get_meta("iteration")?),
        None if args.resume => eprintln!("nothing to resume in {}: starting from scratch", args.out.display()),
        None => {}
    }

    let mut profile = args.profile.then(Vec::new);
    let resumed_stage = resume_from.as_ref().map(|c| c.get_meta("stage").map(str::to_string)).transpose()?;
    let mut fine = if resumed_stage.as_deref() == Some("fine") {
        Stage::from_checkpoint(&ctx, &scene, resume_from.as_ref().context("checkpoint")?)?
    } else {
        let mut coarse = match &resume_from {
            Some(c) => Stage::from_checkpoint(&ctx, &scene, c)?,
            None => Stage::new(&ctx, &scene, &cfg.coarse, cfg.seed)?,
        };
        let resumed_at = coarse.step;
        run_stage(&ctx, &mut coarse, "coarse", &cfg.coarse, cfg.log_every, &mut progress, &mut profile, &saver)?;
        let coarse_file = args.out.join(STAGE_FILES[0].1);
        if coarse.step > resumed_at || !coarse_file.exists() {
            saver.save(&coarse, "coarse", &coarse_file, progress.wall())?;
        }
        let t0 = Instant::now();
        let kernels = CoarseKernels::new(&ctx)?;
        let times = scene.train.distinct_times();
        let mask_interval = radiance_voxel_ratio(&coarse.model.bounds, &cfg.coarse);
        let prep = prepare_fine(&ctx, &kernels, &coarse.model, coarse.deform_res, &times, alpha_shift(cfg.coarse.alpha_init), mask_interval, 1e-3)?;
        eprintln!(
            "fine box {:?}..{:?} ({:.0}% of the coarse box), deformation mask {:.1}% / canonical mask {:.1}% occupied ({:.1}s)",
            prep.bounds.min, prep.bounds.max, 100.0 * prep.bounds.volume() / coarse.model.bounds.volume(), 100.0 * prep.deform_mask.fraction(), 100.0 * prep.canonical_mask.fraction(), t0.elapsed().as_secs_f64()
        );
        Stage::new_fine(&coarse, &prep, &cfg.fine, cfg.seed.wrapping_add(1))?
    };
    let resumed_at = fine.step;
    run_stage(&ctx, &mut fine, "fine", &cfg.fine, cfg.log_every, &mut progress, &mut profile, &saver)?;
    if let Some(p) = &profile {
        let path = args.out.join("profile.json");
        std::fs::write(&path, serde_json::to_string_pretty(p)?).with_context(|| format!("writing {}", path.display()))?;
    }
    let fine_file = args.out.join(STAGE_FILES[1].1);
    if fine.step > resumed_at || !fine_file.exists() {
        saver.save(&fine, "fine", &fine_file, progress.wall())?;
    }
    // The rolling checkpoint is older than the final one now.
    let _ = std::fs::remove_file(saver.latest());
    eprintln!("trained in {:.1}s; checkpoints in {}", progress.wall(), args.out.display());
    if let Some(kind) = eval_split {
        // Training is done and saved: a failure from here on must say so, and how to retry.
        let scored = crate::eval::evaluate(&ctx, &mut fine, &scene, kind, &args.out, Some(&INTERRUPTED)).and_then(|metrics| crate::eval::write_metrics(&args.out.join("metrics.json"), &metrics));
        if let Err(e) = scored {
            return Err(e.context(retry_eval_hint(&fine_file, &args.data, kind, &args.out)));
        }
    }
    Ok(())
}

/// What a user reads when the evaluation after training fails: the model is safe, and the
/// command that scores it again.
fn retry_eval_hint(ckpt: &Path, data: &Path, split: SplitKind, out: &Path) -> String {
    format!(
        "training finished and its checkpoints are safe in {}, but the evaluation of the {split} split failed; retry it with\n  ndvg-train eval --ckpt {} --data {} --split {split} --out {}\nthe cause",
        out.display(),
        ckpt.display(),
        data.display(),
        out.display(),
        split = split.name(),
    )
}
