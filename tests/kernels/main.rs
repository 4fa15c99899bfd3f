//! GPU kernels against their f64 references and finite differences, on one shared device.

mod adam;
mod encoding;
mod errors;
mod grid_ops;
mod grid_sample;
mod composite;
mod rays;
mod mlp;
mod model;
mod profiler;
mod render;
mod scan;
mod total_variation;
