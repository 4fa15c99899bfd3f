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
    has_offsets: u32,
    _pad: u32,
}

/// Invocations per scan workgroup (WG in the shader).
const WORKGROUP: u32 = 256;
/// Values per invocation by default: 4096 values per block, so two levels cover 16.7M values.
const DEFAULT_ITEMS: u32 = 16;

pub struct Scan {
    scan_blocks: Arc<ComputeKernel>,
    add_offsets: Arc<ComputeKernel>,
    compact: Arc<ComputeKernel>,
    /// Values one workgroup scans (WORKGROUP * ITEMS).
    block: u32,
}

impl Scan {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Self::with_block_items(ctx, DEFAULT_ITEMS)
    }

    /// A scan whose invocations take `items` values each (tests use few, to reach the
    /// recursion's deeper levels with small inputs).
    pub fn with_block_items(ctx: &GpuContext, items: u32) -> Result<Self> {
        if items == 0 {
            return Err(NdvgError::invalid("scan", "a scan invocation takes at least one value"));
        }
        let spec = |entry| KernelSpec::new("scan", entry).with_const("ITEMS", items);
        Ok(Self { scan_blocks: ctx.kernel(&spec("scan_blocks"))?, add_offsets: ctx.kernel(&spec("add_block_offsets"))?, compact: ctx.kernel(&spec("compact"))?, block: WORKGROUP * items })
    }

    /// Values one workgroup scans: inputs longer than this take a second level.
    pub fn block_len(&self) -> u32 {
        self.block
    }

    /// prefix[i] = sum of values[..i] (or of `values != 0` with `binarize`), for i < n.
    pub fn exclusive_scan(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, values: &GpuTensor, prefix: &GpuTensor, n: u32, binarize: bool) -> Result<()> {
        if let Some(offsets) = self.scan_within_blocks(ctx, enc, values, prefix, n, binarize)? {
            let u = crate::gpu_uniform(ctx, &Params { n, binarize: binarize as u32, has_offsets: 1, _pad: 0 });
            self.add_offsets.dispatch(ctx, enc, &[("P", u.as_entire_binding()), ("prefix", prefix.binding()), ("block_offsets", offsets.binding())], groups_1d(n as u64, WORKGROUP))?;
        }
        Ok(())
    }

    /// Scans each block of `values` into `prefix` and returns, where there is more than one
    /// block, every block's offset (the exclusive scan of the block totals) for the caller
    /// to add.
    fn scan_within_blocks(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, values: &GpuTensor, prefix: &GpuTensor, n: u32, binarize: bool) -> Result<Option<GpuTensor>> {
        if values.len < n as usize || prefix.len < n as usize {
            return Err(NdvgError::invalid(&self.scan_blocks.name, format!("scan of {n} values into buffers of {} and {}", values.len, prefix.len)));
        }
        if n == 0 {
            return Ok(None);
        }
        let n_blocks = n.div_ceil(self.block);
        let block_sums = GpuTensor::empty(ctx, "scan block sums", n_blocks as usize)?;
        let u = crate::gpu_uniform(ctx, &Params { n, binarize: binarize as u32, has_offsets: 0, _pad: 0 });
        self.scan_blocks.dispatch(
            ctx,
            enc,
            &[("P", u.as_entire_binding()), ("values", values.binding()), ("prefix", prefix.binding()), ("block_sums", block_sums.binding())],
            groups_1d(n_blocks as u64, 1),
        )?;
        if n_blocks == 1 {
            return Ok(None);
        }
        let block_prefix = GpuTensor::empty(ctx, "scan block offsets", n_blocks as usize)?;
        self.exclusive_scan(ctx, enc, &block_sums, &block_prefix, n_blocks, false)?;
        Ok(Some(block_prefix))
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
        // The block offsets are added by the compaction itself, saving a pass over prefix.
        let offsets = self.scan_within_blocks(ctx, enc, flags, prefix, n, true)?;
        let u = crate::gpu_uniform(ctx, &Params { n, binarize: 1, has_offsets: offsets.is_some() as u32, _pad: 0 });
        // With one block there are no offsets to read: prefix stands in for the binding.
        let block_offsets = offsets.as_ref().unwrap_or(prefix);
        self.compact.dispatch(
            ctx,
            enc,
            &[
                ("P", u.as_entire_binding()),
                ("flags", flags.binding()),
                ("flag_prefix", prefix.binding()),
                ("block_offsets", block_offsets.binding()),
                ("indices", indices.binding()),
                ("count", count.binding()),
            ],
            groups_1d(n as u64, WORKGROUP),
        )
    }
}

/// The uniform structs this module uploads (checked against the shaders by a test).
pub(crate) fn uniform_layouts() -> Vec<crate::gpu::contract::UniformLayout> {
    vec![crate::gpu::contract::uniform_layout!("scan", "Params", Params { n, binarize, has_offsets })]
}
