//! Fused MLP forward and backward, three kernel pairs with one layout and the same results:
//! `shaders/mlp_tiled.wgsl` on discrete GPUs and adapters with subgroups of 32 or more lanes,
//! `shaders/mlp_subgroups.wgsl` (written for llvmpipe) where the adapter has subgroups of 8 or
//! more lanes, `shaders/mlp.wgsl` everywhere else.
//! Either can take raw input rows and positionally encode them as it loads them
//! ([`MlpOptions::encoding`]).

use std::sync::Arc;

use crate::gpu::{groups_1d, Bind, ComputeKernel, GpuContext, GpuTensor, KernelSpec, Rows};
use crate::kernels::uniforms::mlp_layout::Params;
use crate::kernels::MatrixView;
use crate::{NdvgError, Result};

pub use crate::shared::{EncodedSegment, InputEncoding, MlpKernels, MlpShape};

mod plans;

use plans::{encoding_consts, TiledPlan, UniformWeights, SUBGROUP_TILE_ROWS};

/// Rows per forward workgroup.
const WG: u32 = 64;
/// Most workgroups (= gradient slots) one backward dispatch uses; each loops over row tiles.
/// Fewer where the slots would exceed the device's storage binding (`Mlp::max_slots`).
const MAX_SLOTS: u32 = 256;
/// The same for the tiled kernels: a GPU keeps several of their workgroups per core, and
/// each writes its slot once, so more slots cost only the reduction's reads.
const TILED_MAX_SLOTS: u32 = 512;

/// How an [`Mlp`] is built.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MlpOptions {
    /// `None`: the device's choice ([`crate::gpu::GpuOptions::mlp_kernels`]), else the
    /// fastest kernels the adapter runs for the shape ([`Mlp::preferred_kernels`]).
    pub kernels: Option<MlpKernels>,
    /// Subgroup kernels: read every weight from storage, as on devices whose uniform bindings
    /// are too small for them (tests run both ways).
    pub storage_weights: bool,
    /// Input rows are raw values the kernels encode as they load them; the encoded width is
    /// the shape's `in_dim`. The input gradient is still of the encoded columns.
    pub encoding: Option<InputEncoding>,
}

/// A compiled MLP of one shape.
pub struct Mlp {
    pub shape: MlpShape,
    pub kernels: MlpKernels,
    pub encoding: Option<InputEncoding>,
    forward: Arc<ComputeKernel>,
    backward: Arc<ComputeKernel>,
    /// Bound where the backward has no grad_input, and (subgroup kernels) at `output`,
    /// which their shared layer code names; allocated once, never read.
    unused_grad_input: GpuTensor,
    unused_output: GpuTensor,
    reduce: Arc<ComputeKernel>,
    /// Subgroup kernels: writes W^T for the backward's input gradient.
    transpose: Option<Arc<ComputeKernel>>,
    /// Subgroup kernels: the ranges of the parameters and of W^T that they read as uniform
    /// buffers, where those fit the device's limits.
    uniform_weights: Option<UniformWeights>,
    /// The backward's input gradient covers columns 0..this (rounded up to a multiple of 4).
    input_grad_columns: usize,
    rows_per_tile: u32,
    rows_per_group: u32,
    /// Gradient slots of the backward: [`MAX_SLOTS`], or as many as one binding holds.
    max_slots: u32,
}

