//! Scenes: the D-NeRF synthetic format, Nerfies/HyperNeRF captures, nerfstudio folders
//! (told apart by their files in [`load_scene`]), cameras, lens
//! distortion and the ray geometry shared by the CPU references and the GPU ray kernels.

pub mod camera;
pub mod camera_path;
pub mod dnerf;
mod error;
mod image_io;
pub mod lens;
pub mod nerfies;
pub mod nerfstudio;
pub mod npy;
pub mod ply;
mod scene;
pub mod synth;

pub use camera::{Aabb, Camera, Lens};
pub use dnerf::load_dnerf;
pub use error::DataError;
pub use lens::Distortion;
pub use scene::{
    load_scene, Frame, LoadOptions, Scene, SceneFormat, Split, SplitKind, OPAQUE_BACKGROUND,
};
