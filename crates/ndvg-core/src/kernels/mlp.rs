//! Fused MLP forward and backward: `shaders/mlp_subgroups.wgsl` where the adapter has
//! subgroups of 8 or more lanes, `shaders/mlp.wgsl` everywhere else (same layout and results).

use std::sync::Arc;

use crate::gpu::{groups_1d, ComputeKernel, GpuContext, GpuTensor, KernelSpec};
use crate::kernels::MatrixView;
use crate::{NdvgError, Result};

pub use crate::shared::MlpShape;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n_rows: u32,
    in_stride: u32,
    in_offset: u32,
    out_stride: u32,
    out_offset: u32,
    want_input_grad: u32,
    n_slots: u32,
    n_params_v4: u32,
}

/// Rows per forward workgroup.
const WG: u32 = 64;
/// Most workgroups (= gradient slots) one backward dispatch uses; each loops over row tiles.
/// Fewer where the slots would exceed the device's storage binding (`Mlp::max_slots`).
const MAX_SLOTS: u32 = 256;

/// Which kernel pair an [`Mlp`] runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MlpKernels {
    /// Weights staged in workgroup memory; runs on every adapter.
    Portable,
    /// Weights shared across lanes with subgroupBroadcast. Needs subgroups of at least 8 lanes
    /// and input and hidden widths that are multiples of 8; 2-3x faster on llvmpipe.
    Subgroups,
}

/// A compiled MLP of one shape.
pub struct Mlp {
    pub shape: MlpShape,
    pub kernels: MlpKernels,
    forward: Arc<ComputeKernel>,
    backward: Arc<ComputeKernel>,
    /// Bound where the backward has no grad_input, and (subgroup kernels) at `output`,
    /// which their shared layer code names; allocated once, never read.
    unused_grad_input: GpuTensor,
    unused_output: GpuTensor,
    reduce: Arc<ComputeKernel>,
    /// Subgroup kernels: writes W^T for the backward's input gradient.
    transpose: Option<Arc<ComputeKernel>>,
    rows_per_tile: u32,
    rows_per_group: u32,
    /// Gradient slots of the backward: [`MAX_SLOTS`], or as many as one binding holds.
    max_slots: u32,
}

/// Scratch for [`Mlp::backward`]: per-workgroup weight-gradient slots, and (subgroup
/// kernels) the transposed weights.
pub struct MlpWorkspace {
    slots: GpuTensor,
    params_t: GpuTensor,
}

impl Mlp {
    /// The fastest kernels the adapter runs for this shape.
    pub fn new(ctx: &GpuContext, shape: MlpShape) -> Result<Self> {
        let kernels = if Self::subgroups_fit(ctx, &shape) { MlpKernels::Subgroups } else { MlpKernels::Portable };
        Self::with_kernels(ctx, shape, kernels)
    }

    fn subgroups_fit(ctx: &GpuContext, shape: &MlpShape) -> bool {
        ctx.subgroup_min_size().is_some_and(|s| s >= 8) && shape.in_dim.is_multiple_of(8) && shape.hidden.is_multiple_of(8)
    }

