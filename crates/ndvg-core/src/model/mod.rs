//! The NDVG model on the GPU: the forward and backward chain of both stages (deformation
//! module -> canonical module -> compositing -> losses).
//!
//! Per batch, in order: each sample's time; deformation features at x; the MLP input
//! [PE(features), PE(x), PE(t)] (44 + 33 + 11 = 88, the reference's order); dx and the
//! occlusion logit; x' = x + dx; density at x'; colour at x', from a 3-channel grid (coarse)
//! or from the colour MLP on [k0 (12), PE_5(x') (33), PE_4(view dir) (27)] (fine);
//! compositing; the photometric and background losses. The backward runs it in reverse.
//!
//! The MLPs encode their inputs as they load them ([`InputEncoding`]): the chain writes only
//! the raw rows ([features, x, t] and [k0, x', view dir]), and the input gradients only of
//! the encoded columns that lead to a parameter (the features', and x''s for the warp).
//!
//! The fine stage evaluates colour only for samples whose weight exceeds
//! `LossWeights::color_thres` (the reference's `fast_color_thres`): a first compositing
//! pass gives the weights, stream compaction packs the kept samples, the colour branch runs
//! on those alone, and the second pass composites with colour 0 elsewhere. That needs one
//! read-back of the kept count per batch (to size the colour MLP's dispatch).
//!
//! A step whose samples do not fit one storage binding runs as several batches (parts of its
//! rays): [`LossScope`] keeps every loss a mean over the whole step, the gradients of the
//! parts add up in the model's gradient buffers ([`ModelKernels::clear_gradients`] once,
//! [`ModelKernels::accumulate_backward`] per part, [`ModelKernels::add_step_terms`] once),
//! and [`ModelKernels::max_samples`] is the most samples one batch may have.

pub(crate) mod glue;
pub mod losses;

pub use glue::Glue;
pub use losses::Losses;

use crate::data::Aabb;
use crate::gpu::{DeviceRows, GpuContext, GpuTensor, Rows};
use crate::kernels::composite::{CompositeSettings, Compositor, RAY_GRAD, RAY_OUT, SAMPLE_GRAD, SAMPLE_IN, SAMPLE_OUT};
use crate::kernels::mlp::{InputEncoding, MlpShape};
use crate::kernels::{DenseGrid, GridSample, MatrixView, Mlp, MlpOptions, MlpWorkspace, PositionalEncoding, RowCounter, SampleBatch, Scan, TotalVariation};
use crate::Result;

/// Positional-encoding frequencies (ALGORITHM.md section 2).
pub const POS_FREQS: u32 = 5;
pub const TIME_FREQS: u32 = 5;
/// Channels of the deformation feature grid.
pub const DEFORM_CHANNELS: u32 = 4;
/// Channels of the fine stage's feature grid k0.
pub const FEATURE_CHANNELS: u32 = 12;
/// View-direction encoding frequencies of the colour MLP.
pub const VIEW_FREQS: u32 = 4;
/// The deformation MLP's raw input row: [features 4, x 3, t 1].
const DEFORM_RAW: u32 = 8;
/// Encoded columns of the features: the deformation MLP's input gradient covers these.
const FEAT_COLS: u32 = 44;
const POS_COLS: u32 = 33;
/// The colour MLP's raw input row: [k0 12, x' 3, view dir 3].
const COLOR_RAW: u32 = 18;
/// The colour MLP's input-gradient columns: k0 and PE(x'), 45, padded to vec4s.
const COLOR_GRAD_COLS: u32 = 48;
const _: () = {
    assert!(InputEncoding::DEFORMATION.raw_width() == DEFORM_RAW as usize && InputEncoding::COLOR.raw_width() == COLOR_RAW as usize);
    assert!(COLOR_GRAD_COLS == (FEATURE_CHANNELS + POS_COLS).div_ceil(4) * 4);
    let (d, c) = (InputEncoding::DEFORMATION.segments, InputEncoding::COLOR.segments);
    assert!(d[0].freqs == TIME_FREQS as usize && d[1].freqs == POS_FREQS as usize && d[2].freqs == TIME_FREQS as usize);
    assert!(c[0].dims == FEATURE_CHANNELS as usize && c[1].freqs == POS_FREQS as usize && c[2].freqs == VIEW_FREQS as usize);
    assert!(d[0].encoded_width() == FEAT_COLS as usize && c[1].encoded_width() == POS_COLS as usize);
};

/// The canonical module's colour part.
pub enum Canonical {
    /// Coarse stage: colour = sigmoid(3-channel grid at x').
    ColorGrid { grid: DenseGrid },
    /// Fine stage: colour = sigmoid(colour MLP([k0(x'), PE(x'), PE(view dir)])).
    FeatureMlp { grid: DenseGrid, mlp: GpuTensor },
}

impl Canonical {
    /// The colour grid (coarse) or the feature grid k0 (fine).
    pub fn grid(&self) -> &DenseGrid {
        match self {
            Canonical::ColorGrid { grid } | Canonical::FeatureMlp { grid, .. } => grid,
        }
    }

    /// The colour MLP (fine stage).
    pub fn mlp(&self) -> Option<&GpuTensor> {
        match self {
            Canonical::ColorGrid { .. } => None,
            Canonical::FeatureMlp { mlp, .. } => Some(mlp),
        }
    }
}

/// The deformation module's tensors (its parameters, or their gradients): the feature grid
/// over the box and the MLP that maps [PE(features), PE(x), PE(t)] to the offset dx into
/// canonical space and the occlusion logit.
pub struct Deformation {
    pub grid: DenseGrid,
    pub mlp: GpuTensor,
    /// Whether the occlusion weights are on: w_occ = sigmoid(logit). Off, w_occ = 1 and the
    /// logit (the MLP's fourth output, kept so the kernels' vec4 rows stay as they are) gets
    /// no gradient, so its parameters stay at their initial zeros and are not saved.
    pub occlusion: bool,
}

/// A deformation module's host tensors: the grid's resolution, the grid (channel-major) and
/// the flat MLP (the full 88-64-64-64-4 shape), and whether the occlusion weights are on.
#[derive(Clone, Copy)]
pub struct HostDeformation<'a> {
    pub res: [u32; 3],
    pub grid: &'a [f32],
    pub mlp: &'a [f32],
    pub occlusion: bool,
}

