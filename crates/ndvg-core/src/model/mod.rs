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

mod backward;
mod buffers;
pub mod camera_gains;
mod forward;
pub(crate) mod glue;
pub mod losses;

pub use camera_gains::CameraGains;

pub use backward::BackgroundBatch;
pub use buffers::{modules, BufferParts, StepBuffers};
pub use glue::{CanonicalRegion, ColumnCopy, DeformRows, Glue, IndexedRows, WarpGrads, WarpOutput};
pub use losses::{
    DeformRegBuffers, DeformRegTerms, Losses, PtcBuffers, PtcTerm, RayLossBuffers, RayLossWeights,
    TotalsSlot,
};

use crate::data::Aabb;
use crate::gpu::{DeviceRows, GpuContext, GpuTensor, Rows};
use crate::kernels::composite::{
    CompositeGrads, CompositeInput, CompositeSettings, Composited, Compositor, RAY_GRAD, RAY_OUT,
    SAMPLE_GRAD, SAMPLE_IN, SAMPLE_OUT,
};
use crate::kernels::encoding::{EncodingGrads, EncodingShape};
use crate::kernels::mlp::{InputEncoding, MlpShape};
use crate::kernels::{
    Compaction, DenseGrid, GridGrads, GridSample, MatrixView, Mlp, MlpGrads, MlpOptions,
    MlpWorkspace, PositionalEncoding, RowCounter, SampleBatch, Scan, TotalVariation,
};
use crate::Result;

/// Positional-encoding frequencies (ALGORITHM.md section 2).
pub const POS_FREQS: u32 = 5;
pub const TIME_FREQS: u32 = 5;
/// The colour MLP's encoding of the warped point.
const POS_ENCODING: EncodingShape = EncodingShape {
    dims: 3,
    n_freqs: POS_FREQS,
};
/// The deformation MLP's encoding of the deformation grid's features.
const FEATURE_ENCODING: EncodingShape = EncodingShape {
    dims: DEFORM_CHANNELS,
    n_freqs: TIME_FREQS,
};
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
    assert!(
        InputEncoding::DEFORMATION.raw_width() == DEFORM_RAW as usize
            && InputEncoding::COLOR.raw_width() == COLOR_RAW as usize
    );
    assert!(COLOR_GRAD_COLS == (FEATURE_CHANNELS + POS_COLS).div_ceil(4) * 4);
    let (d, c) = (
        InputEncoding::DEFORMATION.segments,
        InputEncoding::COLOR.segments,
    );
    assert!(
        d[0].freqs == TIME_FREQS as usize
            && d[1].freqs == POS_FREQS as usize
            && d[2].freqs == TIME_FREQS as usize
    );
    assert!(
        c[0].dims == FEATURE_CHANNELS as usize
            && c[1].freqs == POS_FREQS as usize
            && c[2].freqs == VIEW_FREQS as usize
    );
    assert!(
        d[0].encoded_width() == FEAT_COLS as usize && c[1].encoded_width() == POS_COLS as usize
    );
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

impl<'a> HostDeformation<'a> {
    /// A module with its occlusion weights on.
    pub fn new(res: [u32; 3], grid: &'a [f32], mlp: &'a [f32]) -> Self {
        Self {
            res,
            grid,
            mlp,
            occlusion: true,
        }
    }
}

/// The deformation MLP without its occlusion output: 88-64-64-64-3, as a checkpoint holds it
/// where the occlusion weights are off.
pub const DEFORMATION_WITHOUT_OCCLUSION: MlpShape = MlpShape {
    out_dim: 3,
    ..MlpShape::DEFORMATION
};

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
                    Ok(Deformation {
                        grid: d.grid.zeros_like(ctx, "grad deformation grid")?,
                        mlp: GpuTensor::zeros(ctx, "grad deformation MLP", d.mlp.len)?,
                        occlusion: d.occlusion,
                    })
                })
                .transpose()?,
            density: m.density.zeros_like(ctx, "grad density")?,
            canonical_grid: m
                .canonical
                .grid()
                .zeros_like(ctx, "grad canonical colour grid")?,
            color_mlp: m
                .canonical
                .mlp()
                .map(|mlp| GpuTensor::zeros(ctx, "grad colour MLP", mlp.len))
                .transpose()?,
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
    /// Mean |dx| over points of the static background drawn each step
    /// ([`ModelKernels::add_background_points`]; 0: off).
    pub bg_points: f32,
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

/// One batch of a training step as the model's forward and backward see it: the model, how
/// its samples composite, the losses' weights and scope, the sampled batch, and its rays'
/// times ([rays]) and target colours ([rays][3]).
#[derive(Clone, Copy)]
pub struct TrainingBatch<'a> {
    pub model: &'a Model,
    pub composite: &'a CompositeSettings,
    pub weights: &'a LossWeights,
    pub scope: &'a LossScope,
    pub batch: &'a SampleBatch,
    pub ray_time: &'a GpuTensor,
    pub target: &'a GpuTensor,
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
        Self {
            rays: times.len() as u32,
            canonical_rays: times.iter().filter(|&&t| t == 0.0).count() as u32,
        }
    }
}

