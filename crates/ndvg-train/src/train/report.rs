//! What a person sees of a run: the training process's events as a progress bar and log
//! lines, log.jsonl, the images and metrics files.

use super::*;

/// Turns training events into what a person and a script read: a progress bar or plain
/// lines on stderr, one OUT/log.jsonl row per logged step, the evaluation's images and
/// metrics, the profiled steps.
pub(super) struct Reporter {
    pub(super) log: std::fs::File,
    pub(super) tty: bool,
    pub(super) bar: Option<ProgressBar>,
    pub(super) profile: Vec<serde_json::Value>,
    pub(super) eval: Option<crate::eval::EvalReport>,
    pub(super) adapter: String,
    /// The first failure to write a file (reported when the run returns).
    pub(super) error: Option<anyhow::Error>,
    /// The device memory the run was estimated to need before it started.
    pub(super) estimate: Option<ndvg_core::train::stage::DeviceNeeds>,
    /// OUT/config.json, where effects decided during the run are written back (so that
    /// `--resume` continues with them).
    pub(super) config_path: PathBuf,
}

impl Reporter {
    pub(super) fn line(&self, text: &str) {
        match &self.bar {
            Some(bar) => bar.println(text),
            None => eprintln!("{text}"),
        }
    }

    pub(super) fn on_event(&mut self, event: TrainEvent) {
        if let Err(e) = self.handle(event) {
            self.error.get_or_insert(e);
        }
    }

