//! `e2plan demo`: the main job in a few minutes on a 2-core CPU. It generates every dataset
//! kind and scores the expert's own labels (the label ceiling) under both obstacle rules, then
//! trains the translation-invariant MP-VIN R² beside the planners without that symmetry —
//! MP-VIN No-Sym and the GCN-VIN baseline — on small Graph World graphs, compares their test
//! success, and draws the trained R² planner's values and actions on a test graph.

use std::path::{Path, PathBuf};

use clap::Args;
use e2plan_planners::burn::tensor::Device;
use e2plan_planners::{Model, Run, Variant, plan};
use e2plan_worlds::metric::{Budget, evaluate};
use e2plan_worlds::{
    ActionField, EvalReport, GraphJson, GraphWorldConfig, GridWorldConfig, LabelRule, ObstacleRule,
    Sample, SplitSizes, generate,
};

use super::render::RenderArgs;
use super::train::{TrainArgs, train};
use crate::files::Pick;
use crate::plot::{ascii_maze, draw_plan_to};
use crate::{CliError, CliResult};

/// `e2plan demo`.
#[derive(Args)]
pub struct DemoArgs {
    /// Directory for the datasets, runs and pictures.
    #[arg(long, default_value = "e2plan-demo")]
    pub out: PathBuf,
    /// Seed of everything.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Training epochs of each planner on the small Graph World (20 steps each; 0: skip
    /// training).
    #[arg(long, default_value_t = 12)]
    pub epochs: usize,
    /// Also train Sym-MP-VIN R²⋊D8, the paper's method, on the same budget (about four more
    /// minutes on 2 cores: its step costs about 4.5 times R²'s).
    #[arg(long)]
    pub equivariant: bool,
}

/// The mazes whose label ceiling is shown.
const MAZE: GridWorldConfig = GridWorldConfig { size: 15 };

/// The small Graph World the planners are trained on: 36 nodes, 6 nearest neighbours, in an
/// 8 × 8 square (the density of the paper's 128 nodes in 15 × 15 is close to it).
const SMALL: GraphWorldConfig = GraphWorldConfig {
    nodes: 36,
    k: 6,
    extent: 8.0,
    obstacle_rule: ObstacleRule::Symmetric,
    label_rule: LabelRule::ShortestPath,
};

/// Its splits: 640 training graphs make 20 steps of 32 per epoch.
const SMALL_SIZES: SplitSizes = SplitSizes {
    train: 640,
    val: 100,
    test: 100,
};

/// `e2plan demo`.
pub fn run(args: &DemoArgs) -> CliResult {
    std::fs::create_dir_all(&args.out).map_err(|e| {
        CliError(format!(
            "{}: cannot create the demo directory: {e}",
            args.out.display()
        ))
    })?;
    let dir = &args.out;
    let started = std::time::Instant::now();
    let (ceilings, maze) = label_ceilings(dir, args.seed)?;
    let small = generate::graph_world(&SMALL, SMALL_SIZES, args.seed, &|_| {})?;
    let small_file = dir.join("graph-world-36.npz");
    small.write(&small_file)?;

    say!();
    say!(
        "Expert label ceiling on the test splits (rollout of the expert's own labels, seed {}):",
        args.seed
    );
    say!(
        "{:<18} {:<31} {:>8} {:>12} {:>12} {:>7}",
        "world",
        "expert (obstacles + labels)",
        "graphs",
        "success",
        "all starts",
        "SPL"
    );
    for (world, rule, r) in &ceilings {
        say!(
            "{world:<18} {rule:<31} {:>8} {:>11.2}% {:>11.2}% {:>7.4}",
            r.graphs,
            100.0 * r.success_rate,
            100.0 * r.success_rate_all_starts,
            r.spl
        );
    }

    let mut trained = Vec::new();
    if args.epochs > 0 {
        let mut planners = vec![
            (
                Model::MpVin,
                Some(Variant::R2),
                "MP-VIN R²",
                "run-mp-vin-r2",
            ),
            (
                Model::MpVin,
                Some(Variant::NoSym),
                "MP-VIN No-Sym",
                "run-mp-vin-no-sym",
            ),
            (Model::GcnVin, None, "GCN-VIN", "run-gcn-vin"),
        ];
        if args.equivariant {
            let sym = (
                Model::SymMpVin,
                Some(Variant::R2),
                "MP-VIN R²⋊D8",
                "run-sym-mp-vin-r2-d8",
            );
            planners.insert(1, sym);
        }
        for (model, variant, label, name) in planners {
            say!();
            say!(
                "Training {label} (cpu preset) on Graph World 36 for {} epochs ({} steps):",
                args.epochs,
                args.epochs * SMALL_SIZES.train.div_ceil(32)
            );
            let out = dir.join(name);
            replace_old_run(&out)?;
            let mut train_args = TrainArgs::new(model, small_file.clone(), out);
            train_args.variant = variant;
            train_args.epochs = Some(args.epochs);
            train_args.seed = args.seed;
            let (report, run_dir) = train(&train_args)?;
            trained.push((label, report, run_dir));
        }
    }

    say!();
    say!("Maze test 0 of Grid World 15 (arrows: the expert's moves):");
    say_raw!("{}", ascii_maze(&maze, MAZE.size));
    if let Some((label, _, run_dir)) = trained.first() {
        say!();
        say!(
            "Test success on Graph World 36 ({} test graphs, symmetric rule, after {} epochs = {} steps of 32 graphs):",
            SMALL_SIZES.test,
            args.epochs,
            args.epochs * SMALL_SIZES.train.div_ceil(32)
        );
        say!(
            "{:<16} {:>10} {:>12} {:>7}  run",
            "planner",
            "success",
            "all starts",
            "SPL"
        );
        for (label, r, run_dir) in &trained {
            say!(
                "{label:<16} {:>9.2}% {:>11.2}% {:>7.4}  {}",
                100.0 * r.success_rate,
                100.0 * r.success_rate_all_starts,
                r.spl,
                run_dir.display()
            );
        }
        let picture = dir.join("plan-mp-vin-r2-test-0.png");
        draw_plan(run_dir, &small.test[0], &picture)?;
        say!();
        say!(
            "{label}'s moves (arrows) and values V (dark: lowest, yellow: highest) on test graph 0: {}",
            picture.display()
        );
        say!(
            "Budget: {} steps on {} graphs of 36 nodes, the cpu preset's narrow widths. The paper trains \
             30 epochs on 10 000 graphs of 128 nodes at its full widths, where MP-VIN R² reaches \
             70.24 ± 2.69 % and R²⋊D8 72.17 ± 5.08 % (its Table I); for what e2plan measured at \
             which budget, see docs/results.md.",
            args.epochs * SMALL_SIZES.train.div_ceil(32),
            SMALL_SIZES.train
        );
    }
    say!();
    say!(
        "Files in {} ({:.1} s). Try: e2plan inspect {}",
        dir.display(),
        started.elapsed().as_secs_f64(),
        small_file.display()
    );
    Ok(())
}

