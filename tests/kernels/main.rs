//! GPU kernels against their f64 references and finite differences, on one shared device.

mod adam;
mod background_points;
mod bindings;
mod checked;
mod composite;
mod contract;
mod counts;
mod encoding;
mod errors;
mod export;
mod grid_ops;
mod grid_sample;
mod losses;
mod mlp;
mod model;
mod profiler;
mod rays;
mod render;
mod scan;
mod stability;
mod total_variation;
