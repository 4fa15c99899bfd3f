//! The buffers a step needs: per-sample and per-ray rows sized for a batch, and the model
//! kernels that build them ([`ModelKernels::buffers`], [`ModelKernels::inference_buffers`]).

use super::*;

/// Floats per sample in the widest per-sample buffer (the colour MLP's input gradient): what
/// bounds the samples one batch may hold.
pub(super) const WIDEST_SAMPLE_ROW: u32 = COLOR_GRAD_COLS;

/// Which optional parts of the model a batch's buffers serve: a part a model lacks gets
/// none of its buffers (each holds one value).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BufferParts {
    /// The deformation module.
    pub motion: bool,
    /// The fine stage's view-dependent colour (feature grid + colour MLP).
    pub color_mlp: bool,
}

impl BufferParts {
    /// Every part: buffers that serve any model.
    pub const ALL: Self = Self {
        motion: true,
        color_mlp: true,
    };
}

/// Per-batch intermediate buffers, sized for a batch's capacity, grouped by the part of
/// the model that owns them.
pub struct StepBuffers {
    pub(super) capacity: u32,
    pub(super) max_rays: u32,
    /// The parts of the model whose buffers are allocated.
    pub(super) parts: BufferParts,
    /// Whether the gradient buffers are allocated (training, not rendering).
    pub(super) gradients: bool,
    /// Every model's: warped points, the compositor's rows, the rays' outputs and losses.
    pub composite: CompositeBuffers,
    /// The deformation module's (one value each for a static model).
    pub motion: MotionBuffers,
    /// The fine stage's colour MLP and its packed batch (one value each without it).
    pub color: ColorBuffers,
}

/// [`StepBuffers`] of the compositing chain every model runs.
pub struct CompositeBuffers {
    pub warped: GpuTensor,
    pub comp: GpuTensor,
    pub sample_out: GpuTensor,
    pub ray_out: GpuTensor,
    pub(super) ray_grad: GpuTensor,
    pub ray_loss: GpuTensor,
    pub(super) comp_grad: GpuTensor,
    pub(super) grad_color_raw: GpuTensor,
    /// Per-sample share of the point-colour loss (written by the backward when ptc > 0).
    pub ptc_loss: GpuTensor,
}

/// [`StepBuffers`] of the deformation module.
pub struct MotionBuffers {
    pub sample_time: GpuTensor,
    /// The deformation MLP's raw input rows [features, x, t].
    pub deform_raw: GpuTensor,
    pub deform_out: GpuTensor,
    pub(super) grad_warped: GpuTensor,
    pub(super) grad_deform: GpuTensor,
    pub(super) grad_mlp_in: GpuTensor,
    pub(super) grad_feat: GpuTensor,
    pub reg_loss: GpuTensor,
    /// The deformation MLP's backward workspace (none for a static model).
    pub(super) mlp_ws: Option<MlpWorkspace>,
}

/// [`StepBuffers`] of the colour MLP's branch: the samples that get colour, packed.
pub struct ColorBuffers {
    pub(super) view_dir: GpuTensor,
    /// The colour MLP's raw input rows [k0, x', view dir] of the coloured samples.
    pub(super) color_raw: GpuTensor,
    pub(super) grad_color_in: GpuTensor,
    /// The colour MLP's backward workspace (fine stage, view-dependent colour).
    pub(super) color_ws: Option<MlpWorkspace>,
    /// Fine stage: the samples that get colour, packed.
    pub(super) color_flags: GpuTensor,
    pub(super) color_prefix: GpuTensor,
    pub(super) color_idx: GpuTensor,
    pub(super) color_count: GpuTensor,
    /// Fine stage: how many samples got colour, kept on the device, with the dispatch
    /// records of the colour branch's kernels (no wait for the count).
    pub(super) color_k: DeviceRows,
    pub(super) warped_k: GpuTensor,
    pub(super) raw_k: GpuTensor,
    pub(super) grad_raw_k: GpuTensor,
    pub(super) grad_warped_k: GpuTensor,
    /// Rows of the last forward's colour batch where the host knows them (every sample
    /// with a colour grid); `None` where they are the device count `color_k`.
    pub(super) color_rows: std::cell::Cell<Option<u32>>,
}