/// The label ceiling of one world: its name, the expert's rules, the expert's rollout.
type Ceiling = (&'static str, String, EvalReport);

/// Generates Grid World 15 and Graph World 128 under both obstacle rules and under the paper's
/// protocol (the asymmetric obstacle rule with the authors' greedy labels), writes them with a
/// picture of a maze and a graph and a graph as JSON, and rolls out the expert's own labels.
/// Returns the ceilings and the first test maze.
fn label_ceilings(dir: &Path, seed: u64) -> CliResult<(Vec<Ceiling>, Sample)> {
    let grid_sizes = SplitSizes {
        train: 1000,
        val: 200,
        test: 200,
    };
    let grid = generate::grid_world(&MAZE, grid_sizes, seed, &|_| {})?;
    grid.write(&dir.join("grid-world-15.npz"))?;
    let fields: Vec<ActionField> = grid.test.iter().map(ActionField::expert_discrete).collect();
    let mut rows = vec![(
        "Grid World 15×15",
        "symmetric".into(),
        evaluate(&grid.test, &fields, seed, Budget::TwiceNodes)?,
    )];
    for (rule, labels, file) in [
        (
            ObstacleRule::Symmetric,
            LabelRule::ShortestPath,
            "graph-world-128.npz",
        ),
        (
            ObstacleRule::PaperAsymmetric,
            LabelRule::ShortestPath,
            "graph-world-128-paper-asymmetric.npz",
        ),
        (
            ObstacleRule::PaperAsymmetric,
            LabelRule::GreedyValue,
            "graph-world-128-paper-protocol.npz",
        ),
    ] {
        let cfg = GraphWorldConfig {
            nodes: 128,
            obstacle_rule: rule,
            label_rule: labels,
            ..Default::default()
        };
        let sizes = SplitSizes {
            train: 200,
            val: 100,
            test: 500,
        };
        let d = generate::graph_world(&cfg, sizes, seed, &|_| {})?;
        d.write(&dir.join(file))?;
        let fields: Vec<ActionField> = d.test.iter().map(ActionField::expert_continuous).collect();
        rows.push((
            "Graph World 128",
            match labels {
                LabelRule::ShortestPath => rule.name().to_owned(),
                LabelRule::GreedyValue => format!("{} + {}", rule.name(), labels.name()),
            },
            evaluate(&d.test, &fields, seed, Budget::TwiceNodes)?,
        ));
        if file == "graph-world-128.npz" {
            let json = serde_json::to_string(&GraphJson::from_sample(&d.test[0]))?;
            let path = dir.join("graph-world-128-test-0.json");
            e2plan_worlds::atomic::write_atomically(&path, |w| {
                std::io::Write::write_all(w, json.as_bytes())
            })?;
        }
    }
    for (file, png) in [
        ("grid-world-15.npz", "grid-world-15-test-0.png"),
        ("graph-world-128.npz", "graph-world-128-test-0.png"),
    ] {
        super::render::run(&RenderArgs {
            pick: test_graph(dir, file),
            out: Some(dir.join(png)),
            ascii: false,
            views: None,
            node: None,
        })?;
    }
    let maze = grid.test.into_iter().next().expect("200 test mazes");
    Ok((rows, maze))
}

/// Test graph 0 of a demo dataset.
fn test_graph(dir: &Path, file: &str) -> Pick {
    Pick {
        file: dir.join(file),
        split: "test".into(),
        index: 0,
    }
}

/// A demo run directory from an earlier demo is replaced, not continued.
fn replace_old_run(out: &Path) -> CliResult {
    if out.join("config.json").exists() {
        std::fs::remove_dir_all(out).map_err(|e| {
            CliError(format!(
                "{}: cannot replace the old demo run: {e}",
                out.display()
            ))
        })?;
    }
    Ok(())
}

/// The trained planner of `run_dir` on `sample`: its values and moves, drawn to `png`.
fn draw_plan(run_dir: &Path, sample: &Sample, png: &Path) -> CliResult {
    let run = Run::open(run_dir)?;
    let device = Device::flex();
    let model = run.best_model(&device)?;
    let answer = plan(&run.config.planner, &model, sample, &device)?;
    draw_plan_to(sample, &answer.actions, &answer.values, png)
}
