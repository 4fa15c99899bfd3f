//! Exclusive prefix sum and stream compaction (`shaders/scan.wgsl`): the primitive that
//! packs surviving ray samples so later kernels touch only those.

use std::sync::{Arc, Mutex};

use crate::gpu::{groups_1d, ComputeKernel, GpuContext, GpuTensor, KernelSpec};
use crate::kernels::uniforms::scan::Params;
use crate::{NdvgError, Result};

/// Invocations per scan workgroup (WG in the shader).
const WORKGROUP: u32 = 256;
/// Values per invocation by default: 4096 values per block, so two levels cover 16.7M values.
const DEFAULT_ITEMS: u32 = 16;

/// A compaction's buffers: `flags` in, the indices of the set ones and their number out
/// (`count[0]`), and `prefix` as scratch; each but `count` holds at least n values.
#[derive(Clone, Copy)]
pub struct Compaction<'a> {
    pub flags: &'a GpuTensor,
    pub prefix: &'a GpuTensor,
    pub indices: &'a GpuTensor,
    pub count: &'a GpuTensor,
}

/// One level of a scan: `n` values (or `values != 0` with `binarize`) into `prefix`.
#[derive(Clone, Copy)]
struct ScanLevel<'a> {
    values: &'a GpuTensor,
    prefix: &'a GpuTensor,
    n: u32,
    binarize: bool,
    level: usize,
}

pub struct Scan {
    scan_blocks: Arc<ComputeKernel>,
    add_offsets: Arc<ComputeKernel>,
    compact: Arc<ComputeKernel>,
    /// Values one workgroup scans (WORKGROUP * ITEMS).
    block: u32,
    /// Per level of the recursion, the block sums and block offsets: kept between calls
    /// (grown when a longer input comes), so a scan creates no buffer once warm. Scans
    /// recorded one after another may share them: each is done with its level's scratch
    /// before the next one writes it.
    scratch: Mutex<Vec<Arc<(GpuTensor, GpuTensor)>>>,
}

