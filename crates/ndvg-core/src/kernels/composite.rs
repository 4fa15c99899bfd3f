//! Volume compositing forward and backward (`shaders/composite.wgsl`), and the marching
//! compositor of the renderer (windows of samples front to back, stopping opaque rays).

use std::sync::Arc;

use crate::gpu::{groups_1d, ComputeKernel, GpuContext, GpuTensor, KernelSpec};
use crate::kernels::uniforms::composite::Params;
use crate::{NdvgError, Result};

pub use crate::shared::CompositeSettings;

/// The compositor's row widths (defined in [`crate::shared::rows`], which every shader sees).
pub use crate::shared::rows::{MARCH_STATE, RAY_GRAD, RAY_OUT, SAMPLE_GRAD, SAMPLE_IN, SAMPLE_OUT};

/// Rays to composite and how: `n_samples` samples ([n][SAMPLE_IN] in `samples`) and each
/// ray's segment of them ([rays][2] in `segments`).
#[derive(Clone, Copy)]
pub struct CompositeInput<'a> {
    pub settings: &'a CompositeSettings,
    pub n_rays: u32,
    pub n_samples: u32,
    pub samples: &'a GpuTensor,
    pub segments: &'a GpuTensor,
}

/// What compositing writes: per-sample (alpha, T, w) ([n][SAMPLE_OUT]) and per-ray results
/// ([rays][RAY_OUT]); the backward reads both.
#[derive(Clone, Copy)]
pub struct Composited<'a> {
    pub samples: &'a GpuTensor,
    pub rays: &'a GpuTensor,
}

/// The compositing backward's gradients: given per ray ([rays][RAY_GRAD]) and, optionally,
/// per sample weight ([n]); computed per sample ([n][SAMPLE_GRAD]).
#[derive(Clone, Copy)]
pub struct CompositeGrads<'a> {
    pub rays: &'a GpuTensor,
    pub weights: Option<&'a GpuTensor>,
    pub samples: &'a GpuTensor,
}

/// The marching rays: each ray's compositing state ([rays][MARCH_STATE]) and its record
/// (rays.wgsl's), closed once the ray is opaque.
#[derive(Clone, Copy)]
pub struct MarchRays<'a> {
    pub state: &'a GpuTensor,
    pub records: &'a GpuTensor,
}

pub struct Compositor {
    forward: Arc<ComputeKernel>,
    backward: Arc<ComputeKernel>,
    /// Bound where no weight gradient is asked for (made once, not per dispatch).
    unused_grad_weights: GpuTensor,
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
        ..bytemuck::Zeroable::zeroed()
    }
}

fn check(kernel: &str, t: &GpuTensor, n: u32, width: u32) -> Result<()> {
    if t.len < n as usize * width as usize {
        return Err(NdvgError::invalid(
            kernel,
            format!("'{}' holds {} values, needs {n} x {width}", t.label, t.len),
        ));
    }
    Ok(())
}

impl Compositor {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self {
            forward: ctx.kernel(&KernelSpec::new("composite", "forward"))?,
            backward: ctx.kernel(&KernelSpec::new("composite", "backward"))?,
            unused_grad_weights: GpuTensor::empty(ctx, "no weight gradient", 1)?,
        })
    }

    /// Composites every ray's segment of samples into `out`.
    pub fn forward(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        input: CompositeInput<'_>,
        out: Composited<'_>,
    ) -> Result<()> {
        let CompositeInput {
            settings: s,
            n_rays,
            n_samples,
            samples,
            segments,
        } = input;
        let Composited {
            samples: sample_out,
            rays: ray_out,
        } = out;
        let name = &self.forward.name;
        check(name, samples, n_samples, SAMPLE_IN)?;
        check(name, sample_out, n_samples, SAMPLE_OUT)?;
        check(name, segments, n_rays, 2)?;
        check(name, ray_out, n_rays, RAY_OUT)?;
        let u = crate::gpu_uniform(ctx, &params(s, n_rays, false));
        self.forward.dispatch(
            ctx,
            enc,
            &[
                ("P", u.binding()),
                ("samples", samples.binding()),
                ("segments", segments.binding()),
                ("sample_out", sample_out.binding()),
                ("ray_out", ray_out.binding()),
            ],
            groups_1d(n_rays as u64, 64),
        )
    }

    /// Gradients per sample (density, w_occ, rgb) from per-ray gradients and, optionally,
    /// per-sample gradients of the weights, given the forward's `fwd`.
    pub fn backward(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        input: CompositeInput<'_>,
        fwd: Composited<'_>,
        grads: CompositeGrads<'_>,
    ) -> Result<()> {
        let CompositeInput {
            settings: s,
            n_rays,
            n_samples,
            samples,
            segments,
        } = input;
        let Composited {
            samples: sample_out,
            rays: ray_out,
        } = fwd;
        let CompositeGrads {
            rays: ray_grad,
            weights: grad_weights,
            samples: sample_grad,
        } = grads;
        let name = &self.backward.name;
        check(name, samples, n_samples, SAMPLE_IN)?;
        check(name, sample_out, n_samples, SAMPLE_OUT)?;
        check(name, ray_out, n_rays, RAY_OUT)?;
        check(name, ray_grad, n_rays, RAY_GRAD)?;
        check(name, sample_grad, n_samples, SAMPLE_GRAD)?;
        if let Some(g) = grad_weights {
            check(name, g, n_samples, 1)?;
        }
        let gw = grad_weights.unwrap_or(&self.unused_grad_weights);
        let u = crate::gpu_uniform(ctx, &params(s, n_rays, grad_weights.is_some()));
        self.backward.dispatch(
            ctx,
            enc,
            &[
                ("P", u.binding()),
                ("samples", samples.binding()),
                ("segments", segments.binding()),
                ("sample_fwd", sample_out.binding()),
                ("ray_fwd", ray_out.binding()),
                ("ray_grad", ray_grad.binding()),
                ("grad_weights", gw.binding()),
                ("sample_grad", sample_grad.binding()),
            ],
            groups_1d(n_rays as u64, 64),
        )
    }
}

