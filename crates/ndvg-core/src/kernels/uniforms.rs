//! The uniform structs of every shader, one module per `shaders/<name>.wgsl`, generated at
//! build time from the WGSL by `build.rs`: the struct a kernel wrapper uploads is the one its
//! shader declares, member for member, with `_gapN` bytes where WGSL pads. Build one with
//! its named members and `..bytemuck::Zeroable::zeroed()` for the padding.
//!
//! [`layouts`] lists every generated struct as Rust lays it out; `tests/kernels/contract.rs`
//! reflects the shaders with naga and checks each against it, and that every uniform a
//! shader declares is here.

/// One generated uniform struct as Rust lays it out.
#[derive(Clone, Debug)]
pub struct UniformLayout {
    /// The shader declaring it (`shaders/<shader>.wgsl`).
    pub shader: &'static str,
    /// The struct's name in WGSL (and in module `shader` here).
    pub wgsl_struct: &'static str,
    /// Bytes of the Rust struct.
    pub size: usize,
    /// (member, byte offset) of every member, in order (gaps not included).
    pub fields: Vec<(&'static str, usize)>,
}

include!(concat!(env!("OUT_DIR"), "/uniforms.rs"));
