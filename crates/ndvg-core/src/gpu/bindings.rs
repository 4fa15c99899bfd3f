//! What a dispatch binds, and the caches that let a training step create nothing on the
//! device once it is warm:
//! - a ring of uniform parameter blocks ([`BlockRing`]): every dispatch's small `Params`
//!   struct is a slice of one uniform buffer bound at a dynamic offset, written to the device
//!   in one `write_buffer` per submit, instead of a new buffer per dispatch; a second ring
//!   stages the step's uploads (rays, targets), copied in order inside the step's encoders;
//! - bind groups kept while the tensors they bind live ([`BindGroupCache`]): a kernel that
//!   binds the same tensors as before reuses its bind group; a tensor's drop evicts every
//!   bind group that holds it, so the cache never keeps a freed buffer alive.

use std::collections::HashMap;
use std::sync::Mutex;

use super::tensor::GpuTensor;

/// One resource of a dispatch: a whole tensor, a byte range of one (bound as a uniform array
/// by the MLP kernels), or a uniform parameter block from the ring.
pub enum Bind<'a> {
    Tensor(&'a GpuTensor),
    Range {
        tensor: &'a GpuTensor,
        offset: u64,
        size: u64,
    },
    Uniform(&'a UniformSlice),
}

/// A parameter block written into the context's uniform ring ([`super::GpuContext::uniform`]).
#[derive(Clone, Debug)]
pub struct UniformSlice {
    pub(crate) buffer: wgpu::Buffer,
    /// Which ring buffer (it is replaced when it grows): part of the bind-group key.
    pub(crate) generation: u64,
    /// Dynamic offset of the block in the ring.
    pub(crate) offset: u32,
    /// The block's size, rounded up to 16 bytes: the size the bind group binds.
    pub(crate) size: u64,
}

impl UniformSlice {
    pub fn binding(&self) -> Bind<'_> {
        Bind::Uniform(self)
    }

    /// The u32 at byte `byte` of this block (a row count a device count may overwrite).
    pub fn field(&self, byte: usize) -> UniformField<'_> {
        UniformField { block: self, byte }
    }
}

/// One u32 of a parameter block, named by its byte offset.
#[derive(Clone, Copy, Debug)]
pub struct UniformField<'a> {
    pub block: &'a UniformSlice,
    pub byte: usize,
}

/// Bytes the first ring buffer holds: 16384 blocks at the usual 256-byte offset alignment,
/// a few hundred training steps before a new buffer takes over.
const RING_START_BYTES: u64 = 4 << 20;

/// Blocks handed out front to back through one buffer (uniform parameter blocks, or staged
/// uploads); a submit writes what was handed out since the previous one. A buffer is never
/// wrapped over: when it is full a new one takes over (twice the size where one submit's
/// blocks would fill half of it, up to the device's largest buffer), so no block is
/// overwritten while an encoder that reads it may still be recording, on any thread. The
/// old buffer lives on in the slices and bind groups that use it; its bind groups are
/// dropped from the cache (the caller's `grown`).
pub(crate) struct BlockRing {
    state: Mutex<RingState>,
    align: u64,
    usage: wgpu::BufferUsages,
    label: &'static str,
    max_bytes: u64,
}

struct RingState {
    buffer: Option<wgpu::Buffer>,
    generation: u64,
    capacity: u64,
    head: u64,
    /// Bytes handed out since the last flush, as contiguous runs (buffer, offset, bytes).
    pending: Vec<(wgpu::Buffer, u64, Vec<u8>)>,
    pending_bytes: u64,
}

impl BlockRing {
    /// Blocks at offsets that are multiples of `align`, in buffers of `usage` (COPY_DST
    /// added) of at most `max_bytes`.
    pub fn new(align: u32, usage: wgpu::BufferUsages, label: &'static str, max_bytes: u64) -> Self {
        let align = align.max(16) as u64;
        let max_bytes = (max_bytes / align * align).max(align);
        let state = RingState {
            buffer: None,
            generation: 0,
            capacity: RING_START_BYTES.min(max_bytes),
            head: 0,
            pending: Vec::new(),
            pending_bytes: 0,
        };
        Self {
            state: Mutex::new(state),
            align,
            usage: usage | wgpu::BufferUsages::COPY_DST,
            label,
            max_bytes,
        }
    }

