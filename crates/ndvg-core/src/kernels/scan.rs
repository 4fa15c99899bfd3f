//! Exclusive prefix sum and stream compaction (`shaders/scan.wgsl`): the primitive that
//! packs surviving ray samples so later kernels touch only those.

use std::sync::Arc;

use crate::gpu::{groups_1d, ComputeKernel, GpuContext, GpuTensor, KernelSpec};
use crate::{NdvgError, Result};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    binarize: u32,
    _pad: [u32; 2],
}

/// Values scanned by one workgroup (WG * ITEMS in the shader).
const BLOCK: u32 = 1024;

pub struct Scan {
    scan_blocks: Arc<ComputeKernel>,
    add_offsets: Arc<ComputeKernel>,
    compact: Arc<ComputeKernel>,
}

impl Scan {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self {
            scan_blocks: ctx.kernel(&KernelSpec::new("scan", "scan_blocks"))?,
            add_offsets: ctx.kernel(&KernelSpec::new("scan", "add_block_offsets"))?,
            compact: ctx.kernel(&KernelSpec::new("scan", "compact"))?,
        })
    }

    /// prefix[i] = sum of values[..i] (or of `values != 0` with `binarize`), for i < n.
    pub fn exclusive_scan(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, values: &GpuTensor, prefix: &GpuTensor, n: u32, binarize: bool) -> Result<()> {
        if values.len < n as usize || prefix.len < n as usize {
            return Err(NdvgError::invalid(&self.scan_blocks.name, format!("scan of {n} values into buffers of {} and {}", values.len, prefix.len)));
        }
        if n == 0 {
            return Ok(());
        }
        let n_blocks = n.div_ceil(BLOCK);
        let block_sums = GpuTensor::empty(ctx, "scan block sums", n_blocks as usize)?;
        let u = crate::gpu_uniform(ctx, &Params { n, binarize: binarize as u32, _pad: [0; 2] });
        self.scan_blocks.dispatch(
            ctx,
            enc,
            &[("P", u.as_entire_binding()), ("values", values.binding()), ("prefix", prefix.binding()), ("block_sums", block_sums.binding())],
            groups_1d(n_blocks as u64, 1),
        )?;
        if n_blocks > 1 {
            let block_prefix = GpuTensor::empty(ctx, "scan block offsets", n_blocks as usize)?;
            self.exclusive_scan(ctx, enc, &block_sums, &block_prefix, n_blocks, false)?;
            self.add_offsets.dispatch(ctx, enc, &[("P", u.as_entire_binding()), ("prefix", prefix.binding()), ("block_offsets", block_prefix.binding())], groups_1d(n as u64, 256))?;
        }
        Ok(())
    }

    /// Writes the indices i < n with flags[i] != 0, in order, to `indices`, and their number
    /// to count[0]. `prefix` is scratch of at least n values.
    pub fn compact(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, flags: &GpuTensor, n: u32, prefix: &GpuTensor, indices: &GpuTensor, count: &GpuTensor) -> Result<()> {
        if indices.len < n as usize || count.len < 1 {
            return Err(NdvgError::invalid(&self.compact.name, format!("compaction of {n} flags needs {n} index slots and a count")));
        }
        if n == 0 {
            enc.clear_buffer(&count.buffer, 0, Some(4));
            return Ok(());
        }
        self.exclusive_scan(ctx, enc, flags, prefix, n, true)?;
        let u = crate::gpu_uniform(ctx, &Params { n, binarize: 1, _pad: [0; 2] });
        self.compact.dispatch(
            ctx,
            enc,
            &[("P", u.as_entire_binding()), ("flags", flags.binding()), ("flag_prefix", prefix.binding()), ("indices", indices.binding()), ("count", count.binding())],
            groups_1d(n as u64, 256),
        )
    }
}

/// The uniform structs this module uploads (checked against the shaders by a test).
pub(crate) fn uniform_layouts() -> Vec<crate::gpu::contract::UniformLayout> {
    vec![crate::gpu::contract::uniform_layout!("scan", "Params", Params { n, binarize })]
}
