//! Wrappers of NDVG's per-sample glue kernels (`shaders/ndvg.wgsl`); the loss terms are in
//! [`super::losses`].

use std::sync::Arc;

use crate::gpu::{groups_1d, ComputeKernel, GpuContext, GpuTensor, KernelSpec, Rows};
use crate::kernels::uniforms::ndvg::{CopyParams, MaskParams, Params, RowParams};
use crate::kernels::MatrixView;
use crate::Result;

/// The deformation at each sample: its time ([n]), the deformation MLP's output row (dx,
/// occlusion logit: [n][4]), and whether the occlusion weight applies (w_occ = 1 without).
#[derive(Clone, Copy)]
pub struct DeformRows<'a> {
    pub sample_time: &'a GpuTensor,
    pub deform: &'a GpuTensor,
    pub occlusion: bool,
}

/// What the warp writes: x' = x + dx ([n][3]) and the compositor's distance and w_occ
/// columns of `comp`.
#[derive(Clone, Copy)]
pub struct WarpOutput<'a> {
    pub warped: &'a GpuTensor,
    pub comp: &'a GpuTensor,
}

/// The warp backward's gradients: given for x' ([n][3]) and the compositor's rows
/// (`comp`), written for the deformation MLP's output ([n][4]).
#[derive(Clone, Copy)]
pub struct WarpGrads<'a> {
    pub warped: &'a GpuTensor,
    pub comp: &'a GpuTensor,
    pub deform: &'a GpuTensor,
}

/// Where canonical points may have density: inside `bounds` and, with a mask, in its
/// occupied voxels.
#[derive(Clone, Copy)]
pub struct CanonicalRegion<'a> {
    pub bounds: &'a crate::data::Aabb,
    pub mask: Option<&'a crate::kernels::OccupancyMask>,
}

/// An indexed row copy's buffers: `idx` names, for each packed row, its row in the full
/// buffer (`src` when gathering, `dst` when scattering).
#[derive(Clone, Copy)]
pub struct IndexedRows<'a> {
    pub idx: &'a GpuTensor,
    pub src: &'a GpuTensor,
    pub dst: &'a GpuTensor,
}

/// A column copy between matrices: row r of `dst` from row r of `src`, or from row
/// `idx[r]` where an index is given.
#[derive(Clone, Copy)]
pub struct ColumnCopy<'a> {
    pub idx: Option<&'a GpuTensor>,
    pub src: MatrixView<'a>,
    pub dst: MatrixView<'a>,
}

impl<'a> ColumnCopy<'a> {
    /// Row r to row r.
    pub fn rows(src: MatrixView<'a>, dst: MatrixView<'a>) -> Self {
        Self {
            idx: None,
            src,
            dst,
        }
    }

    /// Row `idx[r]` of `src` to row r of `dst`.
    pub fn gathered(idx: &'a GpuTensor, src: MatrixView<'a>, dst: MatrixView<'a>) -> Self {
        Self {
            idx: Some(idx),
            src,
            dst,
        }
    }
}

pub struct Glue {
    gather_time: Arc<ComputeKernel>,
    warp_forward: Arc<ComputeKernel>,
    identity_warp: Arc<ComputeKernel>,
    warp_backward: Arc<ComputeKernel>,
    color_forward: Arc<ComputeKernel>,
    color_backward: Arc<ComputeKernel>,
    view_dirs: Arc<ComputeKernel>,
    mask_canonical: Arc<ComputeKernel>,
    color_keep_flags: Arc<ComputeKernel>,
    gather_rows: Arc<ComputeKernel>,
    scatter_add_rows: Arc<ComputeKernel>,
    clear_color: Arc<ComputeKernel>,
    scatter_color: Arc<ComputeKernel>,
    copy_columns: Arc<ComputeKernel>,
    /// Bound as the mask where there is none (the kernel then tests the box alone).
    no_mask: GpuTensor,
}

/// Rows per workgroup of every glue kernel.
const WG: u32 = Glue::ROWS_PER_GROUP;

/// Byte offsets of the sample or row count in [`Params`] and [`RowParams`] (where a device
/// count is copied in).
const SAMPLE_COUNT: usize = std::mem::offset_of!(Params, n);
const ROW_COUNT: usize = std::mem::offset_of!(RowParams, n);

