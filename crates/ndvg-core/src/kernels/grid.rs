//! Dense voxel grids on the GPU and their trilinear interpolation (`shaders/grid_sample.wgsl`).

use std::sync::Arc;

use crate::gpu::{ComputeKernel, GpuContext, GpuTensor, KernelSpec, Rows};
use crate::kernels::uniforms::grid_sample::Params;
use crate::kernels::MatrixView;
use crate::shared::{Aabb, GridShape};
use crate::{NdvgError, Result};

/// A run of whole channels stored in one buffer (one storage binding), each voxel's
/// channels contiguous: index `voxel * channels + (c - first_channel)`, voxels z fastest.
pub struct GridChunk {
    pub first_channel: u32,
    pub channels: u32,
    pub data: GpuTensor,
}

/// A dense grid over an axis-aligned box, split into chunks of whole channels so that no
/// buffer exceeds the device's storage-binding limit (190^3 x 12 floats is 316 MiB; lavapipe
/// binds at most 128 MiB). On the device a chunk keeps each voxel's channels together, so a
/// sample reads one corner's channels from one cache line (vec4 loads where the chunk's
/// channels are a multiple of 4); on the host, grids are channel-major (`from_data`,
/// `read`, `write`, checkpoints and the f64 reference), and the conversion happens here.
pub struct DenseGrid {
    pub channels: u32,
    pub res: [u32; 3],
    pub xyz_min: [f32; 3],
    pub xyz_max: [f32; 3],
    pub chunks: Vec<GridChunk>,
}

impl DenseGrid {
    /// Channels per chunk for a grid of `res` under a binding limit of `max_bytes`.
    pub fn channels_per_chunk(res: [u32; 3], channels: u32, max_bytes: u64) -> Result<u32> {
        let channel_bytes = res.iter().map(|&r| r as u64).product::<u64>() * 4;
        let mut per = (max_bytes / channel_bytes.max(1)).min(channels as u64) as u32;
        // Split chunks keep whole vec4s of channels where they can.
        if per < channels && per >= 4 {
            per -= per % 4;
        }
        if per == 0 {
            return Err(NdvgError::invalid("DenseGrid", format!("one channel of a {res:?} grid is {channel_bytes} bytes, over the {max_bytes}-byte binding limit")));
        }
        Ok(per)
    }

    /// A grid of `res` over `bounds` (corners aligned), filled from `data` (channel-major,
    /// length channels * voxels) or zero. `max_chunk_bytes` lowers the chunk size below the
    /// device limit (tests use it to exercise splitting).
    pub fn from_data(
        ctx: &GpuContext,
        label: &str,
        channels: u32,
        res: [u32; 3],
        bounds: Aabb,
        data: Option<&[f32]>,
        max_chunk_bytes: Option<u64>,
    ) -> Result<Self> {
        let (xyz_min, xyz_max) = (bounds.min.to_array(), bounds.max.to_array());
        if res.iter().any(|&r| r < 2) {
            return Err(NdvgError::invalid(
                "DenseGrid",
                format!("resolution {res:?}: every axis needs at least 2 voxels"),
            ));
        }
        // Written so that NaN bounds fail too.
        if (0..3).any(|a| xyz_max[a].partial_cmp(&xyz_min[a]) != Some(std::cmp::Ordering::Greater))
        {
            return Err(NdvgError::invalid(
                "DenseGrid",
                format!("box {xyz_min:?}..{xyz_max:?} is empty"),
            ));
        }
        let nvox = res.iter().map(|&r| r as usize).product::<usize>();
        if let Some(d) = data {
            if d.len() != nvox * channels as usize {
                return Err(NdvgError::invalid(
                    "DenseGrid",
                    format!(
                        "data has {} values, grid needs {}",
                        d.len(),
                        nvox * channels as usize
                    ),
                ));
            }
        }
        let limit = max_chunk_bytes
            .unwrap_or(u64::MAX)
            .min(ctx.max_binding_bytes());
        let per = Self::channels_per_chunk(res, channels, limit)?;
        let mut chunks = Vec::new();
        let mut c0 = 0;
        while c0 < channels {
            let n = per.min(channels - c0);
            let name = format!("{label}[{c0}..{}]", c0 + n);
            let data = match data {
                Some(d) => GpuTensor::from_slice(
                    ctx,
                    &name,
                    &interleave(&d[c0 as usize * nvox..(c0 + n) as usize * nvox], n as usize),
                )?,
                None => GpuTensor::zeros(ctx, &name, n as usize * nvox)?,
            };
            chunks.push(GridChunk {
                first_channel: c0,
                channels: n,
                data,
            });
            c0 += n;
        }
        Ok(Self {
            channels,
            res,
            xyz_min,
            xyz_max,
            chunks,
        })
    }

    pub fn zeros(
        ctx: &GpuContext,
        label: &str,
        channels: u32,
        res: [u32; 3],
        bounds: Aabb,
    ) -> Result<Self> {
        Self::from_data(ctx, label, channels, res, bounds, None, None)
    }

