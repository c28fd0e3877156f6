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
