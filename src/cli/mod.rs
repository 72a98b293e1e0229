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
    #[command(
        after_help = convert::CONVERT_EXAMPLES,
        override_usage = "stereoflow convert [OPTIONS] --config <NAME> <CHECKPOINT>... <OUT>"
    )]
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
        Command::Info(a) => info::run(a),
    }
}

/// Entry point of the binary: one-line errors and a non-zero exit.
pub fn main() -> std::process::ExitCode {
    // A user error is one line: candle appends a captured backtrace to its errors' text
    // whenever RUST_BACKTRACE is set. Library backtraces stay off unless asked for by
    // their own variable; a panic (a bug) still prints its backtrace under RUST_BACKTRACE.
    if std::env::var_os("RUST_LIB_BACKTRACE").is_none() {
        std::env::set_var("RUST_LIB_BACKTRACE", "0");
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    /// Every example line of every command's help reaches the terminal as written, at 80 and
    /// at 200 columns: a command copied from `--help` runs as shown.
    #[test]
    fn help_examples_are_never_wrapped() {
        let examples = [
            ("infer", infer::INFER_EXAMPLES),
            ("eval", eval::EVAL_EXAMPLES),
            ("convert", convert::CONVERT_EXAMPLES),
            ("info", info::INFO_EXAMPLES),
        ];
        for width in [80, 200] {
            let mut cli = Cli::command().term_width(width);
            for (name, text) in examples {
                let help = cli
                    .find_subcommand_mut(name)
                    .unwrap()
                    .render_long_help()
                    .to_string();
                let shown: Vec<&str> = help.lines().map(str::trim_end).collect();
                let lines = text.lines().skip(1).take_while(|l| !l.is_empty());
                for line in lines {
                    assert!(line.len() <= 79, "{name}: longer than 79 columns: {line}");
                    assert!(
                        shown.contains(&line),
                        "{name} at {width} columns: {line:?} is wrapped"
                    );
                }
            }
        }
    }
}
