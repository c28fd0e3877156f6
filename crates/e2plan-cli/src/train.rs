//! `e2plan train`, `e2plan eval` and `e2plan plan`.

use std::path::{Path, PathBuf};

use clap::Args;
use e2plan_planners::burn::module::Module;
use e2plan_planners::preset::{MODELS, ModelChoice, preset};
use e2plan_planners::run::{EpochMetrics, Run, RunConfig, score};
use e2plan_planners::train::{calibration_batches, recalibrate_batch_norm};
use e2plan_planners::{Aggregation, Backend, PlannerConfig, PolicyHead, PolicyKind};
use e2plan_symmetry::Group;
use e2plan_worlds::dataset::Generator;
use e2plan_worlds::{ActionField, Dataset, GraphJson, SplitName, WorldKind};
use indicatif::{ProgressBar, ProgressStyle};
use plotters::prelude::*;

use crate::{CliError, CliResult};

/// `e2plan train`.
#[derive(Args)]
pub struct TrainArgs {
    /// The planner.
    #[arg(long, default_value = "mp-vin", value_parser = MODELS)]
    pub model: String,
    /// MP-VIN: no-sym (absolute positions in the messages) or r2 (relative positions only);
    /// Sym-MP-VIN: r2 (R²⋊G, relative positions) or g (absolute positions).
    #[arg(long, default_value = "r2", value_parser = ["no-sym", "r2", "g"])]
    pub variant: String,
    /// Sym-MP-VIN: the symmetry group (c4, d4, c8, d8, …; default d8). SymVIN: c4 or d4
    /// (default d4).
    #[arg(long)]
    pub group: Option<Group>,
    /// MP-VIN and Sym-MP-VIN: how messages are combined at a node (default: the preset's —
    /// sum at paper, mean at cpu).
    #[arg(long, value_parser = ["sum", "mean", "max"])]
    pub aggregation: Option<String>,
    /// The dataset file (default with --resume: the run's own).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// The new run directory.
    #[arg(long, required_unless_present = "resume")]
    pub out: Option<PathBuf>,
    /// Continue an interrupted run from its last finished epoch.
    #[arg(long, conflicts_with = "out")]
    pub resume: Option<PathBuf>,
    /// Epochs (default: the preset's).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// paper (the paper's recipe) or cpu (smaller, for this kind of machine).
    #[arg(long, default_value = "cpu", value_parser = ["paper", "cpu"])]
    pub preset: String,
    /// Action head (default: continuous on Graph World, discrete on Grid World).
    #[arg(long, value_parser = ["continuous", "discrete"])]
    pub head: Option<String>,
    /// Seed of initialisation, batching and rollout starts.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// cpu (burn-flex) or wgpu (a GPU; needs a build with `--features wgpu`). A resumed run
    /// keeps the device it was started on.
    #[arg(long, default_value = "cpu", conflicts_with = "resume")]
    pub device: Backend,
    /// Precise batch norm: before each validation, re-estimate the batch-norm statistics with
    /// the current weights from this many training-mode passes over training batches (no
    /// weight change; 0 = off, the running averages kept during training).
    #[arg(long, default_value_t = 0, conflicts_with = "resume")]
    pub precise_bn: usize,
    /// Sym-MP-VIN's policy layer: equivariant (the default), or plain — a non-equivariant
    /// message passing on Q's channels, as the authors' release offers.
    #[arg(long, value_parser = ["equivariant", "plain"])]
    pub policy: Option<String>,
}

/// `--policy equivariant|plain` as a [`PolicyKind`].
pub fn policy_kind(policy: &str) -> PolicyKind {
    if policy == "plain" {
        PolicyKind::Plain
    } else {
        PolicyKind::Equivariant
    }
}

impl TrainArgs {
    fn sym_mp_vin_group(&self) -> Group {
        self.group
            .unwrap_or_else(|| Group::dihedral(8).expect("D8 exists"))
    }

    fn sym_vin_group(&self) -> Group {
        self.group
            .unwrap_or_else(|| Group::dihedral(4).expect("D4 exists"))
    }
}

