//! Whole-grid resampling and 3x3x3 max-pooling (`shaders/grid_ops.wgsl`).

use std::sync::Arc;

use crate::gpu::{groups_1d, ComputeKernel, GpuContext, KernelSpec};
use crate::kernels::uniforms::grid_ops::Params;
use crate::kernels::DenseGrid;
use crate::{NdvgError, Result};

pub struct GridOps {
    resample: Arc<ComputeKernel>,
    max_pool: Arc<ComputeKernel>,
}

impl GridOps {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self {
            resample: ctx.kernel(&KernelSpec::new("grid_ops", "resample"))?,
            max_pool: ctx.kernel(&KernelSpec::new("grid_ops", "max_pool3"))?,
        })
    }

    fn record(
        &self,
        kernel: &ComputeKernel,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        src: &DenseGrid,
        dst: &DenseGrid,
    ) -> Result<()> {
        if src.channels != dst.channels
            || src.chunks.len() != dst.chunks.len()
            || src
                .chunks
                .iter()
                .zip(&dst.chunks)
                .any(|(a, b)| a.channels != b.channels)
        {
            return Err(NdvgError::invalid(
                &kernel.name,
                "source and destination grids differ in channels or chunking",
            ));
        }
        for (s, d) in src.chunks.iter().zip(&dst.chunks) {
            let n_out = d.channels * dst.voxels() as u32;
            let u = crate::gpu_uniform(
                ctx,
                &Params {
                    src_res: src.res,
                    channels: s.channels,
                    dst_res: dst.res,
                    n_out,
                },
            );
            kernel.dispatch(
                ctx,
                enc,
                &[
                    ("P", u.binding()),
                    ("src", s.data.binding()),
                    ("dst", d.data.binding()),
                ],
                groups_1d(n_out as u64, 256),
            )?;
        }
        Ok(())
    }

    fn run(
        &self,
        kernel: &ComputeKernel,
        ctx: &GpuContext,
        src: &DenseGrid,
        dst: &DenseGrid,
    ) -> Result<()> {
        let mut enc = ctx.encoder(&kernel.name);
        self.record(kernel, ctx, &mut enc, src, dst)?;
        ctx.submit(&kernel.name, enc)
    }

    /// Records resampling `src` into `dst` (same channels and chunking, any resolution).
    pub fn resample_into(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        src: &DenseGrid,
        dst: &DenseGrid,
    ) -> Result<()> {
        self.record(&self.resample, ctx, enc, src, dst)
    }

    /// Records 3x3x3 max-pooling of `src` into `dst` (same shape and chunking).
    pub fn max_pool3_into(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        src: &DenseGrid,
        dst: &DenseGrid,
    ) -> Result<()> {
        if src.res != dst.res {
            return Err(NdvgError::invalid(
                &self.max_pool.name,
                "max-pooling keeps the resolution",
            ));
        }
        self.record(&self.max_pool, ctx, enc, src, dst)
    }

    /// A new grid of resolution `res` over the same box, trilinearly resampled with
    /// corners aligned (what progressive scaling does at each step).
    pub fn resample(
        &self,
        ctx: &GpuContext,
        src: &DenseGrid,
        res: [u32; 3],
        label: &str,
    ) -> Result<DenseGrid> {
        let dst = DenseGrid::zeros(ctx, label, src.channels, res, src.bounds())?;
        // Chunking follows the destination's size; re-chunk the source to match if needed.
        if dst.chunks.len() != src.chunks.len()
            || dst
                .chunks
                .iter()
                .zip(&src.chunks)
                .any(|(a, b)| a.channels != b.channels)
        {
            let host = src.read(ctx)?;
            let per = dst.chunks[0].channels as u64 * src.voxels() as u64 * 4;
            let matched = DenseGrid::from_data(
                ctx,
                "resample source",
                src.channels,
                src.res,
                src.bounds(),
                Some(&host),
                Some(per),
            )?;
            self.run(&self.resample, ctx, &matched, &dst)?;
        } else {
            self.run(&self.resample, ctx, src, &dst)?;
        }
        Ok(dst)
    }

    /// 3x3x3 max-pooling (stride 1, padding 1) into a new grid of the same shape.
    pub fn max_pool3(&self, ctx: &GpuContext, src: &DenseGrid, label: &str) -> Result<DenseGrid> {
        let dst = src.zeros_like(ctx, label)?;
        self.run(&self.max_pool, ctx, src, &dst)?;
        Ok(dst)
    }
}
