//! Scenes: the D-NeRF synthetic format, Nerfies/HyperNeRF captures, cameras, lens
//! distortion and the ray geometry shared by the CPU references and the GPU ray kernels.

pub mod camera;
pub mod dnerf;
mod error;
mod image_io;
pub mod lens;
pub mod nerfies;
pub mod synth;

pub use camera::{Aabb, Camera};
pub use dnerf::{load_dnerf, DataError, Frame, LoadOptions, Scene, Split, SplitKind};
pub use lens::Distortion;
