use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};

use super::counters::{Counters, HostCounts, TensorMemory};
use std::sync::{Arc, Mutex};

use super::bindings::{BindGroupCache, BlockRing, UniformSlice};
use super::kernel::{ComputeKernel, KernelSpec};
use super::profiler::{KernelTiming, Profiler};
use crate::error::{NdvgError, Result};

/// Choices made when opening the device.
#[derive(Clone, Debug, Default)]
pub struct GpuOptions {
    /// Use the compare-exchange emulation of float atomics even where the adapter has native
    /// `atomicAdd` on f32 (tests run both paths on one machine).
    pub force_atomic_fallback: bool,
    /// Opens the device with at most this many bytes per storage binding (and buffer), below
    /// the adapter's own limit: tests use it to make every split-into-parts path run at small
    /// sizes, as it would on an adapter with small bindings.
    pub max_binding_bytes: Option<u64>,
    /// Build shaders with wgpu's run-time checks (naga's index clamping, loop bounding and
    /// integer-division guards). Off by default: every kernel bounds its own indices and
    /// loops (the tests run both ways and compare), and on Vulkan the driver's robust buffer
    /// access still confines every access to its binding. On for debugging a kernel.
    pub checked_shaders: bool,
    /// The most device memory a run may take (bytes), below what the device has: a shared
    /// GPU, or a test of the refusal. A run that needs more is refused before it starts.
    pub memory_limit_bytes: Option<u64>,
    /// The MLP kernels every MLP of this device runs, where not the adapter's choice (a
    /// comparison, or the GPU kernels tried on a software adapter).
    pub mlp_kernels: Option<crate::shared::MlpKernels>,
}

/// One opened device with its queue, the limits it was opened with, and a cache of compiled
/// kernels. Create one per process and share it: on lavapipe device creation and shader
/// compilation are slow.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
    native_f32_atomics: bool,
    checked_shaders: bool,
    mlp_kernels: Option<crate::shared::MlpKernels>,
    uncaptured: Arc<Mutex<Vec<String>>>,
    kernels: Mutex<HashMap<String, Arc<ComputeKernel>>>,
    profiler: Mutex<Option<Profiler>>,
    /// The part of the model being recorded ([`GpuContext::in_module`]), for the profiler.
    module: Mutex<&'static str>,
    pub(crate) counters: Counters,
    pub(crate) memory: std::sync::Arc<TensorMemory>,
    /// Every dispatch's parameter block, at a dynamic offset (written once per submit).
    uniforms: BlockRing,
    /// Staged uploads that encoders copy into tensors in order ([`super::GpuTensor::write_in`]).
    uploads: BlockRing,
    /// Bind groups kept while their tensors live.
    pub(crate) bind_groups: Arc<BindGroupCache>,
    /// The staging buffer small read-backs share (see `tensor::read_buffer`).
    pub(crate) staging: Mutex<Option<wgpu::Buffer>>,
    /// Recorded work not yet handed to the queue ([`GpuContext::submit`]).
    queued: Mutex<Vec<wgpu::CommandBuffer>>,
    /// The last submission's index (what a wait for work of a given age waits on).
    last_submission: Mutex<Option<wgpu::SubmissionIndex>>,
    /// The device memory a run may use: the largest device-local heap where the backend
    /// reports one (Vulkan), lowered to [`GpuOptions::memory_limit_bytes`].
    memory_limit: Option<(u64, &'static str)>,
    /// The most samples one batch may hold, lowered below the binding limit where a run's
    /// batches must be split finer to fit the device's memory.
    batch_sample_cap: std::sync::atomic::AtomicU32,
}

/// Read-backs up to this size share one staging buffer.
pub(crate) const SHARED_STAGING_BYTES: u64 = 1 << 20;

/// The size of the adapter's largest device-local memory heap, where the backend tells it:
/// Vulkan, through wgpu-hal (wgpu itself exposes no memory size). Other backends: `None`.
#[cfg(any(target_os = "linux", target_os = "windows", target_os = "android"))]
fn device_local_heap_bytes(adapter: &wgpu::Adapter) -> Option<u64> {
    // SAFETY: only reads the physical device's memory properties; no object is created or
    // destroyed, and the guard is dropped before the function returns.
    let hal = unsafe { adapter.as_hal::<wgpu::hal::api::Vulkan>() }?;
    let props = unsafe {
        hal.shared_instance()
            .raw_instance()
            .get_physical_device_memory_properties(hal.raw_physical_device())
    };
    let heaps = props.memory_heaps.get(..props.memory_heap_count as usize)?;
    heaps
        .iter()
        .filter(|h| h.flags.contains(ash::vk::MemoryHeapFlags::DEVICE_LOCAL))
        .map(|h| h.size)
        .max()
}

