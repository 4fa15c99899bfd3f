use super::bindings::{Bind, BindGroupCache, UniformSlice};
use super::context::GpuContext;
use crate::error::{NdvgError, Result};
use std::sync::atomic::{AtomicU64, Ordering};
use wgpu::util::DeviceExt;

/// Tensor ids, unique in the process: the bind-group cache's key.
static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// A flat GPU storage buffer of 4-byte elements (f32 or u32).
pub struct GpuTensor {
    pub buffer: wgpu::Buffer,
    /// Number of 4-byte elements.
    pub len: usize,
    pub label: String,
    pub(crate) id: u64,
    _held: Held,
}

/// The tensor's share of its context's memory tally, given back when it is dropped, with
/// the bind groups that hold its buffer.
struct Held {
    memory: std::sync::Arc<super::counters::TensorMemory>,
    bind_groups: std::sync::Arc<BindGroupCache>,
    bytes: u64,
    id: u64,
}

impl Held {
    fn new(ctx: &GpuContext, bytes: u64) -> Self {
        ctx.memory.hold(bytes);
        Self {
            memory: ctx.memory.clone(),
            bind_groups: ctx.bind_groups.clone(),
            bytes,
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
        }
    }
}

impl Drop for Held {
    fn drop(&mut self) {
        self.memory.release(self.bytes);
        self.bind_groups.evict_tensor(self.id);
    }
}

/// UNIFORM too: the MLP kernels bind ranges of their parameter buffers as uniform buffers
/// (faster per-lane loads on llvmpipe; see kernels::mlp). INDIRECT: device row counts carry
/// their own dispatch records (gpu::rows).
const USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::UNIFORM)
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST)
    .union(wgpu::BufferUsages::INDIRECT);

impl GpuTensor {
    fn check_size(ctx: &GpuContext, label: &str, len: usize) -> Result<()> {
        let bytes = len as u64 * 4;
        if bytes > ctx.max_binding_bytes() {
            return Err(NdvgError::invalid(label, format!("{bytes} bytes exceed the device's largest storage binding ({} bytes); split it", ctx.max_binding_bytes())));
        }
        Ok(())
    }

    /// An uninitialised-by-contract buffer (wgpu zeroes it, but kernels must not rely on that).
    pub fn empty(ctx: &GpuContext, label: &str, len: usize) -> Result<Self> {
        Self::check_size(ctx, label, len)?;
        // Zero-length bindings are invalid; keep at least one element.
        let size = (len.max(1) as u64 * 4).next_multiple_of(16);
        super::counters::Counters::add(&ctx.counters.buffers);
        let buffer = ctx.scoped(label, &|| format!("{len} elements"), || {
            ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size,
                usage: USAGE,
                mapped_at_creation: false,
            })
        })?;
        Ok(Self::held(ctx, buffer, len, label, size))
    }

    pub fn from_slice<T: bytemuck::Pod>(ctx: &GpuContext, label: &str, data: &[T]) -> Result<Self> {
        let len = std::mem::size_of_val(data) / 4;
        Self::check_size(ctx, label, len)?;
        let mut bytes = bytemuck::cast_slice::<T, u8>(data).to_vec();
        bytes.resize((bytes.len().max(4)).next_multiple_of(16), 0);
        super::counters::Counters::add(&ctx.counters.buffers);
        let size = bytes.len() as u64;
        let buffer = ctx.scoped(label, &|| format!("{len} elements"), || {
            ctx.device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some(label),
                    contents: &bytes,
                    usage: USAGE,
                })
        })?;
        Ok(Self::held(ctx, buffer, len, label, size))
    }

    fn held(ctx: &GpuContext, buffer: wgpu::Buffer, len: usize, label: &str, bytes: u64) -> Self {
        log::trace!("tensor '{label}' created: {len} elements");
        let held = Held::new(ctx, bytes);
        Self {
            buffer,
            len,
            label: label.to_string(),
            id: held.id,
            _held: held,
        }
    }

    pub fn zeros(ctx: &GpuContext, label: &str, len: usize) -> Result<Self> {
        let t = Self::empty(ctx, label, len)?;
        let mut enc = ctx.encoder("zero");
        enc.clear_buffer(&t.buffer, 0, None);
        ctx.submit(label, enc)?;
        Ok(t)
    }

    /// A new buffer holding a copy of this one, recorded into `enc` (a GPU-side copy: nothing
    /// passes through the host).
    pub fn duplicate(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        label: &str,
    ) -> Result<Self> {
        let t = Self::empty(ctx, label, self.len)?;
        enc.copy_buffer_to_buffer(&self.buffer, 0, &t.buffer, 0, self.buffer.size());
        Ok(t)
    }

    /// Writes `data` at the start of the tensor at this point of `enc`'s commands (staged in
    /// the context's upload ring and copied by the encoder), so work recorded before it still
    /// reads the old contents and nothing has to be submitted first.
    pub fn write_in<T: bytemuck::Pod>(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        data: &[T],
    ) -> Result<()> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        if bytes.len() > self.len * 4 || !bytes.len().is_multiple_of(4) {
            return Err(NdvgError::invalid(
                &self.label,
                format!("write of {} bytes into {} elements", bytes.len(), self.len),
            ));
        }
        if bytes.is_empty() {
            return Ok(());
        }
        if bytes.len() as u64 * 2 > ctx.max_binding_bytes() {
            // Too large for the ring: a staging buffer of its own, copied at the same point.
            super::counters::Counters::add(&ctx.counters.buffers);
            let staging = ctx
                .device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("upload"),
                    contents: bytes,
                    usage: wgpu::BufferUsages::COPY_SRC,
                });
            enc.copy_buffer_to_buffer(&staging, 0, &self.buffer, 0, bytes.len() as u64);
            return Ok(());
        }
        let staged = ctx.upload_block(bytes);
        enc.copy_buffer_to_buffer(
            &staged.buffer,
            staged.offset as u64,
            &self.buffer,
            0,
            bytes.len() as u64,
        );
        Ok(())
    }

    pub fn write<T: bytemuck::Pod>(&self, ctx: &GpuContext, data: &[T]) -> Result<()> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        if bytes.len() > self.len * 4 || !bytes.len().is_multiple_of(4) {
            return Err(NdvgError::invalid(
                &self.label,
                format!("write of {} bytes into {} elements", bytes.len(), self.len),
            ));
        }
        // Work queued before this write must see the old contents: it goes first.
        ctx.flush()?;
        ctx.queue.write_buffer(&self.buffer, 0, bytes);
        Ok(())
    }

    /// The whole tensor, for [`super::ComputeKernel::dispatch`].
    pub fn binding(&self) -> Bind<'_> {
        Bind::Tensor(self)
    }

    /// `size` bytes from byte `offset`.
    pub fn range(&self, offset: u64, size: u64) -> Bind<'_> {
        Bind::Range {
            tensor: self,
            offset,
            size,
        }
    }

    pub fn read_f32(&self, ctx: &GpuContext) -> Result<Vec<f32>> {
        read_buffer::<f32>(ctx, &self.buffer, self.len as u64 * 4, &self.label)
    }

    pub fn read_u32(&self, ctx: &GpuContext) -> Result<Vec<u32>> {
        read_buffer::<u32>(ctx, &self.buffer, self.len as u64 * 4, &self.label)
    }
}

