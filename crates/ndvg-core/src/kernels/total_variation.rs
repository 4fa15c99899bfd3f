//! Total-variation loss of a grid and its gradient (`shaders/total_variation.wgsl`).

use std::sync::Arc;

use crate::gpu::{groups_1d, ComputeKernel, GpuContext, GpuTensor, KernelSpec};
use crate::kernels::uniforms::total_variation::Params;
use crate::kernels::DenseGrid;
use crate::shared::stencil_counts;
use crate::{NdvgError, Result};

const WG: u32 = 256;

pub struct TotalVariation {
    add_grad: Arc<ComputeKernel>,
    value: Arc<ComputeKernel>,
}

impl TotalVariation {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self {
            add_grad: ctx.kernel(&KernelSpec::new("total_variation", "add_grad"))?,
            value: ctx.kernel(&KernelSpec::new("total_variation", "value"))?,
        })
    }

    fn params(grid: &DenseGrid, chunk_channels: u32, weight: f32) -> Params {
        let counts = stencil_counts(grid.channels as usize, grid.res.map(|r| r as usize));
        let coef = counts.map(|c| {
            if c == 0 {
                0.0
            } else {
                (weight as f64 / (3.0 * c as f64)) as f32
            }
        });
        Params {
            res: grid.res,
            n: chunk_channels * grid.voxels() as u32,
            coef,
            channels: chunk_channels,
        }
    }

    /// grad += weight * dL_tv/dgrid.
    pub fn add_grad(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        grid: &DenseGrid,
        grad: &DenseGrid,
        weight: f32,
    ) -> Result<()> {
        if grad.res != grid.res || grad.chunks.len() != grid.chunks.len() {
            return Err(NdvgError::invalid(
                &self.add_grad.name,
                "gradient grid differs in shape or chunking",
            ));
        }
        for (c, g) in grid.chunks.iter().zip(&grad.chunks) {
            let p = Self::params(grid, c.channels, weight);
            let u = crate::gpu_uniform(ctx, &p);
            self.add_grad.dispatch(
                ctx,
                enc,
                &[
                    ("P", u.binding()),
                    ("grid", c.data.binding()),
                    ("grad", g.data.binding()),
                ],
                groups_1d(p.n as u64, WG),
            )?;
        }
        Ok(())
    }

    /// weight * L_tv, computed on the GPU (per-workgroup partial sums added on the host).
    pub fn value(&self, ctx: &GpuContext, grid: &DenseGrid, weight: f32) -> Result<f64> {
        let mut enc = ctx.encoder(&self.value.name);
        let mut partials = Vec::new();
        for c in &grid.chunks {
            let p = Self::params(grid, c.channels, weight);
            let groups = groups_1d(p.n as u64, WG);
            let out = GpuTensor::empty(ctx, "tv partial sums", (groups[0] * groups[1]) as usize)?;
            let u = crate::gpu_uniform(ctx, &p);
            self.value.dispatch(
                ctx,
                &mut enc,
                &[
                    ("P", u.binding()),
                    ("grid", c.data.binding()),
                    ("partial_sums", out.binding()),
                ],
                groups,
            )?;
            partials.push(out);
        }
        ctx.submit(&self.value.name, enc)?;
        let mut total = 0.0;
        for p in &partials {
            total += p.read_f32(ctx)?.iter().map(|&v| v as f64).sum::<f64>();
        }
        Ok(total)
    }
}
