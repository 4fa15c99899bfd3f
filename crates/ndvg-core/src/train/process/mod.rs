//! Training as a process: the one driver of a run (coarse stage -> fine preparation -> fine
//! stage -> evaluation), which the command line, the tests and the viewer all run. It
//! reports what happens as typed [`TrainEvent`]s through a callback, takes pause and stop
//! requests through a shared [`Control`], saves the rolling checkpoint every
//! `checkpoint_every` steps and on stop, and resumes from any checkpoint it wrote.
//!
//! The driver writes only checkpoints; everything a person reads (progress bars, logs,
//! images, metrics files) is made by the consumer from the events.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::checkpoint::Checkpoint;
use crate::data::{Aabb, Scene, SplitKind};
use crate::gpu::{GpuContext, HostCounts, KernelTiming};
use crate::model::ModelKernels;
use crate::render::{
    RenderModel, RenderedView, Renderer, TimeMaskSettings, TimeMasks, TrainedModel,
};
use crate::shared::alpha_shift;
use crate::train::effects::{
    measure_view_dependence, seen_by_coarse_stage, EffectSettings, Switch,
};
use crate::train::fine_prep::{prepare_fine, FinePrep, MaskAlpha};
use crate::train::stage::SplitMetrics;
use crate::train::{radiance_voxel_ratio, Stage, StageConfig, StepStats, TrainConfig};
use crate::{NdvgError, Result};

mod evaluate;
mod messages;

pub use evaluate::{evaluate_split, EvalViews};
pub use messages::*;

/// The newest checkpoint in a run folder (fine before coarse, then the higher iteration),
/// read in full; `None` where the folder has none.
pub fn newest_checkpoint(out: &Path) -> Result<Option<Checkpoint>> {
    let mut best: Option<((StageKind, u32), PathBuf)> = None;
    for file in [
        LATEST_CHECKPOINT,
        StageKind::Coarse.file(),
        StageKind::Fine.file(),
    ] {
        let path = out.join(file);
        if !path.exists() {
            continue;
        }
        let meta = Checkpoint::load_meta(&path)?;
        let bad = |key: &str, message: String| crate::checkpoint::CheckpointError::BadMeta {
            path: path.clone(),
            key: key.into(),
            message,
        };
        let stage = meta
            .get("stage")
            .and_then(|s| StageKind::parse(s))
            .ok_or_else(|| bad("stage", "missing, or neither 'coarse' nor 'fine'".into()))?;
        let iteration: u32 = meta
            .get("iteration")
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| bad("iteration", "missing or not a number".into()))?;
        if best.as_ref().is_none_or(|(k, _)| (stage, iteration) > *k) {
            best = Some(((stage, iteration), path));
        }
    }
    match best {
        Some((_, path)) => Ok(Some(Checkpoint::load(&path)?)),
        None => Ok(None),
    }
}

/// A run in progress: the parts the stages share.
struct Run<'r> {
    ctx: &'r GpuContext,
    cfg: &'r TrainConfig,
    opts: &'r RunOptions,
    control: &'r Control,
    config_json: String,
    started: Instant,
    /// Wall seconds of the run before this process (when resumed).
    wall_offset: f64,
    /// Seconds spent scoring test views during training (left out of the wall time).
    scoring_s: std::cell::Cell<f64>,
    /// The stage and iteration a resumed run continues from.
    resumed: Option<(StageKind, u32)>,
}

impl<'r> Run<'r> {
    fn wall(&self) -> f64 {
        self.wall_offset + self.started.elapsed().as_secs_f64() - self.scoring_s.get()
    }

    /// The mean PSNR of the fixed test subset under the stage's current model; its time is
    /// kept out of [`Self::wall`].
    fn score_test_views(
        &self,
        stage: &mut Stage,
        kind: StageKind,
        emit: &mut dyn FnMut(TrainEvent),
    ) -> Result<()> {
        let t0 = Instant::now();
        let frames = &stage.scene().test.frames;
        let k = self.opts.test_views.clamp(1, frames.len().max(1));
        let picked: Vec<(crate::data::Camera, f32, Vec<f32>)> = (0..k)
            .filter_map(|i| frames.get(i * frames.len() / k))
            .map(|f| (f.camera, f.time, f.rgb.clone()))
            .collect();
        let mut sum = 0.0;
        for (camera, time, rgb) in &picked {
            let view = stage.render(camera, *time)?;
            sum += crate::metrics::psnr(&view.rgb, rgb);
        }
        self.scoring_s
            .set(self.scoring_s.get() + t0.elapsed().as_secs_f64());
        emit(TrainEvent::TestViews {
            stage: kind,
            iteration: stage.step,
            wall_s: self.wall(),
            psnr: sum / picked.len().max(1) as f64,
            views: picked.len(),
        });
        Ok(())
    }