/// The deformation MLP without its occlusion output: 88-64-64-64-3, as a checkpoint holds it
/// where the occlusion weights are off.
pub const DEFORMATION_WITHOUT_OCCLUSION: MlpShape = MlpShape { out_dim: 3, ..MlpShape::DEFORMATION };

/// The deformation MLP's parameters less those of its occlusion output (the last layer's
/// fourth row and bias).
pub fn without_occlusion_output(mlp: &[f32]) -> Vec<f32> {
    let shape = MlpShape::DEFORMATION;
    let (w, b) = shape.offsets()[shape.n_layers - 1];
    let fan_in = shape.hidden;
    let mut out = mlp[..w + 3 * fan_in].to_vec();
    out.extend_from_slice(&mlp[b..b + 3]);
    out
}

/// The full deformation MLP from one without its occlusion output, whose parameters are
/// zeros (as they start and stay with the occlusion weights off).
pub fn with_zero_occlusion_output(mlp: &[f32]) -> Vec<f32> {
    let shape = MlpShape::DEFORMATION;
    let (w, _) = shape.offsets()[shape.n_layers - 1];
    let fan_in = shape.hidden;
    let mut out = mlp[..w + 3 * fan_in].to_vec();
    out.extend(std::iter::repeat_n(0.0, fan_in));
    out.extend_from_slice(&mlp[w + 3 * fan_in..]);
    out.push(0.0);
    out
}

/// The canonical module's colour part as host tensors.
#[derive(Clone, Copy)]
pub enum HostColor<'a> {
    /// The coarse stage's 3-channel colour grid.
    Grid(&'a [f32]),
    /// The fine stage's feature grid k0 and colour MLP.
    FeatureMlp { features: &'a [f32], mlp: &'a [f32] },
}

/// Parameters of a model of either stage (the coarse one has a colour grid, the fine one a
/// feature grid and the colour MLP). A model being trained has gradient buffers of the same
/// shapes; one loaded for rendering has none.
pub struct Model {
    pub bounds: Aabb,
    /// `None` for a static scene (motion off): x' = x and w_occ = 1, and nothing of the
    /// module is allocated, dispatched or saved.
    pub deformation: Option<Deformation>,
    pub density: DenseGrid,
    pub canonical: Canonical,
    /// Fine stage: warped samples in empty voxels of this mask get alpha 0.
    pub canonical_mask: Option<crate::kernels::OccupancyMask>,
    /// `None` for an inference model ([`Model::without_gradients`]).
    pub grads: Option<ModelGrads>,
}

/// A model's gradient buffers, one per parameter tensor.
pub struct ModelGrads {
    pub deformation: Option<Deformation>,
    pub density: DenseGrid,
    /// Of the colour grid (coarse) or the feature grid (fine).
    pub canonical_grid: DenseGrid,
    /// Of the colour MLP (fine).
    pub color_mlp: Option<GpuTensor>,
}

impl ModelGrads {
    /// Zeroed gradients shaped like `m`'s parameters.
    pub fn for_model(ctx: &GpuContext, m: &Model) -> Result<Self> {
        Ok(Self {
            deformation: m
                .deformation
                .as_ref()
                .map(|d| -> Result<Deformation> {
                    Ok(Deformation { grid: d.grid.zeros_like(ctx, "grad deformation grid")?, mlp: GpuTensor::zeros(ctx, "grad deformation MLP", d.mlp.len)?, occlusion: d.occlusion })
                })
                .transpose()?,
            density: m.density.zeros_like(ctx, "grad density")?,
            canonical_grid: m.canonical.grid().zeros_like(ctx, "grad canonical colour grid")?,
            color_mlp: m.canonical.mlp().map(|mlp| GpuTensor::zeros(ctx, "grad colour MLP", mlp.len)).transpose()?,
        })
    }
}

/// Loss weights of the terms this chain computes.
#[derive(Clone, Copy, Debug)]
pub struct LossWeights {
    pub bg: f32,
    /// Silhouette: mean (1 - T_end - alpha)^2 over rays, the rendered opacity against the
    /// pixel's alpha (0 in the paper; it keeps objects the background colour hides).
    pub alpha: f32,
    pub deform_tv: f32,
    /// Mean |dx| over non-canonical samples.
    pub deform_norm: f32,
    /// Mean |dx| over samples at t == 0.
    pub canonical: f32,
    /// Point-colour loss: sum over rays and kept samples of stopgrad(w) |occ c - C_gt|^2 / rays
    /// (the colour after occlusion, as the compositor uses it).
    pub ptc: f32,
    /// Fine stage: colour is evaluated only where the sample weight exceeds this (0 keeps
    /// every sample of non-zero weight, which is exact).
    pub color_thres: f32,
    /// Whether the deformation grid is trained. False is the paper's "without the
    /// deformation grid" ablation: the grid stays zero, so the MLP sees constant feature
    /// columns (the same function class as an MLP on [PE(x), PE(t)] alone), and its
    /// backward, total variation and input gradient are not dispatched.
    pub deform_grid: bool,
}

/// What the losses of a batch are means over: the whole step's rays, of which the batch may
/// be one part.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LossScope {
    /// Rays of the whole step (the photometric, background, point-colour and d_norm means).
    pub rays: u32,
    /// Of those, the rays at the canonical time t = 0 (the canonical regulariser's mean).
    pub canonical_rays: u32,
}

impl LossScope {
    /// The scope of a step whose rays have these times.
    pub fn of_times(times: &[f32]) -> Self {
        Self { rays: times.len() as u32, canonical_rays: times.iter().filter(|&&t| t == 0.0).count() as u32 }
    }
}

/// Floats per sample in the widest per-sample buffer (the colour MLP's input gradient): what
/// bounds the samples one batch may hold.
const WIDEST_SAMPLE_ROW: u32 = COLOR_GRAD_COLS;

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
    pub const ALL: Self = Self { motion: true, color_mlp: true };
}