/// A kernel's parameter block holding `value`, in the context's uniform ring.
pub(crate) fn uniform<T: bytemuck::Pod>(ctx: &GpuContext, value: &T) -> UniformSlice {
    ctx.uniform_block(bytemuck::bytes_of(value))
}

/// Copies `bytes` bytes of `buffer` to the host.
pub(crate) fn read_buffer<T: bytemuck::Pod>(
    ctx: &GpuContext,
    buffer: &wgpu::Buffer,
    bytes: u64,
    label: &str,
) -> Result<Vec<T>> {
    let err = |message: String| NdvgError::Readback {
        label: label.to_string(),
        message,
    };
    if bytes == 0 {
        return Ok(Vec::new());
    }
    let padded = bytes.next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT);
    let create = |size: u64| {
        super::counters::Counters::add(&ctx.counters.buffers);
        ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    };
    // Small reads (counts, losses) share one staging buffer, held locked until it is unmapped
    // again; large ones (checkpoints, images) take their own rather than keep a large one.
    let mut shared = ctx.staging.lock().unwrap_or_else(|e| e.into_inner());
    let staging = if padded <= super::context::SHARED_STAGING_BYTES {
        if shared.as_ref().is_none_or(|b| b.size() < padded) {
            *shared = Some(create(padded.next_power_of_two().max(256)));
        }
        shared
            .clone()
            .ok_or_else(|| err("no staging buffer".into()))?
    } else {
        create(padded)
    };
    let mut enc = ctx.encoder("readback");
    enc.copy_buffer_to_buffer(buffer, 0, &staging, 0, padded);
    ctx.submit(label, enc)?;
    // A buffer waiting to be mapped may not be in a submission: submit the copy first.
    ctx.flush()?;
    let (tx, rx) = std::sync::mpsc::channel();
    staging
        .slice(..padded)
        .map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
    ctx.wait()?;
    rx.recv()
        .map_err(|e| err(e.to_string()))?
        .map_err(|e| err(e.to_string()))?;
    let view = staging
        .slice(..padded)
        .get_mapped_range()
        .map_err(|e| err(e.to_string()))?;
    let out: Vec<T> = bytemuck::cast_slice::<u8, T>(&view[..bytes as usize]).to_vec();
    drop(view);
    staging.unmap();
    Ok(out)
}