    fn save(
        &self,
        stage: &Stage,
        kind: StageKind,
        path: &Path,
        emit: &mut dyn FnMut(TrainEvent),
    ) -> Result<()> {
        let mut c = stage.checkpoint(kind.name(), &self.config_json)?;
        c.meta
            .insert("wall_s".into(), format!("{:.3}", self.wall()));
        c.meta
            .insert("data".into(), self.opts.data.display().to_string());
        c.save(path)?;
        emit(TrainEvent::CheckpointWritten {
            path: path.to_path_buf(),
            stage: kind,
            iteration: stage.step,
        });
        Ok(())
    }

    /// Runs `stage` to the end of its schedule; `false` where it stopped on request (its
    /// state then saved in the rolling checkpoint).
    fn run_stage<'s>(
        &self,
        stage: &mut Stage<'s>,
        kind: StageKind,
        cfg: &StageConfig,
        emit: &mut dyn FnMut(TrainEvent),
    ) -> Result<bool>
    where
        'r: 's,
    {
        let started = Instant::now();
        let first = stage.step;
        emit(TrainEvent::StageStarted {
            stage: kind,
            first,
            iters: cfg.iters,
        });
        let profile_at = cfg.iters.min(first + 10);
        let log_every = self.cfg.log_every.max(1);
        let mut counted = false;
        let mut incidents = 0u32;
        // The last good state, which a non-finite loss goes back to: the rolling checkpoint,
        // saved here at the stage's start unless a resumed run's is this very state.
        let last_good = self.opts.out.join(LATEST_CHECKPOINT);
        if self.resumed != Some((kind, first)) {
            self.save(stage, kind, &last_good, emit)?;
        }
        while stage.step < cfg.iters {
            if self.control.paused() {
                emit(TrainEvent::Paused {
                    stage: kind,
                    iteration: stage.step,
                });
                while self.control.paused() && !self.control.stop_requested() {
                    std::thread::sleep(Duration::from_millis(50));
                }
                emit(TrainEvent::Resumed {
                    stage: kind,
                    iteration: stage.step,
                });
            }
            if self.control.stop_requested() {
                self.save(stage, kind, &self.opts.out.join(LATEST_CHECKPOINT), emit)?;
                return Ok(false);
            }
            let it = stage.step + 1;
            let every = self.cfg.checkpoint_every;
            // A step that saves is measured first, so a broken state is never saved as good.
            let saves = every > 0 && it.is_multiple_of(every) && it < cfg.iters;
            let measure = it.is_multiple_of(log_every) || it == cfg.iters || saves;
            let profiling = self.opts.profile && it == profile_at;
            if profiling {
                self.ctx.begin_profiling(1 << 14);
            }
            // The counts of the first step past five that does not log (warm-up done:
            // buffers grown, pipelines built), or that logs where every step does.
            let counting = self.opts.profile
                && !counted
                && (!measure || log_every == 1)
                && !profiling
                && it > first + 5;
            if counting {
                // Late survivor counts from the steps before would otherwise land in the
                // counted step, with the buffers they grow.
                stage.settle()?;
            }
            let before = self.ctx.host_counts();
            let stats = stage.step(measure)?;
            for notice in stage.take_notices() {
                emit(TrainEvent::Warning(format!("{kind} stage: {notice}")));
            }
            if counting {
                counted = true;
                emit(TrainEvent::StepCounts {
                    stage: kind,
                    iteration: it,
                    counts: self.ctx.host_counts().since(&before),
                });
            }
            if profiling {
                self.ctx.wait()?;
                emit(TrainEvent::Profiled {
                    stage: kind,
                    iteration: it,
                    timings: self.ctx.end_profiling()?,
                });
            }
            if let Some(stats) = stats {
                let total = stats.total();
                if !total.is_finite() {
                    // The parameters may be broken: back to the last good state, slower.
                    incidents += 1;
                    if incidents > MAX_GUARD_INCIDENTS {
                        return Err(NdvgError::Diverged {
                            stage: kind.name().into(),
                            iteration: it,
                            loss: total,
                            incidents: incidents - 1,
                            checkpoint: last_good,
                        });
                    }
                    let factor = stage.lr_factor * 0.5;
                    let saved = Checkpoint::load(&last_good)?;
                    let scene = stage.scene();
                    *stage = Stage::from_checkpoint(self.ctx, scene, &saved)?;
                    stage.lr_factor = factor;
                    emit(TrainEvent::Warning(format!(
                        "{kind} stage: the loss at iteration {it} is {total}; going back to the state of iteration {} ({}) with the learning rates at {factor} of the schedule's ({incidents} of {MAX_GUARD_INCIDENTS} such reductions)",
                        stage.step,
                        last_good.display()
                    )));
                    continue;
                }
                // Steps refused for overflowing samples only are the stage's to report (its
                // buffers grow); these are the non-finite gradients.
                if !stats.skipped.groups.is_empty() {
                    let groups = stats
                        .skipped
                        .groups
                        .iter()
                        .map(|(g, n)| format!("{g} ({n})"))
                        .collect::<Vec<_>>()
                        .join(", ");
                    incidents += 1;
                    if incidents > MAX_GUARD_INCIDENTS {
                        // The refused steps changed nothing: what the stage holds is good.
                        self.save(stage, kind, &last_good, emit)?;
                        return Err(NdvgError::NonFinite {
                            stage: kind.name().into(),
                            iteration: it,
                            groups,
                            incidents: incidents - 1,
                            checkpoint: last_good,
                        });
                    }
                    // The refused steps changed nothing: the state is the last good one.
                    stage.lr_factor *= 0.5;
                    emit(TrainEvent::Warning(format!(
                        "{kind} stage: {} of the steps up to iteration {it} were not applied, their gradients holding NaN or infinite values in {groups}; continuing from the last good state with the learning rates at {} of the schedule's ({incidents} of {MAX_GUARD_INCIDENTS} such reductions)",
                        stats.skipped.steps, stage.lr_factor
                    )));
                }
                if stats.skipped.overflowed > 0 {
                    emit(TrainEvent::Warning(format!(
                        "{kind} stage: {} of the steps up to iteration {it} were not applied: their surviving samples overflowed the buffers that hold them (the buffers grow)",
                        stats.skipped.overflowed
                    )));
                }
                let rate = (stats.step - first) as f64 / started.elapsed().as_secs_f64().max(1e-9);
                emit(TrainEvent::Step {
                    stage: kind,
                    iters: cfg.iters,
                    wall_s: self.wall(),
                    rays_per_s: rate * cfg.rays as f64,
                    eta_s: (cfg.iters - stats.step) as f64 / rate.max(1e-9),
                    stats,
                });
            }
            let test_every = self.opts.test_every;
            if test_every > 0 && (stage.step.is_multiple_of(test_every) || stage.step == cfg.iters)
            {
                self.score_test_views(stage, kind, emit)?;
            }
            let snap = self.opts.snapshot_every;
            if snap > 0 && (stage.step.is_multiple_of(snap) || stage.step == cfg.iters) {
                emit(TrainEvent::Snapshot {
                    stage: kind,
                    iteration: stage.step,
                    model: Arc::new(stage.snapshot(kind.name())?),
                });
            }
            if saves {
                self.save(stage, kind, &last_good, emit)?;
            }
        }
        Ok(true)
    }
}

