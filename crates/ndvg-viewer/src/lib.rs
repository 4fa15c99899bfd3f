//! ndvg-viewer: a trained NDVG scene in a window, at any moment and from any viewpoint.
//!
//! - [`state`]: what is shown (time and playback, camera, channel) and the render request it
//!   makes; no egui, so tests drive it.
//! - [`orbit`]: the free camera.
//! - [`worker`]: the render thread that owns the model and the library's `Renderer`.
//! - [`run`]: following a training run's folder (newest checkpoint, log curves).
//! - [`browser`]: the in-window file browser for opening checkpoints and runs.
//! - [`app`]: the eframe interface over them.

pub mod app;
pub mod browser;
pub mod orbit;
pub mod run;
pub mod state;
pub mod worker;

pub use app::{Startup, ViewerApp};
pub use state::{RenderRequest, ViewerState};
pub use worker::{OpenRequest, RenderWorker, WorkerEvent};
