//! One training step of a stage: rays drawn, sampled, pushed through the model forward and
//! backward (on the device, its sample counts read late, or on the host where a count is
//! needed at once), and the optimiser step; the step buffers grow with headroom.

use super::*;
use crate::kernels::SampleRequest;
use crate::model::TrainingBatch;

/// A sample batch for up to `rays` rays of `steps` candidates, fewer where their candidates
/// exceed one storage binding (the step then samples its rays in several passes).
pub(super) fn batch_for(ctx: &GpuContext, rays: u32, steps: u32) -> Result<SampleBatch> {
    let fit = SampleBatch::rays_that_fit(ctx, steps);
    if fit == 0 {
        return Err(crate::NdvgError::invalid("SampleBatch", format!("one ray of {steps} candidate samples exceeds the device's largest storage binding ({} bytes)", ctx.max_binding_bytes())));
    }
    SampleBatch::new(ctx, rays.min(fit), steps)
}

/// Grows `bufs` to hold `rays` rays and twice the `samples` a step was counted with. A
/// step's survivors vary with its rays and grow as the model fills in, so every count the
/// host takes leaves that headroom (never more than the batch's `candidates`, every sample
/// surviving, which the device estimate allows for, nor than one batch may hold): the device
/// steps that follow rarely overflow.
pub(super) fn ensure_capacity(
    ctx: &GpuContext,
    kernels: &ModelKernels,
    bufs: &mut StepBuffers,
    samples: u32,
    rays: u32,
    candidates: u64,
) -> Result<()> {
    let (cap_samples, cap_rays) = bufs.capacity();
    let ceiling = candidates.min(ModelKernels::max_samples(ctx) as u64) as u32;
    let wanted = samples
        .saturating_mul(SAMPLE_HEADROOM)
        .min(ceiling)
        .max(samples);
    if wanted > cap_samples || rays > cap_rays {
        let want = wanted.max(cap_samples);
        let parts = bufs.parts();
        // The old buffers go first, so both sets are never alive at once.
        *bufs = kernels.buffers(ctx, 1, 1, parts)?;
        *bufs = kernels.buffers(ctx, want, rays.max(cap_rays), parts)?;
    }
    Ok(())
}

/// The step buffers hold this many times the survivors they are sized from.
pub(super) const SAMPLE_HEADROOM: u32 = 2;

/// The rays of one training step: (camera, pixel) requests, their pixels' colours and alpha
/// [rays][4] and their frames' times.
#[derive(Clone, Debug, Default)]
pub struct RayDraw {
    pub requests: Vec<[u32; 2]>,
    pub target: Vec<f32>,
    pub times: Vec<f32>,
}

/// What a step's forward and backward measured (losses only when asked for).
#[derive(Clone, Debug, Default)]
pub struct GradientPass {
    pub photo: f64,
    pub bg: f64,
    /// The silhouette term (0 unless its weight is set).
    pub alpha: f64,
    pub deform_reg: f64,
    pub ptc: f64,
    pub bg_points: f64,
    /// Samples that got colour, over all parts.
    pub coloured: u64,
    /// Samples, candidates and parts of the step's rays.
    pub parts: PartsSummary,
}

impl GradientPass {
    /// Takes the loss terms from a step's totals ([`crate::model::losses::totals`]).
    fn set_losses(&mut self, totals: &[f32]) {
        let t = |slot: u32| totals.get(slot as usize).map_or(0.0, |&v| v as f64);
        (self.photo, self.bg, self.alpha) = (
            t(loss_slots::PHOTO),
            t(loss_slots::BACKGROUND),
            t(loss_slots::ALPHA),
        );
        (self.deform_reg, self.ptc) = (t(loss_slots::DEFORM_REG), t(loss_slots::POINT_COLOR));
        self.bg_points = t(loss_slots::BG_POINTS);
        let count = |slot: u32| totals.get(slot as usize).map_or(0, |c| c.to_bits() as u64);
        self.coloured += count(loss_slots::COLOURED);
        self.parts.samples += count(loss_slots::SAMPLES);
    }
}

