//! The Rust side of the Rust<->WGSL contract: every uniform struct a kernel wrapper uploads,
//! with its size and field offsets as Rust lays them out, and the WGSL struct it must match.
//! `tests/kernels/contract.rs` reflects each shader's struct with naga and compares, so a
//! field added on one side only fails a test instead of reading garbage on the GPU.

/// One uniform struct as the Rust side writes it.
#[derive(Clone, Debug)]
pub struct UniformLayout {
    /// The shader family (`shaders/<shader>.wgsl`, or a file it imports) declaring it.
    pub shader: &'static str,
    /// The struct's name in WGSL.
    pub wgsl_struct: &'static str,
    /// Bytes of the Rust struct.
    pub size: usize,
    /// (field, byte offset) of every field that is not padding, in order.
    pub fields: Vec<(&'static str, usize)>,
}

/// A [`UniformLayout`] of a `#[repr(C)]` struct, listing its non-padding fields.
macro_rules! uniform_layout {
    ($shader:literal, $wgsl:literal, $ty:ty { $($field:ident),* $(,)? }) => {
        $crate::gpu::contract::UniformLayout {
            shader: $shader,
            wgsl_struct: $wgsl,
            size: std::mem::size_of::<$ty>(),
            fields: vec![$((stringify!($field), std::mem::offset_of!($ty, $field))),*],
        }
    };
}
pub(crate) use uniform_layout;