    /// The box the grid spans.
    pub fn bounds(&self) -> Aabb {
        Aabb::new(self.xyz_min, self.xyz_max)
    }

    /// A zero grid with the same shape and chunking (for gradients and Adam moments).
    pub fn zeros_like(&self, ctx: &GpuContext, label: &str) -> Result<Self> {
        let per = self.chunks.first().map(|c| c.channels).unwrap_or(1);
        let bytes = per as u64 * self.voxels() as u64 * 4;
        Self::from_data(
            ctx,
            label,
            self.channels,
            self.res,
            self.bounds(),
            None,
            Some(bytes),
        )
    }

    /// A copy of this grid with the same chunking, recorded into `enc` (GPU to GPU).
    pub fn duplicate(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        label: &str,
    ) -> Result<Self> {
        let chunks = self
            .chunks
            .iter()
            .map(|c| {
                Ok(GridChunk {
                    first_channel: c.first_channel,
                    channels: c.channels,
                    data: c.data.duplicate(ctx, enc, label)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            channels: self.channels,
            res: self.res,
            xyz_min: self.xyz_min,
            xyz_max: self.xyz_max,
            chunks,
        })
    }

    pub fn voxels(&self) -> usize {
        self.res.iter().map(|&r| r as usize).product()
    }

    pub fn len(&self) -> usize {
        self.voxels() * self.channels as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn shape(&self) -> GridShape {
        GridShape {
            channels: self.channels as usize,
            res: self.res.map(|r| r as usize),
            xyz_min: self.xyz_min.map(|v| v as f64),
            xyz_max: self.xyz_max.map(|v| v as f64),
        }
    }

    /// All values, channel-major.
    pub fn read(&self, ctx: &GpuContext) -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(self.len());
        for c in &self.chunks {
            out.extend(deinterleave(&c.data.read_f32(ctx)?, c.channels as usize));
        }
        Ok(out)
    }

    pub fn write(&self, ctx: &GpuContext, data: &[f32]) -> Result<()> {
        if data.len() != self.len() {
            return Err(NdvgError::invalid(
                "DenseGrid::write",
                format!("{} values for a grid of {}", data.len(), self.len()),
            ));
        }
        let nvox = self.voxels();
        for c in &self.chunks {
            let a = c.first_channel as usize * nvox;
            c.data.write(
                ctx,
                &interleave(
                    &data[a..a + c.channels as usize * nvox],
                    c.channels as usize,
                ),
            )?;
        }
        Ok(())
    }

    /// Records clearing every chunk to zero.
    pub fn clear(&self, encoder: &mut wgpu::CommandEncoder) {
        for c in &self.chunks {
            encoder.clear_buffer(&c.data.buffer, 0, None);
        }
    }
}

/// Channel-major values (`channels` runs of voxels) in the device order, each voxel's
/// channels together.
fn interleave(channel_major: &[f32], channels: usize) -> Vec<f32> {
    transpose(channel_major, channels)
}

/// The inverse of [`interleave`].
fn deinterleave(interleaved: &[f32], channels: usize) -> Vec<f32> {
    transpose(interleaved, interleaved.len() / channels.max(1))
}

/// A row-major matrix of `rows` rows, transposed.
fn transpose(m: &[f32], rows: usize) -> Vec<f32> {
    if rows <= 1 || rows == m.len() {
        return m.to_vec();
    }
    let cols = m.len() / rows;
    let mut out = vec![0.0; m.len()];
    for (r, row) in m.chunks_exact(cols).enumerate() {
        for (c, &x) in row.iter().enumerate() {
            out[c * rows + r] = x;
        }
    }
    out
}

/// Points per workgroup of the sampling kernels.
pub const WG: u32 = 64;

/// Trilinear interpolation of a [`DenseGrid`] at points, forward and backward.
/// The sampling backward's gradients: the sampled values' is given ([n][channels]); the
/// grid's is added to `grid` (same shape and chunking as the sampled grid) and, optionally,
/// the points' to `points` (dense [n][3]).
#[derive(Clone, Copy)]
pub struct GridGrads<'a> {
    pub values: MatrixView<'a>,
    pub grid: &'a DenseGrid,
    pub points: Option<&'a GpuTensor>,
}

pub struct GridSample {
    /// Each kernel in two builds: scalar loads, and (index 1) vec4 loads for chunks whose
    /// channels are a multiple of 4.
    forward: [Arc<ComputeKernel>; 2],
    /// `backward_merged` (runs of points in one cell merged before the atomics) on hardware
    /// GPUs, `backward` (one atomic per point, corner and channel) elsewhere.
    backward: [Arc<ComputeKernel>; 2],
    /// Bound where no point gradient is asked for (made once, not per dispatch).
    unused_grad_points: GpuTensor,
}

impl GridSample {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Self::with_merged_atomics(ctx, ctx.is_hardware_gpu())
    }