/// The silhouette loss needs images with alpha: on fully opaque images it would make
/// every ray opaque, background included.
fn check_alpha_supervision(scene: &Scene, cfg: &TrainConfig) -> Result<()> {
    let has_alpha = scene
        .train
        .frames
        .iter()
        .any(|f| f.alpha.iter().any(|&a| a < 1.0));
    for (stage, w) in [
        ("coarse", cfg.coarse.weights.alpha),
        ("fine", cfg.fine.weights.alpha),
    ] {
        if w > 0.0 && !has_alpha {
            return Err(NdvgError::invalid(
                "configuration",
                format!("{stage}.weights.alpha is {w}, but the training images of {} have no alpha channel (every pixel is opaque): the silhouette loss needs one", scene.root.display()),
            ));
        }
    }
    Ok(())
}

/// The configuration as checkpoints record it.
fn config_document(cfg: &TrainConfig) -> Result<String> {
    serde_json::to_string_pretty(cfg)
        .map_err(|e| NdvgError::invalid("run_training", format!("configuration: {e}")))
}

/// Trains `scene` with `cfg` (coarse stage, fine preparation, fine stage), then renders and
/// scores `opts.eval_split`. Stops early, with its state saved, when `control` asks.
pub fn run_training(
    ctx: &GpuContext,
    scene: &Scene,
    cfg: &TrainConfig,
    opts: &RunOptions,
    control: &Control,
    emit: &mut dyn FnMut(TrainEvent),
) -> Result<Outcome> {
    // A run too large for the device is refused here, not by an out-of-memory error midway;
    // one whose batches alone are too large has them split into more parts. A cap left by an
    // earlier run on this context does not carry over.
    ctx.cap_batch_samples(u32::MAX);
    check_alpha_supervision(scene, cfg)?;
    let needs = crate::train::stage::device_needs(ctx, scene, cfg)?;
    emit(TrainEvent::DeviceEstimated { needs });
    if let Some((limit, source)) = ctx.memory_limit() {
        if needs.total > limit {
            let mib = |b: u64| b.div_ceil(1 << 20);
            // Two stages' batches may be alive at once (while the fine stage is built).
            let smallest = needs.parameters
                + needs.fixed
                + 2 * crate::train::stage::MIN_BATCH_SAMPLES * needs.per_sample;
            if smallest > limit {
                return Err(NdvgError::TooLargeForDevice {
                    needed_mib: mib(smallest),
                    parameters_mib: mib(needs.parameters),
                    batches_mib: mib(smallest - needs.parameters),
                    limit_mib: limit >> 20,
                    limit_source: source.to_string(),
                });
            }
            // Both stages' batches share what the parameters leave.
            let samples = (limit - needs.parameters - needs.fixed) / needs.per_sample.max(1) / 2;
            ctx.cap_batch_samples(samples.min(u32::MAX as u64) as u32);
            emit(TrainEvent::Warning(format!(
                "the batches could take {} MiB with every candidate sample kept, more than the {} MiB of {source}: a batch holds at most {samples} samples (more parts per step)",
                mib(needs.total),
                limit >> 20
            )));
        }
    }
    std::fs::create_dir_all(&opts.out).map_err(|e| NdvgError::Io {
        path: opts.out.clone(),
        message: format!("creating the run folder: {e}"),
    })?;
    let config_json = config_document(cfg)?;
    let resume = opts.resume.as_ref();
    let resumed = match resume {
        Some(c) => {
            let stage = StageKind::parse(c.get_meta("stage")?).ok_or_else(|| {
                crate::checkpoint::CheckpointError::BadMeta {
                    path: c.path.clone(),
                    key: "stage".into(),
                    message: "neither 'coarse' nor 'fine'".into(),
                }
            })?;
            Some((stage, c.get_meta("iteration")?.parse().unwrap_or(0)))
        }
        None => None,
    };
    let wall_offset = resume
        .and_then(|c| c.meta.get("wall_s"))
        .and_then(|s| s.parse().ok())
        .unwrap_or(0.0);
    let mut run = Run {
        ctx,
        cfg,
        opts,
        control,
        config_json,
        started: Instant::now(),
        wall_offset,
        scoring_s: std::cell::Cell::new(0.0),
        resumed,
    };
    emit(TrainEvent::Started {
        scene: scene.name.clone(),
        width: scene.width,
        height: scene.height,
        images: scene.train.frames.len(),
        preset: cfg.preset.clone(),
        adapter: ctx.adapter_name().to_string(),
        resumed,
    });

    let mut fine = match (resume, resumed) {
        (Some(c), Some((StageKind::Fine, _))) => Stage::from_checkpoint(ctx, scene, c)?,
        _ if !cfg.coarse_stage => {
            let mut effects = cfg.effects.clone();
            if let Some(decision) = effects.decide_view_dependence_without_coarse() {
                run.config_json = config_document(&TrainConfig {
                    effects: effects.clone(),
                    ..cfg.clone()
                })?;
                emit(TrainEvent::EffectDecided {
                    line: decision.line(),
                    effects: effects.clone(),
                    seconds: 0.0,
                });
            }
            log::info!("no coarse stage (coarse_stage is off): the fine stage alone over the camera frustums' box, unmasked");
            Stage::new_fine_alone(ctx, scene, &cfg.fine, cfg.seed.wrapping_add(1), &effects)?
        }
        _ => {
            let mut coarse = match resume {
                Some(c) => Stage::from_checkpoint(ctx, scene, c)?,
                None => Stage::new(ctx, scene, &cfg.coarse, cfg.seed, &cfg.effects)?,
            };
            let resumed_at = coarse.step;
            if !run.run_stage(&mut coarse, StageKind::Coarse, &cfg.coarse, emit)? {
                return Ok(Outcome::Stopped {
                    checkpoint: opts.out.join(LATEST_CHECKPOINT),
                });
            }
            let coarse_file = opts.out.join(StageKind::Coarse.file());
            if coarse.step > resumed_at || !coarse_file.exists() {
                run.save(&coarse, StageKind::Coarse, &coarse_file, emit)?;
            }
            // View-dependent colour on `auto` is decided on the coarse model's surfaces,
            // before the fine stage that would have the colour MLP.
            let mut effects = cfg.effects.clone();
            if effects.view_dependent == Switch::Auto {
                let t0 = Instant::now();
                let mut view = coarse.render_model();
                view.geometry.sampling.jitter_seed = None;
                let seen = seen_by_coarse_stage(
                    &cfg.coarse,
                    coarse.step,
                    coarse.model.deformation.is_some(),
                    scene.train.frames.len(),
                );
                let evidence = measure_view_dependence(ctx, &view, &scene.train, seen)?;
                if let Some(decision) = effects.decide_view_dependence(evidence.as_ref()) {
                    run.config_json = config_document(&TrainConfig {
                        effects: effects.clone(),
                        ..cfg.clone()
                    })?;
                    emit(TrainEvent::EffectDecided {
                        line: decision.line(),
                        effects: effects.clone(),
                        seconds: t0.elapsed().as_secs_f64(),
                    });
                }
            }
            let t0 = Instant::now();
            let kernels = ModelKernels::new(ctx)?;
            let times = scene.train.distinct_times();
            let mask_interval = radiance_voxel_ratio(&coarse.model.bounds, &cfg.coarse);
            let prep = if cfg.fine.empty_space_filter {
                prepare_fine(
                    ctx,
                    &kernels,
                    &coarse.model,
                    coarse.deform_res,
                    &times,
                    MaskAlpha {
                        shift: alpha_shift(cfg.coarse.alpha_init),
                        interval: mask_interval,
                        threshold: 1e-3,
                    },
                )?
            } else {
                log::info!("empty-space filtering is off: the fine stage keeps the coarse box and masks nothing");
                FinePrep::unfiltered(
                    coarse.model.bounds,
                    coarse.deform_res,
                    coarse.model.density.res,
                )
            };
            emit(TrainEvent::FinePrepared {
                bounds: prep.bounds,
                coarse_bounds: coarse.model.bounds,
                deform_mask_occupied: prep.deform_mask.fraction(),
                canonical_mask_occupied: prep.canonical_mask.fraction(),
                seconds: t0.elapsed().as_secs_f64(),
            });
            Stage::new_fine(
                &coarse,
                &prep,
                &cfg.fine,
                cfg.seed.wrapping_add(1),
                effects.view_dependent_on(),
            )?
        }
    };
    let resumed_at = fine.step;
    if !run.run_stage(&mut fine, StageKind::Fine, &cfg.fine, emit)? {
        return Ok(Outcome::Stopped {
            checkpoint: opts.out.join(LATEST_CHECKPOINT),
        });
    }
    let fine_file = opts.out.join(StageKind::Fine.file());
    if fine.step > resumed_at || !fine_file.exists() {
        run.save(&fine, StageKind::Fine, &fine_file, emit)?;
    }
    // The rolling checkpoint is older than the final one now.
    let _ = std::fs::remove_file(opts.out.join(LATEST_CHECKPOINT));
    emit(TrainEvent::Trained {
        wall_s: run.wall(),
        checkpoint: fine_file.clone(),
    });
    let metrics = match opts.eval_split {
        Some(kind) => {
            let evaluate = |emit: &mut dyn FnMut(TrainEvent)| -> Result<SplitMetrics> {
                let mut renderer = Renderer::new(ctx)?;
                let masks = match &opts.time_masks {
                    Some(settings) => {
                        let t0 = Instant::now();
                        let masks = TimeMasks::build(
                            ctx,
                            &ModelKernels::new(ctx)?,
                            &fine.render_model(),
                            settings,
                        )?;
                        emit(TrainEvent::TimeMasksBuilt {
                            buckets: settings.buckets,
                            occupied: masks.occupied.clone(),
                            seconds: t0.elapsed().as_secs_f64(),
                        });
                        Some(masks)
                    }
                    None => None,
                };
                let model = RenderModel {
                    time_masks: masks.as_ref(),
                    ..fine.render_model()
                };
                evaluate_split(
                    ctx,
                    &mut renderer,
                    &model,
                    EvalViews {
                        scene,
                        kind,
                        limit: opts.eval_limit,
                    },
                    &opts.out,
                    control,
                    emit,
                )
            };
            Some(evaluate(emit).map_err(|e| NdvgError::EvaluationFailed {
                checkpoint: fine_file.clone(),
                source: Box::new(e),
            })?)
        }
        None => None,
    };
    Ok(Outcome::Finished {
        checkpoint: fine_file,
        metrics,
    })
}