    /// Chosen kernels (tests run both on one adapter).
    pub fn with_kernels(ctx: &GpuContext, shape: MlpShape, kernels: MlpKernels) -> Result<Self> {
        let bad = |m: String| NdvgError::invalid("Mlp", m);
        if !shape.in_dim.is_multiple_of(4) || !shape.hidden.is_multiple_of(4) || shape.n_layers < 2 || shape.out_dim == 0 {
            return Err(bad(format!("{shape:?}: input and hidden widths must be multiples of 4, with at least 2 layers")));
        }
        let budget = ctx.limits.max_compute_workgroup_storage_size.min(32 * 1024);
        let no_fit = || bad(format!("{shape:?} does not fit {budget} bytes of workgroup memory"));
        let common = |file: &'static str, entry: &'static str| {
            KernelSpec::new(file, entry)
                .with_const("IN_DIM", shape.in_dim as u32)
                .with_const("HIDDEN", shape.hidden as u32)
                .with_const("OUT_DIM", shape.out_dim as u32)
                .with_const("N_LAYERS", shape.n_layers as u32)
        };
        let mut transpose = None;
        let (forward, backward, rows_per_group, rows_per_tile) = match kernels {
            MlpKernels::Portable => {
                // Workgroup memory: forward uses it all for weight tiles; backward also stages
                // each row's layer input and output gradient.
                let maxv = shape.in_dim.max(shape.hidden) as u32 / 4;
                let gmaxv = (shape.hidden as u32 / 4).max((shape.out_dim as u32).div_ceil(4));
                let min_tile = 4 * maxv * 16;
                let tile_fwd = budget / 16;
                let per_row = (maxv + gmaxv) * 16;
                let wgb = [32u32, 16, 8, 4].into_iter().find(|&w| w * per_row + min_tile <= budget && w * per_row <= budget * 3 / 4).ok_or_else(no_fit)?;
                let tile_bwd = (budget - wgb * per_row) / 16;
                if tile_fwd * 16 < min_tile {
                    return Err(no_fit());
                }
                let spec = |entry: &'static str, tile: u32| common("mlp", entry).with_const("WG", WG).with_const("WGB", wgb).with_const("TILE_V4", tile);
                (ctx.kernel(&spec("forward", tile_fwd))?, ctx.kernel(&spec("backward", tile_bwd))?, WG, wgb)
            }
            MlpKernels::Subgroups => {
                if !Self::subgroups_fit(ctx, &shape) {
                    return Err(bad(format!("{shape:?}: the subgroup kernels need subgroups of at least 8 lanes and input and hidden widths that are multiples of 8")));
                }
                // Workgroup memory per row: every layer's input (vec4s), and (backward) one
                // layer's output gradient.
                let act_bytes = (shape.in_dim + (shape.n_layers - 1) * shape.hidden) as u32 * 4;
                let grad_bytes = shape.in_dim.max(shape.hidden) as u32 * 4;
                let rows_fwd = [32u32, 16, 8].into_iter().find(|&r| r * act_bytes <= budget).ok_or_else(no_fit)?;
                let rows_bwd = [32u32, 16, 8].into_iter().find(|&r| r * (act_bytes + grad_bytes) <= budget).ok_or_else(no_fit)?;
                let spec = |entry: &'static str, rows: u32| {
                    let (i4, h4, o4, r4) = (shape.in_dim as u32 / 4, shape.hidden as u32 / 4, (shape.out_dim as u32).div_ceil(4), rows / 4);
                    common("mlp_subgroups", entry)
                        .with_const("ROWS", rows)
                        .with_const("IN_V4", i4)
                        .with_const("HID_V4", h4)
                        .with_const("IN_F8", i4 / 8)
                        .with_const("IN_T", i4 % 8)
                        .with_const("HID_F8", h4 / 8)
                        .with_const("HID_T", h4 % 8)
                        .with_const("OUT_F8", o4 / 8)
                        .with_const("OUT_T", o4 % 8)
                        .with_const("ROW_F8", r4 / 8)
                        .with_const("ROW_T", r4 % 8)
                };
                transpose = Some(ctx.kernel(&spec("transpose_weights", rows_bwd))?);
                (ctx.kernel(&spec("forward_subgroups", rows_fwd))?, ctx.kernel(&spec("backward_subgroups", rows_bwd))?, rows_fwd, rows_bwd)
            }
        };
        // Slot reduction: the same kernel for both.
        let reduce = ctx.kernel(&common("mlp", "reduce_slots").with_const("WG", WG).with_const("WGB", 8).with_const("TILE_V4", 4))?;
        let unused_grad_input = GpuTensor::empty(ctx, "unused grad_input", 4)?;
        let unused_output = GpuTensor::empty(ctx, "unused output", 4)?;
        let slot_bytes = shape.n_params().div_ceil(4) as u64 * 16;
        let max_slots = (ctx.max_binding_bytes() / slot_bytes).min(MAX_SLOTS as u64) as u32;
        if max_slots == 0 {
            return Err(bad(format!("{shape:?}: one gradient slot ({slot_bytes} bytes) exceeds the device's largest storage binding ({} bytes)", ctx.max_binding_bytes())));
        }
        Ok(Self { shape, kernels, forward, backward, unused_grad_input, unused_output, reduce, transpose, rows_per_tile, rows_per_group, max_slots })
    }

    pub fn n_params(&self) -> usize {
        self.shape.n_params()
    }

    fn n_params_v4(&self) -> u32 {
        self.shape.n_params().div_ceil(4) as u32
    }

    pub fn workspace(&self, ctx: &GpuContext) -> Result<MlpWorkspace> {
        Ok(MlpWorkspace {
            slots: GpuTensor::empty(ctx, "mlp gradient slots", (self.max_slots * self.n_params_v4() * 4) as usize)?,
            params_t: GpuTensor::empty(ctx, "mlp transposed weights", self.transposed_v4() as usize * 4)?,
        })
    }

    /// vec4s of W^T for every layer, each output width padded to vec4s (`wt_offset` in
    /// mlp_subgroups.wgsl).
    fn transposed_v4(&self) -> u32 {
        let MlpShape { in_dim, hidden, n_layers, out_dim } = self.shape;
        (in_dim * hidden / 4 + (n_layers - 2) * hidden * hidden / 4 + hidden * out_dim.div_ceil(4)) as u32
    }

    fn check_params(&self, name: &str, params: &GpuTensor) -> Result<()> {
        if params.len != self.n_params() {
            return Err(NdvgError::invalid(name, format!("'{}' has {} values, {:?} has {} parameters", params.label, params.len, self.shape, self.n_params())));
        }
        Ok(())
    }

    /// output[r][..out_dim] = MLP(input[r][..in_dim]).
    pub fn forward(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, params: &GpuTensor, n_rows: u32, input: MatrixView, output: MatrixView) -> Result<()> {
        let name = &self.forward.name;
        self.check_params(name, params)?;
        input.check(name, "input", n_rows, self.shape.in_dim as u32)?;
        output.check(name, "output", n_rows, self.shape.out_dim as u32)?;
        let p =
            Params { n_rows, in_stride: input.stride, in_offset: input.offset, out_stride: output.stride, out_offset: output.offset, want_input_grad: 0, n_slots: 0, n_params_v4: self.n_params_v4() };
        let u = crate::gpu_uniform(ctx, &p);
        self.forward.dispatch(
            ctx,
            enc,
            &[("P", u.as_entire_binding()), ("params", params.binding()), ("input", input.tensor.binding()), ("output", output.tensor.binding())],
            groups_1d(n_rows as u64, self.rows_per_group),
        )
    }

    /// grad_params += d/dparams, and (if given) grad_input = d/dinput, of
    /// sum(grad_output * MLP(input)). Recomputes the forward activations.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        params: &GpuTensor,
        n_rows: u32,
        input: MatrixView,
        grad_output: MatrixView,
        grad_input: Option<MatrixView>,
        grad_params: &GpuTensor,
        workspace: &MlpWorkspace,
    ) -> Result<()> {
        let name = &self.backward.name;
        self.check_params(name, params)?;
        self.check_params(name, grad_params)?;
        input.check(name, "input", n_rows, self.shape.in_dim as u32)?;
        grad_output.check(name, "grad_output", n_rows, self.shape.out_dim as u32)?;
        if let Some(gi) = &grad_input {
            gi.check(name, "grad_input", n_rows, self.shape.in_dim as u32)?;
            if gi.stride != input.stride || gi.offset != input.offset {
                return Err(NdvgError::invalid(name, "grad_input must have the input's layout"));
            }
        }
        if n_rows == 0 {
            return Ok(());
        }
        let n_tiles = n_rows.div_ceil(self.rows_per_tile);
        let n_slots = n_tiles.min(self.max_slots);
        let p = Params {
            n_rows,
            in_stride: input.stride,
            in_offset: input.offset,
            out_stride: grad_output.stride,
            out_offset: grad_output.offset,
            want_input_grad: grad_input.is_some() as u32,
            n_slots,
            n_params_v4: self.n_params_v4(),
        };
        let gi = grad_input.map(|g| g.tensor).unwrap_or(&self.unused_grad_input);
        let u = crate::gpu_uniform(ctx, &p);
        let slot_bytes = n_slots as u64 * self.n_params_v4() as u64 * 16;
        enc.clear_buffer(&workspace.slots.buffer, 0, Some(slot_bytes));
        if let Some(transpose) = &self.transpose {
            transpose.dispatch(ctx, enc, &[("params", params.binding()), ("params_t", workspace.params_t.binding())], groups_1d(self.transposed_v4() as u64, 64))?;
        }
        self.backward.dispatch(
            ctx,
            enc,
            &[
                ("P", u.as_entire_binding()),
                ("params", params.binding()),
                ("input", input.tensor.binding()),
                ("grad_output", grad_output.tensor.binding()),
                ("grad_input", gi.binding()),
                ("slots", workspace.slots.binding()),
            ]
            .into_iter()
            // The subgroup backward shares the forward's layer code, which names `output`,
            // and reads W^T.
            .chain((self.kernels == MlpKernels::Subgroups).then(|| [("output", self.unused_output.binding()), ("params_t", workspace.params_t.binding())]).into_iter().flatten())
            .collect::<Vec<_>>(),
            [n_slots, 1, 1],
        )?;
        self.reduce.dispatch(ctx, enc, &[("P", u.as_entire_binding()), ("slots", workspace.slots.binding()), ("grad_params", grad_params.binding())], groups_1d(self.n_params_v4() as u64, 64))
    }
}

/// The uniform structs this module uploads (checked against the shaders by a test).
pub(crate) fn uniform_layouts() -> Vec<crate::gpu::contract::UniformLayout> {
    vec![crate::gpu::contract::uniform_layout!("mlp_layout", "Params", Params { n_rows, in_stride, in_offset, out_stride, out_offset, want_input_grad, n_slots, n_params_v4 })]
}
