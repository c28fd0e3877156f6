//! `e2plan`: the command-line program. A thin shell over the library crates: it parses
//! flags, shows progress, prints text or JSON, and turns every error into one clear line.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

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

/// Writes to standard output; exits 0 on a broken pipe.
pub fn emit(args: std::fmt::Arguments) {
    use std::io::Write;
    if let Err(e) = std::io::stdout().lock().write_fmt(args)
        && e.kind() == std::io::ErrorKind::BrokenPipe
    {
        std::process::exit(0);
    }
}

#[cfg(not(target_env = "msvc"))]
#[global_allocator]
static ALLOCATOR: ReusingAllocator = ReusingAllocator;

/// jemalloc, except that zeroed allocations are zeroed by `memset`. jemalloc zeroes a recycled
/// large block by handing its pages back to the OS (`MADV_DONTNEED`), so every `zeros` tensor
/// of a training step page-faults through fresh memory; a `memset` of the already-mapped pages
/// is several times cheaper.
#[cfg(not(target_env = "msvc"))]
struct ReusingAllocator;

#[cfg(not(target_env = "msvc"))]
unsafe impl std::alloc::GlobalAlloc for ReusingAllocator {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        // SAFETY: forwarded unchanged; the caller upholds `GlobalAlloc::alloc`'s contract.
        unsafe { tikv_jemallocator::Jemalloc.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        // SAFETY: as `alloc`; a non-null result points to `layout.size()` writable bytes.
        unsafe {
            let p = tikv_jemallocator::Jemalloc.alloc(layout);
            if !p.is_null() {
                std::ptr::write_bytes(p, 0, layout.size());
            }
            p
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        // SAFETY: `ptr` came from this allocator, i.e. from jemalloc, with this layout.
        unsafe { tikv_jemallocator::Jemalloc.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, size: usize) -> *mut u8 {
        // SAFETY: as `dealloc`; the caller upholds `GlobalAlloc::realloc`'s contract.
        unsafe { tikv_jemallocator::Jemalloc.realloc(ptr, layout, size) }
    }
}

/// jemalloc's options: serve the large (≈ 50 MB) training activations from the normal arenas
/// and keep freed pages mapped for the next step. jemalloc's defaults hand allocations over
/// 8 MB to an arena that returns them to the OS at once, so every step page-faults through
/// gigabytes of fresh memory (measured: 3–4× slower element-wise ops).
#[cfg(not(target_env = "msvc"))]
#[allow(non_upper_case_globals)]
#[unsafe(export_name = "_rjem_malloc_conf")]
pub static malloc_conf: &[u8; 57] = b"oversize_threshold:0,dirty_decay_ms:-1,muzzy_decay_ms:-1\0";

mod bench;
mod check;
mod demo;
mod generate;
mod inspect;
mod render;
mod train;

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
    ExportGraph(Pick),
    /// Draw one maze or graph with obstacles, goal and the expert's action arrows.
    Render(render::RenderArgs),
    /// Train a planner by imitation of the expert (checkpoints, metrics.csv, curves.png).
    Train(train::TrainArgs),
    /// Score trained runs with the rollout metric (mean ± std over several runs).
    Eval(train::EvalArgs),
    /// Run a trained planner on a JSON graph: actions and values per node.
    Plan(train::PlanArgs),
    /// Generate small datasets of every kind, score the expert, and draw and export examples.
    Demo(demo::DemoArgs),
    /// Time training steps and inference per model (medians), and MP-VIN's fast message
    /// passing against its per-edge reference.
    Bench(bench::BenchArgs),
    /// Check a planner's equivariance: every group element (and translations for R²
    /// variants) applied to the input graph, compared with the transformed output.
    CheckEquivariance(check::CheckArgs),
}

#[derive(Subcommand)]
enum Import {
    /// A GPPN maze file (9 or 12 positional arrays, `np.savez` layout).
    Gppn(generate::GppnArgs),
}

/// Selects one graph of a dataset.
#[derive(Args)]
struct Pick {
    /// The dataset file.
    file: PathBuf,
    /// train, val or test.
    #[arg(long, default_value = "test")]
    split: String,
    /// Index of the graph within the split.
    #[arg(long, default_value_t = 0)]
    index: usize,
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

fn export_graph(pick: &Pick) -> CliResult {
    let picked = inspect::pick(pick)?;
    let json = e2plan_worlds::GraphJson::from_sample(picked.sample());
    say!("{}", serde_json::to_string(&json)?);
    Ok(())
}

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
            let text = e.to_string();
            let line = text.lines().next().unwrap_or("invalid arguments");
            eprintln!("{} (see e2plan --help)", line.trim_end());
            return ExitCode::from(2);
        }
    };
    let result = match &cli.command {
        Command::Generate(world) => generate::run(world),
        Command::Import(Import::Gppn(args)) => generate::import_gppn(args),
        Command::Inspect(args) => inspect::run(args),
        Command::ExportGraph(pick) => export_graph(pick),
        Command::Render(args) => render::run(args),
        Command::Train(args) => train::run(args),
        Command::Eval(args) => train::eval(args),
        Command::Plan(args) => train::plan(args),
        Command::Demo(args) => demo::run(args),
        Command::Bench(args) => bench::run(args),
        Command::CheckEquivariance(args) => check::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(CliError(msg)) => {
            eprintln!("error: {msg}");
            ExitCode::FAILURE
        }
    }
}