/// The grid of VIN and SymVIN for a dataset: Grid World's own mazes, or Graph World
/// discretised onto `⌈S⌉ × ⌈S⌉` cells (SPEC §4.2).
fn vin_grid(model: &str, data: &Dataset, path: &Path) -> CliResult<(usize, bool)> {
    match (&data.meta.world, &data.meta.generator, data.meta.grid_size) {
        (WorldKind::GridWorld, _, Some(m)) => Ok((m, false)),
        (WorldKind::GraphWorld, Generator::GraphWorld(c), _) => {
            Ok((c.extent.ceil() as usize, true))
        }
        _ => Err(CliError(format!(
            "{}: --model {model} expected a grid-world dataset or a generated graph-world dataset, found {} without a grid size or extent",
            path.display(),
            data.meta.world.name()
        ))),
    }
}

/// `e2plan train`.
pub fn run(args: &TrainArgs) -> CliResult {
    train(args).map(|_| ())
}

/// Trains as `e2plan train` does and returns the best checkpoint's test metrics.
pub fn train(args: &TrainArgs) -> CliResult<(e2plan_worlds::EvalReport, PathBuf)> {
    // Refuse a device this build lacks before anything is written.
    args.device.device()?;
    let (run, data) = if let Some(dir) = &args.resume {
        let mut run = Run::open(dir)?;
        if let Some(e) = args.epochs {
            run.config.epochs = e;
        }
        let data = Dataset::read(args.data.as_deref().unwrap_or(&run.config.data))?;
        (run, data)
    } else {
        let data_path = args
            .data
            .clone()
            .ok_or_else(|| CliError("--data expected a dataset file, found none".into()))?;
        let data = Dataset::read(&data_path)?;
        let head = match args.head.as_deref() {
            Some("discrete") => PolicyHead::Discrete,
            Some(_) => PolicyHead::Continuous,
            None if data.meta.world == WorldKind::GridWorld => PolicyHead::Discrete,
            None => PolicyHead::Continuous,
        };
        if head == PolicyHead::Discrete && data.meta.world != WorldKind::GridWorld {
            return Err(CliError(format!(
                "{}: --head discrete expected a grid-world dataset, found {}",
                data_path.display(),
                data.meta.world.name()
            )));
        }
        let choice = ModelChoice {
            model: args.model.clone(),
            variant: args.variant.clone(),
            head,
            aggregation: args.aggregation.as_deref().map(|a| match a {
                "mean" => Aggregation::Mean,
                "max" => Aggregation::Max,
                _ => Aggregation::Sum,
            }),
            grid: if args.model == "vin" || args.model == "sym-vin" {
                Some(vin_grid(&args.model, &data, &data_path)?)
            } else {
                None
            },
            group: match args.model.as_str() {
                "sym-mp-vin" => Some(args.sym_mp_vin_group()),
                // SymVIN's default is the paper's D4 (D8 has no exact grid convolution).
                "sym-vin" => Some(args.sym_vin_group()),
                _ => None,
            },
        };
        let (mut planner, optimizer, epochs) = preset(&args.preset, &choice)?;
        if let Some(policy) = &args.policy {
            planner.set_policy(policy_kind(policy))?;
        }
        let plain =
            matches!(&planner, PlannerConfig::SymMpVin(c) if c.policy_kind() == PolicyKind::Plain);
        let config = RunConfig {
            model: args.model.clone(),
            variant: if args.model == "mp-vin" {
                args.variant.clone()
            } else if args.model == "sym-mp-vin" {
                let policy = if plain { "-plain-policy" } else { "" };
                format!("{}-{}{policy}", args.variant, args.sym_mp_vin_group())
            } else if args.model == "sym-vin" {
                args.sym_vin_group().to_string()
            } else {
                "-".into()
            },
            preset: args.preset.clone(),
            planner,
            optimizer,
            epochs: args.epochs.unwrap_or(epochs),
            seed: args.seed,
            data: std::path::absolute(&data_path).unwrap_or(data_path),
            backend: args.device,
            precise_bn: args.precise_bn,
        };
        let out = args
            .out
            .as_ref()
            .expect("clap requires --out without --resume");
        let run = Run::create(out, config)?;
        (run, data)
    };
    if data.train.is_empty() || data.val.is_empty() {
        return Err(CliError(format!(
            "{}: expected train and val splits with graphs, found {} and {}",
            run.config.data.display(),
            data.train.len(),
            data.val.len()
        )));
    }
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(
            "epoch {prefix} [{bar:30}] {pos}/{len} loss {msg} ({elapsed})",
        )
        .expect("template")
        .progress_chars("=> "),
    );
    let epochs = run.config.epochs;
    let mut history: Vec<(f32, f64)> = read_history(&run.dir().join("metrics.csv"));
    let title = curves_title(&run);
    let mut on_epoch = |m: &EpochMetrics| {
        bar.suspend(|| {
            say!(
                "epoch {}/{}  loss {:.4}  val success {:.2}% (all starts {:.2}%, SPL {:.3})  {:.1} s",
                m.epoch,
                epochs,
                m.train_loss,
                100.0 * m.val.success_rate,
                100.0 * m.val.success_rate_all_starts,
                m.val.spl,
                m.seconds
            )
        });
        history.push((m.train_loss, m.val.success_rate));
        if !history.is_empty() {
            let _ = crate::render::write_picture(&run.dir().join("curves.png"), |tmp| {
                draw_curves(&history, &title, tmp)
            });
        }
        bar.set_prefix(format!("{}/{}", m.epoch + 1, epochs));
        bar.set_position(0);
    };
    bar.set_prefix(format!(
        "{}/{}",
        run.state()?.map_or(1, |s| s.epochs_done + 1),
        epochs
    ));
    let on_step = |b: usize, n: usize, loss: f32| {
        bar.set_length(n as u64);
        bar.set_position(b as u64 + 1);
        bar.set_message(format!("{loss:.4}"));
    };
    let test = run.train(&data, &mut on_epoch, &on_step)?;
    bar.finish_and_clear();
    say!(
        "test (best checkpoint): success {:.2}% (all starts {:.2}%), SPL {:.3}, action agreement {:.2}%  → {}",
        100.0 * test.success_rate,
        100.0 * test.success_rate_all_starts,
        test.spl,
        100.0 * test.action_agreement,
        run.dir().display()
    );
    Ok((test, run.dir().to_owned()))
}