#[cfg(not(any(target_os = "linux", target_os = "windows", target_os = "android")))]
fn device_local_heap_bytes(_adapter: &wgpu::Adapter) -> Option<u64> {
    None
}

fn device_type_rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

impl GpuContext {
    /// The optional features the kernels use where an adapter has them (a device opened
    /// elsewhere for [`GpuContext::adopt`] should ask for these).
    pub const WANTED_FEATURES: wgpu::Features = wgpu::Features::SHADER_FLOAT32_ATOMIC
        .union(wgpu::Features::TIMESTAMP_QUERY)
        .union(wgpu::Features::SUBGROUP);

    /// Opens the best adapter: honours `WGPU_BACKEND` and `WGPU_ADAPTER_NAME` (a
    /// case-insensitive substring), otherwise prefers a discrete GPU, then an integrated
    /// one, and falls back to a software adapter such as lavapipe.
    pub fn new(options: GpuOptions) -> Result<Self> {
        pollster::block_on(Self::new_async(options))
    }

    async fn new_async(options: GpuOptions) -> Result<Self> {
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::all());
        let mut adapters = instance.enumerate_adapters(backends).await;
        let wanted_name = std::env::var("WGPU_ADAPTER_NAME")
            .ok()
            .map(|s| s.to_lowercase());
        let all_names: Vec<String> = adapters.iter().map(|a| a.get_info().name).collect();
        if let Some(name) = &wanted_name {
            adapters.retain(|a| a.get_info().name.to_lowercase().contains(name.as_str()));
        }
        // Only adapters that can run compute shaders.
        adapters.retain(|a| {
            a.get_downlevel_capabilities()
                .flags
                .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS)
        });
        adapters.sort_by_key(|a| device_type_rank(a.get_info().device_type));
        let Some(adapter) = adapters.into_iter().next() else {
            let hint = match wanted_name {
                Some(n) => format!(" matching WGPU_ADAPTER_NAME='{n}' (available: {all_names:?})"),
                None => " (install a Vulkan driver, e.g. `apt-get install mesa-vulkan-drivers libvulkan1`)".to_string(),
            };
            return Err(NdvgError::NoAdapter { hint });
        };
        let adapter_info = adapter.get_info();
        let available = adapter.features();
        let features = available & Self::WANTED_FEATURES;
        let mut limits = adapter.limits();
        if let Some(cap) = options.max_binding_bytes {
            // Rounded to the storage-offset alignment; wgpu then enforces the lowered limit too.
            let align = limits.min_storage_buffer_offset_alignment.max(4) as u64;
            let cap = (cap / align).max(1) * align;
            limits.max_storage_buffer_binding_size =
                limits.max_storage_buffer_binding_size.min(cap);
            limits.max_buffer_size = limits.max_buffer_size.min(cap);
        }
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("ndvg"),
                required_features: features,
                required_limits: limits.clone(),
                ..Default::default()
            })
            .await
            .map_err(|source| NdvgError::RequestDevice {
                adapter: adapter_info.name.clone(),
                source,
            })?;

        let mut ctx = Self::adopt(device, queue, adapter_info, &options);
        if let Some(heap) = device_local_heap_bytes(&adapter) {
            ctx.memory_limit = match ctx.memory_limit {
                Some((user, why)) if user <= heap => Some((user, why)),
                _ => Some((heap, "the device's largest device-local memory heap")),
            };
        }
        if let Some((bytes, source)) = ctx.memory_limit {
            log::info!(
                "device memory a run may use: {} MiB ({source})",
                bytes >> 20
            );
        }
        Ok(ctx)
    }

    /// A context over a device and queue someone else opened (a viewer's eframe device),
    /// with the features and limits that device has: kernels that need a missing feature
    /// fall back as they do on such an adapter.
    pub fn adopt(
        device: wgpu::Device,
        queue: wgpu::Queue,
        adapter_info: wgpu::AdapterInfo,
        options: &GpuOptions,
    ) -> Self {
        let features = device.features();
        let mut limits = device.limits();
        if let Some(cap) = options.max_binding_bytes {
            limits.max_storage_buffer_binding_size =
                limits.max_storage_buffer_binding_size.min(cap);
            limits.max_buffer_size = limits.max_buffer_size.min(cap);
        }
        // wgpu panics on uncaptured errors by default; keep them as messages instead. Every
        // submission runs inside error scopes, so this only sees stray errors.
        let uncaptured = Arc::new(Mutex::new(Vec::new()));
        let sink = uncaptured.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            log::error!("uncaptured GPU error: {e}");
            if let Ok(mut v) = sink.lock() {
                v.push(e.to_string());
            }
        }));
        let native_f32_atomics = features.contains(wgpu::Features::SHADER_FLOAT32_ATOMIC)
            && !options.force_atomic_fallback;
        log::info!(
            "GPU adapter: {} ({:?}, {:?}); native f32 atomics: {}; timestamps: {}; max storage binding {} MiB; max uniform binding {} KiB; workgroup memory {} KiB; shader run-time checks: {}",
            adapter_info.name,
            adapter_info.device_type,
            adapter_info.backend,
            native_f32_atomics,
            features.contains(wgpu::Features::TIMESTAMP_QUERY),
            limits.max_storage_buffer_binding_size >> 20,
            limits.max_uniform_buffer_binding_size >> 10,
            limits.max_compute_workgroup_storage_size >> 10,
            if options.checked_shaders { "on" } else { "off" }
        );
        let uniform_align = limits.min_uniform_buffer_offset_alignment;
        let max_buffer = limits.max_buffer_size;
        Self {
            device,
            queue,
            adapter_info,
            limits,
            features,
            native_f32_atomics,
            checked_shaders: options.checked_shaders,
            mlp_kernels: options.mlp_kernels,
            uncaptured,
            kernels: Mutex::new(HashMap::new()),
            profiler: Mutex::new(None),
            module: Mutex::new(""),
            counters: Counters::default(),
            memory: Default::default(),
            uniforms: BlockRing::new(
                uniform_align,
                wgpu::BufferUsages::UNIFORM,
                "uniform ring",
                max_buffer,
            ),
            uploads: BlockRing::new(256, wgpu::BufferUsages::COPY_SRC, "upload ring", max_buffer),
            bind_groups: Default::default(),
            staging: Mutex::new(None),
            queued: Mutex::new(Vec::new()),
            last_submission: Mutex::new(None),
            memory_limit: options
                .memory_limit_bytes
                .map(|b| (b, "the memory limit asked for (--gpu-memory)")),
            batch_sample_cap: std::sync::atomic::AtomicU32::new(u32::MAX),
        }
    }

    pub fn adapter_name(&self) -> &str {
        &self.adapter_info.name
    }

    pub fn native_f32_atomics(&self) -> bool {
        self.native_f32_atomics
    }

    /// A hardware GPU rather than a CPU adapter such as llvmpipe: a discrete GPU, or one with
    /// subgroups of 32 or more lanes. Kernels written for GPUs are chosen where this holds.
    pub fn is_hardware_gpu(&self) -> bool {
        self.adapter_info.device_type == wgpu::DeviceType::DiscreteGpu
            || self.subgroup_min_size().is_some_and(|s| s >= 32)
    }

    /// The MLP kernels asked for the whole device ([`GpuOptions::mlp_kernels`]).
    pub fn mlp_kernels(&self) -> Option<crate::shared::MlpKernels> {
        self.mlp_kernels
    }

    /// Whether shaders are built with wgpu's run-time checks ([`GpuOptions::checked_shaders`]).
    pub fn checked_shaders(&self) -> bool {
        self.checked_shaders
    }

    /// The smallest subgroup the adapter may run, where WGSL subgroup operations are enabled.
    pub fn subgroup_min_size(&self) -> Option<u32> {
        self.features
            .contains(wgpu::Features::SUBGROUP)
            .then_some(self.adapter_info.subgroup_min_size)
    }

    pub fn has_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// Largest byte size one storage binding may have on this device.
    pub fn max_binding_bytes(&self) -> u64 {
        self.limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
    }

    /// Compiles (once per context) and returns the kernel described by `spec`.
    pub fn kernel(&self, spec: &KernelSpec) -> Result<Arc<ComputeKernel>> {
        let mut spec = spec.clone();
        if self.native_f32_atomics {
            spec.flags.push("NATIVE_F32_ATOMIC");
        }
        let key = spec.cache_key();
        if let Some(k) = self.kernels.lock().ok().and_then(|m| m.get(&key).cloned()) {
            return Ok(k);
        }
        let kernel = Arc::new(ComputeKernel::compile(self, &spec)?);
        if let Ok(mut m) = self.kernels.lock() {
            m.insert(key, kernel.clone());
        }
        Ok(kernel)
    }

    /// Runs `f` inside validation and out-of-memory error scopes and turns a captured error
    /// into [`NdvgError::Gpu`] naming `kernel` and `sizes`.
    pub fn scoped<T>(
        &self,
        kernel: &str,
        sizes: &dyn Fn() -> String,
        f: impl FnOnce() -> T,
    ) -> Result<T> {
        self.counters.scopes.fetch_add(2, Ordering::Relaxed);
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out = f();
        let v = pollster::block_on(validation.pop());
        let o = pollster::block_on(oom.pop());
        if let Some(e) = v.or(o) {
            return Err(NdvgError::Gpu {
                kernel: kernel.to_string(),
                sizes: sizes(),
                message: e.to_string(),
            });
        }
        if let Some(msg) = self.uncaptured.lock().ok().and_then(|mut v| v.pop()) {
            return Err(NdvgError::Gpu {
                kernel: kernel.to_string(),
                sizes: sizes(),
                message: msg,
            });
        }
        Ok(out)
    }

    /// Finishes an encoder (reporting validation errors against `label`) and queues it for
    /// the device. Queued work goes to the device in one submission at [`GpuContext::flush`],
    /// before any wait or tensor write, so a step that records in several encoders is still
    /// one submit.
    pub fn submit(&self, label: &str, encoder: wgpu::CommandEncoder) -> Result<()> {
        let buffer = self.scoped(label, &|| String::from("recording"), || encoder.finish())?;
        self.queued
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(buffer);
        Ok(())
    }

    /// Submits the queued work, after the parameter blocks its dispatches read.
    pub fn flush(&self) -> Result<()> {
        let mut queued = self.queued.lock().unwrap_or_else(|e| e.into_inner());
        if queued.is_empty() {
            return Ok(());
        }
        Counters::add(&self.counters.submits);
        let buffers: Vec<wgpu::CommandBuffer> = queued.drain(..).collect();
        drop(queued);
        let n = buffers.len();
        self.scoped("queued work", &|| format!("{n} command buffers"), || {
            self.uniforms.flush(&self.queue);
            self.uploads.flush(&self.queue);
            let index = self.queue.submit(buffers);
            *self
                .last_submission
                .lock()
                .unwrap_or_else(|e| e.into_inner()) = Some(index);
        })
    }

    /// The index of the last submission made by [`Self::flush`].
    pub(crate) fn last_submission(&self) -> Option<wgpu::SubmissionIndex> {
        self.last_submission
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// Blocks until submission `index` has finished and its callbacks have run: a wait for
    /// old work, counted apart from [`Self::wait`]'s (see [`HostCounts::in_flight_waits`]).
    pub(crate) fn wait_for_submission(&self, index: wgpu::SubmissionIndex) -> Result<()> {
        Counters::add(&self.counters.in_flight_waits);
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(index),
                timeout: None,
            })
            .map(|_| ())
            .map_err(|e| NdvgError::Gpu {
                kernel: "poll".into(),
                sizes: String::new(),
                message: e.to_string(),
            })
    }

    /// A parameter block holding `bytes` in the uniform ring, bound at a dynamic offset by the
    /// kernels whose shaders declare it as a uniform struct.
    pub fn uniform_block(&self, bytes: &[u8]) -> UniformSlice {
        self.uniforms.push(&self.device, bytes, || {
            Counters::add(&self.counters.buffers);
            self.bind_groups.evict_ring();
        })
    }

    /// `bytes` staged in the upload ring, for an encoder to copy from.
    pub(crate) fn upload_block(&self, bytes: &[u8]) -> UniformSlice {
        self.uploads.push(&self.device, bytes, || {
            Counters::add(&self.counters.buffers)
        })
    }

    pub fn encoder(&self, label: &str) -> wgpu::CommandEncoder {
        self.device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) })
    }

    /// Submits the queued work and blocks until all of it has finished.
    pub fn wait(&self) -> Result<()> {
        self.flush()?;
        Counters::add(&self.counters.waits);
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| NdvgError::Gpu {
                kernel: "poll".into(),
                sizes: String::new(),
                message: e.to_string(),
            })
    }

    /// The most device memory a run may use, and where that figure comes from; `None` where
    /// neither the backend nor the options say.
    pub fn memory_limit(&self) -> Option<(u64, &'static str)> {
        self.memory_limit
    }

    /// The most samples one batch may hold for memory's sake (`u32::MAX`: no cap).
    pub fn batch_sample_cap(&self) -> u32 {
        self.batch_sample_cap.load(Ordering::Relaxed)
    }

    /// Caps the samples of one batch (work beyond it is split into more parts), so that a
    /// run's batch buffers fit the device's memory.
    pub fn cap_batch_samples(&self, samples: u32) {
        self.batch_sample_cap
            .store(samples.max(1), Ordering::Relaxed);
    }

    /// (live, peak) bytes of the tensors this context created: the peak is the most device
    /// memory the run's own data took at once.
    pub fn tensor_bytes(&self) -> (u64, u64) {
        (
            self.memory.live.load(Ordering::Relaxed),
            self.memory.peak.load(Ordering::Relaxed),
        )
    }

    /// Bind groups held for reuse (each binds only live tensors).
    pub fn cached_bind_groups(&self) -> usize {
        self.bind_groups.len()
    }

    /// The host's requests to the device so far (subtract two readings for a span).
    pub fn host_counts(&self) -> HostCounts {
        let c = &self.counters;
        let r = |a: &AtomicU64| a.load(Ordering::Relaxed);
        HostCounts {
            buffers_created: r(&c.buffers),
            bind_groups_created: r(&c.bind_groups),
            submits: r(&c.submits),
            blocking_waits: r(&c.waits),
            in_flight_waits: r(&c.in_flight_waits),
            dispatches: r(&c.dispatches),
            error_scopes: r(&c.scopes),
        }
    }

    /// Starts recording per-kernel GPU timestamps for every dispatch (if the adapter has
    /// timestamp queries; otherwise this is a no-op and [`Self::end_profiling`] returns nothing).
    pub fn begin_profiling(&self, max_dispatches: u32) {
        if !self.has_timestamps() {
            log::warn!(
                "adapter '{}' has no timestamp queries: per-kernel times unavailable",
                self.adapter_info.name
            );
            return;
        }
        if let Ok(mut p) = self.profiler.lock() {
            *p = Some(Profiler::new(self, max_dispatches));
        }
    }

    /// Stops profiling and returns the GPU time of every recorded dispatch, in order.
    pub fn end_profiling(&self) -> Result<Vec<KernelTiming>> {
        let profiler = self.profiler.lock().ok().and_then(|mut p| p.take());
        match profiler {
            Some(p) => p.finish(self),
            None => Ok(Vec::new()),
        }
    }

    /// Timestamp writes for the next dispatch named `name`, if profiling.
    pub(crate) fn with_timestamps<T>(
        &self,
        name: &str,
        f: impl FnOnce(Option<wgpu::ComputePassTimestampWrites<'_>>) -> T,
    ) -> T {
        let module = self.module.lock().map(|m| *m).unwrap_or("");
        let guard = self.profiler.lock().ok();
        match guard.as_ref().and_then(|g| g.as_ref()) {
            Some(p) => f(p.next_writes(name, module)),
            None => f(None),
        }
    }

    /// Runs `f` with its dispatches attributed to `module` (a part of the model, such as
    /// "deformation MLP"), in the profiler's timings; the previous module is restored after.
    pub fn in_module<T>(&self, module: &'static str, f: impl FnOnce() -> T) -> T {
        let previous = self
            .module
            .lock()
            .map(|mut m| std::mem::replace(&mut *m, module))
            .unwrap_or("");
        let out = f();
        if let Ok(mut m) = self.module.lock() {
            *m = previous;
        }
        out
    }
}
