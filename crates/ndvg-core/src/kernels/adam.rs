//! Adam optimiser step (`shaders/adam.wgsl`).

use std::sync::Arc;

use crate::gpu::{groups_1d, ComputeKernel, GpuContext, GpuTensor, KernelSpec};
use crate::kernels::uniforms::adam::{GuardParams, Params};
use crate::{NdvgError, Result};

pub use crate::shared::AdamHyper;

/// One parameter group's buffers, each of `param.len` values: the parameters, their
/// gradient, Adam's two moments and, optionally, a factor per element on the group's rate.
#[derive(Clone, Copy)]
pub struct AdamGroup<'a> {
    pub param: &'a GpuTensor,
    pub grad: &'a GpuTensor,
    pub moment1: &'a GpuTensor,
    pub moment2: &'a GpuTensor,
    pub lr_scale: Option<&'a GpuTensor>,
}

impl<'a> AdamGroup<'a> {
    /// A group whose elements all step at the group's rate.
    pub fn new(
        param: &'a GpuTensor,
        grad: &'a GpuTensor,
        moment1: &'a GpuTensor,
        moment2: &'a GpuTensor,
    ) -> Self {
        Self {
            param,
            grad,
            moment1,
            moment2,
            lr_scale: None,
        }
    }
}

/// What stops a step: it is skipped where any of the first `slots` words of `flags` is set
/// ([`Adam::check_finite`] sets them).
#[derive(Clone, Copy)]
pub struct StepGuard<'a> {
    pub flags: &'a GpuTensor,
    pub slots: u32,
}

pub struct Adam {
    step: Arc<ComputeKernel>,
    check_finite: Arc<ComputeKernel>,
    tally_guard: Arc<ComputeKernel>,
    /// The guard of unguarded steps (never set).
    no_guard: GpuTensor,
    /// Bound as `lr_scale` where the rate is not scaled per element (never read).
    no_scale: GpuTensor,
}

impl Adam {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self {
            step: ctx.kernel(&KernelSpec::new("adam", "step"))?,
            check_finite: ctx.kernel(&KernelSpec::new("adam", "check_finite"))?,
            tally_guard: ctx.kernel(&KernelSpec::new("adam", "tally_guard"))?,
            no_guard: GpuTensor::zeros(ctx, "no step guard", 1)?,
            no_scale: GpuTensor::zeros(ctx, "no learning-rate scale", 1)?,
        })
    }

    /// One step (1-based `t`) over one parameter group.
    pub fn step(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        h: &AdamHyper,
        t: u32,
        group: AdamGroup<'_>,
    ) -> Result<()> {
        let unguarded = StepGuard {
            flags: &self.no_guard,
            slots: 0,
        };
        self.guarded_step(ctx, enc, h, t, group, unguarded)
    }

    /// [`Self::step`], not applied (parameter and moments kept) where `guard` is raised.
    pub fn guarded_step(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        h: &AdamHyper,
        t: u32,
        group: AdamGroup<'_>,
        guard: StepGuard<'_>,
    ) -> Result<()> {
        let AdamGroup {
            param,
            grad,
            moment1: m,
            moment2: v,
            lr_scale,
        } = group;
        let StepGuard {
            flags: guard,
            slots: guard_len,
        } = guard;
        let n = param.len;
        if let Some(scale) = lr_scale.filter(|s| s.len != n) {
            return Err(NdvgError::invalid(
                &self.step.name,
                format!("{} learning-rate factors for {n} parameters", scale.len),
            ));
        }
        if [grad.len, m.len, v.len].iter().any(|&l| l != n) || t == 0 {
            return Err(NdvgError::invalid(
                &self.step.name,
                format!("lengths {n}/{}/{}/{} or step {t}", grad.len, m.len, v.len),
            ));
        }
        let p = Params {
            n: n as u32,
            skip_zero_grad: h.skip_zero_grad as u32,
            lr: h.lr as f32,
            beta1: h.beta1 as f32,
            beta2: h.beta2 as f32,
            eps: h.eps as f32,
            bias_correction1: (1.0 - h.beta1.powi(t as i32)) as f32,
            bias_correction2: (1.0 - h.beta2.powi(t as i32)) as f32,
            guard_len,
            lr_scaled: lr_scale.is_some() as u32,
            ..bytemuck::Zeroable::zeroed()
        };
        if guard_len as usize > guard.len {
            return Err(NdvgError::invalid(
                &self.step.name,
                format!("guard of {} slots, {guard_len} consulted", guard.len),
            ));
        }
        let u = crate::gpu_uniform(ctx, &p);
        self.step.dispatch(
            ctx,
            enc,
            &[
                ("P", u.binding()),
                ("param", param.binding()),
                ("grad", grad.binding()),
                ("moment1", m.binding()),
                ("moment2", v.binding()),
                ("guard", guard.binding()),
                ("lr_scale", lr_scale.unwrap_or(&self.no_scale).binding()),
            ],
            groups_1d(n as u64, 256),
        )
    }

    /// Sets `guard[slot]` where any value of `grad` is NaN or infinite.
    pub fn check_finite(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        grad: &GpuTensor,
        guard: &GpuTensor,
        slot: u32,
    ) -> Result<()> {
        if slot as usize >= guard.len {
            return Err(NdvgError::invalid(
                &self.check_finite.name,
                format!("slot {slot} of a guard of {}", guard.len),
            ));
        }
        let u = crate::gpu_uniform(
            ctx,
            &GuardParams {
                n: grad.len as u32,
                slot,
                ..bytemuck::Zeroable::zeroed()
            },
        );
        self.check_finite.dispatch(
            ctx,
            enc,
            &[
                ("G", u.binding()),
                ("grad", grad.binding()),
                ("guard", guard.binding()),
            ],
            groups_1d(grad.len as u64, 256),
        )
    }

    /// After a guarded step: adds the first `groups` slots of `guard` to `totals` (its last
    /// entry, index `groups`, counts the steps not applied) and clears the guard.
    pub fn tally(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        guard: &GpuTensor,
        totals: &GpuTensor,
        groups: u32,
    ) -> Result<()> {
        if groups as usize > guard.len || totals.len <= groups as usize {
            return Err(NdvgError::invalid(
                &self.tally_guard.name,
                format!(
                    "{groups} groups, a guard of {} and totals of {}",
                    guard.len, totals.len
                ),
            ));
        }
        let u = crate::gpu_uniform(
            ctx,
            &GuardParams {
                n: groups,
                slot: 0,
                ..bytemuck::Zeroable::zeroed()
            },
        );
        self.tally_guard.dispatch(
            ctx,
            enc,
            &[
                ("G", u.binding()),
                ("guard", guard.binding()),
                ("totals", totals.binding()),
            ],
            [1, 1, 1],
        )
    }
}