/// Per-batch intermediate buffers, sized for a batch's capacity.
pub struct StepBuffers {
    capacity: u32,
    max_rays: u32,
    /// The parts of the model whose buffers are allocated.
    parts: BufferParts,
    /// Whether the gradient buffers are allocated (training, not rendering).
    gradients: bool,
    pub sample_time: GpuTensor,
    /// The deformation MLP's raw input rows [features, x, t].
    pub deform_raw: GpuTensor,
    pub deform_out: GpuTensor,
    pub warped: GpuTensor,
    pub comp: GpuTensor,
    pub sample_out: GpuTensor,
    pub ray_out: GpuTensor,
    ray_grad: GpuTensor,
    pub ray_loss: GpuTensor,
    comp_grad: GpuTensor,
    grad_warped: GpuTensor,
    grad_color_raw: GpuTensor,
    grad_deform: GpuTensor,
    grad_mlp_in: GpuTensor,
    grad_feat: GpuTensor,
    pub reg_loss: GpuTensor,
    view_dir: GpuTensor,
    /// The colour MLP's raw input rows [k0, x', view dir] of the coloured samples.
    color_raw: GpuTensor,
    grad_color_in: GpuTensor,
    /// The deformation MLP's backward workspace (none for a static model).
    mlp_ws: Option<MlpWorkspace>,
    /// The colour MLP's backward workspace (fine stage, view-dependent colour).
    color_ws: Option<MlpWorkspace>,
    /// Fine stage: the samples that get colour, packed.
    color_flags: GpuTensor,
    color_prefix: GpuTensor,
    color_idx: GpuTensor,
    color_count: GpuTensor,
    warped_k: GpuTensor,
    raw_k: GpuTensor,
    grad_raw_k: GpuTensor,
    grad_warped_k: GpuTensor,
    /// Fine stage: how many samples got colour, kept on the device, with the dispatch
    /// records of the colour branch's kernels (no wait for the count).
    color_k: DeviceRows,
    /// Rows of the last forward's colour batch where the host knows them (every sample
    /// with a colour grid); `None` where they are the device count `color_k`.
    color_rows: std::cell::Cell<Option<u32>>,
    /// Per-sample share of the point-colour loss (written by the backward when ptc > 0).
    pub ptc_loss: GpuTensor,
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

/// Options of an MLP that encodes its raw input rows with `e`.
fn encoded(e: InputEncoding) -> MlpOptions {
    MlpOptions { encoding: Some(e), ..Default::default() }
}

/// The compiled kernels the chain uses.
pub struct ModelKernels {
    grid: GridSample,
    pe: PositionalEncoding,
    pub mlp: Mlp,
    pub color_mlp: Mlp,
    glue: Glue,
    losses: losses::Losses,
    compositor: Compositor,
    tv: TotalVariation,
    scan: Scan,
    rows: RowCounter,
}

impl StepBuffers {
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
    fn check_serves(&self, m: &Model, kernel: &str) -> Result<()> {
        let need = m.parts();
        if (need.motion && !self.parts.motion) || (need.color_mlp && !self.parts.color_mlp) {
            return Err(crate::NdvgError::invalid(kernel, format!("buffers made for {:?} cannot serve a model with {:?}", self.parts, need)));
        }
        Ok(())
    }

    /// Samples that got colour in the last forward, where the host knows them (all samples
    /// with a colour grid); `None` where the count stayed on the device (the colour MLP's
    /// batch: [`ModelKernels::sum_losses`] adds it to the loss totals).
    pub fn color_rows(&self) -> Option<u32> {
        self.color_rows.get()
    }

    /// Samples that got colour in the last forward, read from the device where the count
    /// stayed there (a blocking wait: for tests and tools, not for a training step).
    pub fn read_color_rows(&self, ctx: &GpuContext) -> Result<u32> {
        match self.color_rows.get() {
            Some(n) => Ok(n),
            None => Ok(self.color_k.words.read_u32(ctx)?[0]),
        }
    }
}

impl ModelKernels {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self {
            grid: GridSample::new(ctx)?,
            pe: PositionalEncoding::new(ctx)?,
            // Only the grid features' encodings (columns 0..FEAT_COLS) lead to a parameter.
            mlp: Mlp::with_options(ctx, MlpShape::DEFORMATION, encoded(InputEncoding::DEFORMATION))?.with_input_grad_columns(FEAT_COLS as usize)?,
            // The features and the warped position's encoding lead to parameters, the view
            // direction's encoding does not.
            color_mlp: Mlp::with_options(ctx, MlpShape::COLOR, encoded(InputEncoding::COLOR))?.with_input_grad_columns((FEATURE_CHANNELS + POS_COLS) as usize)?,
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
        (ctx.max_binding_bytes() / (4 * WIDEST_SAMPLE_ROW as u64)).min(u32::MAX as u64 / 2).min(ctx.batch_sample_cap() as u64) as u32
    }

    /// Buffers for training batches of up to `max_samples` samples (at most
    /// [`Self::max_samples`]) and `max_rays` rays, of a model with the optional `parts` (the
    /// buffers of those it lacks hold one value).
    pub fn buffers(&self, ctx: &GpuContext, max_samples: u32, max_rays: u32, parts: BufferParts) -> Result<StepBuffers> {
        self.buffers_for(ctx, max_samples, max_rays, true, parts)
    }

    /// Buffers for the forward chain alone (rendering): the gradient buffers hold one value.
    pub fn inference_buffers(&self, ctx: &GpuContext, max_samples: u32, max_rays: u32, parts: BufferParts) -> Result<StepBuffers> {
        self.buffers_for(ctx, max_samples, max_rays, false, parts)
    }