/// The marching compositor: a ray's samples arrive window by window, and a ray whose
/// transmittance falls below `t_stop` is closed so no later window samples it. Over the same
/// samples the result equals [`Compositor::forward`] with the same `t_stop`.
pub struct Marcher {
    weights: Arc<ComputeKernel>,
    accumulate: Arc<ComputeKernel>,
    finish: Arc<ComputeKernel>,
}

impl Marcher {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let k = |e| ctx.kernel(&KernelSpec::new("composite", e));
        Ok(Self {
            weights: k("march_weights")?,
            accumulate: k("march_accumulate")?,
            finish: k("march_finish")?,
        })
    }

    /// The initial state of `n_rays` rays: nothing seen, T = 1.
    pub fn initial_state(n_rays: u32) -> Vec<f32> {
        let mut v = vec![0.0; (n_rays * MARCH_STATE) as usize];
        for r in v.chunks_mut(MARCH_STATE as usize) {
            r[0] = 1.0;
        }
        v
    }

    /// (alpha, T, w) of the window's samples into `sample_out`, from each ray's state.
    pub fn weights(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        window: CompositeInput<'_>,
        state: &GpuTensor,
        sample_out: &GpuTensor,
    ) -> Result<()> {
        let CompositeInput {
            settings: s,
            n_rays,
            n_samples,
            samples,
            segments,
        } = window;
        let name = &self.weights.name;
        check(name, samples, n_samples, SAMPLE_IN)?;
        check(name, sample_out, n_samples, SAMPLE_OUT)?;
        check(name, segments, n_rays, 2)?;
        check(name, state, n_rays, MARCH_STATE)?;
        let u = crate::gpu_uniform(ctx, &params(s, n_rays, false));
        self.weights.dispatch(
            ctx,
            enc,
            &[
                ("P", u.binding()),
                ("samples", samples.binding()),
                ("segments", segments.binding()),
                ("state", state.binding()),
                ("sample_out", sample_out.binding()),
            ],
            groups_1d(n_rays as u64, 64),
        )
    }

    /// Adds the window's samples (with their colours now in its samples, their weights in
    /// `sample_out` and the deformation `deform` [n][4]) to each ray's state, and closes the
    /// rays whose T fell below the settings' `t_stop`.
    pub fn accumulate(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        window: CompositeInput<'_>,
        sample_out: &GpuTensor,
        deform: &GpuTensor,
        march: MarchRays<'_>,
    ) -> Result<()> {
        let CompositeInput {
            settings: s,
            n_rays,
            n_samples,
            samples,
            segments,
        } = window;
        let MarchRays {
            state,
            records: rays,
        } = march;
        let name = &self.accumulate.name;
        check(name, samples, n_samples, SAMPLE_IN)?;
        check(name, sample_out, n_samples, SAMPLE_OUT)?;
        check(name, deform, n_samples, 4)?;
        check(name, state, n_rays, MARCH_STATE)?;
        check(name, rays, n_rays, crate::kernels::rays::RAY_FLOATS as u32)?;
        let u = crate::gpu_uniform(ctx, &params(s, n_rays, false));
        self.accumulate.dispatch(
            ctx,
            enc,
            &[
                ("P", u.binding()),
                ("samples", samples.binding()),
                ("segments", segments.binding()),
                ("sample_out", sample_out.binding()),
                ("deform", deform.binding()),
                ("state", state.binding()),
                ("rays_rw", rays.binding()),
            ],
            groups_1d(n_rays as u64, 64),
        )
    }

    /// Each ray's final colour (over the background), depth, T and samples used into
    /// `ray_out` ([rays][6], as [`Compositor::forward`] writes it).
    pub fn finish(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        s: &CompositeSettings,
        n_rays: u32,
        state: &GpuTensor,
        ray_out: &GpuTensor,
    ) -> Result<()> {
        let name = &self.finish.name;
        check(name, state, n_rays, MARCH_STATE)?;
        check(name, ray_out, n_rays, RAY_OUT)?;
        let u = crate::gpu_uniform(ctx, &params(s, n_rays, false));
        self.finish.dispatch(
            ctx,
            enc,
            &[
                ("P", u.binding()),
                ("state", state.binding()),
                ("ray_out", ray_out.binding()),
            ],
            groups_1d(n_rays as u64, 64),
        )
    }
}