/// The backward's gradients: the output's is given ([rows][out_dim]); the parameters' is
/// added to `params`, summed per workgroup slot in `workspace`; the input's, where asked,
/// is written to `input`.
#[derive(Clone, Copy)]
pub struct MlpGrads<'a> {
    pub output: MatrixView<'a>,
    pub input: Option<MatrixView<'a>>,
    pub params: &'a GpuTensor,
    pub workspace: &'a MlpWorkspace,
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
        Self::with_options(ctx, shape, MlpOptions::default())
    }

    pub fn with_options(ctx: &GpuContext, shape: MlpShape, opts: MlpOptions) -> Result<Self> {
        // Asked for here, else for the whole device (`GpuOptions::mlp_kernels`), else chosen.
        let kernels = opts
            .kernels
            .or(ctx.mlp_kernels())
            .unwrap_or_else(|| Self::preferred_kernels(ctx, &shape));
        Self::build(ctx, shape, kernels, !opts.storage_weights, opts.encoding)
    }

    /// The tiled kernels on GPUs (discrete, or with subgroups of 32 or more lanes) where the
    /// shape fits their workgroup memory, the subgroup kernels on llvmpipe-like adapters
    /// (subgroups of 8 or 16), the portable ones elsewhere.
    pub fn preferred_kernels(ctx: &GpuContext, shape: &MlpShape) -> MlpKernels {
        if ctx.is_hardware_gpu() && TiledPlan::fit(ctx, shape).is_some() {
            MlpKernels::Tiled
        } else if Self::subgroups_fit(ctx, shape) {
            MlpKernels::Subgroups
        } else {
            MlpKernels::Portable
        }
    }

    fn subgroups_fit(ctx: &GpuContext, shape: &MlpShape) -> bool {
        ctx.subgroup_min_size().is_some_and(|s| s >= 8)
            && shape.in_dim.is_multiple_of(8)
            && shape.hidden.is_multiple_of(8)
    }

    /// Chosen kernels (tests run both on one adapter); the subgroup kernels read their
    /// weights from uniform buffers where they fit.
    pub fn with_kernels(ctx: &GpuContext, shape: MlpShape, kernels: MlpKernels) -> Result<Self> {
        Self::with_options(
            ctx,
            shape,
            MlpOptions {
                kernels: Some(kernels),
                ..Default::default()
            },
        )
    }

    /// The subgroup kernels with every weight read from storage, as on devices whose uniform
    /// bindings are too small for them (tests run both ways).
    pub fn with_storage_weights(ctx: &GpuContext, shape: MlpShape) -> Result<Self> {
        Self::with_options(
            ctx,
            shape,
            MlpOptions {
                kernels: Some(MlpKernels::Subgroups),
                storage_weights: true,
                ..Default::default()
            },
        )
    }

    /// Only the first `columns` columns of the backward's input gradient are wanted: it
    /// writes columns 0..columns rounded up to a multiple of 4 and leaves the others as they
    /// were (their inputs have no trained parameter upstream, e.g. positional encodings of
    /// sample positions, times and view directions).
    pub fn with_input_grad_columns(mut self, columns: usize) -> Result<Self> {
        if columns == 0 || columns > self.shape.in_dim {
            return Err(NdvgError::invalid(
                "Mlp::with_input_grad_columns",
                format!("{columns} columns of an input {} wide", self.shape.in_dim),
            ));
        }
        self.input_grad_columns = columns;
        Ok(self)
    }

    /// Whether the kernels read their weights from uniform buffers.
    pub fn uniform_weights(&self) -> bool {
        self.uniform_weights.is_some()
    }

    /// Columns of an input row: the raw width where the input is encoded.
    pub fn input_width(&self) -> usize {
        self.encoding.map_or(self.shape.in_dim, |e| e.raw_width())
    }

    fn build(
        ctx: &GpuContext,
        shape: MlpShape,
        kernels: MlpKernels,
        allow_uniform_weights: bool,
        encoding: Option<InputEncoding>,
    ) -> Result<Self> {
        let bad = |m: String| NdvgError::invalid("Mlp", m);
        if !shape.in_dim.is_multiple_of(4)
            || !shape.hidden.is_multiple_of(4)
            || shape.n_layers < 2
            || shape.out_dim == 0
        {
            return Err(bad(format!(
                "{shape:?}: input and hidden widths must be multiples of 4, with at least 2 layers"
            )));
        }
        let encoding_consts = match &encoding {
            Some(e) => Some(encoding_consts(e, &shape).map_err(bad)?),
            None => None,
        };
        let budget = ctx.limits.max_compute_workgroup_storage_size.min(32 * 1024);
        let no_fit = || {
            bad(format!(
                "{shape:?} does not fit {budget} bytes of workgroup memory"
            ))
        };
        let common = |file: &'static str, entry: &'static str| {
            let spec = KernelSpec::new(file, entry)
                .with_const("IN_DIM", shape.in_dim as u32)
                .with_const("HIDDEN", shape.hidden as u32)
                .with_const("OUT_DIM", shape.out_dim as u32)
                .with_const("N_LAYERS", shape.n_layers as u32);
            match &encoding_consts {
                Some(consts) => consts
                    .iter()
                    .fold(spec.with_flag("ENCODED_INPUT"), |spec, &(name, v)| {
                        spec.with_const(name, v)
                    }),
                None => spec,
            }
        };
        let mut transpose = None;
        let mut uniform_weights = None;
        let (forward, backward, rows_per_group, rows_per_tile) = match kernels {
            MlpKernels::Portable => {
                // Workgroup memory: forward uses it all for weight tiles; backward also stages
                // each row's layer input and output gradient.
                let maxv = shape.in_dim.max(shape.hidden) as u32 / 4;
                let gmaxv = (shape.hidden as u32 / 4).max((shape.out_dim as u32).div_ceil(4));
                let min_tile = 4 * maxv * 16;
                let tile_fwd = budget / 16;
                let per_row = (maxv + gmaxv) * 16;
                let wgb = [32u32, 16, 8, 4]
                    .into_iter()
                    .find(|&w| w * per_row + min_tile <= budget && w * per_row <= budget * 3 / 4)
                    .ok_or_else(no_fit)?;
                let tile_bwd = (budget - wgb * per_row) / 16;
                if tile_fwd * 16 < min_tile {
                    return Err(no_fit());
                }
                let spec = |entry: &'static str, tile: u32| {
                    common("mlp", entry)
                        .with_const("WG", WG)
                        .with_const("WGB", wgb)
                        .with_const("TILE_V4", tile)
                };
                (
                    ctx.kernel(&spec("forward", tile_fwd))?,
                    ctx.kernel(&spec("backward", tile_bwd))?,
                    WG,
                    wgb,
                )
            }
            MlpKernels::Subgroups => {
                if !Self::subgroups_fit(ctx, &shape) {
                    return Err(bad(format!("{shape:?}: the subgroup kernels need subgroups of at least 8 lanes and input and hidden widths that are multiples of 8")));
                }
                // Workgroup memory: every layer's input and one layer's output gradient, for
                // the tile's rows.
                let act_bytes = (shape.in_dim + (shape.n_layers - 1) * shape.hidden) as u32 * 4;
                let grad_bytes = shape
                    .in_dim
                    .max(shape.hidden)
                    .max(4 * shape.out_dim.div_ceil(4)) as u32
                    * 4;
                if SUBGROUP_TILE_ROWS * (act_bytes + grad_bytes) > budget {
                    return Err(no_fit());
                }
                uniform_weights =
                    UniformWeights::fit(ctx, &shape).filter(|_| allow_uniform_weights);
                let spec = |entry: &'static str| {
                    let (i4, h4, o4) = (
                        shape.in_dim as u32 / 4,
                        shape.hidden as u32 / 4,
                        (shape.out_dim as u32).div_ceil(4),
                    );
                    let spec = common("mlp_subgroups", entry)
                        .with_const("ROWS", SUBGROUP_TILE_ROWS)
                        .with_const("IN_V4", i4)
                        .with_const("HID_V4", h4)
                        .with_const("IN_F8", i4 / 8)
                        .with_const("IN_T", i4 % 8)
                        .with_const("HID_F8", h4 / 8)
                        .with_const("HID_T", h4 % 8)
                        .with_const("OUT_F8", o4 / 8)
                        .with_const("OUT_T", o4 % 8);
                    match &uniform_weights {
                        Some(u) => u
                            .consts()
                            .into_iter()
                            .fold(spec.with_flag("UNIFORM_WEIGHTS"), |spec, (name, v)| {
                                spec.with_const(name, v)
                            }),
                        None => spec,
                    }
                };
                transpose = Some(ctx.kernel(&spec("transpose_weights"))?);
                (
                    ctx.kernel(&spec("forward_subgroups"))?,
                    ctx.kernel(&spec("backward_subgroups"))?,
                    SUBGROUP_TILE_ROWS,
                    SUBGROUP_TILE_ROWS,
                )
            }
            MlpKernels::Tiled => {
                let plan = TiledPlan::fit(ctx, &shape).ok_or_else(no_fit)?;
                let spec = |entry: &'static str| {
                    plan.consts()
                        .into_iter()
                        .fold(common("mlp_tiled", entry), |spec, (name, v)| {
                            spec.with_const(name, v)
                        })
                };
                (
                    ctx.kernel(&spec("forward"))?,
                    ctx.kernel(&spec("backward"))?,
                    plan.tile_rows,
                    plan.tile_rows,
                )
            }
        };
        // Slot reduction: the same kernel for both (and for any input encoding).
        let plain = |entry| {
            KernelSpec::new("mlp", entry)
                .with_const("IN_DIM", shape.in_dim as u32)
                .with_const("HIDDEN", shape.hidden as u32)
                .with_const("OUT_DIM", shape.out_dim as u32)
                .with_const("N_LAYERS", shape.n_layers as u32)
        };
        let reduce = ctx.kernel(
            &plain("reduce_slots")
                .with_const("WG", WG)
                .with_const("WGB", 8)
                .with_const("TILE_V4", 4),
        )?;
        let unused_grad_input = GpuTensor::empty(ctx, "unused grad_input", 4)?;
        let unused_output = GpuTensor::empty(ctx, "unused output", 4)?;
        let slot_bytes = shape.n_params().div_ceil(4) as u64 * 16;
        let most_slots = if kernels == MlpKernels::Tiled {
            TILED_MAX_SLOTS
        } else {
            MAX_SLOTS
        };
        let max_slots = (ctx.max_binding_bytes() / slot_bytes).min(most_slots as u64) as u32;
        if max_slots == 0 {
            return Err(bad(format!("{shape:?}: one gradient slot ({slot_bytes} bytes) exceeds the device's largest storage binding ({} bytes)", ctx.max_binding_bytes())));
        }
        Ok(Self {
            shape,
            kernels,
            encoding,
            forward,
            backward,
            unused_grad_input,
            unused_output,
            reduce,
            transpose,
            uniform_weights,
            input_grad_columns: shape.in_dim,
            rows_per_tile,
            rows_per_group,
            max_slots,
        })
    }

    pub fn n_params(&self) -> usize {
        self.shape.n_params()
    }

    fn n_params_v4(&self) -> u32 {
        self.shape.n_params().div_ceil(4) as u32
    }

    pub fn workspace(&self, ctx: &GpuContext) -> Result<MlpWorkspace> {
        Ok(MlpWorkspace {
            slots: GpuTensor::empty(
                ctx,
                "mlp gradient slots",
                (self.max_slots * self.n_params_v4() * 4) as usize,
            )?,
            params_t: GpuTensor::empty(
                ctx,
                "mlp transposed weights",
                self.transposed_v4() as usize * 4,
            )?,
        })
    }

    /// vec4s of W^T for every layer, each output width padded to vec4s (`wt_offset` in
    /// mlp_subgroups.wgsl).
    fn transposed_v4(&self) -> u32 {
        let MlpShape {
            in_dim,
            hidden,
            n_layers,
            out_dim,
        } = self.shape;
        (in_dim * hidden / 4 + (n_layers - 2) * hidden * hidden / 4 + hidden * out_dim.div_ceil(4))
            as u32
    }

    fn check_params(&self, name: &str, params: &GpuTensor) -> Result<()> {
        if params.len != self.n_params() {
            return Err(NdvgError::invalid(
                name,
                format!(
                    "'{}' has {} values, {:?} has {} parameters",
                    params.label,
                    params.len,
                    self.shape,
                    self.n_params()
                ),
            ));
        }
        Ok(())
    }

    /// output[r][..out_dim] = MLP(input[r][..in_dim]).
    /// The number of rows may be a device count ([`Rows::Device`], with a dispatch record
    /// for [`Self::rows_per_group`]).
    pub fn forward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        params: &GpuTensor,
        n_rows: impl Into<Rows<'r>>,
        input: MatrixView,
        output: MatrixView,
    ) -> Result<()> {
        let rows = n_rows.into();
        let n_rows = rows.bound();
        let name = &self.forward.name;
        self.check_params(name, params)?;
        input.check(name, "input", n_rows, self.input_width() as u32)?;
        output.check(name, "output", n_rows, self.shape.out_dim as u32)?;
        let p = Params {
            n_rows,
            in_stride: input.stride,
            in_offset: input.offset,
            out_stride: output.stride,
            out_offset: output.offset,
            input_grad_v4: 0,
            n_slots: 0,
            n_params_v4: self.n_params_v4(),
            gin_stride: input.stride,
            gin_offset: input.offset,
            ..bytemuck::Zeroable::zeroed()
        };
        let u = crate::gpu_uniform(ctx, &p);
        let mut bindings = vec![
            ("P", u.binding()),
            ("params", params.binding()),
            ("input", input.tensor.binding()),
            ("output", output.tensor.binding()),
        ];
        if let Some(uw) = &self.uniform_weights {
            bindings.extend(uw.weight_bindings(params, &["w_first", "w_hidden", "w_last"]));
        }
        self.forward.dispatch_rows(
            ctx,
            enc,
            &bindings,
            u.field(std::mem::offset_of!(Params, n_rows)),
            rows,
            self.rows_per_group,
        )
    }

    /// Rows per workgroup of the forward (a device row count needs a dispatch record for it).
    pub fn rows_per_group(&self) -> u32 {
        self.rows_per_group
    }

    /// grad_params += d/dparams, and (if given) grad_input = d/dinput (the columns of
    /// [`Mlp::with_input_grad_columns`]), of
    /// sum(grad_output * MLP(input)). Recomputes the forward activations.
    pub fn backward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        params: &GpuTensor,
        n_rows: impl Into<Rows<'r>>,
        input: MatrixView,
        grads: MlpGrads<'_>,
    ) -> Result<()> {
        let MlpGrads {
            output: grad_output,
            input: grad_input,
            params: grad_params,
            workspace,
        } = grads;
        let rows = n_rows.into();
        let n_rows = rows.bound();
        let name = &self.backward.name;
        self.check_params(name, params)?;
        self.check_params(name, grad_params)?;
        input.check(name, "input", n_rows, self.input_width() as u32)?;
        grad_output.check(name, "grad_output", n_rows, self.shape.out_dim as u32)?;
        if let Some(gi) = &grad_input {
            // Only the asked columns are written, so the matrix may be that narrow.
            gi.check(
                name,
                "grad_input",
                n_rows,
                (self.input_grad_columns.div_ceil(4) * 4).min(self.shape.in_dim) as u32,
            )?;
        }
        if n_rows == 0 {
            return Ok(());
        }
        // A device count is at most its capacity: the slots are those the capacity would
        // take (each workgroup loops over the tiles the count has; the others add nothing).
        let n_tiles = n_rows.div_ceil(self.rows_per_tile);
        let n_slots = n_tiles.min(self.max_slots);
        let p = Params {
            n_rows,
            in_stride: input.stride,
            in_offset: input.offset,
            out_stride: grad_output.stride,
            out_offset: grad_output.offset,
            input_grad_v4: if grad_input.is_some() {
                self.input_grad_columns.div_ceil(4) as u32
            } else {
                0
            },
            n_slots,
            n_params_v4: self.n_params_v4(),
            gin_stride: grad_input.as_ref().map_or(input.stride, |g| g.stride),
            gin_offset: grad_input.as_ref().map_or(input.offset, |g| g.offset),
            ..bytemuck::Zeroable::zeroed()
        };
        let gi = grad_input
            .map(|g| g.tensor)
            .unwrap_or(&self.unused_grad_input);
        let u = crate::gpu_uniform(ctx, &p);
        // A device count into the block before any kernel reads it (the slot reduction reads
        // the same block but not the count).
        crate::gpu::patch_count(
            name,
            enc,
            rows,
            u.field(std::mem::offset_of!(Params, n_rows)),
        )?;
        // The tiled backward writes whole slots; the others add into them.
        if self.kernels != MlpKernels::Tiled {
            let slot_bytes = n_slots as u64 * self.n_params_v4() as u64 * 16;
            enc.clear_buffer(&workspace.slots.buffer, 0, Some(slot_bytes));
        }
        if let Some(transpose) = &self.transpose {
            transpose.dispatch(
                ctx,
                enc,
                &[
                    ("params", params.binding()),
                    ("params_t", workspace.params_t.binding()),
                ],
                groups_1d(self.transposed_v4() as u64, 64),
            )?;
        }
        let mut bindings = vec![
            ("P", u.binding()),
            ("params", params.binding()),
            ("input", input.tensor.binding()),
            ("grad_output", grad_output.tensor.binding()),
            ("grad_input", gi.binding()),
            ("slots", workspace.slots.binding()),
        ];
        if self.kernels == MlpKernels::Subgroups {
            // The subgroup backward shares the forward's layer code, which names `output`.
            bindings.push(("output", self.unused_output.binding()));
            match &self.uniform_weights {
                Some(uw) => {
                    bindings.extend(uw.weight_bindings(params, &["w_first", "w_hidden"]));
                    bindings.extend(uw.transposed_bindings(&workspace.params_t));
                }
                None => bindings.push(("params_t", workspace.params_t.binding())),
            }
        }
        self.backward
            .dispatch(ctx, enc, &bindings, [n_slots, 1, 1])?;
        self.reduce.dispatch(
            ctx,
            enc,
            &[
                ("P", u.binding()),
                ("slots", workspace.slots.binding()),
                ("grad_params", grad_params.binding()),
            ],
            groups_1d(self.n_params_v4() as u64, 64),
        )
    }
}