    fn buffers_for(&self, ctx: &GpuContext, max_samples: u32, max_rays: u32, gradients: bool, parts: BufferParts) -> Result<StepBuffers> {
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
        let g = |label: &str, len: usize| GpuTensor::empty(ctx, label, if gradients { len } else { 1 });
        // The deformation module's buffers, and their gradients.
        let d = |label: &str, len: usize| GpuTensor::empty(ctx, label, if motion { len } else { 1 });
        let dg = |label: &str, len: usize| GpuTensor::empty(ctx, label, if motion && gradients { len } else { 1 });
        // The colour MLP's buffers, and their gradients.
        let c = |label: &str, len: usize| GpuTensor::empty(ctx, label, if color_mlp { len } else { 1 });
        let cg = |label: &str, len: usize| GpuTensor::empty(ctx, label, if color_mlp && gradients { len } else { 1 });
        Ok(StepBuffers {
            capacity: max_samples,
            max_rays,
            parts,
            gradients,
            sample_time: d("sample time", n)?,
            deform_raw: d("deformation MLP raw input", n * DEFORM_RAW as usize)?,
            // The renderer's marcher reads the offsets (zero for a static model).
            deform_out: if gradients { d("deformation MLP output", n * 4)? } else { t("deformation MLP output", n * 4)? },
            warped: t("warped points", n * 3)?,
            comp: t("compositor input", n * SAMPLE_IN as usize)?,
            sample_out: t("sample weights", n * SAMPLE_OUT as usize)?,
            ray_out: t("ray outputs", r * RAY_OUT as usize)?,
            ray_grad: g("ray gradients", r * RAY_GRAD as usize)?,
            ray_loss: t("ray losses", r * crate::shared::rows::RAY_LOSS as usize)?,
            comp_grad: g("sample gradients", n * SAMPLE_GRAD as usize)?,
            grad_warped: dg("warped point gradients", n * 3)?,
            grad_color_raw: g("raw colour gradients", n * 3)?,
            grad_deform: dg("deformation output gradients", n * 4)?,
            grad_mlp_in: dg("deformation MLP input gradients", n * FEAT_COLS as usize)?,
            grad_feat: dg("feature gradients", n * 4)?,
            reg_loss: dg("regulariser losses", n)?,
            view_dir: t("view directions", n * 3)?,
            color_raw: c("colour MLP raw input", n * COLOR_RAW as usize)?,
            grad_color_in: cg("colour MLP input gradients", n * COLOR_GRAD_COLS as usize)?,
            mlp_ws: if motion && gradients { Some(self.mlp.workspace(ctx)?) } else { None },
            color_ws: if color_mlp && gradients { Some(self.color_mlp.workspace(ctx)?) } else { None },
            color_flags: c("colour flags", n)?,
            color_prefix: c("colour flag prefix", n)?,
            color_idx: c("coloured samples", n)?,
            color_count: t("coloured sample count", 1)?,
            // Workgroup sizes of the kernels that run over the coloured samples.
            color_k: DeviceRows::new(
                ctx,
                "coloured samples (device count)",
                n as u32,
                &[Glue::ROWS_PER_GROUP, crate::kernels::grid::WG, crate::kernels::encoding::WG, self.color_mlp.rows_per_group()],
            )?,
            warped_k: c("coloured warped points", n * 3)?,
            raw_k: c("coloured raw colours", n * 3)?,
            grad_raw_k: cg("coloured raw colour gradients", n * 3)?,
            grad_warped_k: GpuTensor::empty(ctx, "coloured warped point gradients", if motion && color_mlp && gradients { n * 3 } else { 1 })?,
            color_rows: std::cell::Cell::new(None),
            ptc_loss: g("point-colour losses", n)?,
        })
    }

    /// Records the forward chain and the losses for `batch` (rays with times `ray_time` and
    /// target colours `target` [rays][3]), as shares of means over `scope`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: &Model,
        s: &CompositeSettings,
        w: &LossWeights,
        scope: &LossScope,
        batch: &SampleBatch,
        ray_time: &GpuTensor,
        target: &GpuTensor,
        b: &StepBuffers,
    ) -> Result<()> {
        let rows = batch.rows();
        let n = rows.bound();
        if n > b.capacity || batch.n_rays > b.max_rays {
            return Err(crate::NdvgError::invalid("ModelKernels::forward", format!("{n} samples / {} rays exceed buffers for {} / {}", batch.n_rays, b.capacity, b.max_rays)));
        }
        if n > 0 {
            if m.deformation.is_some() {
                ctx.in_module(modules::DEFORM_GRID, || self.gather_time(ctx, enc, batch, ray_time, b))?;
            }
            self.deform_and_density(ctx, enc, m, &batch.sample_geom, rows, b)?;
            ctx.in_module(modules::CANONICAL_GRIDS, || self.mask_canonical(ctx, enc, m, rows, b))?;
            // The fine stage needs the weights first (they do not depend on colour), to
            // colour only the samples whose weight exceeds the threshold.
            if matches!(m.canonical, Canonical::FeatureMlp { .. }) {
                ctx.in_module(modules::COMPOSITING, || self.compositor.forward(ctx, enc, s, batch.n_rays, n, &b.comp, &batch.segments, &b.sample_out, &b.ray_out))?;
            }
            self.color_weighted_samples(ctx, enc, m, w.color_thres, batch, b)?;
        }
        ctx.in_module(modules::COMPOSITING, || self.compositor.forward(ctx, enc, s, batch.n_rays, n, &b.comp, &batch.segments, &b.sample_out, &b.ray_out))?;
        ctx.in_module(modules::LOSSES, || self.losses.ray_losses(ctx, enc, batch.n_rays, scope, w.bg, w.alpha, &b.ray_out, target, &b.ray_grad, &b.ray_loss))
    }