impl<'a> Stage<'a> {
    /// One optimisation step; with `measure`, reads back the batch's losses.
    pub fn step(&mut self, measure: bool) -> Result<Option<StepStats>> {
        let ctx = self.ctx;
        if let Some(&(at, level)) = self.pending_scales.first() {
            if self.step >= at {
                self.pending_scales.remove(0);
                self.scale_grids(level)?;
            }
        }
        self.handle_late_counts()?;
        let rays = self.draw_rays();
        let mut pass = self.record_gradients(&rays, measure)?;
        let mut enc = ctx.encoder("optimiser step");
        self.record_background_points(&mut enc, &rays.times, measure)?;
        self.kernels
            .add_step_terms(ctx, &mut enc, &self.model, &self.weights)?;
        // Where the survivors' count stayed on the device, a step whose samples overflowed
        // their buffers is not applied; the host learns of it a step or two later.
        let device_count = match self.batch.rows() {
            Rows::Device(d) => Some(&d.words),
            Rows::Host(_) => None,
        };
        if let Some(words) = device_count {
            self.late_counts.record(ctx, &mut enc, words, 0)?;
        }
        let skip_if = device_count.map(|w| (w, DeviceRows::OVERFLOW_WORD));
        ctx.in_module(crate::model::modules::OPTIMISER, || {
            self.optim.step(
                ctx,
                &mut enc,
                &self.model.param_groups()?,
                self.cfg.lr_scale(self.step - self.lr_origin) * self.lr_factor,
                skip_if,
            )
        })?;
        // The gains refit on the rays of a step that ran in one batch: its output rows are
        // the step's rays, in order.
        let rendered_words = match (&self.camera_gains, pass.parts.parts) {
            (Some(_), 1) if measure => rays.requests.len() * RAY_OUT,
            _ => 0,
        };
        let count_words = self.optim.count_words();
        if measure {
            // The loss totals and the guard's counts into one buffer, read in one wait.
            let words = loss_slots::LEN + count_words + rendered_words;
            if self.readout.len != words {
                self.readout = GpuTensor::zeros(ctx, "step readout", words)?;
            }
            enc.copy_buffer_to_buffer(
                &self.loss_totals.buffer,
                0,
                &self.readout.buffer,
                0,
                Some(4 * loss_slots::LEN as u64),
            );
            self.optim
                .record_counts_copy(&mut enc, &self.readout, loss_slots::LEN);
            if rendered_words > 0 {
                enc.copy_buffer_to_buffer(
                    &self.bufs.composite.ray_out.buffer,
                    0,
                    &self.readout.buffer,
                    4 * (loss_slots::LEN + count_words) as u64,
                    Some(4 * rendered_words as u64),
                );
            }
        }
        ctx.submit("optimiser step", enc)?;
        // The step's work goes to the device now, while the host draws the next step's rays.
        ctx.flush()?;
        self.late_counts.submitted(ctx);
        self.step += 1;
        if !measure {
            return Ok(None);
        }
        let words = self.readout.read_u32(ctx)?;
        let totals: Vec<f32> = words[..loss_slots::LEN]
            .iter()
            .map(|&w| f32::from_bits(w))
            .collect();
        pass.set_losses(&totals);
        let counts_end = loss_slots::LEN + count_words;
        let skipped = self
            .optim
            .skipped_from(ctx, &words[loss_slots::LEN..counts_end])?;
        if rendered_words > 0 {
            let rendered: Vec<f32> = words[counts_end..]
                .iter()
                .map(|&w| f32::from_bits(w))
                .collect();
            self.refit_camera_gains(&rays, &rendered);
        }
        let n = pass.parts.samples;
        Ok(Some(StepStats {
            skipped,
            step: self.step,
            photo: pass.photo,
            bg: pass.bg,
            alpha: pass.alpha,
            deform_reg: pass.deform_reg,
            ptc: pass.ptc,
            bg_points: pass.bg_points,
            color_fraction: pass.coloured as f64 / n.max(1) as f64,
            psnr: -10.0 * pass.photo.max(1e-12).log10(),
            samples: n.min(u32::MAX as u64) as u32,
            kept_fraction: pass.parts.kept_fraction(),
        }))
    }

    /// Draws the next step's rays: an image among those the schedule uses so far, then a
    /// pixel, per ray.
    pub fn draw_rays(&mut self) -> RayDraw {
        let split = &self.scene.train;
        let n_images = self.cfg.images_at(self.step, split.frames.len() as u32);
        let (w, h) = (self.scene.width, self.scene.height);
        let n = self.cfg.rays as usize;
        let mut draw = RayDraw {
            requests: Vec::with_capacity(n),
            target: Vec::with_capacity(n * RAY_TARGET),
            times: Vec::with_capacity(n),
        };
        for _ in 0..n {
            let img = self.rng.below(n_images);
            let px = self.rng.below(w * h);
            let f = &split.frames[img as usize];
            draw.requests.push([img, px]);
            let rgb = &f.rgb[px as usize * 3..px as usize * 3 + 3];
            // With per-camera gains, the render matches the pixel over its camera's gain.
            match self.camera_gains.as_ref().and_then(|g| g.gain(f.camera_id)) {
                Some(g) => {
                    draw.target
                        .extend_from_slice(&[rgb[0] / g[0], rgb[1] / g[1], rgb[2] / g[2]])
                }
                None => draw.target.extend_from_slice(rgb),
            }
            draw.target.push(f.alpha[px as usize]);
            draw.times.push(f.time);
        }
        self.sampling.jitter_seed = Some(self.rng.next_u32());
        draw
    }