impl Scan {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Self::with_block_items(ctx, DEFAULT_ITEMS)
    }

    /// A scan whose invocations take `items` values each (tests use few, to reach the
    /// recursion's deeper levels with small inputs).
    pub fn with_block_items(ctx: &GpuContext, items: u32) -> Result<Self> {
        if items == 0 {
            return Err(NdvgError::invalid(
                "scan",
                "a scan invocation takes at least one value",
            ));
        }
        let spec = |entry| KernelSpec::new("scan", entry).with_const("ITEMS", items);
        Ok(Self {
            scan_blocks: ctx.kernel(&spec("scan_blocks"))?,
            add_offsets: ctx.kernel(&spec("add_block_offsets"))?,
            compact: ctx.kernel(&spec("compact"))?,
            block: WORKGROUP * items,
            scratch: Mutex::new(Vec::new()),
        })
    }

    /// Level `level`'s block sums and offsets, at least `n_blocks` long.
    fn scratch(
        &self,
        ctx: &GpuContext,
        level: usize,
        n_blocks: u32,
    ) -> Result<Arc<(GpuTensor, GpuTensor)>> {
        let mut levels = self
            .scratch
            .lock()
            .map_err(|_| NdvgError::invalid(&self.scan_blocks.name, "scratch lock poisoned"))?;
        if let Some(s) = levels.get(level).filter(|s| s.0.len >= n_blocks as usize) {
            return Ok(s.clone());
        }
        let len = n_blocks.next_power_of_two() as usize;
        let s = Arc::new((
            GpuTensor::empty(ctx, "scan block sums", len)?,
            GpuTensor::empty(ctx, "scan block offsets", len)?,
        ));
        // Levels are asked for in order (0 first, each deeper one from the one above).
        if level < levels.len() {
            levels[level] = s.clone();
        } else {
            levels.push(s.clone());
        }
        Ok(s)
    }

    /// Values one workgroup scans: inputs longer than this take a second level.
    pub fn block_len(&self) -> u32 {
        self.block
    }

    /// prefix[i] = sum of values[..i] (or of `values != 0` with `binarize`), for i < n.
    pub fn exclusive_scan(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        values: &GpuTensor,
        prefix: &GpuTensor,
        n: u32,
        binarize: bool,
    ) -> Result<()> {
        let top = ScanLevel {
            values,
            prefix,
            n,
            binarize,
            level: 0,
        };
        self.exclusive_scan_at(ctx, enc, top)
    }

    fn exclusive_scan_at(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        scan: ScanLevel<'_>,
    ) -> Result<()> {
        let ScanLevel {
            prefix,
            n,
            binarize,
            ..
        } = scan;
        if let Some(scratch) = self.scan_within_blocks(ctx, enc, scan)? {
            let offsets = &scratch.1;
            let u = crate::gpu_uniform(
                ctx,
                &Params {
                    n,
                    binarize: binarize as u32,
                    has_offsets: 1,
                    ..bytemuck::Zeroable::zeroed()
                },
            );
            self.add_offsets.dispatch(
                ctx,
                enc,
                &[
                    ("P", u.binding()),
                    ("prefix", prefix.binding()),
                    ("block_offsets", offsets.binding()),
                ],
                groups_1d(n as u64, WORKGROUP),
            )?;
        }
        Ok(())
    }

    /// Scans each block of `values` into `prefix` and returns, where there is more than one
    /// block, every block's offset (the exclusive scan of the block totals) for the caller
    /// to add.
    /// Returns the level's scratch, whose second tensor holds the offsets.
    fn scan_within_blocks(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        scan: ScanLevel<'_>,
    ) -> Result<Option<Arc<(GpuTensor, GpuTensor)>>> {
        let ScanLevel {
            values,
            prefix,
            n,
            binarize,
            level,
        } = scan;
        if values.len < n as usize || prefix.len < n as usize {
            return Err(NdvgError::invalid(
                &self.scan_blocks.name,
                format!(
                    "scan of {n} values into buffers of {} and {}",
                    values.len, prefix.len
                ),
            ));
        }
        if n == 0 {
            return Ok(None);
        }
        let n_blocks = n.div_ceil(self.block);
        let scratch = self.scratch(ctx, level, n_blocks)?;
        let (block_sums, block_prefix) = (&scratch.0, &scratch.1);
        let u = crate::gpu_uniform(
            ctx,
            &Params {
                n,
                binarize: binarize as u32,
                has_offsets: 0,
                ..bytemuck::Zeroable::zeroed()
            },
        );
        self.scan_blocks.dispatch(
            ctx,
            enc,
            &[
                ("P", u.binding()),
                ("values", values.binding()),
                ("prefix", prefix.binding()),
                ("block_sums", block_sums.binding()),
            ],
            groups_1d(n_blocks as u64, 1),
        )?;
        if n_blocks == 1 {
            return Ok(None);
        }
        let sums = ScanLevel {
            values: block_sums,
            prefix: block_prefix,
            n: n_blocks,
            binarize: false,
            level: level + 1,
        };
        self.exclusive_scan_at(ctx, enc, sums)?;
        Ok(Some(scratch.clone()))
    }

    /// Writes the indices i < n with flags[i] != 0, in order, to `indices`, and their number
    /// to count[0].
    pub fn compact(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: u32,
        buffers: Compaction<'_>,
    ) -> Result<()> {
        let Compaction {
            flags,
            prefix,
            indices,
            count,
        } = buffers;
        if indices.len < n as usize || count.len < 1 {
            return Err(NdvgError::invalid(
                &self.compact.name,
                format!("compaction of {n} flags needs {n} index slots and a count"),
            ));
        }
        if n == 0 {
            enc.clear_buffer(&count.buffer, 0, Some(4));
            return Ok(());
        }
        // The block offsets are added by the compaction itself, saving a pass over prefix.
        let flag_scan = ScanLevel {
            values: flags,
            prefix,
            n,
            binarize: true,
            level: 0,
        };
        let scratch = self.scan_within_blocks(ctx, enc, flag_scan)?;
        let offsets = scratch.as_ref().map(|s| &s.1);
        let u = crate::gpu_uniform(
            ctx,
            &Params {
                n,
                binarize: 1,
                has_offsets: offsets.is_some() as u32,
                ..bytemuck::Zeroable::zeroed()
            },
        );
        // With one block there are no offsets to read: prefix stands in for the binding.
        let block_offsets = offsets.unwrap_or(prefix);
        self.compact.dispatch(
            ctx,
            enc,
            &[
                ("P", u.binding()),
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