    /// The backward that merges neighbouring points' shares of one cell before its atomics,
    /// or not (tests run both on one adapter).
    pub fn with_merged_atomics(ctx: &GpuContext, merged: bool) -> Result<Self> {
        let builds = |entry: &'static str| -> Result<[Arc<ComputeKernel>; 2]> {
            let spec = KernelSpec::new("grid_sample", entry);
            Ok([
                ctx.kernel(&spec)?,
                ctx.kernel(&spec.with_flag("CHANNEL_VEC4"))?,
            ])
        };
        Ok(Self {
            forward: builds("forward")?,
            backward: builds(if merged {
                "backward_merged"
            } else {
                "backward"
            })?,
            unused_grad_points: GpuTensor::empty(ctx, "unused grad_points", 4)?,
        })
    }

    /// Which build of a kernel reads `chunk`.
    fn build(chunk: &GridChunk) -> usize {
        chunk.channels.is_multiple_of(4) as usize
    }

    fn params(
        grid: &DenseGrid,
        chunk: &GridChunk,
        n_points: u32,
        point_stride: u32,
        row_stride: u32,
        col: u32,
        point_grad: bool,
    ) -> Params {
        Params {
            res: grid.res,
            n_points,
            xyz_min: grid.xyz_min,
            channels: chunk.channels,
            xyz_max: grid.xyz_max,
            row_stride,
            first_channel: col + chunk.first_channel,
            point_grad: point_grad as u32,
            point_stride,
            ..bytemuck::Zeroable::zeroed()
        }
    }

    fn check_points(kernel: &str, points: &MatrixView, n: u32) -> Result<()> {
        if points.offset != 0 || points.stride < 3 {
            return Err(NdvgError::invalid(
                kernel,
                "points must be rows whose first three columns are xyz",
            ));
        }
        points.check(kernel, "points", n, 3)
    }

    /// values[n][offset + c] = grid_c(points[n]) for all channels c; `points` rows start with xyz.
    /// The number of points may be a device count ([`Rows::Device`]).
    pub fn forward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        grid: &DenseGrid,
        points: MatrixView,
        n_points: impl Into<Rows<'r>>,
        values: MatrixView,
    ) -> Result<()> {
        let rows = n_points.into();
        let n_points = rows.bound();
        let name = &self.forward[0].name;
        Self::check_points(name, &points, n_points)?;
        values.check(name, "values", n_points, grid.channels)?;
        for chunk in &grid.chunks {
            let u = crate::gpu_uniform(
                ctx,
                &Self::params(
                    grid,
                    chunk,
                    n_points,
                    points.stride,
                    values.stride,
                    values.offset,
                    false,
                ),
            );
            let bindings = [
                ("P", u.binding()),
                ("grid", chunk.data.binding()),
                ("points", points.tensor.binding()),
                ("values", values.tensor.binding()),
            ];
            self.forward[Self::build(chunk)].dispatch_rows(
                ctx,
                enc,
                &bindings,
                u.field(std::mem::offset_of!(Params, n_points)),
                rows,
                WG,
            )?;
        }
        Ok(())
    }

    /// grad_grid += d/dgrid of sum(grad_values * values); with `grad_points`, also
    /// grad_points += d/dpoints of the same (needed where points depend on parameters).
    pub fn backward<'r>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        grid: &DenseGrid,
        points: MatrixView,
        n_points: impl Into<Rows<'r>>,
        grads: GridGrads<'_>,
    ) -> Result<()> {
        let GridGrads {
            values: grad_values,
            grid: grad_grid,
            points: grad_points,
        } = grads;
        let rows = n_points.into();
        let n_points = rows.bound();
        let name = &self.backward[0].name;
        Self::check_points(name, &points, n_points)?;
        grad_values.check(name, "grad_values", n_points, grid.channels)?;
        if grad_grid.res != grid.res || grad_grid.chunks.len() != grid.chunks.len() {
            return Err(NdvgError::invalid(
                name,
                "gradient grid differs in shape or chunking from the grid",
            ));
        }
        if let Some(gp) = grad_points {
            Self::check_points(name, &MatrixView::dense(gp, 3), n_points)?;
        }
        let gp = grad_points.unwrap_or(&self.unused_grad_points);
        for (chunk, gchunk) in grid.chunks.iter().zip(&grad_grid.chunks) {
            let u = crate::gpu_uniform(
                ctx,
                &Self::params(
                    grid,
                    chunk,
                    n_points,
                    points.stride,
                    grad_values.stride,
                    grad_values.offset,
                    grad_points.is_some(),
                ),
            );
            let bindings = [
                ("P", u.binding()),
                ("grid", chunk.data.binding()),
                ("points", points.tensor.binding()),
                ("grad_values", grad_values.tensor.binding()),
                ("grad_grid", gchunk.data.binding()),
                ("grad_points", gp.binding()),
            ];
            self.backward[Self::build(chunk)].dispatch_rows(
                ctx,
                enc,
                &bindings,
                u.field(std::mem::offset_of!(Params, n_points)),
                rows,
                WG,
            )?;
        }
        Ok(())
    }
}
