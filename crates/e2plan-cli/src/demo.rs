//! `e2plan demo`: the main job on small embedded defaults — generate every dataset kind,
//! score the expert's own labels (the label ceiling) under both obstacle rules, train MP-VIN
//! (R², cpu preset) and the GCN-VIN baseline on Graph World 128 for a few epochs, compare
//! their test success, and leave the datasets, runs and pictures behind.

use std::path::PathBuf;

use clap::Args;
use e2plan_worlds::metric::{Budget, evaluate};
use e2plan_worlds::{
    ActionField, GraphJson, GraphWorldConfig, GridWorldConfig, ObstacleRule, SplitSizes, generate,
};

use crate::CliResult;

/// `e2plan demo`.
#[derive(Args)]
pub struct DemoArgs {
    /// Directory for the datasets, pictures and the exported graph.
    #[arg(long, default_value = "e2plan-demo")]
    pub out: PathBuf,
    /// Seed of everything.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Training epochs of each planner (0: skip training).
    #[arg(long, default_value_t = 3)]
    pub epochs: usize,
}

/// `e2plan demo`.
pub fn run(args: &DemoArgs) -> CliResult {
    std::fs::create_dir_all(&args.out).map_err(|e| {
        crate::CliError(format!(
            "{}: cannot create the demo directory: {e}",
            args.out.display()
        ))
    })?;
    let dir = &args.out;
    let started = std::time::Instant::now();

    let grid = generate::grid_world(
        &GridWorldConfig { size: 15 },
        SplitSizes {
            train: 1000,
            val: 200,
            test: 200,
        },
        args.seed,
        &|_| {},
    )?;
    grid.write(&dir.join("grid-world-15.npz"))?;
    let mut rows = Vec::new();
    let fields: Vec<ActionField> = grid.test.iter().map(ActionField::expert_discrete).collect();
    rows.push((
        "Grid World 15×15",
        "symmetric",
        evaluate(&grid.test, &fields, args.seed, Budget::TwiceNodes)?,
    ));

    for (rule, file) in [
        (ObstacleRule::Symmetric, "graph-world-128.npz"),
        (
            ObstacleRule::PaperAsymmetric,
            "graph-world-128-paper-asymmetric.npz",
        ),
    ] {
        let cfg = GraphWorldConfig {
            nodes: 128,
            obstacle_rule: rule,
            ..Default::default()
        };
        let d = generate::graph_world(
            &cfg,
            SplitSizes {
                train: 200,
                val: 100,
                test: 500,
            },
            args.seed,
            &|_| {},
        )?;
        d.write(&dir.join(file))?;
        let fields: Vec<ActionField> = d.test.iter().map(ActionField::expert_continuous).collect();
        rows.push((
            "Graph World 128",
            rule.name(),
            evaluate(&d.test, &fields, args.seed, Budget::TwiceNodes)?,
        ));
        if rule == ObstacleRule::Symmetric {
            let json = serde_json::to_string(&GraphJson::from_sample(&d.test[0]))?;
            let path = dir.join("graph-world-128-test-0.json");
            e2plan_worlds::npz::write_atomically(&path, |w| {
                std::io::Write::write_all(w, json.as_bytes())
            })?;
        }
    }
    let pick = |file: &str| crate::Pick {
        file: dir.join(file),
        split: "test".into(),
        index: 0,
    };
    for (file, png) in [
        ("grid-world-15.npz", "grid-world-15-test-0.png"),
        ("graph-world-128.npz", "graph-world-128-test-0.png"),
    ] {
        crate::render::run(&crate::render::RenderArgs {
            pick: pick(file),
            out: Some(dir.join(png)),
            ascii: false,
        })?;
    }
    say!();
    say!(
        "Expert label ceiling on the test splits (rollout of the expert's own labels, seed {}):",
        args.seed
    );
    say!(
        "{:<18} {:<17} {:>8} {:>12} {:>12} {:>7}",
        "world",
        "obstacle rule",
        "graphs",
        "success",
        "all starts",
        "SPL"
    );
    for (world, rule, r) in rows {
        say!(
            "{world:<18} {rule:<17} {:>8} {:>11.2}% {:>11.2}% {:>7.4}",
            r.graphs,
            100.0 * r.success_rate,
            100.0 * r.success_rate_all_starts,
            r.spl
        );
    }
    let mut trained = Vec::new();
    if args.epochs > 0 {
        for (model, label) in [("mp-vin", "MP-VIN R² (cpu preset)"), ("gcn-vin", "GCN-VIN")] {
            say!();
            say!(
                "Training {label} on Graph World 128 for {} epochs:",
                args.epochs
            );
            let out = dir.join(format!("run-{model}"));
            if out.join("config.json").exists() {
                std::fs::remove_dir_all(&out).map_err(|e| {
                    crate::CliError(format!(
                        "{}: cannot replace the old demo run: {e}",
                        out.display()
                    ))
                })?;
            }
            let (report, run_dir) = crate::train::train(&crate::train::TrainArgs {
                model: model.into(),
                variant: "r2".into(),
                group: None,
                aggregation: None,
                data: Some(dir.join("graph-world-128.npz")),
                out: Some(out),
                resume: None,
                epochs: Some(args.epochs),
                preset: "cpu".into(),
                head: None,
                seed: args.seed,
                device: e2plan_planners::Backend::Cpu,
                precise_bn: 0,
                policy: None,
            })?;
            trained.push((label, report, run_dir));
        }
    }
    say!();
    say!("Maze test 0:");
    say_raw!("{}", crate::render::ascii_maze(&grid.test[0], 15));
    if !trained.is_empty() {
        say!();
        say!(
            "Test success on Graph World 128 (symmetric rule, {} test graphs, after {} epochs):",
            trained[0].1.graphs,
            args.epochs
        );
        say!(
            "{:<24} {:>10} {:>12} {:>7}  run",
            "planner",
            "success",
            "all starts",
            "SPL"
        );
        for (label, r, dir) in &trained {
            say!(
                "{label:<24} {:>9.2}% {:>11.2}% {:>7.4}  {}",
                100.0 * r.success_rate,
                100.0 * r.success_rate_all_starts,
                r.spl,
                dir.display()
            );
        }
    }
    say!();
    say!(
        "Files in {} ({:.1} s). Try: e2plan inspect {}",
        dir.display(),
        started.elapsed().as_secs_f64(),
        dir.join("graph-world-128.npz").display()
    );
    Ok(())
}