/// "sym-mp-vin r2-D8, cpu preset, seed 0: g128-r2d8-s0" (the variant left out where it is "-").
fn curves_title(run: &Run) -> String {
    let c = &run.config;
    let variant = if c.variant == "-" {
        String::new()
    } else {
        format!(" {}", c.variant)
    };
    let name = run
        .dir()
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!(
        "{}{variant}, {} preset, seed {}: {name}",
        c.model, c.preset, c.seed
    )
}

fn read_history(path: &Path) -> Vec<(f32, f64)> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((f.get(1)?.parse().ok()?, f.get(2)?.parse().ok()?))
        })
        .collect()
}

/// Learning curves, one point per epoch: the training loss (top) and the validation success
/// from a random start, in % (bottom), with the best epoch — the kept checkpoint: the first
/// epoch of highest validation success, as `Run::train` chooses it — marked.
pub(crate) fn draw_curves(history: &[(f32, f64)], title: &str, path: &Path) -> Result<(), String> {
    let e = |e: DrawingAreaErrorKind<_>| e.to_string();
    let area = BitMapBackend::new(path, (720, 600)).into_drawing_area();
    area.fill(&WHITE).map_err(e)?;
    let area = area.titled(title, ("sans-serif", 18)).map_err(e)?;
    let (top, bottom) = area.split_vertically(275);
    let epoch = |i: usize| (i + 1) as f64;
    let x_end = (history.len() as f64).max(2.0);
    let max_loss = history
        .iter()
        .map(|p| f64::from(p.0))
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max)
        .max(1e-6);
    let best = history
        .iter()
        .enumerate()
        .fold(None::<(usize, f64)>, |b, (i, p)| match b {
            Some((_, s)) if s >= p.1 => b,
            _ => Some((i, p.1)),
        });
    let panels = [
        (
            &top,
            "training loss",
            max_loss * 1.05,
            RGBColor(200, 60, 40),
        ),
        (
            &bottom,
            "validation success, random start (%)",
            100.0,
            RGBColor(40, 110, 200),
        ),
    ];
    for (panel, (on, y_desc, y_end, colour)) in panels.into_iter().enumerate() {
        let mut chart = ChartBuilder::on(on)
            .margin(12)
            .x_label_area_size(38)
            .y_label_area_size(60)
            .build_cartesian_2d(1.0..x_end, 0.0..y_end)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("epoch")
            .y_desc(y_desc)
            .x_labels(history.len().clamp(2, 12))
            .x_label_formatter(&|x| format!("{x:.0}"))
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 14))
            .light_line_style(WHITE)
            .draw()
            .map_err(e)?;
        let y = |p: &(f32, f64)| {
            if panel == 0 {
                f64::from(p.0)
            } else {
                100.0 * p.1
            }
        };
        let points = history.iter().enumerate().map(|(i, p)| (epoch(i), y(p)));
        chart
            .draw_series(LineSeries::new(points, colour.stroke_width(2)).point_size(3))
            .map_err(e)?;
        if let (1, Some((i, s))) = (panel, best) {
            let at = (epoch(i), 100.0 * s);
            chart
                .draw_series([Circle::new(at, 7, BLACK.stroke_width(2))])
                .map_err(e)?;
            let label = format!("best: epoch {}, {:.2} %", i + 1, 100.0 * s);
            let anchor = (1.0 + 0.02 * (x_end - 1.0), 92.0);
            chart
                .draw_series([Text::new(label, anchor, ("sans-serif", 14))])
                .map_err(e)?;
        }
    }
    area.present().map_err(e)
}