/// The parts of the model a step's dispatches are attributed to in the profiler
/// ([`GpuContext::in_module`]): the rows of `ndvg-train bench train`'s table.
pub mod modules {
    pub const SAMPLING: &str = "sampling and filtering";
    pub const DEFORM_GRID: &str = "deformation grid";
    pub const DEFORM_MLP: &str = "deformation MLP";
    pub const CANONICAL_GRIDS: &str = "canonical grids";
    pub const COLOR_MLP: &str = "colour MLP";
    pub const COMPOSITING: &str = "compositing";
    pub const LOSSES: &str = "losses";
    pub const COMPOSITING_BACKWARD: &str = "compositing backward";
    pub const COLOR_MLP_BACKWARD: &str = "colour MLP backward";
    pub const CANONICAL_GRIDS_BACKWARD: &str = "canonical grids backward";
    pub const DEFORM_MLP_BACKWARD: &str = "deformation MLP backward";
    pub const DEFORM_GRID_BACKWARD: &str = "deformation grid backward";
    pub const OPTIMISER: &str = "optimiser";
    /// Every module in the order of a step.
    pub const ALL: [&str; 13] = [
        SAMPLING,
        DEFORM_GRID,
        DEFORM_MLP,
        CANONICAL_GRIDS,
        COLOR_MLP,
        COMPOSITING,
        LOSSES,
        COMPOSITING_BACKWARD,
        COLOR_MLP_BACKWARD,
        CANONICAL_GRIDS_BACKWARD,
        DEFORM_MLP_BACKWARD,
        DEFORM_GRID_BACKWARD,
        OPTIMISER,
    ];
}

impl StepBuffers {
    /// The compositor's input for `batch`, whose samples' colour and density these buffers
    /// hold.
    pub fn composite_input<'a>(
        &'a self,
        settings: &'a CompositeSettings,
        batch: &'a SampleBatch,
    ) -> CompositeInput<'a> {
        CompositeInput {
            settings,
            n_rays: batch.n_rays,
            n_samples: batch.rows().bound(),
            samples: &self.composite.comp,
            segments: &batch.segments,
        }
    }

    /// The deformation at each of the samples these buffers hold (`occlusion`: whether the
    /// model's occlusion weights are on).
    pub fn deform_rows(&self, occlusion: bool) -> DeformRows<'_> {
        DeformRows {
            sample_time: &self.motion.sample_time,
            deform: &self.motion.deform_out,
            occlusion,
        }
    }

    /// Where the compositor writes its per-sample and per-ray results.
    pub fn composited(&self) -> Composited<'_> {
        Composited {
            samples: &self.composite.sample_out,
            rays: &self.composite.ray_out,
        }
    }

    /// (samples, rays) these buffers hold.
    pub fn capacity(&self) -> (u32, u32) {
        (self.capacity, self.max_rays)
    }

    /// The parts of the model these buffers serve.
    pub fn parts(&self) -> BufferParts {
        self.parts
    }

    /// An error where `m` has a part these buffers were made without (its kernels would
    /// write past their one-value stand-ins).
    pub(super) fn check_serves(&self, m: &Model, kernel: &str) -> Result<()> {
        let need = m.parts();
        if (need.motion && !self.parts.motion) || (need.color_mlp && !self.parts.color_mlp) {
            return Err(crate::NdvgError::invalid(
                kernel,
                format!(
                    "buffers made for {:?} cannot serve a model with {:?}",
                    self.parts, need
                ),
            ));
        }
        Ok(())
    }

    /// Samples that got colour in the last forward, where the host knows them (all samples
    /// with a colour grid); `None` where the count stayed on the device (the colour MLP's
    /// batch: [`ModelKernels::sum_losses`] adds it to the loss totals).
    pub fn color_rows(&self) -> Option<u32> {
        self.color.color_rows.get()
    }

    /// Samples that got colour in the last forward, read from the device where the count
    /// stayed there (a blocking wait: for tests and tools, not for a training step).
    pub fn read_color_rows(&self, ctx: &GpuContext) -> Result<u32> {
        match self.color.color_rows.get() {
            Some(n) => Ok(n),
            None => Ok(self.color.color_k.words.read_u32(ctx)?[0]),
        }
    }
}