    /// The forward and backward of `rays` without the optimiser: leaves the step's gradients
    /// (less the step-wide terms of [`ModelKernels::add_step_terms`]) in the model's gradient
    /// buffers. Rays whose samples exceed one batch run in parts whose gradients add up to
    /// those of the whole; with `measure`, the losses are read back (one wait).
    pub fn compute_gradients(&mut self, rays: &RayDraw, measure: bool) -> Result<GradientPass> {
        let mut pass = self.record_gradients(rays, measure)?;
        if measure {
            pass.set_losses(&self.loss_totals.read_f32(self.ctx)?);
        }
        Ok(pass)
    }

    /// [`Self::compute_gradients`], with the loss totals left on the device (in
    /// `loss_totals`) where `measure` is set: on the device's count of the survivors where
    /// it may ([`Self::counts_on_device`]), else on the host's.
    fn record_gradients(&mut self, rays: &RayDraw, measure: bool) -> Result<GradientPass> {
        let one_batch = rays.requests.len() <= self.batch.max_rays as usize;
        if self.counts_on_device && !self.host_step_due && one_batch {
            return self.record_gradients_on_device(rays, measure);
        }
        let pass = self.record_gradients_on_host(rays, measure)?;
        // Later steps leave the count on the device once one part held a step.
        self.host_step_due = pass.parts.parts != 1;
        Ok(pass)
    }

    /// One batch, its survivors' count left on the device: nothing waits. The buffers hold
    /// what the last host step measured, with headroom; a step with more survivors is flagged
    /// on the device, not applied ([`Self::step`]), and the buffers grow when the host reads
    /// the flag ([`Self::handle_late_counts`]).
    fn record_gradients_on_device(
        &mut self,
        rays: &RayDraw,
        measure: bool,
    ) -> Result<GradientPass> {
        let ctx = self.ctx;
        let scope = LossScope::of_times(&rays.times);
        let Self {
            kernels,
            bufs,
            model,
            composite,
            weights,
            ray_time,
            target,
            sampler,
            batch,
            cameras,
            sampling,
            deform_mask,
            loss_totals,
            counter,
            ..
        } = self;
        let (capacity, _) = bufs.capacity();
        batch.count_on_device(ctx, capacity, &kernels.sample_rows_per_group())?;
        ctx.in_module(crate::model::modules::SAMPLING, || {
            sampler.generate(ctx, batch, cameras, &rays.requests, 0, sampling)
        })?;
        ensure_capacity(ctx, kernels, bufs, 0, batch.n_rays, 0)?;
        let mut enc = ctx.encoder("training step");
        ray_time.write_in(ctx, &mut enc, &rays.times)?;
        target.write_in(ctx, &mut enc, &rays.target)?;
        kernels.clear_gradients(&mut enc, model)?;
        enc.clear_buffer(&loss_totals.buffer, 0, None);
        ctx.in_module(crate::model::modules::SAMPLING, || {
            sampler.filter_on_device(
                ctx,
                &mut enc,
                batch,
                sampling,
                deform_mask.as_ref(),
                counter,
            )
        })?;
        let t = TrainingBatch {
            model,
            composite,
            weights,
            scope: &scope,
            batch,
            ray_time,
            target,
        };
        kernels.forward(ctx, &mut enc, &t, bufs)?;
        kernels.accumulate_backward(ctx, &mut enc, &t, bufs)?;
        if measure {
            kernels.sum_losses(ctx, &mut enc, &t, bufs, loss_totals)?;
        }
        ctx.submit("training step", enc)?;
        // The samples and coloured samples come with the loss totals where measured.
        let candidates = batch.n_rays as u64 * batch.steps_per_ray as u64;
        Ok(GradientPass {
            coloured: bufs.color_rows().unwrap_or(0) as u64,
            parts: PartsSummary {
                samples: 0,
                candidates,
                parts: 1,
            },
            ..Default::default()
        })
    }

    /// Takes the survivor counts of earlier device steps that have arrived (no wait). Where
    /// one overflowed its buffers (that step was not applied), the buffers grow to its count
    /// with headroom, or, past what one batch may hold, the steps go back to the host's
    /// count and run in parts; either way with a notice.
    fn handle_late_counts(&mut self) -> Result<()> {
        let ctx = self.ctx;
        for words in self.late_counts.take(ctx)? {
            let (overflowed, raw) = (
                words[DeviceRows::OVERFLOW_WORD] != 0,
                words[DeviceRows::HEADER_WORDS - 1],
            );
            let (capacity, rays) = self.bufs.capacity();
            if !overflowed || raw <= capacity {
                continue;
            }
            let most = ModelKernels::max_samples(ctx);
            if raw > most {
                self.host_step_due = true;
                self.notices.push(format!("near step {}: {raw} samples survived, more than the {most} one batch holds: a step was not applied, and the steps now run in parts", self.step));
            } else {
                let candidates = self.batch.n_rays as u64 * self.batch.steps_per_ray as u64;
                ensure_capacity(ctx, &self.kernels, &mut self.bufs, raw, rays, candidates)?;
                self.notices.push(format!(
                    "near step {}: {raw} samples survived, more than the {capacity} the buffers held: a step was not applied, and the buffers grew to {}",
                    self.step,
                    self.bufs.capacity().0
                ));
            }
        }
        Ok(())
    }