/// `e2plan eval`.
#[derive(Args)]
pub struct EvalArgs {
    /// Run directories (several: mean ± std over them, e.g. one per seed).
    #[arg(long, required = true)]
    pub run: Vec<PathBuf>,
    /// The dataset file.
    #[arg(long)]
    pub data: PathBuf,
    /// train, val or test.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Seed of the rollout starts.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
    /// cpu (burn-flex) or wgpu (a GPU; needs a build with `--features wgpu`).
    #[arg(long, default_value = "cpu")]
    pub device: Backend,
    /// Precise batch norm: re-estimate each run's batch-norm statistics with this many
    /// training-mode passes over batches of the dataset's training split before scoring
    /// (0 = off: the statistics saved with the checkpoint).
    #[arg(long, default_value_t = 0)]
    pub precise_bn: usize,
    /// Score the last checkpoint instead of the best one.
    #[arg(long)]
    pub last: bool,
}

fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 {
        xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var.sqrt())
}

/// `e2plan eval`.
pub fn eval(args: &EvalArgs) -> CliResult {
    let split: SplitName = args.split.parse()?;
    let data = Dataset::read(&args.data)?;
    let device = args.device.device()?;
    let mut reports = Vec::new();
    for dir in &args.run {
        let run = Run::open(dir)?;
        let mut model = if args.last {
            run.last_model(&device)?
        } else {
            run.best_model(&device)?
        };
        if args.precise_bn > 0 {
            let cfg = &run.config;
            let train = cfg.planner.prepare(&data.train, cfg.seed)?;
            let batches = calibration_batches(&train, cfg.optimizer.batch_size, cfg.seed, 0);
            let training = args.device.training_device()?;
            model = recalibrate_batch_norm(&model, &batches, args.precise_bn, &training)
                .valid()
                .fork(&device);
        }
        reports.push(score(
            &run.config.planner,
            &model,
            data.split(split),
            args.seed,
            &device,
        )?);
    }
    let field = |f: fn(&e2plan_worlds::EvalReport) -> f64| {
        mean_std(&reports.iter().map(f).collect::<Vec<_>>())
    };
    let rows = [
        ("success_rate", field(|r| r.success_rate)),
        (
            "success_rate_all_starts",
            field(|r| r.success_rate_all_starts),
        ),
        ("spl", field(|r| r.spl)),
        ("action_agreement", field(|r| r.action_agreement)),
    ];
    if args.json {
        let summary: serde_json::Map<String, serde_json::Value> = rows
            .iter()
            .map(|(k, (m, s))| (k.to_string(), serde_json::json!({ "mean": m, "std": s })))
            .collect();
        say!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({ "runs": args.run, "split": split.name(), "reports": reports, "summary": summary })
            )?
        );
    } else {
        say!(
            "{} run(s) on the {} split of {} ({} graphs), rollout seed {}:",
            reports.len(),
            split.name(),
            args.data.display(),
            data.split(split).len(),
            args.seed
        );
        for (k, (m, s)) in rows {
            let pct = k != "spl";
            let scale = if pct { 100.0 } else { 1.0 };
            say!(
                "  {k:<25} {:.2} ± {:.2}{}",
                scale * m,
                scale * s,
                if pct { " %" } else { "" }
            );
        }
    }
    Ok(())
}

