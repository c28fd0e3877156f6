//! `e2plan bench`: median wall times of training steps and inference per model, at a preset,
//! on Graph World batches — and, for MP-VIN, the fast message passing against the per-edge
//! reference in the same run.

use std::time::Instant;

use clap::Args;
use e2plan_planners::{
    Backend, GraphBatch, Model, ModelChoice, PlannerConfig, PolicyHead, PolicyKind, Preset,
    Product, StepTimes, Trainer, imitation_loss, locality_renumbering, record_products,
};
use e2plan_symmetry::Group;
use e2plan_worlds::{GraphWorldConfig, Sample, SplitName, generate};
use rayon::prelude::*;

use crate::files::ensure_fits;
use crate::{CliError, CliResult};

/// `e2plan bench`.
#[derive(Args)]
pub struct BenchArgs {
    /// Models to time (comma-separated).
    #[arg(
        long,
        value_enum,
        default_value = "mp-vin,gcn-vin,gat-vin,vin",
        value_delimiter = ','
    )]
    pub models: Vec<Model>,
    /// Graph sizes for the batch-32 training step and one-graph inference.
    #[arg(long, default_value = "128,256", value_delimiter = ',')]
    pub nodes: Vec<usize>,
    /// Nodes of the single large graph timed for inference (0 = skip).
    #[arg(long, default_value_t = 10_000)]
    pub large: usize,
    /// The preset whose widths are timed.
    #[arg(long, value_enum, default_value_t = Preset::Paper)]
    pub preset: Preset,
    /// Timed repetitions per measurement (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Also time the per-edge reference implementation of MP-VIN and Sym-MP-VIN (forward +
    /// backward).
    #[arg(long)]
    pub reference: bool,
    /// Also split the training step into forward, backward, and clipping with the RMSprop
    /// update (medians of each part alone).
    #[arg(long)]
    pub breakdown: bool,
    /// Also time the three matrix products of ψ's hidden layer at the paper preset's shapes
    /// (52 346 edge rows × 256 × 256: forward, and the two of the backward) and print the
    /// rate in GFLOP/s: the floor of MP-VIN's training step on this machine.
    #[arg(long)]
    pub matmul: bool,
    /// Also time the visual tasks' image encoder (32×32 RGB views → 256 features) on a
    /// batch of this many views: forward, and forward + backward, per view and in GFLOP/s.
    #[arg(long, value_name = "VIEWS")]
    pub encoder: Option<usize>,
    /// Time visual training steps instead of the Graph World table: per model (its default
    /// mapper), a batch of 32 Miniworld-grid 15×15 mazes and, for the graph planners, of 32
    /// Miniworld-Graph 256 graphs, four 32×32 views in every free node (synthetic pixels:
    /// the step's cost does not depend on them).
    #[arg(long)]
    pub visual: bool,
    /// Sym-MP-VIN's policy layer: equivariant (default) or plain (not equivariant).
    #[arg(long, value_enum)]
    pub policy: Option<PolicyKind>,
    /// MP-VIN and Sym-MP-VIN: train with the wide rows recomputed in the backward
    /// (`e2plan train --recompute-edges`).
    #[arg(long)]
    pub recompute_edges: bool,
    /// Time one-graph inference alone at every `--nodes` size (with its floor, as `--large`
    /// does): no training step and no batch, so `--reps` can be large enough to profile it.
    #[arg(long, conflicts_with_all = ["breakdown", "reference", "visual"])]
    pub inference_only: bool,
    /// Print JSON lines instead of a table.
    #[arg(long)]
    pub json: bool,
    /// The group of sym-mp-vin (c4, d4, c8, d8, …; default d8) and sym-vin (c4, d4, c8 or d8;
    /// default d4).
    #[arg(long)]
    pub group: Option<Group>,
    /// cpu (burn-flex) or wgpu (a GPU; needs a build with `--features wgpu`).
    #[arg(long, value_enum, default_value_t = Backend::Cpu)]
    pub device: Backend,
}

/// Median seconds of `reps` runs of `f` after one warm-up run.
fn median_seconds(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..reps.max(1))
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

/// The floor of the work that recorded `products` ([`record_products`]): each distinct
/// product with how often it ran.
struct Floor(Vec<(Product, usize)>);