fn rows(ctx: &GpuContext, n: u32, width: u32, value: f32, scale: f32) -> crate::gpu::UniformSlice {
    crate::gpu_uniform(
        ctx,
        &RowParams {
            n,
            width,
            value,
            scale,
        },
    )
}

fn u(ctx: &GpuContext, n: u32) -> crate::gpu::UniformSlice {
    crate::gpu_uniform(
        ctx,
        &Params {
            n,
            occlusion: 0,
            ..bytemuck::Zeroable::zeroed()
        },
    )
}

/// The warp kernels' parameters: with `occlusion`, w_occ = sigmoid(logit); without, 1.
fn warp_params(ctx: &GpuContext, n: u32, occlusion: bool) -> crate::gpu::UniformSlice {
    crate::gpu_uniform(
        ctx,
        &Params {
            n,
            occlusion: occlusion as u32,
            ..bytemuck::Zeroable::zeroed()
        },
    )
}

impl Glue {
    /// Rows per workgroup of every glue kernel (a device row count needs a dispatch record
    /// for it).
    pub const ROWS_PER_GROUP: u32 = 64;

    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let k = |e| ctx.kernel(&KernelSpec::new("ndvg", e));
        Ok(Self {
            gather_time: k("gather_time")?,
            warp_forward: k("warp_forward")?,
            identity_warp: k("identity_warp")?,
            warp_backward: k("warp_backward")?,
            color_forward: k("color_forward")?,
            color_backward: k("color_backward")?,
            view_dirs: k("view_dirs")?,
            mask_canonical: k("mask_canonical")?,
            color_keep_flags: k("color_keep_flags")?,
            gather_rows: k("gather_rows")?,
            scatter_add_rows: k("scatter_add_rows")?,
            clear_color: k("clear_color")?,
            scatter_color: k("scatter_color")?,
            copy_columns: k("copy_columns")?,
            no_mask: GpuTensor::from_slice(ctx, "no canonical mask", &[1u32])?,
        })
    }

    pub fn gather_time<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        sample_ray: &GpuTensor,
        ray_time: &GpuTensor,
        sample_time: &GpuTensor,
    ) -> Result<()> {
        let n = n.into();
        let b = u(ctx, n.bound());
        self.gather_time.dispatch_rows(
            ctx,
            enc,
            &[
                ("P", b.binding()),
                ("sample_ray", sample_ray.binding()),
                ("ray_time", ray_time.binding()),
                ("sample_time", sample_time.binding()),
            ],
            b.field(SAMPLE_COUNT),
            n,
            WG,
        )
    }

    pub fn warp_forward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        geom: &GpuTensor,
        deformed: DeformRows<'_>,
        out: WarpOutput<'_>,
    ) -> Result<()> {
        let DeformRows {
            sample_time,
            deform,
            occlusion,
        } = deformed;
        let WarpOutput { warped, comp } = out;
        let n = n.into();
        let b = warp_params(ctx, n.bound(), occlusion);
        self.warp_forward.dispatch_rows(
            ctx,
            enc,
            &[
                ("P", b.binding()),
                ("geom", geom.binding()),
                ("sample_time_in", sample_time.binding()),
                ("deform", deform.binding()),
                ("warped", warped.binding()),
                ("comp", comp.binding()),
            ],
            b.field(SAMPLE_COUNT),
            n,
            WG,
        )
    }

    /// x' = x and w_occ = 1 (no deformation module, or the canonical view), and the
    /// distance column of `comp`.
    pub fn identity_warp<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        geom: &GpuTensor,
        warped: &GpuTensor,
        comp: &GpuTensor,
    ) -> Result<()> {
        let n = n.into();
        let b = u(ctx, n.bound());
        self.identity_warp.dispatch_rows(
            ctx,
            enc,
            &[
                ("P", b.binding()),
                ("geom", geom.binding()),
                ("warped", warped.binding()),
                ("comp", comp.binding()),
            ],
            b.field(SAMPLE_COUNT),
            n,
            WG,
        )
    }

    pub fn warp_backward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        deformed: DeformRows<'_>,
        grads: WarpGrads<'_>,
    ) -> Result<()> {
        let DeformRows {
            sample_time,
            deform,
            occlusion,
        } = deformed;
        let WarpGrads {
            warped: grad_warped,
            comp: comp_grad,
            deform: grad_deform,
        } = grads;
        let n = n.into();
        let b = warp_params(ctx, n.bound(), occlusion);
        self.warp_backward.dispatch_rows(
            ctx,
            enc,
            &[
                ("P", b.binding()),
                ("sample_time_in", sample_time.binding()),
                ("deform", deform.binding()),
                ("grad_warped", grad_warped.binding()),
                ("comp_grad", comp_grad.binding()),
                ("grad_deform", grad_deform.binding()),
            ],
            b.field(SAMPLE_COUNT),
            n,
            WG,
        )
    }

    pub fn color_forward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        comp: &GpuTensor,
    ) -> Result<()> {
        let n = n.into();
        let b = u(ctx, n.bound());
        self.color_forward.dispatch_rows(
            ctx,
            enc,
            &[("P", b.binding()), ("comp", comp.binding())],
            b.field(SAMPLE_COUNT),
            n,
            WG,
        )
    }

    pub fn color_backward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        comp: &GpuTensor,
        comp_grad: &GpuTensor,
        grad_color_raw: &GpuTensor,
    ) -> Result<()> {
        let n = n.into();
        let b = u(ctx, n.bound());
        self.color_backward.dispatch_rows(
            ctx,
            enc,
            &[
                ("P", b.binding()),
                ("comp", comp.binding()),
                ("comp_grad", comp_grad.binding()),
                ("grad_color_raw", grad_color_raw.binding()),
            ],
            b.field(SAMPLE_COUNT),
            n,
            WG,
        )
    }

    /// Unit view direction [n][3] of each sample from its ray.
    pub fn view_dirs<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        sample_ray: &GpuTensor,
        rays: &GpuTensor,
        view_dir: &GpuTensor,
    ) -> Result<()> {
        let n = n.into();
        let b = u(ctx, n.bound());
        self.view_dirs.dispatch_rows(
            ctx,
            enc,
            &[
                ("P", b.binding()),
                ("sample_ray", sample_ray.binding()),
                ("rays", rays.binding()),
                ("view_dir", view_dir.binding()),
            ],
            b.field(SAMPLE_COUNT),
            n,
            WG,
        )
    }

    /// Sets the density column of `comp` to "empty" where the warped point lies outside
    /// the region.
    pub fn mask_canonical<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        region: CanonicalRegion<'_>,
        warped: &GpuTensor,
        comp: &GpuTensor,
    ) -> Result<()> {
        let CanonicalRegion { bounds, mask } = region;
        let n = n.into();
        let (lo, hi, res) = mask.map_or(([0.0; 3], [1.0; 3], [2; 3]), |m| {
            (m.bounds.min.to_array(), m.bounds.max.to_array(), m.res)
        });
        let p = MaskParams {
            lo,
            n: n.bound(),
            hi,
            has_mask: mask.is_some() as u32,
            res,
            box_lo: bounds.min.to_array(),
            box_hi: bounds.max.to_array(),
            ..bytemuck::Zeroable::zeroed()
        };
        let b = crate::gpu_uniform(ctx, &p);
        let bits = mask.map_or(&self.no_mask, |m| &m.data);
        self.mask_canonical.dispatch_rows(
            ctx,
            enc,
            &[
                ("M", b.binding()),
                ("mask", bits.binding()),
                ("warped_in", warped.binding()),
                ("comp", comp.binding()),
            ],
            b.field(std::mem::offset_of!(MaskParams, n)),
            n,
            WG,
        )
    }

    /// flags[s] = (weight of sample s > threshold), from the compositor's per-sample output.
    pub fn color_keep_flags<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        threshold: f32,
        sample_out: &GpuTensor,
        flags: &GpuTensor,
    ) -> Result<()> {
        let n = n.into();
        let b = rows(ctx, n.bound(), 0, threshold, 0.0);
        self.color_keep_flags.dispatch_rows(
            ctx,
            enc,
            &[
                ("Q", b.binding()),
                ("sample_w", sample_out.binding()),
                ("flags", flags.binding()),
            ],
            b.field(ROW_COUNT),
            n,
            WG,
        )
    }

    /// dst[j] = src[idx[j]] for `m` packed rows of `width` floats.
    pub fn gather_rows<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: impl Into<Rows<'r>>,
        width: u32,
        rows: IndexedRows<'_>,
    ) -> Result<()> {
        Self::indexed_rows(&self.gather_rows, ctx, enc, m.into(), width, rows)
    }

    /// dst[idx[j]] += src[j] for `m` packed rows of `width` floats.
    pub fn scatter_add_rows<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: impl Into<Rows<'r>>,
        width: u32,
        rows: IndexedRows<'_>,
    ) -> Result<()> {
        Self::indexed_rows(&self.scatter_add_rows, ctx, enc, m.into(), width, rows)
    }

    /// One of the indexed row copies ([`Self::gather_rows`], [`Self::scatter_add_rows`]):
    /// their bindings are the same.
    fn indexed_rows(
        kernel: &ComputeKernel,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        m: Rows,
        width: u32,
        IndexedRows { idx, src, dst }: IndexedRows<'_>,
    ) -> Result<()> {
        let b = rows(ctx, m.bound(), width, 0.0, 0.0);
        let bindings = [
            ("Q", b.binding()),
            ("rows_idx", idx.binding()),
            ("rows_src", src.binding()),
            ("rows_dst", dst.binding()),
        ];
        kernel.dispatch_rows(ctx, enc, &bindings, b.field(ROW_COUNT), m, WG)
    }

    /// `width` columns of `n` rows from `src` into `dst` (at their strides and offsets).
    pub fn copy_columns<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: impl Into<Rows<'r>>,
        width: u32,
        copy: ColumnCopy<'_>,
    ) -> Result<()> {
        let ColumnCopy { idx, src, dst } = copy;
        let rows = n.into();
        let n = rows.bound();
        let name = &self.copy_columns.name;
        dst.check(name, "dst", n, width)?;
        if idx.is_none() {
            src.check(name, "src", n, width)?;
        }
        if n == 0 {
            return Ok(());
        }
        let p = CopyParams {
            n,
            width,
            src_stride: src.stride,
            src_offset: src.offset,
            dst_stride: dst.stride,
            dst_offset: dst.offset,
            gather: idx.is_some() as u32,
            ..bytemuck::Zeroable::zeroed()
        };
        let u = crate::gpu_uniform(ctx, &p);
        // Without an index the kernel never reads rows_idx, but it is bound: src stands in.
        let rows_idx = idx.unwrap_or(src.tensor);
        let bindings = [
            ("C", u.binding()),
            ("rows_idx", rows_idx.binding()),
            ("rows_src", src.tensor.binding()),
            ("rows_dst", dst.tensor.binding()),
        ];
        self.copy_columns.dispatch_rows(
            ctx,
            enc,
            &bindings,
            u.field(std::mem::offset_of!(CopyParams, n)),
            rows,
            WG,
        )
    }

    /// The compositor's colour columns (`packed.dst`) of all `n` samples: 0, except
    /// sigmoid(raw[j]) (`packed.src`) at the `m` packed rows idx[j].
    pub fn scatter_color<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        n: u32,
        m: impl Into<Rows<'r>>,
        packed: IndexedRows<'_>,
    ) -> Result<()> {
        let IndexedRows {
            idx,
            src: raw,
            dst: comp,
        } = packed;
        let m = m.into();
        let b = rows(ctx, n, 0, 0.0, 0.0);
        self.clear_color.dispatch(
            ctx,
            enc,
            &[("Q", b.binding()), ("comp", comp.binding())],
            groups_1d(n as u64, 64),
        )?;
        if matches!(m, Rows::Host(0)) {
            return Ok(());
        }
        let b = rows(ctx, m.bound(), 3, 0.0, 0.0);
        let bindings = [
            ("Q", b.binding()),
            ("rows_idx", idx.binding()),
            ("rows_src", raw.binding()),
            ("comp", comp.binding()),
        ];
        self.scatter_color
            .dispatch_rows(ctx, enc, &bindings, b.field(ROW_COUNT), m, WG)
    }
}
