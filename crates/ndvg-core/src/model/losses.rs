//! The loss terms of a training step (`shaders/losses.wgsl`): photometric and background
//! per ray, the deformation regularisers and the point-colour loss per sample. Each writes
//! its gradient and its share of the loss; every term is a mean over the whole step
//! ([`LossScope`]), also when the step runs in parts. Their f64 twin is
//! `reference::model::model_loss`.

use std::sync::Arc;

use super::LossScope;
use crate::gpu::{groups_1d, ComputeKernel, GpuContext, GpuTensor, KernelSpec, Rows};
use crate::kernels::uniforms::losses::{PtcParams, RayLossParams, RegParams, SumParams};

/// Rays or samples per workgroup of the loss kernels.
const WG: u32 = 64;
use crate::Result;

/// Where each term's total sits in a step's loss totals ([`Losses::sum_columns`]).
pub mod totals {
    pub const PHOTO: u32 = 0;
    pub const BACKGROUND: u32 = 1;
    pub const ALPHA: u32 = 2;
    pub const DEFORM_REG: u32 = 3;
    pub const POINT_COLOR: u32 = 4;
    /// Not losses: u32 counts added on the device, the samples that got colour and (where
    /// the survivors' count stayed on the device) the samples.
    pub const COLOURED: u32 = 5;
    pub const SAMPLES: u32 = 6;
    /// The background-points term ([`super::super::ModelKernels::add_background_points`]).
    pub const BG_POINTS: u32 = 7;
    /// Words in the totals buffer.
    pub const LEN: usize = 8;
}

/// Where column sums go: `totals[slot..]`.
#[derive(Clone, Copy)]
pub struct TotalsSlot<'a> {
    pub totals: &'a GpuTensor,
    pub slot: u32,
}

/// The weights of the per-ray terms beside the photometric loss.
#[derive(Clone, Copy, Debug)]
pub struct RayLossWeights {
    pub background: f32,
    pub alpha: f32,
}

/// The per-ray losses' buffers: the composited rays (`ray_out` [rays][6]) and targets
/// ([rays][4], rgb and alpha) in; each ray's gradient and loss shares out.
#[derive(Clone, Copy)]
pub struct RayLossBuffers<'a> {
    pub ray_out: &'a GpuTensor,
    pub target: &'a GpuTensor,
    pub ray_grad: &'a GpuTensor,
    pub ray_loss: &'a GpuTensor,
}

/// The deformation regularisers: `slots_per_ray` candidate slots per ray, and the weights of
/// the d_norm and canonical terms.
#[derive(Clone, Copy, Debug)]
pub struct DeformRegTerms {
    pub slots_per_ray: u32,
    pub norm_weight: f32,
    pub canonical_weight: f32,
}

/// The regularisers' buffers: each sample's time and deformation (dx, logit) in; the
/// deformation's gradient (added to) and each sample's loss share out.
#[derive(Clone, Copy)]
pub struct DeformRegBuffers<'a> {
    pub sample_time: &'a GpuTensor,
    pub deform: &'a GpuTensor,
    pub grad_deform: &'a GpuTensor,
    pub reg_loss: &'a GpuTensor,
}

/// The point-colour loss's weight, and the sample weight above which a sample counts.
#[derive(Clone, Copy, Debug)]
pub struct PtcTerm {
    pub weight: f32,
    pub threshold: f32,
}

/// The point-colour loss's buffers: each sample's ray, the rays' targets, the compositor's
/// per-sample input and output in; the gradient of `comp` (added to) and each sample's loss
/// share out.
#[derive(Clone, Copy)]
pub struct PtcBuffers<'a> {
    pub sample_ray: &'a GpuTensor,
    pub target: &'a GpuTensor,
    pub comp: &'a GpuTensor,
    pub sample_out: &'a GpuTensor,
    pub comp_grad: &'a GpuTensor,
    pub loss: &'a GpuTensor,
}

pub struct Losses {
    ray_losses: Arc<ComputeKernel>,
    deform_reg: Arc<ComputeKernel>,
    ptc_backward: Arc<ComputeKernel>,
    sum_columns: Arc<ComputeKernel>,
}

