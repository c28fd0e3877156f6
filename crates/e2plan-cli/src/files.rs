//! What the commands read and where they write: one graph picked from a dataset or a JSON
//! file, and the check of an output path before any work is done.

use std::path::{Path, PathBuf};

use clap::Args;
use e2plan_worlds::{Dataset, GraphJson, Sample, SplitName, WorldKind};

use crate::{CliError, CliResult};

/// Selects one graph of a dataset.
#[derive(Args)]
pub struct Pick {
    /// The dataset file.
    pub file: PathBuf,
    /// train, val or test.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Index of the graph within the split.
    #[arg(long, default_value_t = 0)]
    pub index: usize,
}

/// One graph chosen from a dataset file, or the graph of a JSON graph file.
pub struct Picked {
    /// The graph with its expert values and moves.
    pub sample: Sample,
    /// How to draw it.
    pub world: WorldKind,
    /// Maze side, for Grid World.
    pub grid_size: Option<usize>,
}

impl Picked {
    /// The chosen sample.
    pub fn sample(&self) -> &Sample {
        &self.sample
    }
}

/// Whether a path names a JSON graph rather than a dataset.
pub fn is_json(path: &std::path::Path) -> bool {
    path.extension().and_then(|e| e.to_str()) == Some("json")
}

/// Loads one graph: `--split`/`--index` of a dataset, or a JSON graph file (whose labels,
/// when present, are validated and used as its moves).
pub fn pick(p: &Pick) -> Result<Picked, CliError> {
    if is_json(&p.file) {
        let (json, _) = GraphJson::read(&p.file)?;
        let sample = json
            .to_sample()
            .map_err(|e| CliError(format!("{}: {e}", p.file.display())))?;
        return Ok(Picked {
            sample,
            world: WorldKind::GraphWorld,
            grid_size: None,
        });
    }
    let split: SplitName = p.split.parse()?;
    let mut dataset = Dataset::read(&p.file)?;
    let n = dataset.split(split).len();
    if p.index >= n {
        return Err(CliError(format!(
            "{}: --index expected a graph index in 0..{n} of the {} split, found {}",
            p.file.display(),
            split.name(),
            p.index
        )));
    }
    let samples = match split {
        SplitName::Train => &mut dataset.train,
        SplitName::Val => &mut dataset.val,
        SplitName::Test => &mut dataset.test,
    };
    Ok(Picked {
        sample: samples.swap_remove(p.index),
        world: dataset.meta.world,
        grid_size: dataset.meta.grid_size,
    })
}

/// Refuses output paths whose directory does not exist, before any work is lost.
pub fn check_out(out: &Path) -> CliResult {
    let dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !dir.is_dir() {
        return Err(CliError(format!(
            "{}: expected an output path in an existing directory, found no directory {}",
            out.display(),
            dir.display()
        )));
    }
    if out.is_dir() {
        return Err(CliError(format!(
            "{}: expected an output file path, found a directory",
            out.display()
        )));
    }
    Ok(())
}

/// Whether `a` and `b` name one existing file (through links, other spellings of the path,
/// or hard links).
pub fn same_file(a: &Path, b: &Path) -> bool {
    let (Ok(ma), Ok(mb)) = (std::fs::metadata(a), std::fs::metadata(b)) else {
        return false;
    };
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        ma.dev() == mb.dev() && ma.ino() == mb.ino()
    }
    #[cfg(not(unix))]
    {
        let _ = (ma, mb);
        matches!((a.canonicalize(), b.canonicalize()), (Ok(x), Ok(y)) if x == y)
    }
}

/// The memory this machine can still give a process (Linux's `MemAvailable`), if known.
pub fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb.saturating_mul(1024))
}

/// Refuses, before any work, what would take more memory than this machine has available:
/// `need` bytes for `what` (a phrase naming the work and the flags that size it).
pub fn ensure_fits(need: u64, what: impl std::fmt::Display) -> CliResult {
    match available_memory() {
        Some(have) if need > have => Err(CliError(format!(
            "{what}: expected work that fits in memory, found an estimated {} for {} available; make it smaller",
            gigabytes(need),
            gigabytes(have)
        ))),
        _ => Ok(()),
    }
}

fn gigabytes(bytes: u64) -> String {
    format!("{:.1} GB", bytes as f64 / 1e9)
}
