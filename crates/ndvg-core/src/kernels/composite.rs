//! Volume compositing forward and backward (`shaders/composite.wgsl`).

use std::sync::Arc;

use crate::gpu::{groups_1d, ComputeKernel, GpuContext, GpuTensor, KernelSpec};
use crate::{NdvgError, Result};

pub use crate::reference::render::CompositeSettings;

/// Floats per sample row of the compositor's input: density, w_occ, r, g, b, distance.
pub const SAMPLE_IN: u32 = 6;
/// Floats per sample row of its output: alpha, T, weight.
pub const SAMPLE_OUT: u32 = 3;
/// Floats per ray of its output: r, g, b, depth, T_end, samples used.
pub const RAY_OUT: u32 = 6;
/// Floats per ray of the incoming gradient: d/d(r, g, b, depth, T_end).
pub const RAY_GRAD: u32 = 5;
/// Floats per sample of the outgoing gradient: d/d(density, w_occ, r, g, b).
pub const SAMPLE_GRAD: u32 = 5;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n_rays: u32,
    use_grad_weights: u32,
    shift: f32,
    interval: f32,
    bg: f32,
    far: f32,
    t_stop: f32,
    _pad: u32,
}

pub struct Compositor {
    forward: Arc<ComputeKernel>,
    backward: Arc<ComputeKernel>,
}

fn params(s: &CompositeSettings, n_rays: u32, use_grad_weights: bool) -> Params {
    Params {
        n_rays,
        use_grad_weights: use_grad_weights as u32,
        shift: s.shift as f32,
        interval: s.interval as f32,
        bg: s.bg as f32,
        far: s.far as f32,
        t_stop: s.t_stop as f32,
        _pad: 0,
    }
}

fn check(kernel: &str, t: &GpuTensor, n: u32, width: u32) -> Result<()> {
    if t.len < n as usize * width as usize {
        return Err(NdvgError::invalid(kernel, format!("'{}' holds {} values, needs {n} x {width}", t.label, t.len)));
    }
    Ok(())
}

impl Compositor {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self {
            forward: ctx.kernel(&KernelSpec::new("composite", "forward"))?,
            backward: ctx.kernel(&KernelSpec::new("composite", "backward"))?,
        })
    }

    /// Composites every ray's segment of `samples` ([n][6]) into `ray_out` ([rays][6]) and
    /// per-sample (alpha, T, w) into `sample_out`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        s: &CompositeSettings,
        n_rays: u32,
        n_samples: u32,
        samples: &GpuTensor,
        segments: &GpuTensor,
        sample_out: &GpuTensor,
        ray_out: &GpuTensor,
    ) -> Result<()> {
        let name = &self.forward.name;
        check(name, samples, n_samples, SAMPLE_IN)?;
        check(name, sample_out, n_samples, SAMPLE_OUT)?;
        check(name, segments, n_rays, 2)?;
        check(name, ray_out, n_rays, RAY_OUT)?;
        let u = crate::gpu_uniform(ctx, &params(s, n_rays, false));
        self.forward.dispatch(
            ctx,
            enc,
            &[(0, u.as_entire_binding()), (1, samples.binding()), (2, segments.binding()), (3, sample_out.binding()), (4, ray_out.binding())],
            groups_1d(n_rays as u64, 64),
        )
    }

    /// Gradients per sample ([n][5]: density, w_occ, rgb) from per-ray gradients ([rays][5])
    /// and, optionally, per-sample gradients of the weights.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        s: &CompositeSettings,
        n_rays: u32,
        n_samples: u32,
        samples: &GpuTensor,
        segments: &GpuTensor,
        sample_out: &GpuTensor,
        ray_out: &GpuTensor,
        ray_grad: &GpuTensor,
        grad_weights: Option<&GpuTensor>,
        sample_grad: &GpuTensor,
    ) -> Result<()> {
        let name = &self.backward.name;
        check(name, samples, n_samples, SAMPLE_IN)?;
        check(name, sample_out, n_samples, SAMPLE_OUT)?;
        check(name, ray_out, n_rays, RAY_OUT)?;
        check(name, ray_grad, n_rays, RAY_GRAD)?;
        check(name, sample_grad, n_samples, SAMPLE_GRAD)?;
        if let Some(g) = grad_weights {
            check(name, g, n_samples, 1)?;
        }
        let unused = GpuTensor::empty(ctx, "no weight gradient", 1)?;
        let gw = grad_weights.unwrap_or(&unused);
        let u = crate::gpu_uniform(ctx, &params(s, n_rays, grad_weights.is_some()));
        self.backward.dispatch(
            ctx,
            enc,
            &[
                (0, u.as_entire_binding()),
                (1, samples.binding()),
                (2, segments.binding()),
                (5, sample_out.binding()),
                (6, ray_out.binding()),
                (7, ray_grad.binding()),
                (8, gw.binding()),
                (9, sample_grad.binding()),
            ],
            groups_1d(n_rays as u64, 64),
        )
    }
}