impl Losses {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let k = |e| ctx.kernel(&KernelSpec::new("losses", e));
        Ok(Self {
            ray_losses: k("ray_losses")?,
            deform_reg: k("deform_reg_backward")?,
            ptc_backward: k("ptc_backward")?,
            sum_columns: k("sum_columns")?,
        })
    }

    /// Adds the sum of each column of `shares` ([n][width] loss shares) to
    /// `totals[slot + column]`, on the device.
    pub fn sum_columns<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        width: u32,
        shares: &GpuTensor,
        into: TotalsSlot<'_>,
    ) -> Result<()> {
        let TotalsSlot { totals, slot } = into;
        let rows = n.into();
        let n = rows.bound();
        let name = &self.sum_columns.name;
        if shares.len < n as usize * width as usize
            || totals.len < (slot + width) as usize
            || width == 0
        {
            return Err(crate::NdvgError::invalid(
                name,
                format!("{n} x {width} shares in '{}' ({} values) into slots {slot}.. of '{}' ({} values)", shares.label, shares.len, totals.label, totals.len),
            ));
        }
        if n == 0 {
            return Ok(());
        }
        let b = crate::gpu_uniform(
            ctx,
            &SumParams {
                n,
                width,
                slot,
                ..bytemuck::Zeroable::zeroed()
            },
        );
        // One workgroup per column, whatever the count: a device count goes into the block.
        crate::gpu::patch_count(name, enc, rows, b.field(std::mem::offset_of!(SumParams, n)))?;
        self.sum_columns.dispatch(
            ctx,
            enc,
            &[
                ("S", b.binding()),
                ("shares", shares.binding()),
                ("totals", totals.binding()),
            ],
            [width, 1, 1],
        )
    }

    /// Per-ray photometric, background and silhouette losses and their gradients for
    /// `n_rays` rays, as shares of means over `scope.rays`.
    pub fn ray_losses(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n_rays: u32,
        scope: &LossScope,
        weights: RayLossWeights,
        buffers: RayLossBuffers<'_>,
    ) -> Result<()> {
        let RayLossWeights {
            background: bg_weight,
            alpha: alpha_weight,
        } = weights;
        let RayLossBuffers {
            ray_out,
            target,
            ray_grad,
            ray_loss,
        } = buffers;
        let b = crate::gpu_uniform(
            ctx,
            &RayLossParams {
                n_rays,
                loss_rays: scope.rays.max(1),
                bg_weight,
                alpha_weight,
            },
        );
        self.ray_losses.dispatch(
            ctx,
            enc,
            &[
                ("L", b.binding()),
                ("ray_out", ray_out.binding()),
                ("target_rgb", target.binding()),
                ("ray_grad", ray_grad.binding()),
                ("ray_loss", ray_loss.binding()),
            ],
            groups_1d(n_rays as u64, 64),
        )
    }

    /// Adds the d_norm and canonical regularisers' gradients to `grad_deform` and writes each
    /// sample's loss share to `reg_loss`: means over every candidate sample slot of the
    /// step's rays (`scope.rays` of `slots_per_ray` each; dropped samples count as dx = 0),
    /// as the reference takes them over its dense [rays, samples, 3] tensor, the canonical
    /// one over the `scope.canonical_rays` rays at t = 0.
    pub fn deform_regularizers<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        scope: &LossScope,
        terms: DeformRegTerms,
        buffers: DeformRegBuffers<'_>,
    ) -> Result<()> {
        let DeformRegTerms {
            slots_per_ray,
            norm_weight,
            canonical_weight: can_weight,
        } = terms;
        let DeformRegBuffers {
            sample_time,
            deform,
            grad_deform,
            reg_loss,
        } = buffers;
        let n = n.into();
        let b = crate::gpu_uniform(
            ctx,
            &RegParams {
                n: n.bound(),
                n_rays: scope.rays,
                slots_per_ray,
                canonical_rays: scope.canonical_rays,
                norm_weight,
                can_weight,
                ..bytemuck::Zeroable::zeroed()
            },
        );
        let bindings = [
            ("R", b.binding()),
            ("sample_time", sample_time.binding()),
            ("deform", deform.binding()),
            ("grad_deform", grad_deform.binding()),
            ("reg_loss", reg_loss.binding()),
        ];
        self.deform_reg.dispatch_rows(
            ctx,
            enc,
            &bindings,
            b.field(std::mem::offset_of!(RegParams, n)),
            n,
            WG,
        )
    }

    /// The point-colour loss over the samples whose weight exceeds the term's threshold:
    /// adds its gradient to the occlusion and colour columns of `comp_grad` and writes each
    /// sample's share to `loss`.
    pub fn ptc_backward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        scope: &LossScope,
        term: PtcTerm,
        buffers: PtcBuffers<'_>,
    ) -> Result<()> {
        let PtcTerm { weight, threshold } = term;
        let PtcBuffers {
            sample_ray,
            target,
            comp,
            sample_out,
            comp_grad,
            loss,
        } = buffers;
        let n = n.into();
        let b = crate::gpu_uniform(
            ctx,
            &PtcParams {
                n: n.bound(),
                threshold,
                scale: weight / scope.rays.max(1) as f32,
                ..bytemuck::Zeroable::zeroed()
            },
        );
        let bindings = [
            ("Q", b.binding()),
            ("sample_w", sample_out.binding()),
            ("sample_ray", sample_ray.binding()),
            ("comp", comp.binding()),
            ("target_rgb", target.binding()),
            ("comp_grad", comp_grad.binding()),
            ("ptc_loss", loss.binding()),
        ];
        self.ptc_backward.dispatch_rows(
            ctx,
            enc,
            &bindings,
            b.field(std::mem::offset_of!(PtcParams, n)),
            n,
            WG,
        )
    }
}
