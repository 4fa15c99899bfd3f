//! Typed errors of the library. Binaries wrap these in `anyhow`.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum NdvgError {
    #[error("no GPU adapter found{hint}")]
    NoAdapter { hint: String },

    #[error("could not open a device on adapter '{adapter}': {source}")]
    RequestDevice {
        adapter: String,
        #[source]
        source: wgpu::RequestDeviceError,
    },

    /// A wgpu validation or out-of-memory error, attributed to the kernel that caused it.
    #[error("GPU error in kernel '{kernel}' ({sizes}): {message}")]
    Gpu {
        kernel: String,
        sizes: String,
        message: String,
    },

    #[error("reading back buffer '{label}' failed: {message}")]
    Readback { label: String, message: String },

    #[error("invalid argument to '{kernel}': {message}")]
    InvalidArgument { kernel: String, message: String },

    #[error("shader '{file}': {message}")]
    Shader { file: String, message: String },

    /// A checkpoint that could not be read or written: a `checkpoint::CheckpointError`
    /// (boxed, as this type sits below the modules whose errors it carries).
    #[error("{0}")]
    Checkpoint(Box<dyn std::error::Error + Send + Sync>),

    /// A configuration value that was refused: a `train::ConfigError`.
    #[error("{0}")]
    Config(Box<dyn std::error::Error + Send + Sync>),

    #[error("{}: {message}", path.display())]
    Io {
        path: std::path::PathBuf,
        message: String,
    },

    /// A logged loss stayed non-finite after the stage went back to its last good state with
    /// lower learning rates, as many times as it may.
    #[error("the {stage} stage diverged at iteration {iteration}: loss {loss} again after going back to the last good state with the learning rates halved {incidents} times; that state is in {}", checkpoint.display())]
    Diverged {
        stage: String,
        iteration: u32,
        loss: f64,
        incidents: u32,
        checkpoint: std::path::PathBuf,
    },

    /// Steps kept producing non-finite gradients after the learning rates were lowered.
    #[error("the {stage} stage stopped at iteration {iteration}: its gradients held NaN or infinite values in {groups} again after the learning rates were halved {incidents} times; the last good state is in {}", checkpoint.display())]
    NonFinite {
        stage: String,
        iteration: u32,
        groups: String,
        incidents: u32,
        checkpoint: std::path::PathBuf,
    },

    /// The run would need more device memory than the device has (or than was allowed).
    #[error("this run needs about {needed_mib} MiB of device memory ({parameters_mib} MiB of parameters with their gradients and Adam moments, {batches_mib} MiB of batch buffers), and {limit_source} is {limit_mib} MiB; lower the voxel budgets or --rays")]
    TooLargeForDevice {
        needed_mib: u64,
        parameters_mib: u64,
        batches_mib: u64,
        limit_mib: u64,
        limit_source: String,
    },

    /// Training finished and was saved, but scoring it failed.
    #[error("training finished and is saved in {}, but its evaluation failed: {source}", checkpoint.display())]
    EvaluationFailed {
        checkpoint: std::path::PathBuf,
        #[source]
        source: Box<NdvgError>,
    },
}

impl NdvgError {
    pub fn invalid(kernel: &str, message: impl Into<String>) -> Self {
        NdvgError::InvalidArgument {
            kernel: kernel.to_string(),
            message: message.into(),
        }
    }
}

pub type Result<T, E = NdvgError> = std::result::Result<T, E>;
