use super::context::GpuContext;
use crate::error::{NdvgError, Result};
use wgpu::util::DeviceExt;

/// A flat GPU storage buffer of 4-byte elements (f32 or u32).
pub struct GpuTensor {
    pub buffer: wgpu::Buffer,
    /// Number of 4-byte elements.
    pub len: usize,
    pub label: String,
    _held: Held,
}

/// The tensor's share of its context's memory tally, given back when it is dropped.
struct Held {
    memory: std::sync::Arc<super::context::TensorMemory>,
    bytes: u64,
}

impl Held {
    fn new(ctx: &GpuContext, bytes: u64) -> Self {
        ctx.memory.hold(bytes);
        Self { memory: ctx.memory.clone(), bytes }
    }
}

impl Drop for Held {
    fn drop(&mut self) {
        self.memory.release(self.bytes);
    }
}

/// UNIFORM too: the MLP kernels bind ranges of their parameter buffers as uniform buffers
/// (faster per-lane loads on llvmpipe; see kernels::mlp).
const USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE.union(wgpu::BufferUsages::UNIFORM).union(wgpu::BufferUsages::COPY_SRC).union(wgpu::BufferUsages::COPY_DST);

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
        super::context::Counters::add(&ctx.counters.buffers);
        let buffer = ctx.scoped(label, &|| format!("{len} elements"), || ctx.device.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size, usage: USAGE, mapped_at_creation: false }))?;
        Ok(Self { buffer, len, label: label.to_string(), _held: Held::new(ctx, size) })
    }

    pub fn from_slice<T: bytemuck::Pod>(ctx: &GpuContext, label: &str, data: &[T]) -> Result<Self> {
        let len = std::mem::size_of_val(data) / 4;
        Self::check_size(ctx, label, len)?;
        let mut bytes = bytemuck::cast_slice::<T, u8>(data).to_vec();
        bytes.resize((bytes.len().max(4)).next_multiple_of(16), 0);
        super::context::Counters::add(&ctx.counters.buffers);
        let size = bytes.len() as u64;
        let buffer = ctx.scoped(label, &|| format!("{len} elements"), || ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some(label), contents: &bytes, usage: USAGE }))?;
        Ok(Self { buffer, len, label: label.to_string(), _held: Held::new(ctx, size) })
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
    pub fn duplicate(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder, label: &str) -> Result<Self> {
        let t = Self::empty(ctx, label, self.len)?;
        enc.copy_buffer_to_buffer(&self.buffer, 0, &t.buffer, 0, self.buffer.size());
        Ok(t)
    }

    pub fn write<T: bytemuck::Pod>(&self, ctx: &GpuContext, data: &[T]) -> Result<()> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        if bytes.len() > self.len * 4 || !bytes.len().is_multiple_of(4) {
            return Err(NdvgError::invalid(&self.label, format!("write of {} bytes into {} elements", bytes.len(), self.len)));
        }
        ctx.queue.write_buffer(&self.buffer, 0, bytes);
        Ok(())
    }

    pub fn binding(&self) -> wgpu::BindingResource<'_> {
        self.buffer.as_entire_binding()
    }

    pub fn read_f32(&self, ctx: &GpuContext) -> Result<Vec<f32>> {
        read_buffer::<f32>(ctx, &self.buffer, self.len as u64 * 4, &self.label)
    }

    pub fn read_u32(&self, ctx: &GpuContext) -> Result<Vec<u32>> {
        read_buffer::<u32>(ctx, &self.buffer, self.len as u64 * 4, &self.label)
    }
}

/// Creates a small uniform buffer holding `value`.
pub(crate) fn uniform<T: bytemuck::Pod>(ctx: &GpuContext, value: &T) -> wgpu::Buffer {
    let mut bytes = bytemuck::bytes_of(value).to_vec();
    bytes.resize(bytes.len().next_multiple_of(16), 0);
    super::context::Counters::add(&ctx.counters.buffers);
    ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some("kernel params"), contents: &bytes, usage: wgpu::BufferUsages::UNIFORM })
}

/// Copies `bytes` bytes of `buffer` to the host.
pub(crate) fn read_buffer<T: bytemuck::Pod>(ctx: &GpuContext, buffer: &wgpu::Buffer, bytes: u64, label: &str) -> Result<Vec<T>> {
    let err = |message: String| NdvgError::Readback { label: label.to_string(), message };
    if bytes == 0 {
        return Ok(Vec::new());
    }
    let padded = bytes.next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT);
    super::context::Counters::add(&ctx.counters.buffers);
    let staging =
        ctx.device.create_buffer(&wgpu::BufferDescriptor { label: Some("readback"), size: padded, usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST, mapped_at_creation: false });
    let mut enc = ctx.encoder("readback");
    enc.copy_buffer_to_buffer(buffer, 0, &staging, 0, padded);
    ctx.submit(label, enc)?;
    let (tx, rx) = std::sync::mpsc::channel();
    staging.slice(..).map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    ctx.wait()?;
    rx.recv().map_err(|e| err(e.to_string()))?.map_err(|e| err(e.to_string()))?;
    let view = staging.slice(..).get_mapped_range().map_err(|e| err(e.to_string()))?;
    let out: Vec<T> = bytemuck::cast_slice::<u8, T>(&view[..bytes as usize]).to_vec();
    drop(view);
    staging.unmap();
    Ok(out)
}
