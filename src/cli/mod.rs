//! The `stereoflow` command line.
//!
//! One module per command holds its clap options and turns them into the command's job;
//! the commands themselves (`crate::infer`, `crate::eval`, ...) never see a string option.

mod convert;
mod dataset;
mod engine;
mod eval;
mod infer;
mod info;
pub mod reference;
mod values;

pub use convert::ConvertArgs;
pub use dataset::DatasetArgs;
pub use engine::EngineArgs;
pub use eval::EvalArgs;
pub use infer::InferArgs;
pub use info::InfoArgs;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "stereoflow",
    version,
    about = "StereoFlow stereo matching and benchmark evaluation",
    after_help = "Examples:\n  stereoflow infer left.png right.png            # built-in model, writes left.pfm and left.exr\n  stereoflow eval --dataset kitti2015 --root data/kitti2015 --pred-dir out/kitti --json kitti.json\n  stereoflow info data/middlebury\n\nRun `stereoflow <command> --help` for each command's options and examples."
)]
pub struct Cli {
    /// Worker threads (default: all cores).
    #[arg(long, global = true, value_name = "N")]
    pub threads: Option<usize>,
    /// No progress bars or informational messages (errors are still printed).
    #[arg(long, short, global = true)]
    pub quiet: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Estimate disparity for a pair, a folder, a list or a benchmark.
    #[command(after_help = infer::INFER_EXAMPLES)]
    Infer(InferArgs),
    /// Score stored predictions against a benchmark's ground truth.
    #[command(after_help = eval::EVAL_EXAMPLES)]
    Eval(EvalArgs),
    /// Convert a PyTorch checkpoint to a checked safetensors weights file.
    #[command(after_help = convert::CONVERT_EXAMPLES)]
    Convert(ConvertArgs),
    /// Show what a weights file, disparity map, image or dataset folder holds.
    #[command(after_help = info::INFO_EXAMPLES)]
    Info(InfoArgs),
}

pub fn run(cli: Cli) -> Result<()> {
    crate::kernels::keep_candle_on_the_pool();
    let mut pool = rayon::ThreadPoolBuilder::new().stack_size(WORKER_STACK_BYTES);
    if let Some(asked) = cli.threads {
        if asked == 0 {
            bail!("--threads must be at least 1");
        }
        // More threads than cores only trade the cores among them (at 1000 threads a
        // 0.2 s pair takes 45 s), and each thread reserves a stack.
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let n = asked.min(cores);
        if n < asked && !cli.quiet {
            eprintln!("warning: --threads {asked}: this machine has {cores} cores; using {cores}");
        }
        // Candle's matmul reads RAYON_NUM_THREADS; the rest uses the global pool.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        pool = pool.num_threads(n);
    }
    // Without --threads an already started pool (a second run in one process) is kept.
    if let Err(e) = pool.build_global() {
        if cli.threads.is_some() {
            return Err(e).context("cannot start the thread pool");
        }
    }
    // The command itself runs on a worker of the pool, so each kernel's parallel loop is
    // split from inside the pool rather than handed over by the main thread, which would
    // sleep and be woken once per loop (thousands per pair; with one thread the two
    // threads then traded the CPU and its caches at every op).
    rayon::scope(|_| dispatch(&cli))
}

/// A pool worker's stack: the main thread's usual 8 MiB, as the commands run there.
const WORKER_STACK_BYTES: usize = 8 << 20;

fn dispatch(cli: &Cli) -> Result<()> {
    match &cli.command {
        Command::Eval(a) => eval::run(a, cli.quiet),
        Command::Infer(a) => infer::run(a, cli.quiet),
        Command::Convert(a) => convert::run(a, cli.quiet),
        Command::Info(a) => crate::io::stdout::print(&crate::info::describe(
            &a.path,
            a.data.dataset,
            &a.data.spec(),
        )?),
    }
}

/// Entry point of the binary: one-line errors and a non-zero exit.
pub fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    crate::interrupt::install();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