    /// The deformation module and the density at x' for `n` points (rows of `geom`: x, y, z,
    /// distance) at the times already in `b.sample_time`: fills the MLP input and output,
    /// the warped points, and columns 0 (density), 1 (w_occ) and 5 of the compositor input.
    /// A model without a deformation module takes x' = x (see [`Self::canonical_and_density`]).
    pub fn deform_and_density<'r>(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, m: &Model, geom_t: &GpuTensor, n: impl Into<Rows<'r>>, b: &StepBuffers) -> Result<()> {
        let n: Rows = n.into();
        b.check_serves(m, "ModelKernels::deform_and_density")?;
        let Some(d) = &m.deformation else {
            return self.canonical_and_density(ctx, enc, m, geom_t, n, b);
        };
        let geom = MatrixView::dense(geom_t, 4);
        let raw = |column| MatrixView::columns(&b.deform_raw, DEFORM_RAW, column);
        ctx.in_module(modules::DEFORM_GRID, || -> Result<()> {
            self.grid.forward(ctx, enc, &d.grid, geom, n, raw(0))?;
            self.glue.copy_columns(ctx, enc, n, 3, None, geom, raw(DEFORM_CHANNELS))?;
            self.glue.copy_columns(ctx, enc, n, 1, None, MatrixView::dense(&b.sample_time, 1), raw(DEFORM_CHANNELS + 3))
        })?;
        ctx.in_module(modules::DEFORM_MLP, || -> Result<()> {
            self.mlp.forward(ctx, enc, &d.mlp, n, MatrixView::dense(&b.deform_raw, DEFORM_RAW), MatrixView::dense(&b.deform_out, 4))?;
            self.glue.warp_forward(ctx, enc, n, geom_t, &b.sample_time, &b.deform_out, d.occlusion, &b.warped, &b.comp)
        })?;
        self.density_at_warped(ctx, enc, m, n, b)
    }

    /// The density at x' = x, with w_occ = 1: a model without a deformation module, or any
    /// model seen in its canonical space.
    pub fn canonical_and_density<'r>(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, m: &Model, geom_t: &GpuTensor, n: impl Into<Rows<'r>>, b: &StepBuffers) -> Result<()> {
        let n: Rows = n.into();
        ctx.in_module(modules::CANONICAL_GRIDS, || self.glue.identity_warp(ctx, enc, n, geom_t, &b.warped, &b.comp))?;
        self.density_at_warped(ctx, enc, m, n, b)
    }

    fn density_at_warped<'r>(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, m: &Model, n: impl Into<Rows<'r>>, b: &StepBuffers) -> Result<()> {
        let n: Rows = n.into();
        ctx.in_module(modules::CANONICAL_GRIDS, || self.grid.forward(ctx, enc, &m.density, MatrixView::dense(&b.warped, 3), n, MatrixView::columns(&b.comp, SAMPLE_IN, 0)))
    }

    /// Canonical-space filtering (fine stage) and the colour of every sample of `batch`
    /// whose weight in `b.sample_out` exceeds `color_thres` (the colour grid colours them
    /// all): the colour columns of `b.comp`, 0 for the rest. The fine stage submits `enc`
    /// and reads back the coloured count once, to size the colour MLP's dispatch.
    pub fn color_weighted_samples(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, m: &Model, color_thres: f32, batch: &SampleBatch, b: &StepBuffers) -> Result<()> {
        b.check_serves(m, "ModelKernels::color_weighted_samples")?;
        let module = if matches!(m.canonical, Canonical::ColorGrid { .. }) { modules::CANONICAL_GRIDS } else { modules::COLOR_MLP };
        ctx.in_module(module, || self.color_weighted_samples_inner(ctx, enc, m, color_thres, batch, b))
    }

    fn color_weighted_samples_inner(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, m: &Model, color_thres: f32, batch: &SampleBatch, b: &StepBuffers) -> Result<()> {
        let rows = batch.rows();
        let n = rows.bound();
        match &m.canonical {
            Canonical::ColorGrid { grid, .. } => {
                self.grid.forward(ctx, enc, grid, MatrixView::dense(&b.warped, 3), rows, MatrixView::columns(&b.comp, SAMPLE_IN, 2))?;
                self.glue.color_forward(ctx, enc, rows, &b.comp)?;
                // Every sample is coloured: as many as there are samples, if the host knows them.
                b.color_rows.set(match rows {
                    Rows::Host(n) => Some(n),
                    Rows::Device(_) => None,
                });
            }
            Canonical::FeatureMlp { grid, mlp, .. } => {
                if n > b.color_k.capacity {
                    return Err(crate::NdvgError::invalid("ModelKernels::color_weighted_samples", format!("{n} samples for buffers of {}", b.color_k.capacity)));
                }
                if let Rows::Device(_) = rows {
                    // The compaction runs over every slot: those past the count keep no flag.
                    enc.clear_buffer(&b.color_flags.buffer, 0, None);
                }
                self.glue.color_keep_flags(ctx, enc, rows, color_thres, &b.sample_out, &b.color_flags)?;
                self.scan.compact(ctx, enc, &b.color_flags, n, &b.color_prefix, &b.color_idx, &b.color_count)?;
                // The count k stays on the device: the branch's kernels run over it by
                // indirect dispatch, so the host records on without waiting for it.
                self.rows.record(ctx, enc, &b.color_count, &b.color_k)?;
                b.color_rows.set(None);
                let k = &b.color_k;
                // x' of the coloured samples stays in a buffer of its own too: the grid
                // lookup writes k0 into the raw rows, so it cannot read x' there.
                let raw = |column| MatrixView::columns(&b.color_raw, COLOR_RAW, column);
                let (warped, warped_k) = (MatrixView::dense(&b.warped, 3), MatrixView::dense(&b.warped_k, 3));
                self.glue.copy_columns(ctx, enc, k, 3, Some(&b.color_idx), warped, warped_k)?;
                self.glue.copy_columns(ctx, enc, k, 3, None, warped_k, raw(FEATURE_CHANNELS))?;
                self.glue.view_dirs(ctx, enc, rows, &batch.sample_ray, &batch.rays, &b.view_dir)?;
                self.glue.copy_columns(ctx, enc, k, 3, Some(&b.color_idx), MatrixView::dense(&b.view_dir, 3), raw(FEATURE_CHANNELS + 3))?;
                ctx.in_module(modules::CANONICAL_GRIDS, || self.grid.forward(ctx, enc, grid, warped_k, k, raw(0)))?;
                self.color_mlp.forward(ctx, enc, mlp, k, MatrixView::dense(&b.color_raw, COLOR_RAW), MatrixView::dense(&b.raw_k, 3))?;
                self.glue.scatter_color(ctx, enc, n, k, &b.color_idx, &b.raw_k, &b.comp)?;
            }
        }
        Ok(())
    }

    /// The colour of `n` points already deformed by [`Self::deform_and_density`] (x' in
    /// `b.warped`), each seen along its unit direction in `dirs` [n][3]: the compositor's
    /// colour columns of `b.comp`, after the sigmoid. What a scene export colours its mesh
    /// with; no weights or threshold are involved.
    pub fn colors_at(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, m: &Model, n: u32, dirs: &GpuTensor, b: &StepBuffers) -> Result<()> {
        b.check_serves(m, "ModelKernels::colors_at")?;
        if n > b.capacity || dirs.len < 3 * n as usize {
            return Err(crate::NdvgError::invalid("ModelKernels::colors_at", format!("{n} points with {} direction floats exceed buffers for {}", dirs.len, b.capacity)));
        }
        let warped = MatrixView::dense(&b.warped, 3);
        match &m.canonical {
            Canonical::ColorGrid { grid, .. } => {
                self.grid.forward(ctx, enc, grid, warped, n, MatrixView::columns(&b.comp, SAMPLE_IN, 2))?;
                self.glue.color_forward(ctx, enc, n, &b.comp)
            }
            Canonical::FeatureMlp { grid, mlp, .. } => {
                let raw = |column| MatrixView::columns(&b.color_raw, COLOR_RAW, column);
                self.glue.copy_columns(ctx, enc, n, 3, None, warped, raw(FEATURE_CHANNELS))?;
                self.glue.copy_columns(ctx, enc, n, 3, None, MatrixView::dense(dirs, 3), raw(FEATURE_CHANNELS + 3))?;
                self.grid.forward(ctx, enc, grid, warped, n, raw(0))?;
                self.color_mlp.forward(ctx, enc, mlp, n, MatrixView::dense(&b.color_raw, COLOR_RAW), MatrixView::dense(&b.raw_k, 3))?;
                // Every point is "coloured": the packed rows are the identity.
                b.color_idx.write(ctx, &(0..n).collect::<Vec<u32>>())?;
                self.glue.scatter_color(ctx, enc, n, n, &b.color_idx, &b.raw_k, &b.comp)
            }
        }
    }

    /// Warped samples outside the model's box, or (fine stage) in empty voxels of the
    /// canonical mask, get alpha 0.
    pub fn mask_canonical<'r>(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, m: &Model, n: impl Into<Rows<'r>>, b: &StepBuffers) -> Result<()> {
        let n: Rows = n.into();
        self.glue.mask_canonical(ctx, enc, n, &m.bounds, m.canonical_mask.as_ref(), &b.warped, &b.comp)
    }

    /// Each sample's time from its ray's (`ray_time` [rays]) into `b.sample_time`.
    pub fn gather_time(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, batch: &SampleBatch, ray_time: &GpuTensor, b: &StepBuffers) -> Result<()> {
        self.glue.gather_time(ctx, enc, batch.rows(), &batch.sample_ray, ray_time, &b.sample_time)
    }

    /// Records the backward chain of a step that is one batch: clears the model's gradient
    /// buffers, accumulates the batch's gradients and adds the step-wide terms.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: &Model,
        s: &CompositeSettings,
        w: &LossWeights,
        scope: &LossScope,
        batch: &SampleBatch,
        target: &GpuTensor,
        b: &StepBuffers,
    ) -> Result<()> {
        self.clear_gradients(enc, m)?;
        self.accumulate_backward(ctx, enc, m, s, w, scope, batch, target, b)?;
        self.add_step_terms(ctx, enc, m, w)
    }

    /// Zeroes every gradient buffer of `m` (once per step, before its batches' backwards).
    pub fn clear_gradients(&self, enc: &mut wgpu::CommandEncoder, m: &Model) -> Result<()> {
        let g = m.gradients()?;
        if let Some(d) = &g.deformation {
            d.grid.clear(enc);
            enc.clear_buffer(&d.mlp.buffer, 0, None);
        }
        g.density.clear(enc);
        g.canonical_grid.clear(enc);
        if let Some(grad_mlp) = &g.color_mlp {
            enc.clear_buffer(&grad_mlp.buffer, 0, None);
        }
        Ok(())
    }

    /// Workgroup sizes (rows) of the kernels that run over a batch's samples: a device count
    /// of the survivors needs a dispatch record for each.
    pub fn sample_rows_per_group(&self) -> Vec<u32> {
        vec![Glue::ROWS_PER_GROUP, crate::kernels::grid::WG, crate::kernels::encoding::WG, self.mlp.rows_per_group()]
    }

    /// Adds the batch's loss shares (its forward and backward just recorded into `b`) to
    /// `totals`, on the device ([`losses::totals`]): what a logging step reads back, in
    /// place of every ray's and sample's share.
    #[allow(clippy::too_many_arguments)]
    pub fn sum_losses(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, m: &Model, w: &LossWeights, batch: &SampleBatch, b: &StepBuffers, totals: &GpuTensor) -> Result<()> {
        use losses::totals as slot;
        let rows = batch.rows();
        let n = rows.bound();
        ctx.in_module(modules::LOSSES, || -> Result<()> {
            self.losses.sum_columns(ctx, enc, batch.n_rays, crate::shared::rows::RAY_LOSS, &b.ray_loss, totals, slot::PHOTO)?;
            // The per-sample terms are written by the backward, where there are samples.
            if n > 0 && m.deformation.is_some() {
                self.losses.sum_columns(ctx, enc, rows, 1, &b.reg_loss, totals, slot::DEFORM_REG)?;
            }
            if n > 0 && w.ptc != 0.0 {
                self.losses.sum_columns(ctx, enc, rows, 1, &b.ptc_loss, totals, slot::POINT_COLOR)?;
            }
            // The counts that stayed on the device: the samples, and the coloured ones (the
            // colour MLP's batch; with a colour grid, every sample).
            if let Rows::Device(d) = rows {
                self.rows.add_count(ctx, enc, d, totals, slot::SAMPLES)?;
            }
            if n > 0 && b.color_rows.get().is_none() {
                let coloured = match (&m.canonical, rows) {
                    (Canonical::ColorGrid { .. }, Rows::Device(d)) => d,
                    _ => &b.color_k,
                };
                self.rows.add_count(ctx, enc, coloured, totals, slot::COLOURED)?;
            }
            Ok(())
        })
    }

    /// Adds the gradients of one batch's losses (its forward just recorded into `b`) to the
    /// model's gradient buffers.
    #[allow(clippy::too_many_arguments)]
    pub fn accumulate_backward(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: &Model,
        s: &CompositeSettings,
        w: &LossWeights,
        scope: &LossScope,
        batch: &SampleBatch,
        target: &GpuTensor,
        b: &StepBuffers,
    ) -> Result<()> {
        let rows = batch.rows();
        let n = rows.bound();
        let g = m.gradients()?;
        b.check_serves(m, "ModelKernels::accumulate_backward")?;
        if !b.gradients {
            return Err(crate::NdvgError::invalid("ModelKernels::accumulate_backward", "inference buffers hold no gradients"));
        }
        if n > 0 {
            ctx.in_module(modules::COMPOSITING_BACKWARD, || {
                self.compositor.backward(ctx, enc, s, batch.n_rays, n, &b.comp, &batch.segments, &b.sample_out, &b.ray_out, &b.ray_grad, None, &b.comp_grad)
            })?;
            // The gradient to x' leads to a parameter only through the deformation module.
            let motion = m.deformation.as_ref().zip(g.deformation.as_ref());
            let grad_warped = motion.map(|_| &b.grad_warped);
            if let Some(gw) = grad_warped {
                enc.clear_buffer(&gw.buffer, 0, None);
            }
            let warped = MatrixView::dense(&b.warped, 3);
            let thres = if matches!(m.canonical, Canonical::FeatureMlp { .. }) { w.color_thres } else { 0.0 };
            if w.ptc != 0.0 {
                ctx.in_module(modules::LOSSES, || self.losses.ptc_backward(ctx, enc, rows, scope, w.ptc, thres, &batch.sample_ray, target, &b.comp, &b.sample_out, &b.comp_grad, &b.ptc_loss))?;
            }
            ctx.in_module(modules::COMPOSITING_BACKWARD, || self.glue.color_backward(ctx, enc, rows, &b.comp, &b.comp_grad, &b.grad_color_raw))?;
            match &m.canonical {
                Canonical::ColorGrid { grid } => {
                    ctx.in_module(modules::CANONICAL_GRIDS_BACKWARD, || self.grid.backward(ctx, enc, grid, warped, rows, MatrixView::dense(&b.grad_color_raw, 3), &g.canonical_grid, grad_warped))?
                }
                Canonical::FeatureMlp { grid, mlp } => {
                    let grad_mlp = g.color_mlp.as_ref().ok_or_else(|| crate::NdvgError::invalid("ModelKernels::accumulate_backward", "a fine model without a colour-MLP gradient buffer"))?;
                    let k = &b.color_k;
                    {
                        let grad_in = |column| MatrixView::columns(&b.grad_color_in, COLOR_GRAD_COLS, column);
                        ctx.in_module(modules::COLOR_MLP_BACKWARD, || -> Result<()> {
                            self.glue.gather_rows(ctx, enc, k, 3, &b.color_idx, &b.grad_color_raw, &b.grad_raw_k)?;
                            let color_raw = MatrixView::dense(&b.color_raw, COLOR_RAW);
                            let ws = b.color_ws.as_ref().ok_or_else(|| crate::NdvgError::invalid("ModelKernels::accumulate_backward", "buffers made for a model without a colour MLP"))?;
                            self.color_mlp.backward(ctx, enc, mlp, k, color_raw, MatrixView::dense(&b.grad_raw_k, 3), Some(grad_in(0)), grad_mlp, ws)
                        })?;
                        let warped_k = MatrixView::dense(&b.warped_k, 3);
                        let grad_warped_k = grad_warped.map(|_| &b.grad_warped_k);
                        if let Some(gk) = grad_warped_k {
                            enc.clear_buffer(&gk.buffer, 0, None);
                        }
                        ctx.in_module(modules::CANONICAL_GRIDS_BACKWARD, || self.grid.backward(ctx, enc, grid, warped_k, k, grad_in(0), &g.canonical_grid, grad_warped_k))?;
                        if let (Some(gk), Some(gw)) = (grad_warped_k, grad_warped) {
                            ctx.in_module(modules::COLOR_MLP_BACKWARD, || -> Result<()> {
                                self.pe.backward(ctx, enc, k, 3, POS_FREQS, warped_k, grad_in(FEATURE_CHANNELS), MatrixView::dense(gk, 3), true)?;
                                self.glue.scatter_add_rows(ctx, enc, k, 3, &b.color_idx, gk, gw)
                            })?;
                        }
                    }
                }
            }
            ctx.in_module(modules::CANONICAL_GRIDS_BACKWARD, || self.grid.backward(ctx, enc, &m.density, warped, rows, MatrixView::columns(&b.comp_grad, SAMPLE_GRAD, 0), &g.density, grad_warped))?;
            let Some((d, gd)) = motion else {
                return Ok(());
            };
            let mlp_ws = b.mlp_ws.as_ref().ok_or_else(|| crate::NdvgError::invalid("ModelKernels::accumulate_backward", "buffers made for a model without motion"))?;
            ctx.in_module(modules::DEFORM_MLP_BACKWARD, || self.glue.warp_backward(ctx, enc, rows, &b.sample_time, &b.deform_out, d.occlusion, &b.grad_warped, &b.comp_grad, &b.grad_deform))?;
            ctx.in_module(modules::LOSSES, || {
                self.losses.deform_regularizers(ctx, enc, rows, scope, batch.steps_per_ray, w.deform_norm, w.canonical, &b.sample_time, &b.deform_out, &b.grad_deform, &b.reg_loss)
            })?;
            ctx.in_module(modules::DEFORM_MLP_BACKWARD, || -> Result<()> {
                // The input gradient leads only to the deformation grid.
                let grad_in = w.deform_grid.then(|| MatrixView::dense(&b.grad_mlp_in, FEAT_COLS));
                self.mlp.backward(ctx, enc, &d.mlp, rows, MatrixView::dense(&b.deform_raw, DEFORM_RAW), MatrixView::dense(&b.grad_deform, 4), grad_in, &gd.mlp, mlp_ws)?;
                if w.deform_grid {
                    let feat = MatrixView::columns(&b.deform_raw, DEFORM_RAW, 0);
                    self.pe.backward(ctx, enc, rows, 4, TIME_FREQS, feat, MatrixView::dense(&b.grad_mlp_in, FEAT_COLS), MatrixView::dense(&b.grad_feat, 4), false)?;
                }
                Ok(())
            })?;
            if w.deform_grid {
                ctx.in_module(modules::DEFORM_GRID_BACKWARD, || {
                    self.grid.backward(ctx, enc, &d.grid, MatrixView::dense(&batch.sample_geom, 4), rows, MatrixView::dense(&b.grad_feat, 4), &gd.grid, None)
                })?;
            }
        }
        Ok(())
    }

    /// The gradient terms of a step that do not depend on its rays (the deformation grid's
    /// total variation), added once per step.
    pub fn add_step_terms(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, m: &Model, w: &LossWeights) -> Result<()> {
        if let (Some(d), Some(gd)) = (&m.deformation, &m.gradients()?.deformation) {
            if w.deform_tv != 0.0 && w.deform_grid {
                ctx.in_module(modules::DEFORM_GRID_BACKWARD, || self.tv.add_grad(ctx, enc, &d.grid, &gd.grid, w.deform_tv))?;
            }
        }
        Ok(())
    }
}

