//! The GPU runtime: adapter selection, device, buffers, kernel compilation and dispatch,
//! error capture and timestamp profiling.

mod bindings;
mod context;
mod counters;
mod kernel;
mod late_read;
mod profiler;
mod rows;
mod shader;
mod tensor;

pub use bindings::{Bind, UniformField, UniformSlice};
pub use context::{GpuContext, GpuOptions};
pub use counters::HostCounts;
pub use kernel::{groups_1d, reflect_bindings, ComputeKernel, KernelSpec};
pub use late_read::LateRead;
pub use profiler::KernelTiming;
pub use rows::{patch_count, DeviceRows, Rows};
pub use shader::{compose_shader, shader_source};
pub(crate) use tensor::uniform;
pub use tensor::GpuTensor;