impl Floor {
    /// The distinct products of `products`, or none where nothing was recorded (off
    /// burn-flex, or a planner whose work is not in these products).
    fn new(products: &[Product]) -> Option<Self> {
        let mut distinct: Vec<(Product, usize)> = Vec::new();
        for p in products {
            match distinct.iter_mut().find(|(q, _)| q == p) {
                Some((_, count)) => *count += 1,
                None => distinct.push((*p, 1)),
            }
        }
        (!distinct.is_empty()).then_some(Self(distinct))
    }

    /// One timing of the floor: each distinct product that ran split over the pool run once
    /// on fixed operands after a warm-up run on them (operands allocated outside the
    /// timing, one shape at a time), times how often it ran; plus the products that ran one
    /// per thread beside each other (evaluation's tiles, [`Product::spread`]) all run again
    /// that way, spread over the pool, each thread reusing one output buffer.
    fn seconds(&self) -> f64 {
        let (spread, whole): (Vec<_>, Vec<_>) = self.0.iter().partition(|(p, _)| p.spread);
        let whole: f64 = whole
            .iter()
            .map(|(p, count)| {
                let (lhs, rhs) = p.operands();
                std::hint::black_box(p.run(&lhs, &rhs));
                let t = Instant::now();
                std::hint::black_box(p.run(&lhs, &rhs));
                t.elapsed().as_secs_f64() * *count as f64
            })
            .sum();
        if spread.is_empty() {
            return whole;
        }
        let operands: Vec<_> = spread.iter().map(|(p, _)| p.operands()).collect();
        let jobs: Vec<usize> = (spread.iter().enumerate())
            .flat_map(|(i, &(_, count))| std::iter::repeat_n(i, count))
            .collect();
        let run = |out: &mut Vec<f32>, &i: &usize| {
            let (lhs, rhs) = &operands[i];
            std::hint::black_box(spread[i].0.run_into(lhs, rhs, out));
        };
        (0..spread.len()).for_each(|i| run(&mut Vec::new(), &i));
        let t = Instant::now();
        jobs.par_iter().for_each_init(Vec::new, run);
        whole + t.elapsed().as_secs_f64()
    }
}

/// The ratio of some work to its floor, measured in pairs so that both see the same speed of
/// a machine whose speed swings: `reps` times the work timed once, then the floor once.
struct Paired {
    /// The median floor, in seconds.
    floor: f64,
    /// The median of the pairs' ratios.
    ratio: f64,
    /// The smallest and largest of the pairs' ratios.
    range: [f64; 2],
}

impl Paired {
    fn measure(reps: usize, floor: &Floor, mut work: impl FnMut()) -> Self {
        let (mut floors, mut ratios) = (Vec::new(), Vec::new());
        for _ in 0..reps.max(1) {
            let t = Instant::now();
            work();
            let seconds = t.elapsed().as_secs_f64();
            let f = floor.seconds();
            floors.push(f);
            ratios.push(seconds / f);
        }
        let range = [f64::min, f64::max].map(|pick| ratios.iter().copied().fold(ratios[0], pick));
        Self {
            floor: median(floors),
            ratio: median(ratios),
            range,
        }
    }

    /// `2041.9 ms (1.83× its floor)`, with the pairs' range when there are several.
    fn text(&self) -> String {
        let (ratio, [low, high]) = (self.ratio, self.range);
        let range = if high > low {
            format!("; pairs {low:.2}–{high:.2}×")
        } else {
            String::new()
        };
        format!("{:.1} ms ({ratio:.2}× its floor{range})", 1e3 * self.floor)
    }
}