fn chunk_pairs<'a>(p: &'a DenseGrid, g: &'a DenseGrid) -> Vec<(&'a GpuTensor, &'a GpuTensor)> {
    p.chunks.iter().zip(&g.chunks).map(|(a, b)| (&a.data, &b.data)).collect()
}

impl Model {
    /// A model from host tensors (channel-major grids, flat MLPs), with gradient buffers:
    /// the deformation module where there is one, the density and the colour part over the
    /// radiance grid's `radiance_res`.
    pub fn build(ctx: &GpuContext, bounds: Aabb, deformation: Option<HostDeformation>, radiance_res: [u32; 3], density: &[f32], color: HostColor) -> Result<Self> {
        let (lo, hi) = (bounds.min.to_array(), bounds.max.to_array());
        let deformation = deformation
            .map(|d| -> Result<Deformation> {
                Ok(Deformation {
                    grid: DenseGrid::from_data(ctx, "deformation grid", DEFORM_CHANNELS, d.res, lo, hi, Some(d.grid), None)?,
                    mlp: GpuTensor::from_slice(ctx, "deformation MLP", d.mlp)?,
                    occlusion: d.occlusion,
                })
            })
            .transpose()?;
        let density = DenseGrid::from_data(ctx, "density", 1, radiance_res, lo, hi, Some(density), None)?;
        let canonical = match color {
            HostColor::Grid(c) => Canonical::ColorGrid { grid: DenseGrid::from_data(ctx, "colour grid", 3, radiance_res, lo, hi, Some(c), None)? },
            HostColor::FeatureMlp { features, mlp } => Canonical::FeatureMlp {
                grid: DenseGrid::from_data(ctx, "feature grid", FEATURE_CHANNELS, radiance_res, lo, hi, Some(features), None)?,
                mlp: GpuTensor::from_slice(ctx, "colour MLP", mlp)?,
            },
        };
        let mut m = Self { bounds, deformation, density, canonical, canonical_mask: None, grads: None };
        m.grads = Some(ModelGrads::for_model(ctx, &m)?);
        Ok(m)
    }

