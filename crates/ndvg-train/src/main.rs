//! `ndvg-train`: the command-line front end of NDVG.

mod bench;
mod bench_step;
mod bench_train;
mod eval;
mod export;
mod inspect;
mod plots;
mod profile;
mod sweep;
mod synth;
mod train;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "ndvg-train",
    version,
    about = "Neural Deformable Voxel Grids on any Vulkan, Metal or DX12 GPU"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Build shaders with wgpu's run-time checks (index clamping, loop bounding, division
    /// guards): slower, for debugging a kernel.
    #[arg(long, global = true)]
    checked_shaders: bool,
    /// The most device memory (MiB) a run may take, below what the device has (a shared GPU):
    /// a run that needs more is refused before it starts.
    #[arg(long, global = true, value_name = "MIB")]
    gpu_memory: Option<u64>,
    /// The MLP kernels to run instead of the adapter's choice: `tiled` (written for GPUs),
    /// `subgroups` (written for llvmpipe), `portable` (any adapter).
    #[arg(long, global = true, value_enum)]
    mlp_kernels: Option<ndvg_core::kernels::MlpKernels>,
}

#[derive(Subcommand)]
enum Command {
    /// Train NDVG on a scene: coarse stage, fine stage, then evaluation on a split.
    Train(train::TrainArgs),
    /// Render a split from a checkpoint and score it (PSNR, SSIM) into OUT/metrics.json.
    Eval(eval::EvalArgs),
    /// Render a checkpoint along a camera path: RGB PNGs, depth EXRs, disparity PNGs.
    Render(eval::RenderArgs),
    /// The scene at one time as a coloured mesh (PLY, marching cubes) and its density volume (.npy).
    Export(export::ExportArgs),
    /// Train one run per setting and report test PSNR against training time (the Pareto
    /// front and the cheapest setting within 0.5 dB of the best) in sweep.csv and sweep.json.
    Sweep(sweep::SweepArgs),
    /// Write a procedural scene in the D-NeRF format (static, moving, large motion, specular, appearing).
    Synth(synth::SynthArgs),
    /// Summarise a D-NeRF scene folder (exits non-zero with the loader's error on bad data).
    Inspect(inspect::InspectArgs),
    /// Measure the GPU kernels at NDVG's real sizes.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
}

#[derive(Subcommand)]
enum BenchWhat {
    /// Time every kernel (GPU timestamps where the adapter has them) and report throughput.
    Kernels(bench::KernelBenchArgs),
    /// Time one training step of each stage per module of the model (GPU timestamps).
    Train(bench_train::TrainBenchArgs),
}

fn main() -> std::process::ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if e.downcast_ref::<train::Interrupted>().is_some() => {
            eprintln!("{e}");
            std::process::ExitCode::from(130)
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    let gpu = ndvg_core::gpu::GpuOptions {
        checked_shaders: cli.checked_shaders,
        memory_limit_bytes: cli.gpu_memory.map(|m| m << 20),
        mlp_kernels: cli.mlp_kernels,
        ..Default::default()
    };
    match cli.command {
        Command::Train(args) => train::run(&args, &gpu),
        Command::Eval(args) => eval::run_eval(&args, &gpu),
        Command::Render(args) => eval::run_render(&args, &gpu),
        Command::Export(args) => export::run(&args, &gpu),
        Command::Synth(args) => synth::run(&args),
        Command::Sweep(args) => sweep::run(&args),
        Command::Inspect(args) => inspect::run(&args, &gpu),
        Command::Bench {
            what: BenchWhat::Kernels(args),
        } => bench::run_kernels(&args, &gpu),
        Command::Bench {
            what: BenchWhat::Train(args),
        } => bench_train::run(&args, &gpu),
    }
}
