//! `e2plan bench`: median wall times of training steps and inference per model, at a preset,
//! on Graph World batches — and, for MP-VIN, the fast message passing against the per-edge
//! reference in the same run.

use std::time::Instant;

use clap::Args;
use e2plan_planners::burn::module::Module;
use e2plan_planners::preset::{ModelChoice, preset};
use e2plan_planners::train::{Trainer, imitation_loss};
use e2plan_planners::{GraphBatch, Planner, PlannerConfig, PolicyHead};
use e2plan_symmetry::Group;
use e2plan_worlds::{GraphWorldConfig, Sample, SplitName, generate};

use crate::CliResult;

/// `e2plan bench`.
#[derive(Args)]
pub struct BenchArgs {
    /// Models to time (comma-separated).
    #[arg(
        long,
        default_value = "mp-vin,gcn-vin,gat-vin,vin",
        value_delimiter = ','
    )]
    pub models: Vec<String>,
    /// Graph sizes for the batch-32 training step and one-graph inference.
    #[arg(long, default_value = "128,256", value_delimiter = ',')]
    pub nodes: Vec<usize>,
    /// Nodes of the single large graph timed for inference (0 = skip).
    #[arg(long, default_value_t = 10_000)]
    pub large: usize,
    /// paper or cpu.
    #[arg(long, default_value = "paper", value_parser = ["paper", "cpu"])]
    pub preset: String,
    /// Timed repetitions per measurement (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Also time the per-edge reference implementation of MP-VIN and Sym-MP-VIN (forward +
    /// backward).
    #[arg(long)]
    pub reference: bool,
    /// Print JSON lines instead of a table.
    #[arg(long)]
    pub json: bool,
    /// The group of sym-mp-vin (c4, d4, c8, d8, …; default d8) and sym-vin (c4, d4, c8 or d8;
    /// default d4).
    #[arg(long)]
    pub group: Option<Group>,
    /// cpu (burn-flex) or wgpu (a GPU; needs a build with `--features wgpu`).
    #[arg(long, default_value = "cpu")]
    pub device: e2plan_planners::Backend,
}

/// Median seconds of `reps` runs of `f` after one warm-up run.
fn median_seconds(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut times: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    let n = times.len();
    if n % 2 == 1 {
        times[n / 2]
    } else {
        0.5 * (times[n / 2 - 1] + times[n / 2])
    }
}

fn graphs(nodes: usize, count: usize) -> CliResult<Vec<Sample>> {
    // Keep the node density of the 128-node world (S = 15) for larger graphs.
    let cfg = GraphWorldConfig {
        nodes,
        extent: 15.0 * (nodes as f32 / 128.0).sqrt().max(1.0),
        ..Default::default()
    };
    (0..count)
        .map(|i| Ok(generate::graph_world_sample(&cfg, 0, SplitName::Test, i)?))
        .collect()
}

fn config(args: &BenchArgs, model: &str, extent: f32) -> CliResult<PlannerConfig> {
    let choice = ModelChoice {
        model: model.into(),
        variant: "r2".into(),
        head: PolicyHead::Continuous,
        aggregation: None,
        grid: (model == "vin" || model == "sym-vin").then_some((extent.ceil() as usize, true)),
        group: match model {
            "sym-mp-vin" => Some(args.group.unwrap_or(Group::dihedral(8)?)),
            "sym-vin" => Some(args.group.unwrap_or(Group::dihedral(4)?)),
            _ => None,
        },
    };
    Ok(preset(&args.preset, &choice)?.0)
}

/// Forces a lazily computed tensor.
fn sync(t: e2plan_planners::burn::tensor::Tensor<2>) {
    let _ = t.into_data();
}

/// `e2plan bench`.
pub fn run(args: &BenchArgs) -> CliResult {
    let train_device = args.device.training_device()?;
    train_device.seed(0);
    let device = args.device.device()?;
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    if !args.json {
        say!(
            "e2plan bench: preset {}, device {}, Graph World batches of 32 graphs, median of {} runs, {} threads",
            args.preset,
            args.device,
            args.reps,
            threads
        );
        say!(
            "{:<8} {:>6} {:>10} {:>10} {:>14} {:>14} {:>14}",
            "model",
            "nodes",
            "params",
            "edges",
            "train step",
            "infer 1 graph",
            "infer batch"
        );
    }
    let mut sizes = args.nodes.clone();
    if args.large > 0 {
        sizes.push(args.large);
    }
    for model in &args.models {
        for &nodes in &sizes {
            let large = args.large > 0 && nodes == args.large && !args.nodes.contains(&nodes);
            let extent = 15.0 * (nodes as f32 / 128.0).sqrt().max(1.0);
            let cfg = config(args, model, extent)?;
            let count = if large { 1 } else { 32 };
            let samples = graphs(nodes, count)?;
            let inputs = cfg.prepare(&samples, 0)?;
            let refs: Vec<&Sample> = inputs.iter().collect();
            let planner = cfg.init(&train_device)?;
            let params = planner.num_parameters();
            let train_batch = GraphBatch::new(&refs, &train_device);
            let edges: usize = samples.iter().map(|s| s.graph().num_edges()).sum();
            let head = cfg.head();
            let step = (!large).then(|| {
                let mut trainer = Trainer::new(
                    planner.clone(),
                    e2plan_planners::train::OptimizerSettings::paper(),
                    head,
                );
                median_seconds(args.reps, || {
                    trainer.step(&train_batch);
                })
            });
            let inference: Planner = planner.valid();
            let one = GraphBatch::new(&refs[..1], &device);
            let infer_one = median_seconds(args.reps, || sync(inference.forward(&one).actions));
            let infer_batch = (!large).then(|| {
                let batch = GraphBatch::new(&refs, &device);
                median_seconds(args.reps, || sync(inference.forward(&batch).actions))
            });
            let fmt = |s: Option<f64>| s.map_or("-".to_string(), |s| format!("{:.1} ms", 1e3 * s));
            if args.json {
                say!(
                    "{}",
                    serde_json::json!({
                        "model": model, "nodes": nodes, "graphs": count, "params": params,
                        "edges": edges, "preset": args.preset, "threads": threads,
                        "train_step_s": step, "infer_one_graph_s": infer_one,
                        "infer_batch_s": infer_batch,
                    })
                );
            } else {
                say!(
                    "{:<8} {:>6} {:>10} {:>10} {:>14} {:>14} {:>14}",
                    model,
                    if large {
                        format!("{nodes}×1")
                    } else {
                        nodes.to_string()
                    },
                    params,
                    edges,
                    fmt(step),
                    fmt(Some(infer_one)),
                    fmt(infer_batch)
                );
            }
            if args.reference && (model == "mp-vin" || model == "sym-mp-vin") && !large {
                let backward = |reference: bool| {
                    median_seconds(args.reps, || {
                        let out = if reference {
                            planner.forward_reference(&train_batch)
                        } else {
                            planner.forward(&train_batch)
                        };
                        let _ = imitation_loss(&out, &train_batch, head).backward();
                    })
                };
                let (fast, slow) = (backward(false), backward(true));
                if args.json {
                    say!(
                        "{}",
                        serde_json::json!({
                            "model": model, "nodes": nodes, "graphs": count,
                            "forward_backward_fast_s": fast, "forward_backward_reference_s": slow,
                        })
                    );
                } else {
                    say!(
                        "  forward+backward: fast {:.1} ms, per-edge reference {:.1} ms ({:.2}× slower)",
                        1e3 * fast,
                        1e3 * slow,
                        slow / fast
                    );
                }
            }
        }
    }
    Ok(())
}