    /// A copy of the parameters and canonical mask for inference (no gradient buffers),
    /// recorded into `enc`: GPU to GPU, so a training run can hand its current model to a
    /// renderer on another thread without a trip through the host.
    pub fn duplicate_for_inference(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder) -> Result<Self> {
        let canonical = match &self.canonical {
            Canonical::ColorGrid { grid } => Canonical::ColorGrid { grid: grid.duplicate(ctx, enc, "colour grid")? },
            Canonical::FeatureMlp { grid, mlp } => Canonical::FeatureMlp { grid: grid.duplicate(ctx, enc, "feature grid")?, mlp: mlp.duplicate(ctx, enc, "colour MLP")? },
        };
        let deformation = self
            .deformation
            .as_ref()
            .map(|d| -> Result<Deformation> { Ok(Deformation { grid: d.grid.duplicate(ctx, enc, "deformation grid")?, mlp: d.mlp.duplicate(ctx, enc, "deformation MLP")?, occlusion: d.occlusion }) })
            .transpose()?;
        Ok(Self {
            bounds: self.bounds,
            deformation,
            density: self.density.duplicate(ctx, enc, "density")?,
            canonical,
            canonical_mask: self.canonical_mask.as_ref().map(|m| m.duplicate(ctx, enc)).transpose()?,
            grads: None,
        })
    }