/// The process's peak resident size (`VmHWM` of `/proc/self/status`), where there is one.
fn peak_resident_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Starts a model's own peak: the pages the allocator holds free returned to the OS, then the
/// kernel's high-water mark reset to the resident size (`/proc/self/clear_refs`). False where
/// either cannot be done: a peak read after is then the run's so far.
fn reset_peak() -> bool {
    crate::alloc::return_free_pages() && std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// The median of `values` (not empty).
fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

/// `bench --matmul`: the rate of ψ's hidden-layer products, `[E, 256] × [256, 256]` (forward),
/// `[E, 256] × [256, 256]ᵀ` (gradient of the input) and `[E, 256]ᵀ × [E, 256]` (gradient of
/// the weight), E = 52 346 (a batch of 32 Graph World 128 graphs).
fn matmul_rates(reps: usize, threads: usize, json: bool) {
    use e2plan_planners::burn::tensor::{Device, Distribution, Tensor};
    let device = Device::flex();
    let (e, h): (usize, usize) = (52_346, 256);
    let random = |rows, cols| -> Tensor<2> {
        Tensor::random([rows, cols], Distribution::Normal(0.0, 1.0), &device)
    };
    let (x, w, g) = (random(e, h), random(h, h), random(e, h));
    let flop = 2.0 * (e * h * h) as f64;
    for name in ["x w", "g wᵀ", "xᵀ g"] {
        let product = || match name {
            "x w" => x.clone().matmul(w.clone()),
            "g wᵀ" => g.clone().matmul(w.clone().transpose()),
            _ => x.clone().transpose().matmul(g.clone()),
        };
        let s = median_seconds(reps, || sync(product()));
        let rate = flop / s / 1e9;
        if json {
            say!(
                "{}",
                serde_json::json!({"matmul": name, "rows": e, "width": h, "s": s, "gflops": rate, "threads": threads})
            );
        } else {
            say!(
                "matmul {name:<5} [{e} × {h}] · [{h} × {h}]: {:.1} ms, {rate:.0} GFLOP/s ({threads} threads)",
                1e3 * s
            );
        }
    }
}

/// Multiply–adds of the image encoder per view: 8·8·32 outputs of a 10·10·3 kernel,
/// 4·4·64 of 5·5·32, 256 of 4·4·64.
const ENCODER_MACS: f64 = (FIRST_LAYER_MACS + 4 * 4 * 64 * 800 + 256 * 1024) as f64;
/// The first layer's share: the images need no gradient, so a backward pass is every layer's
/// kernel gradient and every layer's input gradient but the first's.
const FIRST_LAYER_MACS: usize = 8 * 8 * 32 * 300;

/// `bench --encoder N`: the image encoder's forward and forward + backward on `N` views.
fn encoder_rates(views: usize, reps: usize, threads: usize, json: bool) -> CliResult {
    use e2plan_planners::burn::tensor::Device;
    use e2plan_planners::{IMAGE_SIDE, ImageEncoder, pixels};
    if views == 0 {
        return Err(CliError(
            "--encoder: expected at least one view, found 0".into(),
        ));
    }
    let side = IMAGE_SIDE;
    ensure_fits(
        (views as u64).saturating_mul((side * side * 3 * 4 * 8) as u64),
        format!("the encoder on {views} views"),
    )?;
    let bytes: Vec<u8> = (0..views * side * side * 3)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    let device = Device::flex();
    let encoder = ImageEncoder::new(&device); // not autodiff: batch norm uses its running statistics
    let images = pixels(&bytes, views, side, side, &device);
    let forward = median_seconds(reps, || sync(encoder.forward(images.clone())));
    let train_device = Device::flex().autodiff();
    let trained = ImageEncoder::new(&train_device);
    let images = pixels(&bytes, views, side, side, &train_device);
    let both = median_seconds(reps, || {
        let _ = trained.forward(images.clone()).sum().backward();
    });
    let flop = 2.0 * ENCODER_MACS * views as f64;
    let backward_flop = 2.0 * (2.0 * ENCODER_MACS - FIRST_LAYER_MACS as f64) * views as f64;
    let rows = [
        ("forward", forward, flop),
        ("forward + backward", both, flop + backward_flop),
    ];
    for (what, s, f) in rows {
        if json {
            say!(
                "{}",
                serde_json::json!({"encoder": what, "views": views, "s": s, "us_per_view": 1e6 * s / views as f64, "gflops": f / s / 1e9, "threads": threads})
            );
        } else {
            say!(
                "encoder {what:<18} {views} views: {:.1} ms, {:.1} µs a view, {:.1} GFLOP/s ({threads} threads)",
                1e3 * s,
                1e6 * s / views as f64,
                f / s / 1e9
            );
        }
    }
    Ok(())
}

/// Graph World at the node density of the 128-node world (S = 15) for every size, with 10
/// neighbours (fewer for graphs that have fewer other nodes).
fn bench_world(nodes: usize) -> GraphWorldConfig {
    GraphWorldConfig {
        nodes,
        k: 10.min(nodes.saturating_sub(1)),
        extent: 15.0 * (nodes as f32 / 128.0).sqrt().max(1.0),
        ..Default::default()
    }
}

fn graphs(nodes: usize, count: usize) -> CliResult<Vec<Sample>> {
    // Keep the node density of the 128-node world (S = 15) for larger graphs.
    let cfg = bench_world(nodes);
    ensure_fits(
        cfg.bytes_per_graph().saturating_mul(count as u64),
        format!("{count} graph(s) of {nodes} nodes"),
    )?;
    (0..count)
        .map(|i| Ok(generate::graph_world_sample(&cfg, 0, SplitName::Test, i)?))
        .collect()
}

fn config(args: &BenchArgs, model: Model, extent: f32) -> CliResult<PlannerConfig> {
    let choice = ModelChoice {
        grid: model.on_grid().then_some((extent.ceil() as usize, true)),
        group: match model {
            Model::SymMpVin => Some(args.group.unwrap_or(Group::dihedral(8)?)),
            Model::SymVin => Some(args.group.unwrap_or(Group::dihedral(4)?)),
            _ => None,
        },
        ..ModelChoice::new(model, PolicyHead::Continuous)
    };
    let mut config = args.preset.planner(&choice)?;
    if let (Some(policy), Model::SymMpVin) = (args.policy, model) {
        config.set_policy(policy)?;
    }
    if args.recompute_edges && matches!(model, Model::MpVin | Model::SymMpVin) {
        config.set_recompute_edges(true)?;
    }
    Ok(config)
}

/// Forces a lazily computed tensor.
fn sync(t: e2plan_planners::burn::tensor::Tensor<2>) {
    let _ = t.into_data();
}

/// `e2plan bench`.
pub fn run(args: &BenchArgs) -> CliResult {
    if args.reps == 0 {
        return Err(CliError(
            "--reps: expected at least one timed run, found 0".into(),
        ));
    }
    for &nodes in args
        .nodes
        .iter()
        .chain(std::iter::once(&args.large).filter(|&&n| n > 0))
    {
        bench_world(nodes).validate().map_err(|_| {
            CliError(format!(
                "--nodes, --large: expected graphs of at least 3 nodes, found {nodes}"
            ))
        })?;
    }
    let train_device = args.device.training_device()?;
    train_device.seed(0);
    let device = args.device.device()?;
    let threads = rayon::current_num_threads(); // the pool burn-flex and the kernels use
    if args.matmul {
        matmul_rates(args.reps, threads, args.json);
    }
    if let Some(views) = args.encoder {
        encoder_rates(views, args.reps, threads, args.json)?;
    }
    if args.visual {
        return visual_steps(args, threads);
    }
    if !args.json {
        say!(
            "e2plan bench: preset {}, device {}, {}, median of {} runs, {} threads",
            args.preset,
            args.device,
            if args.inference_only {
                "one Graph World graph per size, inference only"
            } else {
                "Graph World batches of 32 graphs"
            },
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
    for &model in &args.models {
        for &nodes in &sizes {
            // One graph, inference only: the large graph, or every size with --inference-only.
            let one_graph = args.inference_only
                || (args.large > 0 && nodes == args.large && !args.nodes.contains(&nodes));
            let own_peak = reset_peak();
            let count = if one_graph { 1 } else { 32 };
            let cfg = config(args, model, bench_world(nodes).extent)?;
            // Timed as `plan` runs each graph: a large one renumbered in locality order.
            let samples: Vec<Sample> = (graphs(nodes, count)?.into_iter())
                .map(|s| locality_renumbering(&cfg, &s).map_or(s, |(_, renumbered)| renumbered))
                .collect();
            let inputs = cfg.prepare(&samples, 0)?;
            let refs: Vec<&Sample> = inputs.iter().collect();
            let edges_total: u64 = samples.iter().map(|s| s.graph().num_edges() as u64).sum();
            let nodes_total: u64 = samples.iter().map(|s| s.graph().num_nodes() as u64).sum();
            ensure_fits(
                if one_graph {
                    cfg.inference_bytes(1, nodes_total, edges_total)
                } else {
                    cfg.step_bytes(count as u64, nodes_total, edges_total)
                },
                format!(
                    "{} {model} on {count} graph(s) of {nodes} nodes at the {} preset",
                    if one_graph {
                        "inference of"
                    } else {
                        "a training step of"
                    },
                    args.preset
                ),
            )?;
            let planner = cfg.init(&train_device)?;
            let params = planner.num_parameters();
            let train_batch = GraphBatch::new(&refs, &train_device);
            let edges: usize = samples.iter().map(|s| s.graph().num_edges()).sum();
            let head = cfg.head();
            let mut parts = Vec::new();
            let mut step_products = Vec::new();
            let mut trainer =
                (!one_graph).then(|| Trainer::new(planner.clone(), args.preset.optimizer(), head));
            let step = trainer.as_mut().map(|trainer| {
                step_products = record_products(|| trainer.step_timed(&train_batch)).1;
                median_seconds(args.reps, || parts.push(trainer.step_timed(&train_batch).1))
            });
            let inference = planner.for_inference();
            let one = GraphBatch::new(&refs[..1], &device);
            let one_products = record_products(|| sync(inference.forward(&one).actions)).1;
            let infer_one = median_seconds(args.reps, || sync(inference.forward(&one).actions));
            let infer_batch = (!one_graph).then(|| {
                let batch = GraphBatch::new(&refs, &device);
                median_seconds(args.reps, || sync(inference.forward(&batch).actions))
            });
            // The step's and the inferences' peak, before the floors allocate their operands.
            let peak = peak_resident_bytes();
            // The floors: the products alone, each timed right after the work it is the floor
            // of, `reps` pairs after one floor pass to warm up.
            let step_floor =
                trainer
                    .as_mut()
                    .zip(Floor::new(&step_products))
                    .map(|(trainer, floor)| {
                        floor.seconds();
                        Paired::measure(args.reps, &floor, || {
                            trainer.step_timed(&train_batch);
                        })
                    });
            let one_floor = Floor::new(&one_products).map(|floor| {
                floor.seconds();
                Paired::measure(args.reps, &floor, || sync(inference.forward(&one).actions))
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
                        "train_step_floor_s": step_floor.as_ref().map(|p| p.floor),
                        "train_step_floor_ratio": step_floor.as_ref().map(|p| p.ratio),
                        "train_step_floor_ratio_range": step_floor.as_ref().map(|p| p.range),
                        "infer_one_graph_floor_s": one_floor.as_ref().map(|p| p.floor),
                        "infer_one_graph_floor_ratio": one_floor.as_ref().map(|p| p.ratio),
                        "infer_one_graph_floor_ratio_range": one_floor.as_ref().map(|p| p.range),
                        "peak_resident_bytes": peak, "peak_is_own": own_peak,
                    })
                );
            } else {
                say!(
                    "{:<8} {:>6} {:>10} {:>10} {:>14} {:>14} {:>14}",
                    model,
                    if one_graph {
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
                let text = |p: &Option<Paired>| p.as_ref().map_or("-".to_string(), Paired::text);
                if step_floor.is_some() || one_floor.is_some() {
                    say!(
                        "  products alone (the floor), each timed right after the work: train step {}, 1 graph {}",
                        text(&step_floor),
                        text(&one_floor)
                    );
                }
                if peak.is_some() {
                    say!("  {}", peak_text(peak, own_peak));
                }
            }
            if args.breakdown && step.is_some() {
                // The same timed steps (the warm-up left out), each part's median.
                let part = |f: fn(&StepTimes) -> f64| median(parts[1..].iter().map(f).collect());
                let forward = part(|t| t.forward);
                let backward = part(|t| t.backward);
                let update = part(|t| t.update);
                if args.json {
                    say!(
                        "{}",
                        serde_json::json!({
                            "model": model, "nodes": nodes, "graphs": count,
                            "forward_s": forward, "backward_s": backward, "clip_update_s": update,
                        })
                    );
                } else {
                    say!(
                        "  training step: forward {:.1} ms, backward {:.1} ms, clipping + RMSprop {:.1} ms (medians)",
                        1e3 * forward,
                        1e3 * backward,
                        1e3 * update
                    );
                }
            }
            if args.reference && matches!(model, Model::MpVin | Model::SymMpVin) && !one_graph {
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

/// `peak resident size X GB`, said of a peak from [`reset_peak`] (`own`) or, where that could
/// not reset it, of the run's so far; empty where the system does not say.
fn peak_text(bytes: Option<u64>, own: bool) -> String {
    bytes.map_or(String::new(), |b| {
        format!(
            "peak resident size {:.2} GB{}",
            b as f64 / 1e9,
            if own {
                ""
            } else {
                " (the run's so far: this system cannot reset it)"
            }
        )
    })
}

/// Four views of 32×32 pixels for every free node of `sample`, bytes from a fixed hash.
fn synthetic_views(sample: Sample) -> CliResult<Sample> {
    use e2plan_planners::IMAGE_SIDE;
    use e2plan_worlds::NodeViews;
    let g = sample.graph();
    let mut rows = Vec::with_capacity(g.num_nodes());
    let mut next = 0u32;
    for i in 0..g.num_nodes() {
        rows.push((!g.is_obstacle(i)).then_some(next));
        next += u32::from(!g.is_obstacle(i));
    }
    let bytes = next as usize * 4 * IMAGE_SIDE * IMAGE_SIDE * 3;
    let block = (0..bytes)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    let views = NodeViews::new(4, IMAGE_SIDE, IMAGE_SIDE, rows, block)?;
    Ok(sample.with_views(std::sync::Arc::new(views))?)
}

/// `bench --visual`: a visual planner's training step (encoder, mapper, planner, both
/// losses, RMSprop) on batches of 32 Miniworld mazes and graphs.
fn visual_steps(args: &BenchArgs, threads: usize) -> CliResult {
    use e2plan_planners::VisualConfig;
    use e2plan_worlds::{GridWorldConfig, MiniworldGraphConfig, SplitSizes};
    let sizes = SplitSizes {
        train: 32,
        val: 0,
        test: 0,
    };
    let worlds = [
        (
            "miniworld-grid 15×15",
            generate::miniworld_grid(&GridWorldConfig { size: 15 }, sizes, 0, &|_| {})?,
        ),
        (
            "miniworld-graph 256",
            generate::miniworld_graph(&MiniworldGraphConfig::default(), sizes, 0, &|_| {})?,
        ),
    ];
    if !args.json {
        say!(
            "e2plan bench --visual: preset {}, batches of 32, four 32×32 views per free node, median of {} runs, {} threads",
            args.preset,
            args.reps,
            threads
        );
    }
    let device = args.device.training_device()?;
    for (world, data) in worlds {
        let grid = data.meta.grid_size.is_some();
        let samples: Vec<Sample> = data
            .train
            .into_iter()
            .map(synthetic_views)
            .collect::<CliResult<_>>()?;
        let views: usize = samples
            .iter()
            .map(|s| s.views().map_or(0, |v| v.rendered() * v.cameras()))
            .sum();
        for &model in &args.models {
            let choice = ModelChoice::miniworld(model, grid, 15, args.group)?;
            let cfg = PlannerConfig::Visual(VisualConfig::new(args.preset.planner(&choice)?));
            let head = cfg.head();
            let inputs = cfg.prepare(&samples, 0)?;
            let refs: Vec<&Sample> = inputs.iter().collect();
            let nodes: u64 = samples.iter().map(|s| s.graph().num_nodes() as u64).sum();
            let edges: u64 = samples.iter().map(|s| s.graph().num_edges() as u64).sum();
            ensure_fits(
                cfg.step_bytes(32, nodes, edges),
                format!("a visual {model} step at the {} preset", args.preset),
            )?;
            let own_peak = reset_peak();
            let mut trainer = Trainer::new(cfg.init(&device)?, args.preset.optimizer(), head);
            let batch = GraphBatch::new(&refs, &device);
            let mut parts = Vec::new();
            let step = median_seconds(args.reps, || parts.push(trainer.step_timed(&batch).1));
            let peak = peak_resident_bytes();
            let part = |f: fn(&StepTimes) -> f64| median(parts[1..].iter().map(f).collect());
            let (forward, backward) = (part(|t| t.forward), part(|t| t.backward));
            let mapper = cfg.visual().map_or("-", |v| v.mapper.name());
            if args.json {
                say!(
                    "{}",
                    serde_json::json!({
                        "visual": world, "model": model, "mapper": mapper, "preset": args.preset,
                        "graphs": 32, "views": views, "train_step_s": step, "forward_s": forward,
                        "backward_s": backward, "threads": threads,
                        "peak_resident_bytes": peak, "peak_is_own": own_peak,
                    })
                );
            } else {
                say!(
                    "{world:<22} {model:<10} {mapper:<5} mapper, {views} views: step {:.2} s (forward {:.2} s, backward {:.2} s); {}",
                    step,
                    forward,
                    backward,
                    peak_text(peak, own_peak)
                );
            }
        }
    }
    Ok(())
}
