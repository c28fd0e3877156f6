//! `e2plan`: the command-line program. A thin shell over the library crates: `main` parses
//! the flags and dispatches to one file per command under `commands/`; every error becomes
//! one clear line and a non-zero exit.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// `println!` for command output: a closed pipe (`e2plan inspect F | head`) ends the program
/// quietly instead of panicking.
macro_rules! say {
    () => { $crate::emit(format_args!("\n")) };
    ($($t:tt)*) => { $crate::emit(format_args!("{}\n", format_args!($($t)*))) };
}

/// `print!` counterpart of [`say!`].
macro_rules! say_raw {
    ($($t:tt)*) => { $crate::emit(format_args!($($t)*)) };
}

mod alloc;
mod charts;
mod commands;
mod files;
mod plot;

use commands::{
    bench, check, demo, eval, export_graph, generate, import, inspect, plan, render, repro, train,
};

/// Writes to standard output; exits 0 on a broken pipe.
pub fn emit(args: std::fmt::Arguments) {
    use std::io::Write;
    if let Err(e) = std::io::stdout().lock().write_fmt(args)
        && e.kind() == std::io::ErrorKind::BrokenPipe
    {
        std::process::exit(0);
    }
}

/// Learned, symmetry-aware path planning on geometric graphs (MP-VIN and baselines).
#[derive(Parser)]
#[command(name = "e2plan", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate a dataset (Grid World mazes or Graph World kNN graphs) with expert labels.
    #[command(subcommand)]
    Generate(generate::World),
    /// Import a legacy dataset into e2plan's format.
    #[command(subcommand)]
    Import(Import),
    /// Print counts, shapes, metadata, reachability and the expert's own rollout success.
    Inspect(inspect::InspectArgs),
    /// Print one graph of a dataset as JSON (positions, edges, goal, obstacles, labels).
    ExportGraph(files::Pick),
    /// Draw one maze or graph with obstacles, goal and the expert's action arrows.
    Render(render::RenderArgs),
    /// Train a planner by imitation of the expert (checkpoints, metrics.csv, curves.png).
    Train(train::TrainArgs),
    /// Score trained runs with the rollout metric (mean ± std over several runs).
    Eval(eval::EvalArgs),
    /// Run a trained planner on a JSON graph: actions and values per node.
    Plan(plan::PlanArgs),
    /// The main job, in a few minutes: datasets, the expert's ceiling, and a symmetric
    /// planner trained beside the baselines, with a picture of what it learned.
    Demo(demo::DemoArgs),
    /// Time training steps and inference per model (medians), and MP-VIN's fast message
    /// passing against its per-edge reference.
    Bench(bench::BenchArgs),
    /// Check a planner's equivariance: every group element (and translations for R²
    /// variants) applied to the input graph, compared with the transformed output.
    CheckEquivariance(check::CheckArgs),
    /// Reproduce an experiment of the paper from one command: datasets, every run, the
    /// table beside the paper's numbers and the learning curves (resumable).
    Repro(repro::ReproArgs),
    /// One run of `e2plan repro` (started by it).
    #[command(hide = true)]
    ReproJob {
        /// The job file `e2plan repro` wrote.
        job: std::path::PathBuf,
    },
}

#[derive(Subcommand)]
enum Import {
    /// A GPPN maze file (9 or 12 positional arrays, `np.savez` layout).
    Gppn(import::GppnArgs),
}

/// An error for the user: one line, already saying what was expected and found.
pub struct CliError(String);

impl<E: std::fmt::Display> From<E> for CliError {
    fn from(e: E) -> Self {
        CliError(e.to_string())
    }
}

/// The result of a command.
pub type CliResult<T = ()> = Result<T, CliError>;

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            use clap::error::ErrorKind::*;
            if matches!(
                e.kind(),
                DisplayHelp | DisplayVersion | DisplayHelpOnMissingArgumentOrSubcommand
            ) {
                let _ = e.print();
                return if e.kind() == DisplayHelpOnMissingArgumentOrSubcommand {
                    ExitCode::from(2)
                } else {
                    ExitCode::SUCCESS
                };
            }
            // One line: clap's first, and for a missing argument the names it lists below.
            let text = e.to_string();
            let mut line = text
                .lines()
                .next()
                .unwrap_or("invalid arguments")
                .trim_end()
                .to_owned();
            if e.kind() == MissingRequiredArgument {
                let missing: Vec<&str> = text
                    .lines()
                    .skip(1)
                    .map(str::trim)
                    .take_while(|l| !l.is_empty())
                    .collect();
                line = format!("{line} {}", missing.join(", "));
            }
            eprintln!("{line} (see e2plan --help)");
            return ExitCode::from(2);
        }
    };
    // The kernels' splits run on this thread rather than being handed over (same bits).
    e2plan_planners::use_this_thread_in_pool();
    let result = match &cli.command {
        Command::Generate(world) => generate::run(world),
        Command::Import(Import::Gppn(args)) => import::run(args),
        Command::Inspect(args) => inspect::run(args),
        Command::ExportGraph(pick) => export_graph::run(pick),
        Command::Render(args) => render::run(args),
        Command::Train(args) => train::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Plan(args) => plan::run(args),
        Command::Demo(args) => demo::run(args),
        Command::Bench(args) => bench::run(args),
        Command::CheckEquivariance(args) => check::run(args),
        Command::Repro(args) => repro::run(args),
        Command::ReproJob { job } => repro::run_job(job),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(CliError(msg)) => {
            eprintln!("error: {msg}");
            ExitCode::FAILURE
        }
    }
}