    /// The optional parts this model has (what its batches' buffers must serve).
    pub fn parts(&self) -> BufferParts {
        BufferParts { motion: self.deformation.is_some(), color_mlp: self.canonical.mlp().is_some() }
    }

    /// The same model for inference only: its gradient buffers are released.
    pub fn without_gradients(mut self) -> Self {
        self.grads = None;
        self
    }

    /// The gradient buffers, or an error for an inference model.
    pub fn gradients(&self) -> Result<&ModelGrads> {
        self.grads.as_ref().ok_or_else(|| crate::NdvgError::invalid("Model", "an inference model has no gradient buffers (it was loaded for rendering)"))
    }

    /// A coarse-stage model (colour grid) with a deformation module (occlusion weights on) from host tensors
    /// (channel-major grids, flat MLP).
    #[allow(clippy::too_many_arguments)]
    pub fn from_host(ctx: &GpuContext, bounds: Aabb, deform_res: [u32; 3], radiance_res: [u32; 3], deform_grid: &[f32], deform_mlp: &[f32], density: &[f32], color: &[f32]) -> Result<Self> {
        Self::build(ctx, bounds, Some(HostDeformation { res: deform_res, grid: deform_grid, mlp: deform_mlp, occlusion: true }), radiance_res, density, HostColor::Grid(color))
    }

    /// A fine-stage model (feature grid + colour MLP) with a deformation module (occlusion weights on) from host
    /// tensors.
    #[allow(clippy::too_many_arguments)]
    pub fn fine_from_host(
        ctx: &GpuContext,
        bounds: Aabb,
        deform_res: [u32; 3],
        radiance_res: [u32; 3],
        deform_grid: &[f32],
        deform_mlp: &[f32],
        density: &[f32],
        features: &[f32],
        color_mlp: &[f32],
    ) -> Result<Self> {
        Self::build(
            ctx,
            bounds,
            Some(HostDeformation { res: deform_res, grid: deform_grid, mlp: deform_mlp, occlusion: true }),
            radiance_res,
            density,
            HostColor::FeatureMlp { features, mlp: color_mlp },
        )
    }

    /// (parameter, gradient) pairs of every optimised tensor, grouped as
    /// [deformation grid, deformation MLP (both where the model has motion), density, colour
    /// grid or feature grid (+ colour MLP)].
    pub fn param_groups(&self) -> Result<Vec<Vec<(&GpuTensor, &GpuTensor)>>> {
        let g = self.gradients()?;
        let mut groups = Vec::new();
        if let (Some(d), Some(gd)) = (&self.deformation, &g.deformation) {
            groups.push(chunk_pairs(&d.grid, &gd.grid));
            groups.push(vec![(&d.mlp, &gd.mlp)]);
        }
        groups.push(chunk_pairs(&self.density, &g.density));
        groups.push(chunk_pairs(self.canonical.grid(), &g.canonical_grid));
        if let (Some(mlp), Some(grad_mlp)) = (self.canonical.mlp(), &g.color_mlp) {
            groups.push(vec![(mlp, grad_mlp)]);
        }
        Ok(groups)
    }
}
