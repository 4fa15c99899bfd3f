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
        totals: &GpuTensor,
        slot: u32,
    ) -> Result<()> {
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
    /// `n_rays` rays (`ray_out` [rays][6] against `target` [rays][4], rgb and alpha), as
    /// shares of means over `scope.rays`.
    pub fn ray_losses(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n_rays: u32,
        scope: &LossScope,
        bg_weight: f32,
        alpha_weight: f32,
        ray_out: &GpuTensor,
        target: &GpuTensor,
        ray_grad: &GpuTensor,
        ray_loss: &GpuTensor,
    ) -> Result<()> {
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
        slots_per_ray: u32,
        norm_weight: f32,
        can_weight: f32,
        sample_time: &GpuTensor,
        deform: &GpuTensor,
        grad_deform: &GpuTensor,
        reg_loss: &GpuTensor,
    ) -> Result<()> {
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

    /// The point-colour loss over the samples with weight above `threshold`: adds its
    /// gradient to the occlusion and colour columns of `comp_grad` and writes each sample's
    /// share to `loss`.
    pub fn ptc_backward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        scope: &LossScope,
        weight: f32,
        threshold: f32,
        sample_ray: &GpuTensor,
        target: &GpuTensor,
        comp: &GpuTensor,
        sample_out: &GpuTensor,
        comp_grad: &GpuTensor,
        loss: &GpuTensor,
    ) -> Result<()> {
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