/// Options of an MLP that encodes its raw input rows with `e`.
fn encoded(e: InputEncoding) -> MlpOptions {
    MlpOptions {
        encoding: Some(e),
        ..Default::default()
    }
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

fn chunk_pairs<'a>(p: &'a DenseGrid, g: &'a DenseGrid) -> Vec<(&'a GpuTensor, &'a GpuTensor)> {
    p.chunks
        .iter()
        .zip(&g.chunks)
        .map(|(a, b)| (&a.data, &b.data))
        .collect()
}

impl Model {
    /// A model from host tensors (channel-major grids, flat MLPs), with gradient buffers:
    /// the deformation module where there is one, the density and the colour part over the
    /// radiance grid's `radiance_res`.
    pub fn build(
        ctx: &GpuContext,
        bounds: Aabb,
        deformation: Option<HostDeformation>,
        radiance_res: [u32; 3],
        density: &[f32],
        color: HostColor,
    ) -> Result<Self> {
        let deformation = deformation
            .map(|d| -> Result<Deformation> {
                Ok(Deformation {
                    grid: DenseGrid::from_data(
                        ctx,
                        "deformation grid",
                        DEFORM_CHANNELS,
                        d.res,
                        bounds,
                        Some(d.grid),
                        None,
                    )?,
                    mlp: GpuTensor::from_slice(ctx, "deformation MLP", d.mlp)?,
                    occlusion: d.occlusion,
                })
            })
            .transpose()?;
        let density =
            DenseGrid::from_data(ctx, "density", 1, radiance_res, bounds, Some(density), None)?;
        let canonical = match color {
            HostColor::Grid(c) => Canonical::ColorGrid {
                grid: DenseGrid::from_data(
                    ctx,
                    "colour grid",
                    3,
                    radiance_res,
                    bounds,
                    Some(c),
                    None,
                )?,
            },
            HostColor::FeatureMlp { features, mlp } => Canonical::FeatureMlp {
                grid: DenseGrid::from_data(
                    ctx,
                    "feature grid",
                    FEATURE_CHANNELS,
                    radiance_res,
                    bounds,
                    Some(features),
                    None,
                )?,
                mlp: GpuTensor::from_slice(ctx, "colour MLP", mlp)?,
            },
        };
        let mut m = Self {
            bounds,
            deformation,
            density,
            canonical,
            canonical_mask: None,
            grads: None,
        };
        m.grads = Some(ModelGrads::for_model(ctx, &m)?);
        Ok(m)
    }

    /// A copy of the parameters and canonical mask for inference (no gradient buffers),
    /// recorded into `enc`: GPU to GPU, so a training run can hand its current model to a
    /// renderer on another thread without a trip through the host.
    pub fn duplicate_for_inference(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
    ) -> Result<Self> {
        let canonical = match &self.canonical {
            Canonical::ColorGrid { grid } => Canonical::ColorGrid {
                grid: grid.duplicate(ctx, enc, "colour grid")?,
            },
            Canonical::FeatureMlp { grid, mlp } => Canonical::FeatureMlp {
                grid: grid.duplicate(ctx, enc, "feature grid")?,
                mlp: mlp.duplicate(ctx, enc, "colour MLP")?,
            },
        };
        let deformation = self
            .deformation
            .as_ref()
            .map(|d| -> Result<Deformation> {
                Ok(Deformation {
                    grid: d.grid.duplicate(ctx, enc, "deformation grid")?,
                    mlp: d.mlp.duplicate(ctx, enc, "deformation MLP")?,
                    occlusion: d.occlusion,
                })
            })
            .transpose()?;
        Ok(Self {
            bounds: self.bounds,
            deformation,
            density: self.density.duplicate(ctx, enc, "density")?,
            canonical,
            canonical_mask: self
                .canonical_mask
                .as_ref()
                .map(|m| m.duplicate(ctx, enc))
                .transpose()?,
            grads: None,
        })
    }

    /// The optional parts this model has (what its batches' buffers must serve).
    pub fn parts(&self) -> BufferParts {
        BufferParts {
            motion: self.deformation.is_some(),
            color_mlp: self.canonical.mlp().is_some(),
        }
    }

    /// The same model for inference only: its gradient buffers are released.
    pub fn without_gradients(mut self) -> Self {
        self.grads = None;
        self
    }

    /// The gradient buffers, or an error for an inference model.
    pub fn gradients(&self) -> Result<&ModelGrads> {
        self.grads.as_ref().ok_or_else(|| {
            crate::NdvgError::invalid(
                "Model",
                "an inference model has no gradient buffers (it was loaded for rendering)",
            )
        })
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
