//! NDVG core library: the GPU context, the WGSL kernel library with its CPU reference
//! twins, and (in later modules) the model, renderer and dataset.
//!
//! Every kernel in `shaders/<family>.wgsl` has a typed wrapper in [`kernels`] and a plain-Rust
//! twin in [`reference`] that the tests compare against.

pub mod checkpoint;
pub mod data;
pub mod error;
pub mod export;
pub mod gpu;
pub mod kernels;
pub mod metrics;
pub mod model;
pub mod reference;
pub mod render;
pub mod shared;
pub mod train;

pub use error::{NdvgError, Result};
pub(crate) use gpu::uniform as gpu_uniform;
pub use gpu::{GpuContext, GpuTensor};
