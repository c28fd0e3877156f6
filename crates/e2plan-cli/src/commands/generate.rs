//! `e2plan generate grid-world|graph-world|miniworld-grid|miniworld-graph`: a dataset with
//! expert labels (the `miniworld-…` ones are layouts for the visual tasks, `docs/visual.md`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::{Args, Subcommand};
use e2plan_worlds::{
    Dataset, GraphWorldConfig, GridWorldConfig, LabelRule, MiniworldGraphConfig,
    MiniworldSemanticConfig, ObstacleRule, SemanticLevel, SplitSizes, generate,
};
use indicatif::{ProgressBar, ProgressStyle};

use crate::files::{check_out, ensure_fits};
use crate::{CliError, CliResult};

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
// The variants are the subcommands' names (`grid-world`, `graph-world`, …).
#[allow(clippy::enum_variant_names)]
#[derive(Subcommand)]
pub enum World {
    /// Random mazes (`docs/worlds.md`), labelled by the Dijkstra expert; default 10000/2000/2000.
    GridWorld {
        /// Maze side m (odd, ≥ 5).
        #[arg(long, default_value_t = 15)]
        size: usize,
        #[command(flatten)]
        common: Common,
    },
    /// Random kNN graphs (`docs/worlds.md`), labelled by the Dijkstra expert; default 1000/200/200.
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
        /// shortest-path (the next node of a shortest path) or greedy-value (the neighbour
        /// nearest the goal, the edge's length ignored: the authors' generator). The paper's
        /// protocol is --obstacle-cost paper-asymmetric --label-rule greedy-value.
        #[arg(long, default_value = "shortest-path")]
        label_rule: String,
        #[command(flatten)]
        common: Common,
    },
    /// Grid World mazes as a layout for the Miniworld renderer (`docs/visual.md`); default
    /// 200/50/100 (the cpu visual preset; the paper's 1000/200/200 with the flags).
    MiniworldGrid {
        /// Maze side m (odd, ≥ 5).
        #[arg(long, default_value_t = 15)]
        size: usize,
        #[command(flatten)]
        common: Common,
    },
    /// Random graphs in mazes as a layout for the Miniworld renderer (`docs/visual.md`):
    /// obstacles are the nodes in wall cells, edges that enter a wall cell are removed;
    /// default 200/50/100.
    MiniworldGraph {
        /// Maze side m (odd, ≥ 5).
        #[arg(long, default_value_t = 15)]
        size: usize,
        /// Positions per maze, obstacles included.
        #[arg(long, default_value_t = 256)]
        nodes: usize,
        /// Nearest neighbours per node (the graph is then made undirected).
        #[arg(long, default_value_t = 10)]
        k: usize,
        /// A graph whose goal reaches fewer than this fraction of the free nodes is drawn
        /// again.
        #[arg(long, default_value_t = 0.5)]
        min_goal_component: f64,
        #[command(flatten)]
        common: Common,
    },
    /// Semantic-goal graphs in mazes with objects, the stand-in for the paper's semantic
    /// proof of concept (`docs/visual.md`). --train/--val/--test count **mazes**, each with
    /// --graphs-per-maze graphs; default 24/4/7 mazes.
    MiniworldSemantic {
        /// Maze side m (odd, ≥ 5).
        #[arg(long, default_value_t = 15)]
        size: usize,
        /// Positions drawn per graph (the largest component is kept).
        #[arg(long, default_value_t = 128)]
        nodes: usize,
        /// Nearest neighbours per node (the graph is then made undirected).
        #[arg(long, default_value_t = 10)]
        k: usize,
        /// Graphs per maze.
        #[arg(long, default_value_t = 20)]
        graphs_per_maze: usize,
        /// Distractor objects per maze.
        #[arg(long, default_value_t = 3)]
        distractors: usize,
        /// a: one target category (red-pillar); b: a target category per graph, given as a
        /// one-hot.
        #[arg(long, default_value = "a")]
        level: String,
        #[command(flatten)]
        common: Common,
    },
}

