//! `ndvg-train`: the command-line front end of NDVG.

mod bench;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "ndvg-train", version, about = "Neural Deformable Voxel Grids on any Vulkan, Metal or DX12 GPU")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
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
}

fn main() -> Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    match Cli::parse().command {
        Command::Bench { what: BenchWhat::Kernels(args) } => bench::run_kernels(&args),
    }
}
