//! Fills a [`DeviceRows`] from a raw count on the device (`shaders/counts.wgsl`): the count
//! clamped to the capacity, the overflow flag and the dispatch records of its consumers;
//! and adds such counts up on the device (a logging step's coloured samples).

use std::sync::Arc;

use crate::gpu::{ComputeKernel, DeviceRows, GpuContext, GpuTensor, KernelSpec};
use crate::kernels::uniforms::counts::{Params, TallyParams};
use crate::{NdvgError, Result};

pub struct RowCounter {
    row_args: Arc<ComputeKernel>,
    add_count: Arc<ComputeKernel>,
}

impl RowCounter {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self {
            row_args: ctx.kernel(&KernelSpec::new("counts", "row_args"))?,
            add_count: ctx.kernel(&KernelSpec::new("counts", "add_count"))?,
        })
    }

    /// Records: word `slot` of `tally` (u32) += the count of `rows`.
    pub fn add_count(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        rows: &DeviceRows,
        tally: &GpuTensor,
        slot: u32,
    ) -> Result<()> {
        if slot as usize >= tally.len {
            return Err(NdvgError::invalid(
                &self.add_count.name,
                format!("slot {slot} of '{}' ({} words)", tally.label, tally.len),
            ));
        }
        let u = crate::gpu_uniform(
            ctx,
            &TallyParams {
                slot,
                ..bytemuck::Zeroable::zeroed()
            },
        );
        self.add_count.dispatch(
            ctx,
            enc,
            &[
                ("T", u.binding()),
                ("counted", rows.words.binding()),
                ("tally", tally.binding()),
            ],
            [1, 1, 1],
        )
    }

    /// Records: `rows` takes the count in word 0 of `raw` (written earlier in the same
    /// submission), clamped to its capacity.
    pub fn record(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        raw: &GpuTensor,
        rows: &DeviceRows,
    ) -> Result<()> {
        let n_sizes = rows.rows_per_group.len();
        if n_sizes > DeviceRows::MAX_SIZES
            || rows.words.len < DeviceRows::HEADER_WORDS + 3 * n_sizes
        {
            return Err(NdvgError::invalid(
                &self.row_args.name,
                format!(
                    "'{}' holds {} words for {n_sizes} dispatch records",
                    rows.words.label, rows.words.len
                ),
            ));
        }
        // Four records' sizes to a vec4, as the shader reads them.
        let mut sizes = [[0u32; 4]; DeviceRows::MAX_SIZES / 4];
        for (k, &per) in rows.rows_per_group.iter().enumerate() {
            sizes[k / 4][k % 4] = per;
        }
        let u = crate::gpu_uniform(
            ctx,
            &Params {
                capacity: rows.capacity,
                n_sizes: n_sizes as u32,
                sizes,
                ..bytemuck::Zeroable::zeroed()
            },
        );
        self.row_args.dispatch(
            ctx,
            enc,
            &[
                ("P", u.binding()),
                ("raw_count", raw.binding()),
                ("rows", rows.words.binding()),
            ],
            [1, 1, 1],
        )
    }
}
