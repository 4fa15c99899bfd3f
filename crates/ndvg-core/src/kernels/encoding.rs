//! Positional encoding, forward and backward (`shaders/encoding.wgsl`).

use std::sync::Arc;

use crate::gpu::{groups_1d, ComputeKernel, GpuContext, KernelSpec, Rows};
use crate::kernels::uniforms::encoding::Params;
use crate::kernels::MatrixView;
use crate::Result;

/// Rows per workgroup.
pub const WG: u32 = 64;

/// PE_L of a D-dimensional input: `dims` = D, `n_freqs` = L.
#[derive(Clone, Copy, Debug)]
pub struct EncodingShape {
    pub dims: u32,
    pub n_freqs: u32,
}

impl EncodingShape {
    /// Width of the encoding: D * (1 + 2L).
    pub fn width(self) -> u32 {
        PositionalEncoding::width(self.dims, self.n_freqs)
    }
}

/// The backward's gradients: `output`'s is given ([rows][width]); `input`'s ([rows][dims])
/// is added to what `input` holds where `accumulate`, written over it otherwise.
#[derive(Clone, Copy)]
pub struct EncodingGrads<'a> {
    pub output: MatrixView<'a>,
    pub input: MatrixView<'a>,
    pub accumulate: bool,
}

pub struct PositionalEncoding {
    forward: Arc<ComputeKernel>,
    backward: Arc<ComputeKernel>,
}

impl PositionalEncoding {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self {
            forward: ctx.kernel(&KernelSpec::new("encoding", "forward"))?,
            backward: ctx.kernel(&KernelSpec::new("encoding", "backward"))?,
        })
    }

    /// Width of PE_L of a D-dimensional input: D * (1 + 2L).
    pub fn width(dims: u32, n_freqs: u32) -> u32 {
        dims * (1 + 2 * n_freqs)
    }

    fn params(
        n_rows: u32,
        shape: EncodingShape,
        input: &MatrixView,
        output: &MatrixView,
        grad_input: &MatrixView,
        accumulate: bool,
    ) -> Params {
        Params {
            n_rows,
            dims: shape.dims,
            n_freqs: shape.n_freqs,
            in_stride: input.stride,
            in_offset: input.offset,
            out_stride: output.stride,
            out_offset: output.offset,
            accumulate: accumulate as u32,
            gin_stride: grad_input.stride,
            gin_offset: grad_input.offset,
            ..bytemuck::Zeroable::zeroed()
        }
    }

    /// output[r][..width] = PE_L(input[r][..dims]).
    pub fn forward(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n_rows: u32,
        shape: EncodingShape,
        input: MatrixView,
        output: MatrixView,
    ) -> Result<()> {
        input.check(&self.forward.name, "input", n_rows, shape.dims)?;
        output.check(&self.forward.name, "output", n_rows, shape.width())?;
        let u = crate::gpu_uniform(
            ctx,
            &Self::params(n_rows, shape, &input, &output, &input, false),
        );
        self.forward.dispatch(
            ctx,
            enc,
            &[
                ("P", u.binding()),
                ("input", input.tensor.binding()),
                ("output", output.tensor.binding()),
            ],
            groups_1d(n_rows as u64, WG),
        )
    }

    /// grad_input[r][..dims] (+)= d/dinput of sum(grad_output * PE(input)).
    pub fn backward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n_rows: impl Into<Rows<'r>>,
        shape: EncodingShape,
        input: MatrixView,
        grads: EncodingGrads<'_>,
    ) -> Result<()> {
        let rows = n_rows.into();
        let n_rows = rows.bound();
        let name = &self.backward.name;
        let EncodingGrads {
            output: grad_output,
            input: grad_input,
            accumulate,
        } = grads;
        input.check(name, "input", n_rows, shape.dims)?;
        grad_output.check(name, "grad_output", n_rows, shape.width())?;
        grad_input.check(name, "grad_input", n_rows, shape.dims)?;
        let u = crate::gpu_uniform(
            ctx,
            &Self::params(n_rows, shape, &input, &grad_output, &grad_input, accumulate),
        );
        let bindings = [
            ("P", u.binding()),
            ("input", input.tensor.binding()),
            ("grad_output", grad_output.tensor.binding()),
            ("grad_input", grad_input.tensor.binding()),
        ];
        self.backward.dispatch_rows(
            ctx,
            enc,
            &bindings,
            u.field(std::mem::offset_of!(Params, n_rows)),
            rows,
            WG,
        )
    }
}