/// `e2plan plan`.
#[derive(Args)]
pub struct PlanArgs {
    /// The run directory (its best checkpoint is used).
    #[arg(long)]
    pub run: PathBuf,
    /// A graph in the JSON interchange format.
    #[arg(long)]
    pub graph: PathBuf,
    /// Print `{"actions": [...], "values": [...]}`, one entry per node.
    #[arg(long)]
    pub json: bool,
    /// Also draw the value field and action arrows to this PNG.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// cpu (burn-flex) or wgpu (a GPU; needs a build with `--features wgpu`).
    #[arg(long, default_value = "cpu")]
    pub device: Backend,
}

/// `e2plan plan`.
pub fn plan(args: &PlanArgs) -> CliResult {
    let run = Run::open(&args.run)?;
    let (json, _) = GraphJson::read(&args.graph)?;
    let sample = json
        .to_sample()
        .map_err(|e| CliError(format!("{}: {e}", args.graph.display())))?;
    let device = args.device.device()?;
    let model = run.best_model(&device)?;
    let (field, values) = run
        .config
        .planner
        .plan(&model, &sample, &device)
        .map_err(|e| CliError(format!("{}: {e}", args.graph.display())))?;
    let actions: Vec<serde_json::Value> = match &field {
        ActionField::Continuous(a) => a.iter().map(|v| serde_json::json!(v)).collect(),
        ActionField::Discrete(a) => a
            .iter()
            .map(|v| serde_json::json!(v.map(|x| x as u8)))
            .collect(),
    };
    if let Some(png) = &args.png {
        crate::generate::check_out(png)?;
        let arrows: Vec<Option<[f32; 2]>> = (0..sample.graph().num_nodes())
            .map(|i| field.vector(i))
            .collect();
        crate::render::draw_graph_to(&sample, &arrows, Some(&values), png)?;
    }
    if args.json {
        say!(
            "{}",
            serde_json::to_string(&serde_json::json!({ "actions": actions, "values": values }))?
        );
    } else {
        let report = e2plan_worlds::metric::evaluate(
            std::slice::from_ref(&sample),
            std::slice::from_ref(&field),
            0,
            e2plan_worlds::metric::Budget::TwiceNodes,
        )?;
        say!(
            "{}: {} nodes; the planner reaches the goal from {:.2}% of {} valid starts (action agreement with Dijkstra {:.2}%)",
            args.graph.display(),
            sample.graph().num_nodes(),
            100.0 * report.success_rate_all_starts,
            report.starts,
            100.0 * report.action_agreement
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The curves carry text (title, axis labels, the best-epoch note), so drawing them fails
    /// with FontUnavailable unless the embedded font registers; one epoch and several draw.
    #[test]
    fn learning_curves_draw_with_the_embedded_font() {
        let dir = tempfile::tempdir().unwrap();
        let history = [(2.1f32, 0.05f64), (1.4, 0.30), (0.9, 0.30), (f32::NAN, 0.2)];
        for n in [1, history.len()] {
            let path = dir.path().join(format!("curves-{n}.png"));
            crate::render::write_picture(&path, |tmp| {
                draw_curves(&history[..n], "mp-vin r2, cpu preset, seed 0: test", tmp)
            })
            .unwrap_or_else(|e| panic!("{}", e.0));
            let png = std::fs::read(&path).unwrap();
            assert_eq!(&png[1..4], b"PNG");
        }
    }
}