    /// Resizes the step buffers to hold `samples` surviving samples (within what one batch
    /// may hold). They grow on their own as steps need; a smaller bound makes the next device
    /// steps overflow, which they survive (the tests use it).
    pub fn set_sample_capacity(&mut self, samples: u32) -> Result<()> {
        let (_, rays) = self.bufs.capacity();
        let parts = self.bufs.parts();
        // The old buffers go first, so both sets are never alive at once.
        self.bufs = self.kernels.buffers(self.ctx, 1, 1, parts)?;
        self.bufs = self.kernels.buffers(
            self.ctx,
            samples.clamp(1, ModelKernels::max_samples(self.ctx)),
            rays,
            parts,
        )?;
        Ok(())
    }

    /// Surviving samples the step buffers hold now.
    pub fn sample_capacity(&self) -> u32 {
        self.bufs.capacity().0
    }

    /// Whether the last step left its survivors' count on the device.
    pub fn last_count_on_device(&self) -> bool {
        matches!(self.batch.rows(), Rows::Device(_))
    }

    /// Waits for the device and handles every survivor count still on its way (the buffers
    /// grow where a step overflowed them), so that the next step starts settled: what the
    /// per-step host counts of a warm step are taken after.
    pub fn settle(&mut self) -> Result<()> {
        self.ctx.wait()?;
        self.handle_late_counts()
    }

    /// Warnings since the last call (overflowing samples handled), for the run's log.
    pub fn take_notices(&mut self) -> Vec<String> {
        std::mem::take(&mut self.notices)
    }

    /// [`Self::record_gradients`] on the host's count of the survivors (one wait per part).
    fn record_gradients_on_host(&mut self, rays: &RayDraw, measure: bool) -> Result<GradientPass> {
        let ctx = self.ctx;
        let scope = LossScope::of_times(&rays.times);
        let mut pass = GradientPass::default();
        // The gradients (and loss totals) are cleared in the first part's encoder: no submit
        // of its own.
        let mut cleared = false;
        let Self {
            kernels,
            bufs,
            model,
            composite,
            weights,
            ray_time,
            target,
            sampler,
            batch,
            cameras,
            sampling,
            deform_mask,
            loss_totals,
            ..
        } = self;
        pass.parts = ctx.in_module(crate::model::modules::SAMPLING, || {
            sampler.sample_in_parts(
                ctx,
                batch,
                &SampleRequest {
                    cameras,
                    requests: &rays.requests,
                    settings: sampling,
                    mask: deform_mask.as_ref(),
                },
                ModelKernels::max_samples(ctx),
                |batch, range| {
                    let n = batch.n_samples;
                    ensure_capacity(
                        ctx,
                        kernels,
                        bufs,
                        n,
                        batch.n_rays,
                        batch.n_rays as u64 * batch.steps_per_ray as u64,
                    )?;
                    let mut enc = ctx.encoder("training step");
                    ray_time.write_in(ctx, &mut enc, &rays.times[range.clone()])?;
                    target.write_in(
                        ctx,
                        &mut enc,
                        &rays.target[range.start * RAY_TARGET..range.end * RAY_TARGET],
                    )?;
                    if !cleared {
                        kernels.clear_gradients(&mut enc, model)?;
                        enc.clear_buffer(&loss_totals.buffer, 0, None);
                        cleared = true;
                    }
                    let t = TrainingBatch {
                        model,
                        composite,
                        weights,
                        scope: &scope,
                        batch,
                        ray_time,
                        target,
                    };
                    kernels.forward(ctx, &mut enc, &t, bufs)?;
                    kernels.accumulate_backward(ctx, &mut enc, &t, bufs)?;
                    if measure {
                        kernels.sum_losses(ctx, &mut enc, &t, bufs, loss_totals)?;
                    }
                    ctx.submit("training step", enc)?;
                    // Where the count stayed on the device, the loss totals carry it.
                    pass.coloured += bufs.color_rows().unwrap_or(0) as u64;
                    Ok(())
                },
            )
        })?;
        if !cleared {
            let mut enc = ctx.encoder("clear gradients");
            self.kernels.clear_gradients(&mut enc, &self.model)?;
            enc.clear_buffer(&self.loss_totals.buffer, 0, None);
            ctx.submit("clear gradients", enc)?;
        }
        Ok(pass)
    }
}