    pub(super) fn handle(&mut self, event: TrainEvent) -> Result<()> {
        match event {
            TrainEvent::Started { scene, width, height, images, preset, adapter, resumed } => {
                eprintln!("training '{scene}' ({width}x{height}, {images} images) with the {preset} schedule on {adapter}");
                if let Some((stage, it)) = resumed {
                    eprintln!("resuming from the {stage} stage at iteration {it}");
                }
                self.eval = Some(crate::eval::EvalReport::new(&scene, width, height, &adapter));
                self.adapter = adapter;
            }
            TrainEvent::StageStarted { stage, first, iters } => {
                if self.tty {
                    let bar = ProgressBar::new(iters as u64).with_prefix(format!("{stage:>6}")).with_position(first as u64);
                    let style = ProgressStyle::with_template("{prefix} [{bar:28}] {pos:>6}/{len:<6} {msg} | {per_sec} | elapsed {elapsed} eta {eta}").unwrap_or_else(|_| ProgressStyle::default_bar());
                    bar.set_style(style.progress_chars("=> "));
                    self.bar = Some(bar);
                }
            }
            TrainEvent::Step { stage, stats: s, iters, wall_s, rays_per_s, eta_s } => {
                let row = serde_json::json!({
                    "stage": stage, "iteration": s.step, "wall_s": wall_s,
                    "loss": {"photo": s.photo, "bg": s.bg, "alpha": s.alpha, "deform_reg": s.deform_reg, "ptc": s.ptc, "bg_points": s.bg_points},
                    "psnr": s.psnr, "samples": s.samples, "kept_fraction": s.kept_fraction, "color_fraction": s.color_fraction,
                });
                writeln!(self.log, "{row}")?;
                let loss = s.total();
                match &self.bar {
                    Some(bar) => {
                        bar.set_position(s.step as u64);
                        bar.set_message(format!("loss {loss:.5} psnr {:5.2} | {rays_per_s:>7.0} rays/s", s.psnr));
                    }
                    None => eprintln!("{stage:>6} {:>6}/{iters:<6} loss {loss:.5} psnr {:5.2} | {rays_per_s:>8.0} rays/s | elapsed {wall_s:>6.0}s eta {eta_s:>6.0}s", s.step, s.psnr),
                }
                if s.step == iters {
                    if let Some(bar) = self.bar.take() {
                        bar.finish();
                    }
                }
            }
            TrainEvent::Profiled { stage, iteration, timings } => {
                let rows = crate::profile::kernel_breakdown(&timings);
                crate::profile::print_breakdown(&format!("{stage} iteration {iteration}"), &rows);
                let total: f64 = rows.iter().map(|r| r.1).sum();
                let by_module = crate::profile::module_breakdown(&timings);
                self.profile.push(serde_json::json!({"stage": stage, "iteration": iteration, "adapter": self.adapter, "total_ms": total,
                    "kernels": rows.iter().map(|(k, ms, n)| serde_json::json!({"kernel": k, "ms": ms, "dispatches": n})).collect::<Vec<_>>(),
                    "modules": by_module.iter().map(|(m, ms, n)| serde_json::json!({"module": m, "ms": ms, "dispatches": n})).collect::<Vec<_>>()}));
            }
            TrainEvent::EffectDecided { line, effects, seconds } => {
                self.line(&format!("{line} [measured in {seconds:.1}s]"));
                let text = std::fs::read_to_string(&self.config_path).with_context(|| format!("reading {}", self.config_path.display()))?;
                let mut cfg: TrainConfig = serde_json::from_str(&text).with_context(|| format!("{} is not a valid training configuration", self.config_path.display()))?;
                cfg.effects = effects;
                std::fs::write(&self.config_path, serde_json::to_string_pretty(&cfg)?).with_context(|| format!("writing {}", self.config_path.display()))?;
            }
            TrainEvent::FinePrepared { bounds, coarse_bounds, deform_mask_occupied, canonical_mask_occupied, seconds } => self.line(&format!(
                "fine box {:?}..{:?} ({:.0}% of the coarse box), deformation mask {:.1}% / canonical mask {:.1}% occupied ({seconds:.1}s)",
                bounds.min,
                bounds.max,
                100.0 * bounds.volume() / coarse_bounds.volume(),
                100.0 * deform_mask_occupied,
                100.0 * canonical_mask_occupied
            )),
            TrainEvent::CheckpointWritten { path, stage, iteration } => log::info!("saved {} ({stage} stage, iteration {iteration})", path.display()),
            TrainEvent::Paused { stage, iteration } => self.line(&format!("paused in the {stage} stage at iteration {iteration}")),
            TrainEvent::Resumed { stage, iteration } => self.line(&format!("continuing the {stage} stage at iteration {iteration}")),
            TrainEvent::Warning(w) => self.line(&format!("warning: {w}")),
            TrainEvent::DeviceEstimated { needs } => self.estimate = Some(needs),
            TrainEvent::TestViews { stage, iteration, wall_s, psnr, views } => {
                writeln!(self.log, "{}", serde_json::json!({"stage": stage, "iteration": iteration, "wall_s": wall_s, "test_psnr": psnr, "test_views": views}))?;
                self.line(&format!("{stage:>6} {iteration:>6}: test PSNR {psnr:.2} dB over {views} views at {wall_s:.0}s"));
            }
            // The command line asks for none (RunOptions::snapshot_every is 0); a viewer does.
            TrainEvent::Snapshot { .. } => {}
            TrainEvent::StepCounts { stage, iteration, counts } => {
                self.line(&format!("{stage} iteration {iteration} on the host: {counts:?}"));
                self.profile.push(serde_json::json!({"stage": stage, "iteration": iteration, "adapter": self.adapter, "per_step": counts}));
            }
            TrainEvent::TimeMasksBuilt { buckets, occupied, seconds } => self.line(&format!(
                "render-time occupancy: {buckets} time buckets in {seconds:.1}s, {:.1}% of vertices occupied on average",
                100.0 * occupied.iter().sum::<f64>() / occupied.len().max(1) as f64
            )),
            TrainEvent::Trained { wall_s, checkpoint } => eprintln!("trained in {wall_s:.1}s; final checkpoint {}", checkpoint.display()),
            e @ (TrainEvent::EvalView { .. } | TrainEvent::Evaluated { .. }) => {
                if let Some(report) = self.eval.as_mut() {
                    report.handle(&e)?;
                }
            }
        }
        Ok(())
    }
}