    /// Writes `bytes` into the next free block; `grown` is called when a new ring buffer was
    /// created (the bind groups of the old one are then dropped by the caller).
    pub fn push(&self, device: &wgpu::Device, bytes: &[u8], grown: impl FnOnce()) -> UniformSlice {
        let size = (bytes.len().max(4) as u64).next_multiple_of(16);
        let step = size.next_multiple_of(self.align);
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let buffer = match s.buffer.clone() {
            Some(b) if s.head + step <= s.capacity => b,
            old => {
                if old.is_some() && (s.pending_bytes + step) * 2 > s.capacity {
                    s.capacity = (s.capacity * 2).min(self.max_bytes);
                }
                while step > s.capacity && s.capacity < self.max_bytes {
                    s.capacity = (s.capacity * 2).min(self.max_bytes);
                }
                let b = device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(self.label),
                    size: s.capacity,
                    usage: self.usage,
                    mapped_at_creation: false,
                });
                s.buffer = Some(b.clone());
                s.generation += 1;
                s.head = 0;
                grown();
                b
            }
        };
        let offset = s.head;
        s.head += step;
        s.pending_bytes += step;
        let mut block = bytes.to_vec();
        block.resize(step as usize, 0);
        // Extend the last run where this block follows it in the same buffer.
        match s.pending.last_mut() {
            Some((b, start, run)) if *b == buffer && *start + run.len() as u64 == offset => {
                run.extend_from_slice(&block)
            }
            _ => s.pending.push((buffer.clone(), offset, block)),
        }
        UniformSlice {
            buffer,
            generation: s.generation,
            offset: offset as u32,
            size,
        }
    }

    /// Queues the blocks handed out since the last flush for the next submit.
    pub fn flush(&self, queue: &wgpu::Queue) {
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        for (buffer, offset, bytes) in s.pending.drain(..) {
            queue.write_buffer(&buffer, offset, &bytes);
        }
        s.pending_bytes = 0;
    }
}

/// What a bind group binds, as a cache key: per binding number, the tensor's id (or the
/// uniform ring's generation), offset and size.
#[derive(Clone, PartialEq, Eq, Hash, Debug)]
pub(crate) struct BindKey {
    kernel: u64,
    entries: Vec<(u32, Resource, u64, u64)>,
}

#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
enum Resource {
    Tensor(u64),
    Ring(u64),
}

impl BindKey {
    pub fn new(kernel: u64, entries: &[(u32, &Bind<'_>)]) -> Self {
        let entries = entries
            .iter()
            .map(|(binding, b)| match b {
                Bind::Tensor(t) => (*binding, Resource::Tensor(t.id), 0, t.buffer.size()),
                Bind::Range {
                    tensor,
                    offset,
                    size,
                } => (*binding, Resource::Tensor(tensor.id), *offset, *size),
                Bind::Uniform(u) => (*binding, Resource::Ring(u.generation), 0, u.size),
            })
            .collect();
        Self { kernel, entries }
    }

    fn tensors(&self) -> impl Iterator<Item = u64> + '_ {
        self.entries.iter().filter_map(|(_, r, _, _)| match r {
            Resource::Tensor(id) => Some(*id),
            Resource::Ring(_) => None,
        })
    }
}

/// Bind groups by what they bind. Bounded: past `MAX_ENTRIES` (a run whose tensors change
/// every step) it starts over rather than grow.
#[derive(Default)]
pub(crate) struct BindGroupCache {
    inner: Mutex<CacheState>,
}

#[derive(Default)]
struct CacheState {
    groups: HashMap<BindKey, wgpu::BindGroup>,
    /// The keys that bind each tensor, for eviction when it is dropped.
    by_tensor: HashMap<u64, Vec<BindKey>>,
}

const MAX_ENTRIES: usize = 4096;

impl BindGroupCache {
    pub fn get(&self, key: &BindKey) -> Option<wgpu::BindGroup> {
        self.inner.lock().ok()?.groups.get(key).cloned()
    }

    pub fn insert(&self, key: BindKey, group: wgpu::BindGroup) {
        let Ok(mut s) = self.inner.lock() else { return };
        if s.groups.len() >= MAX_ENTRIES {
            s.groups.clear();
            s.by_tensor.clear();
        }
        for id in key.tensors() {
            s.by_tensor.entry(id).or_default().push(key.clone());
        }
        s.groups.insert(key, group);
    }

    /// Drops every bind group that binds tensor `id` (called as the tensor is dropped).
    pub fn evict_tensor(&self, id: u64) {
        let Ok(mut s) = self.inner.lock() else { return };
        let Some(keys) = s.by_tensor.remove(&id) else {
            return;
        };
        for k in keys {
            // The key is listed under its other tensors too.
            for other in k.tensors().filter(|&o| o != id) {
                if let Some(list) = s.by_tensor.get_mut(&other) {
                    list.retain(|x| x != &k);
                }
            }
            s.groups.remove(&k);
        }
    }

    /// Drops the bind groups of an old uniform ring.
    pub fn evict_ring(&self) {
        let Ok(mut s) = self.inner.lock() else { return };
        s.groups.retain(|k, _| {
            !k.entries
                .iter()
                .any(|(_, r, _, _)| matches!(r, Resource::Ring(_)))
        });
    }

    pub fn len(&self) -> usize {
        self.inner.lock().map(|s| s.groups.len()).unwrap_or(0)
    }
}
