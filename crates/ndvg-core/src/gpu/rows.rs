//! Row counts that stay on the device. A compaction (the colour branch's samples above the
//! weight threshold) leaves its count in a buffer; instead of waiting to read it, the host
//! records the kernels that consume those rows as indirect dispatches, and each kernel's
//! parameter block gets the count by a GPU-side copy just before it runs. The host only knows
//! an upper bound (the capacity the buffers are sized for).
//!
//! [`DeviceRows`] holds the count and one indirect-dispatch record per workgroup size its
//! consumers use; `kernels::counts::RowCounter` fills it from a raw count.

use super::bindings::UniformField;
use super::{groups_1d, Bind, ComputeKernel, GpuContext, GpuTensor};
use crate::{NdvgError, Result};

/// How many rows a dispatch covers.
#[derive(Clone, Copy)]
pub enum Rows<'a> {
    /// Known on the host.
    Host(u32),
    /// Left on the device by earlier work of the same submission.
    Device(&'a DeviceRows),
}

impl From<u32> for Rows<'_> {
    fn from(n: u32) -> Self {
        Rows::Host(n)
    }
}

impl<'a> From<&'a DeviceRows> for Rows<'a> {
    fn from(d: &'a DeviceRows) -> Self {
        Rows::Device(d)
    }
}

impl Rows<'_> {
    /// The most rows there can be: the count itself, or a device count's capacity. Buffers
    /// are checked against it, and parameter blocks carry it until the count is copied in.
    pub fn bound(&self) -> u32 {
        match self {
            Rows::Host(n) => *n,
            Rows::Device(d) => d.capacity,
        }
    }
}

/// A row count on the device. Words of `words`: 0, the count (at most `capacity`); 1, set
/// where the raw count exceeded the capacity; 2, the raw count; then an indirect-dispatch
/// record (x, y, 1) per entry of `rows_per_group`, laid out as [`groups_1d`] splits
/// workgroups.
pub struct DeviceRows {
    pub words: GpuTensor,
    pub capacity: u32,
    pub rows_per_group: Vec<u32>,
}

impl DeviceRows {
    /// Words before the dispatch records.
    pub const HEADER_WORDS: usize = 3;
    /// The word set where the raw count exceeded the capacity.
    pub const OVERFLOW_WORD: usize = 1;
    /// Workgroup sizes one count serves (`counts.wgsl` reads them from one uniform block).
    pub const MAX_SIZES: usize = 8;

    /// A count of at most `capacity` rows, for consumers whose workgroups cover each of
    /// `rows_per_group` rows.
    pub fn new(
        ctx: &GpuContext,
        label: &str,
        capacity: u32,
        rows_per_group: &[u32],
    ) -> Result<Self> {
        let mut sizes: Vec<u32> = rows_per_group.to_vec();
        sizes.sort_unstable();
        sizes.dedup();
        if sizes.is_empty() || sizes.len() > Self::MAX_SIZES || sizes[0] == 0 {
            return Err(NdvgError::invalid(
                label,
                format!(
                    "1 to {} non-zero workgroup sizes, not {rows_per_group:?}",
                    Self::MAX_SIZES
                ),
            ));
        }
        let words = GpuTensor::zeros(ctx, label, Self::HEADER_WORDS + 3 * sizes.len())?;
        Ok(Self {
            words,
            capacity,
            rows_per_group: sizes,
        })
    }

    /// Byte offset of the dispatch record for workgroups of `rows_per_group` rows.
    fn args_offset(&self, kernel: &str, rows_per_group: u32) -> Result<u64> {
        let i = self.rows_per_group.iter().position(|&r| r == rows_per_group).ok_or_else(|| {
            NdvgError::invalid(kernel, format!("the device row count '{}' has dispatch records for workgroups of {:?} rows, not {rows_per_group}", self.words.label, self.rows_per_group))
        })?;
        Ok(4 * (Self::HEADER_WORDS + 3 * i) as u64)
    }
}

/// Where `rows` is a device count, records its copy into the parameter block's `field` (for a dispatch whose workgroups do not follow the count, such
/// as one looping over tiles or one workgroup per column); nothing for a host count.
pub fn patch_count(
    kernel: &str,
    encoder: &mut wgpu::CommandEncoder,
    rows: Rows<'_>,
    field: UniformField<'_>,
) -> Result<()> {
    let UniformField { block, byte } = field;
    if let Rows::Device(d) = rows {
        if byte + 4 > block.size as usize {
            return Err(NdvgError::invalid(
                kernel,
                format!(
                    "count field at byte {byte} of a {}-byte parameter block",
                    block.size
                ),
            ));
        }
        encoder.copy_buffer_to_buffer(
            &d.words.buffer,
            0,
            &block.buffer,
            block.offset as u64 + byte as u64,
            Some(4),
        );
    }
    Ok(())
}

impl ComputeKernel {
    /// Dispatches over `rows` in workgroups of `rows_per_group` rows. Where the rows are a
    /// device count, the parameter block's `count` field (the block bound among `bindings`)
    /// is overwritten with the count first, by a copy on the device, and the workgroups come
    /// from the count's dispatch record.
    pub fn dispatch_rows(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        bindings: &[(&str, Bind<'_>)],
        count: UniformField<'_>,
        rows: Rows<'_>,
        rows_per_group: u32,
    ) -> Result<()> {
        match rows {
            Rows::Host(n) => {
                self.dispatch(ctx, encoder, bindings, groups_1d(n as u64, rows_per_group))
            }
            Rows::Device(d) => {
                let offset = d.args_offset(&self.name, rows_per_group)?;
                patch_count(&self.name, encoder, rows, count)?;
                self.dispatch_indirect(ctx, encoder, bindings, &d.words, offset)
            }
        }
    }
}