impl ModelKernels {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self {
            grid: GridSample::new(ctx)?,
            pe: PositionalEncoding::new(ctx)?,
            // Only the grid features' encodings (columns 0..FEAT_COLS) lead to a parameter.
            mlp: Mlp::with_options(
                ctx,
                MlpShape::DEFORMATION,
                encoded(InputEncoding::DEFORMATION),
            )?
            .with_input_grad_columns(FEAT_COLS as usize)?,
            // The features and the warped position's encoding lead to parameters, the view
            // direction's encoding does not.
            color_mlp: Mlp::with_options(ctx, MlpShape::COLOR, encoded(InputEncoding::COLOR))?
                .with_input_grad_columns((FEATURE_CHANNELS + POS_COLS) as usize)?,
            glue: Glue::new(ctx)?,
            losses: losses::Losses::new(ctx)?,
            compositor: Compositor::new(ctx)?,
            tv: TotalVariation::new(ctx)?,
            scan: Scan::new(ctx)?,
            rows: RowCounter::new(ctx)?,
        })
    }

    /// The most samples one batch's buffers may hold on this device (every per-sample buffer
    /// stays within one storage binding, and the batch within the context's memory cap).
    pub fn max_samples(ctx: &GpuContext) -> u32 {
        (ctx.max_binding_bytes() / (4 * WIDEST_SAMPLE_ROW as u64))
            .min(u32::MAX as u64 / 2)
            .min(ctx.batch_sample_cap() as u64) as u32
    }

    /// Buffers for training batches of up to `max_samples` samples (at most
    /// [`Self::max_samples`]) and `max_rays` rays, of a model with the optional `parts` (the
    /// buffers of those it lacks hold one value).
    pub fn buffers(
        &self,
        ctx: &GpuContext,
        max_samples: u32,
        max_rays: u32,
        parts: BufferParts,
    ) -> Result<StepBuffers> {
        self.buffers_for(ctx, max_samples, max_rays, true, parts)
    }

    /// Buffers for the forward chain alone (rendering): the gradient buffers hold one value.
    pub fn inference_buffers(
        &self,
        ctx: &GpuContext,
        max_samples: u32,
        max_rays: u32,
        parts: BufferParts,
    ) -> Result<StepBuffers> {
        self.buffers_for(ctx, max_samples, max_rays, false, parts)
    }

    fn buffers_for(
        &self,
        ctx: &GpuContext,
        max_samples: u32,
        max_rays: u32,
        gradients: bool,
        parts: BufferParts,
    ) -> Result<StepBuffers> {
        let BufferParts { motion, color_mlp } = parts;
        if max_samples > Self::max_samples(ctx) {
            return Err(crate::NdvgError::invalid(
                "ModelKernels::buffers",
                format!(
                    "{max_samples} samples exceed the {} one batch holds on this device (its largest storage binding is {} bytes); run the rays in parts",
                    Self::max_samples(ctx),
                    ctx.max_binding_bytes()
                ),
            ));
        }
        let n = max_samples.max(1) as usize;
        let r = max_rays.max(1) as usize;
        let t = |label: &str, len: usize| GpuTensor::empty(ctx, label, len);
        let g =
            |label: &str, len: usize| GpuTensor::empty(ctx, label, if gradients { len } else { 1 });
        // The deformation module's buffers, and their gradients.
        let d =
            |label: &str, len: usize| GpuTensor::empty(ctx, label, if motion { len } else { 1 });
        let dg = |label: &str, len: usize| {
            GpuTensor::empty(ctx, label, if motion && gradients { len } else { 1 })
        };
        // The colour MLP's buffers, and their gradients.
        let c =
            |label: &str, len: usize| GpuTensor::empty(ctx, label, if color_mlp { len } else { 1 });
        let cg = |label: &str, len: usize| {
            GpuTensor::empty(ctx, label, if color_mlp && gradients { len } else { 1 })
        };
        Ok(StepBuffers {
            capacity: max_samples,
            max_rays,
            parts,
            gradients,
            composite: CompositeBuffers {
                warped: t("warped points", n * 3)?,
                comp: t("compositor input", n * SAMPLE_IN as usize)?,
                sample_out: t("sample weights", n * SAMPLE_OUT as usize)?,
                ray_out: t("ray outputs", r * RAY_OUT as usize)?,
                ray_grad: g("ray gradients", r * RAY_GRAD as usize)?,
                ray_loss: t("ray losses", r * crate::shared::rows::RAY_LOSS as usize)?,
                comp_grad: g("sample gradients", n * SAMPLE_GRAD as usize)?,
                grad_color_raw: g("raw colour gradients", n * 3)?,
                ptc_loss: g("point-colour losses", n)?,
            },
            motion: MotionBuffers {
                sample_time: d("sample time", n)?,
                deform_raw: d("deformation MLP raw input", n * DEFORM_RAW as usize)?,
                // The renderer's marcher reads the offsets (zero for a static model).
                deform_out: if gradients {
                    d("deformation MLP output", n * 4)?
                } else {
                    t("deformation MLP output", n * 4)?
                },
                grad_warped: dg("warped point gradients", n * 3)?,
                grad_deform: dg("deformation output gradients", n * 4)?,
                grad_mlp_in: dg("deformation MLP input gradients", n * FEAT_COLS as usize)?,
                grad_feat: dg("feature gradients", n * 4)?,
                reg_loss: dg("regulariser losses", n)?,
                mlp_ws: if motion && gradients {
                    Some(self.mlp.workspace(ctx)?)
                } else {
                    None
                },
            },
            color: ColorBuffers {
                view_dir: t("view directions", n * 3)?,
                color_raw: c("colour MLP raw input", n * COLOR_RAW as usize)?,
                grad_color_in: cg("colour MLP input gradients", n * COLOR_GRAD_COLS as usize)?,
                color_ws: if color_mlp && gradients {
                    Some(self.color_mlp.workspace(ctx)?)
                } else {
                    None
                },
                color_flags: c("colour flags", n)?,
                color_prefix: c("colour flag prefix", n)?,
                color_idx: c("coloured samples", n)?,
                color_count: t("coloured sample count", 1)?,
                // Workgroup sizes of the kernels that run over the coloured samples.
                color_k: DeviceRows::new(
                    ctx,
                    "coloured samples (device count)",
                    n as u32,
                    &[
                        Glue::ROWS_PER_GROUP,
                        crate::kernels::grid::WG,
                        crate::kernels::encoding::WG,
                        self.color_mlp.rows_per_group(),
                    ],
                )?,
                warped_k: c("coloured warped points", n * 3)?,
                raw_k: c("coloured raw colours", n * 3)?,
                grad_raw_k: cg("coloured raw colour gradients", n * 3)?,
                grad_warped_k: GpuTensor::empty(
                    ctx,
                    "coloured warped point gradients",
                    if motion && color_mlp && gradients {
                        n * 3
                    } else {
                        1
                    },
                )?,
                color_rows: std::cell::Cell::new(None),
            },
        })
    }
}