impl World {
    fn common(&self) -> &Common {
        match self {
            World::GridWorld { common, .. }
            | World::GraphWorld { common, .. }
            | World::MiniworldGrid { common, .. }
            | World::MiniworldGraph { common, .. }
            | World::MiniworldSemantic { common, .. } => common,
        }
    }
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
pub fn generate_world(world: &World) -> Result<(Dataset, PathBuf, f64), CliError> {
    let started = Instant::now();
    let common = world.common();
    check_out(&common.out)?;
    let dataset = match world {
        World::GridWorld { size, .. } | World::MiniworldGrid { size, .. } => {
            let layout = matches!(world, World::MiniworldGrid { .. });
            let sizes = sizes(
                common,
                if layout {
                    (200, 50, 100)
                } else {
                    (10_000, 2_000, 2_000)
                },
            )?;
            let cfg = GridWorldConfig { size: *size };
            cfg.validate()?;
            let flags = "--size, --train, --val, --test";
            let each = cfg.bytes_per_maze();
            generate_behind_bar(sizes.total(), 1, each, flags, "mazes", |p| {
                if layout {
                    generate::miniworld_grid(&cfg, sizes, common.seed, p)
                } else {
                    generate::grid_world(&cfg, sizes, common.seed, p)
                }
            })?
        }
        World::GraphWorld {
            nodes,
            k,
            extent,
            obstacle_cost,
            label_rule,
            ..
        } => {
            let sizes = sizes(common, (1_000, 200, 200))?;
            let cfg = GraphWorldConfig {
                nodes: *nodes,
                k: *k,
                extent: *extent,
                obstacle_rule: obstacle_cost.parse::<ObstacleRule>()?,
                label_rule: label_rule.parse::<LabelRule>()?,
            };
            cfg.validate()?;
            let flags = "--nodes, --k, --train, --val, --test";
            generate_behind_bar(
                sizes.total(),
                1,
                cfg.bytes_per_graph(),
                flags,
                "graphs",
                |p| generate::graph_world(&cfg, sizes, common.seed, p),
            )?
        }
        World::MiniworldGraph {
            size,
            nodes,
            k,
            min_goal_component,
            ..
        } => {
            let sizes = sizes(common, (200, 50, 100))?;
            let cfg = MiniworldGraphConfig {
                maze_size: *size,
                nodes: *nodes,
                k: *k,
                min_goal_component: *min_goal_component,
            };
            cfg.validate()?;
            let flags = "--size, --nodes, --k, --train, --val, --test";
            let each = layout_graph_bytes(*size, *nodes, *k);
            generate_behind_bar(sizes.total(), 1, each, flags, "graphs", |p| {
                generate::miniworld_graph(&cfg, sizes, common.seed, p)
            })?
        }
        World::MiniworldSemantic {
            size,
            nodes,
            k,
            graphs_per_maze,
            distractors,
            level,
            ..
        } => {
            let mazes = sizes(common, (24, 4, 7))?;
            let level = match level.as_str() {
                "a" | "A" => SemanticLevel::A,
                "b" | "B" => SemanticLevel::B,
                other => {
                    return Err(CliError(format!(
                        "--level: expected a (one target category) or b (one per graph), found {other}"
                    )));
                }
            };
            let cfg = MiniworldSemanticConfig {
                maze_size: *size,
                nodes: *nodes,
                k: *k,
                graphs_per_maze: *graphs_per_maze,
                distractors: *distractors,
                level,
                ..Default::default()
            };
            cfg.validate()?;
            let flags = "--size, --nodes, --k, --graphs-per-maze, --train, --val, --test";
            let each = layout_graph_bytes(*size, *nodes, *k);
            generate_behind_bar(mazes.total(), *graphs_per_maze, each, flags, "mazes", |p| {
                generate::miniworld_semantic(&cfg, mazes, common.seed, p)
            })?
        }
    };
    dataset.write(&common.out)?;
    Ok((dataset, common.out.clone(), started.elapsed().as_secs_f64()))
}

/// Refuses a dataset that cannot fit in memory (`items × per_item` graphs of `bytes` each),
/// then generates it behind a progress bar counting `what`.
fn generate_behind_bar(
    items: Option<usize>,
    per_item: usize,
    bytes: u64,
    flags: &str,
    what: &str,
    generate: impl FnOnce(&(dyn Fn(usize) + Sync)) -> e2plan_worlds::Result<Dataset>,
) -> CliResult<Dataset> {
    let graphs = (items.unwrap_or(usize::MAX) as u64).saturating_mul(per_item as u64);
    ensure_fits(graphs.saturating_mul(bytes), flags)?;
    let bar = progress(items.unwrap_or(0), what);
    let d = generate(&|n| bar.inc(n as u64));
    bar.finish_and_clear();
    Ok(d?)
}

/// About how many bytes one graph of a layout takes in memory: the graph and its maze.
fn layout_graph_bytes(size: usize, nodes: usize, k: usize) -> u64 {
    GraphWorldConfig {
        nodes,
        k,
        ..Default::default()
    }
    .bytes_per_graph()
    .saturating_add((size as u64).saturating_mul(size as u64))
}

fn sizes(c: &Common, default: (usize, usize, usize)) -> CliResult<SplitSizes> {
    let sizes = SplitSizes {
        train: c.train.unwrap_or(default.0),
        val: c.val.unwrap_or(default.1),
        test: c.test.unwrap_or(default.2),
    };
    match sizes.total() {
        Some(_) => Ok(sizes),
        None => Err(CliError(
            "--train, --val, --test: expected counts whose sum fits in memory, found an overflowing sum"
                .into(),
        )),
    }
}

/// `e2plan generate …`.
pub fn run(world: &World) -> CliResult {
    let json = world.common().json;
    let (d, out, secs) = generate_world(world)?;
    summary(&d, &out, secs, json)
}

pub(crate) fn summary(d: &Dataset, out: &Path, secs: f64, json: bool) -> CliResult {
    if json {
        let v = serde_json::json!({ "out": out, "seconds": secs, "metadata": d.meta });
        say!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let s = d.meta.splits;
        let what = match &d.meta.layout {
            Some(l) if l.kind != e2plan_worlds::LayoutKind::MiniworldGrid => format!(
                "{} layout {}, {} draws rejected by the generator's rules",
                l.kind.name(),
                l.layout_id,
                l.rejected
            ),
            Some(l) => format!("{} layout {}", l.kind.name(), l.layout_id),
            None => d.meta.world.name().to_owned(),
        };
        say!(
            "wrote {} ({what}, {} train / {} val / {} test) in {secs:.2} s",
            out.display(),
            s.train,
            s.val,
            s.test
        );
    }
    Ok(())
}
