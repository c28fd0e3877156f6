//! `e2plan generate …` and `e2plan import gppn`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::{Args, Subcommand};
use e2plan_worlds::gppn::GppnActionOrder;
use e2plan_worlds::{
    Dataset, GraphWorldConfig, GridWorldConfig, ObstacleRule, SplitSizes, generate,
};
use indicatif::{ProgressBar, ProgressStyle};

use crate::CliResult;

/// Graphs per split and the seed.
#[derive(Args, Clone)]
pub struct Common {
    /// Training graphs.
    #[arg(long)]
    pub train: Option<usize>,
    /// Validation graphs.
    #[arg(long)]
    pub val: Option<usize>,
    /// Test graphs.
    #[arg(long)]
    pub test: Option<usize>,
    /// Seed of every random choice (same seed, same file, byte for byte).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output dataset file (.npz), written atomically.
    #[arg(long)]
    pub out: PathBuf,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    pub json: bool,
}

/// The world to generate.
#[derive(Subcommand)]
pub enum World {
    /// Random mazes (SPEC §3.1), labelled by the Dijkstra expert; default 10000/2000/2000.
    GridWorld {
        /// Maze side m (odd, ≥ 5).
        #[arg(long, default_value_t = 15)]
        size: usize,
        #[command(flatten)]
        common: Common,
    },
    /// Random kNN graphs (SPEC §3.3), labelled by the Dijkstra expert; default 1000/200/200.
    GraphWorld {
        /// Nodes per graph.
        #[arg(long, default_value_t = 128)]
        nodes: usize,
        /// Nearest neighbours per node (the graph is then made undirected).
        #[arg(long, default_value_t = 10)]
        k: usize,
        /// Side S of the square [0, S)² the nodes are drawn from.
        #[arg(long, default_value_t = 15.0, allow_negative_numbers = true)]
        extent: f32,
        /// symmetric (correct) or paper-asymmetric (the reference release's defect).
        #[arg(long, default_value = "symmetric")]
        obstacle_cost: String,
        #[command(flatten)]
        common: Common,
    },
}

/// `e2plan import gppn`.
#[derive(Args)]
pub struct GppnArgs {
    /// The legacy GPPN .npz file.
    pub file: PathBuf,
    /// Output dataset file.
    #[arg(long)]
    pub out: PathBuf,
    /// The file's policy action order: auto (detect from the labels), news or 4abs-cc.
    #[arg(long, default_value = "auto")]
    pub action_order: String,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    pub json: bool,
}

fn progress(total: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({elapsed}, eta {eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_owned());
    bar
}

/// Generates the requested world and writes it; returns the dataset.
pub fn generate_world(world: &World) -> Result<(Dataset, PathBuf, f64), crate::CliError> {
    let started = Instant::now();
    let common = match world {
        World::GridWorld { common, .. } | World::GraphWorld { common, .. } => common,
    };
    check_out(&common.out)?;
    let dataset = match world {
        World::GridWorld { size, .. } => {
            let sizes = sizes(common, (10_000, 2_000, 2_000));
            let cfg = GridWorldConfig { size: *size };
            let bar = progress(sizes.train + sizes.val + sizes.test, "mazes");
            let d = generate::grid_world(&cfg, sizes, common.seed, &|n| bar.inc(n as u64));
            bar.finish_and_clear();
            d?
        }
        World::GraphWorld {
            nodes,
            k,
            extent,
            obstacle_cost,
            ..
        } => {
            let sizes = sizes(common, (1_000, 200, 200));
            let cfg = GraphWorldConfig {
                nodes: *nodes,
                k: *k,
                extent: *extent,
                obstacle_rule: obstacle_cost.parse::<ObstacleRule>()?,
            };
            let bar = progress(sizes.train + sizes.val + sizes.test, "graphs");
            let d = generate::graph_world(&cfg, sizes, common.seed, &|n| bar.inc(n as u64));
            bar.finish_and_clear();
            d?
        }
    };
    dataset.write(&common.out)?;
    Ok((dataset, common.out.clone(), started.elapsed().as_secs_f64()))
}

fn sizes(c: &Common, default: (usize, usize, usize)) -> SplitSizes {
    SplitSizes {
        train: c.train.unwrap_or(default.0),
        val: c.val.unwrap_or(default.1),
        test: c.test.unwrap_or(default.2),
    }
}

/// Refuses output paths whose directory does not exist, before any work is lost.
pub fn check_out(out: &Path) -> CliResult {
    let dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !dir.is_dir() {
        return Err(crate::CliError(format!(
            "{}: expected an output path in an existing directory, found no directory {}",
            out.display(),
            dir.display()
        )));
    }
    if out.is_dir() {
        return Err(crate::CliError(format!(
            "{}: expected an output file path, found a directory",
            out.display()
        )));
    }
    Ok(())
}

/// `e2plan generate …`.
pub fn run(world: &World) -> CliResult {
    let json = match world {
        World::GridWorld { common, .. } | World::GraphWorld { common, .. } => common.json,
    };
    let (d, out, secs) = generate_world(world)?;
    summary(&d, &out, secs, json)
}

fn summary(d: &Dataset, out: &Path, secs: f64, json: bool) -> CliResult {
    if json {
        let v = serde_json::json!({ "out": out, "seconds": secs, "metadata": d.meta });
        say!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let s = d.meta.splits;
        say!(
            "wrote {} ({}, {} train / {} val / {} test) in {secs:.2} s",
            out.display(),
            d.meta.world.name(),
            s.train,
            s.val,
            s.test
        );
    }
    Ok(())
}

/// `e2plan import gppn`.
pub fn import_gppn(args: &GppnArgs) -> CliResult {
    let started = Instant::now();
    let order: GppnActionOrder = args.action_order.parse()?;
    check_out(&args.out)?;
    let imp = e2plan_worlds::gppn::import_gppn(&args.file, order)?;
    imp.dataset.write(&args.out)?;
    if args.json {
        let v = serde_json::json!({
            "out": args.out, "layout": imp.layout, "action_order": imp.action_order.name(),
            "optimal_label_fraction": imp.optimal_fraction, "metadata": imp.dataset.meta,
        });
        say!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        say!(
            "{}: GPPN {} layout, action order {}, {:.2} % of labels are shortest-path moves",
            args.file.display(),
            imp.layout,
            imp.action_order.name(),
            100.0 * imp.optimal_fraction
        );
        summary(
            &imp.dataset,
            &args.out,
            started.elapsed().as_secs_f64(),
            false,
        )?;
    }
    Ok(())
}
