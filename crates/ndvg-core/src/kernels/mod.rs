//! Typed wrappers of the WGSL kernels, one module per shader family. Each wrapper
//! validates sizes, builds the uniform block and records dispatches into a caller's
//! encoder, so many kernels share one submission.

pub mod adam;
pub mod composite;
pub mod counts;
pub mod encoding;
pub mod grid;
pub mod grid_ops;
pub mod mlp;
pub mod rays;
pub mod scan;
pub mod total_variation;
pub mod uniforms;

pub use adam::{Adam, AdamGroup, AdamHyper, StepGuard};
pub use composite::{CompositeSettings, Compositor, Marcher};
pub use counts::RowCounter;
pub use encoding::PositionalEncoding;
pub use grid::{DenseGrid, GridChunk, GridGrads, GridSample};
pub use grid_ops::GridOps;
pub use mlp::{InputEncoding, Mlp, MlpGrads, MlpKernels, MlpOptions, MlpWorkspace};
pub use rays::{
    OccupancyMask, PartsSummary, RaySampler, SampleBatch, SampleRequest, SampleSettings,
};
pub use scan::{Compaction, Scan};
pub use total_variation::TotalVariation;

/// A matrix stored in a flat buffer: row r, column c lives at `r * stride + offset + c`.
/// Lets several kernels write side by side into one wide row (e.g. an MLP input).
#[derive(Clone, Copy)]
pub struct MatrixView<'a> {
    pub tensor: &'a crate::GpuTensor,
    pub stride: u32,
    pub offset: u32,
}

impl<'a> MatrixView<'a> {
    /// A dense matrix whose rows are `width` wide.
    pub fn dense(tensor: &'a crate::GpuTensor, width: u32) -> Self {
        Self {
            tensor,
            stride: width,
            offset: 0,
        }
    }

    pub fn columns(tensor: &'a crate::GpuTensor, stride: u32, offset: u32) -> Self {
        Self {
            tensor,
            stride,
            offset,
        }
    }

    /// Checks that `rows` rows of `width` columns fit in the buffer.
    pub(crate) fn check(
        &self,
        kernel: &str,
        what: &str,
        rows: u32,
        width: u32,
    ) -> crate::Result<()> {
        if self.offset + width > self.stride {
            return Err(crate::NdvgError::invalid(
                kernel,
                format!(
                    "{what}: columns {}..{} exceed row stride {}",
                    self.offset,
                    self.offset + width,
                    self.stride
                ),
            ));
        }
        let need = if rows == 0 {
            0
        } else {
            (rows as u64 - 1) * self.stride as u64 + self.offset as u64 + width as u64
        };
        if need > self.tensor.len as u64 {
            return Err(crate::NdvgError::invalid(
                kernel,
                format!(
                    "{what}: {rows} rows of stride {} need {need} elements, buffer '{}' has {}",
                    self.stride, self.tensor.label, self.tensor.len
                ),
            ));
        }
        Ok(())
    }
}
