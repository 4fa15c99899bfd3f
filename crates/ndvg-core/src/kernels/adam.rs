//! Adam optimiser step (`shaders/adam.wgsl`).

use std::sync::Arc;

use crate::gpu::{groups_1d, ComputeKernel, GpuContext, GpuTensor, KernelSpec};
use crate::{NdvgError, Result};

pub use crate::shared::AdamHyper;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    skip_zero_grad: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    bias_correction1: f32,
    bias_correction2: f32,
}

pub struct Adam {
    step: Arc<ComputeKernel>,
}

impl Adam {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self { step: ctx.kernel(&KernelSpec::new("adam", "step"))? })
    }

    /// One step (1-based `t`) over one parameter group; all four buffers hold `param.len` values.
    pub fn step(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, h: &AdamHyper, t: u32, param: &GpuTensor, grad: &GpuTensor, m: &GpuTensor, v: &GpuTensor) -> Result<()> {
        let n = param.len;
        if [grad.len, m.len, v.len].iter().any(|&l| l != n) || t == 0 {
            return Err(NdvgError::invalid(&self.step.name, format!("lengths {n}/{}/{}/{} or step {t}", grad.len, m.len, v.len)));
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
        };
        let u = crate::gpu_uniform(ctx, &p);
        self.step.dispatch(
            ctx,
            enc,
            &[("P", u.as_entire_binding()), ("param", param.binding()), ("grad", grad.binding()), ("moment1", m.binding()), ("moment2", v.binding())],
            groups_1d(n as u64, 256),
        )
    }
}

/// The uniform structs this module uploads (checked against the shaders by a test).
pub(crate) fn uniform_layouts() -> Vec<crate::gpu::contract::UniformLayout> {
    vec![crate::gpu::contract::uniform_layout!("adam", "Params", Params { n, skip_zero_grad, lr, beta1, beta2, eps, bias_correction1, bias_correction2 })]
}
