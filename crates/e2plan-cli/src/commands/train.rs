//! `e2plan train`: a planner trained by imitation of the expert into a run directory.

use std::path::{Path, PathBuf};

use clap::Args;
use e2plan_planners::{
    Aggregation, Backend, EpochMetrics, MapperKind, Model, ModelChoice, OptimizerSettings,
    PlannerConfig, PolicyHead, PolicyKind, Preset, Run, RunConfig, Variant, VisualConfig,
    VisualTask, check_k,
};
use e2plan_symmetry::Group;
use e2plan_worlds::dataset::Generator;
use e2plan_worlds::grid::MAX_SIZE;
use e2plan_worlds::{Dataset, EvalReport, ViewKind, Views, WorldKind};
use indicatif::{ProgressBar, ProgressStyle};

use crate::files::ensure_fits;
use crate::plot::{draw_curves, write_picture};
use crate::{CliError, CliResult};

/// `e2plan train`.
#[derive(Args)]
pub struct TrainArgs {
    /// The planner.
    #[arg(long, value_enum, default_value_t = Model::MpVin)]
    pub model: Model,
    /// MP-VIN: no-sym (absolute positions in the messages) or r2 (relative positions only);
    /// Sym-MP-VIN: r2 (R²⋊G, relative positions) or g (absolute positions). Default r2.
    #[arg(long, value_enum)]
    pub variant: Option<Variant>,
    /// Sym-MP-VIN: the symmetry group (c4, d4, c8, d8, …; default d8). SymVIN: c4, d4, c8 or
    /// d8 (default d4).
    #[arg(long)]
    pub group: Option<Group>,
    /// MP-VIN and Sym-MP-VIN: how messages are combined at a node (default: the preset's —
    /// sum at paper, mean at cpu).
    #[arg(long, value_enum)]
    pub aggregation: Option<Aggregation>,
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
    /// Graphs per training batch (default: the preset's, 32 at both presets); every other
    /// optimizer setting stays the preset's.
    #[arg(long, conflicts_with = "resume")]
    pub batch_size: Option<usize>,
    /// Every hyperparameter at once: the paper's, or smaller for a CPU.
    #[arg(long, value_enum, default_value_t = Preset::Cpu)]
    pub preset: Preset,
    /// Action head (default: continuous on Graph World, discrete on Grid World).
    #[arg(long, value_enum)]
    pub head: Option<PolicyHead>,
    /// Seed of initialisation, batching and rollout starts.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// cpu (burn-flex) or wgpu (a GPU; needs a build with `--features wgpu`). A resumed run
    /// keeps the device it was started on.
    #[arg(long, value_enum, default_value_t = Backend::Cpu, conflicts_with = "resume")]
    pub device: Backend,
    /// Precise batch norm: before each validation, re-estimate the batch-norm statistics with
    /// the current weights from this many training-mode passes over training batches (no
    /// weight change; 0 = off, the running averages kept during training).
    #[arg(long, default_value_t = 0, conflicts_with = "resume")]
    pub precise_bn: usize,
    /// Sym-MP-VIN's policy layer: equivariant (the default), or plain — a non-equivariant
    /// message passing on Q's channels, as the authors' release offers.
    #[arg(long, value_enum)]
    pub policy: Option<PolicyKind>,
    /// Value-iteration steps K (default: the preset's, 20; the paper uses 40 on 27×27 mazes).
    #[arg(long, conflicts_with = "resume")]
    pub k: Option<usize>,
    /// The views file of a Miniworld layout (`scripts/miniworld_render.py`): the planner
    /// navigates from images, behind an image encoder and a mapper that predicts the
    /// occupancy it plans on (a resumed run reads the run's own unless given).
    #[arg(long)]
    pub views: Option<PathBuf>,
    /// With --views: the mapper — plain (graph planners), lift (Sym-MP-VIN: equivariant) or
    /// grid (VIN, SymVIN). Default: grid for the grid planners, lift for Sym-MP-VIN, plain
    /// otherwise.
    #[arg(long, value_enum, requires = "views", conflicts_with = "resume")]
    pub mapper: Option<MapperKind>,
    /// With --views: λ, the weight of the mapper's occupancy loss beside the planner's
    /// (the paper's 1).
    #[arg(long, requires = "views", conflicts_with = "resume")]
    pub map_weight: Option<f32>,
    /// Less memory: MP-VIN recomputes the messages' per-edge activations in the backward
    /// instead of keeping them (one more matrix product per layer application; the same
    /// numbers to the bit), Sym-MP-VIN its value-iteration layer's per-node first-layer rows
    /// (the same numbers to float32 round-off); `docs/performance.md`, Memory. A resumed run
    /// keeps its choice.
    #[arg(long, conflicts_with = "resume")]
    pub recompute_edges: bool,
}

impl TrainArgs {
    /// The arguments of `e2plan train --data DATA --out OUT --model MODEL` with every other
    /// flag at its default.
    pub fn new(model: Model, data: PathBuf, out: PathBuf) -> Self {
        Self {
            model,
            variant: None,
            group: None,
            aggregation: None,
            data: Some(data),
            out: Some(out),
            resume: None,
            epochs: None,
            batch_size: None,
            preset: Preset::Cpu,
            head: None,
            seed: 0,
            device: Backend::Cpu,
            precise_bn: 0,
            policy: None,
            k: None,
            views: None,
            mapper: None,
            map_weight: None,
            recompute_edges: false,
        }
    }

    /// The group the planner is built over: the flag's, or the paper's default (D8 for
    /// Sym-MP-VIN, D4 for SymVIN, whose D8 has no exact grid convolution); none for the
    /// planners without one.
    pub fn group(&self) -> Option<Group> {
        let default = match self.model {
            Model::SymMpVin => 8,
            Model::SymVin => 4,
            _ => return None,
        };
        Some(
            self.group
                .unwrap_or_else(|| Group::dihedral(default).expect("D4 and D8 exist")),
        )
    }
}

/// The grid of VIN and SymVIN for a dataset: Grid World's own mazes, or Graph World
/// discretised onto `⌈S⌉ × ⌈S⌉` cells (`docs/worlds.md`).
fn vin_grid(model: Model, data: &Dataset, path: &Path) -> CliResult<(usize, bool)> {
    match (&data.meta.world, &data.meta.generator, data.meta.grid_size) {
        (WorldKind::GridWorld, _, Some(m)) => Ok((m, false)),
        (WorldKind::GraphWorld, Generator::GraphWorld(c), _) => {
            let side = c.extent.ceil();
            if !(1.0..=MAX_SIZE as f32).contains(&side) {
                return Err(CliError(format!(
                    "{}: --model {model} expected a graph-world extent that discretises onto 1 to {MAX_SIZE} cells a side, found field `metadata.generator.extent` {}",
                    path.display(),
                    c.extent
                )));
            }
            Ok((side as usize, true))
        }
        // A graph layout stands in its maze: the grid is the maze's.
        (WorldKind::GraphWorld, Generator::MiniworldGraph(c), _) => Ok((c.maze_size, true)),
        _ => Err(CliError(format!(
            "{}: --model {model} expected a grid-world dataset or a generated graph-world dataset, found {} without a grid size or extent",
            path.display(),
            data.meta.world.name()
        ))),
    }
}

impl TrainArgs {
    /// Refuses flags that the chosen planner has no use for, and zero epochs, before anything
    /// is read or written.
    fn check(&self) -> CliResult {
        if self.epochs == Some(0) {
            return Err(CliError(
                "--epochs: expected at least one epoch, found 0".into(),
            ));
        }
        if self.batch_size == Some(0) {
            return Err(CliError(
                "--batch-size: expected at least one graph a batch, found 0".into(),
            ));
        }
        if let Some(k) = self.k {
            // The planners' own bound, named as the flag.
            check_k(k).map_err(|e| CliError(format!("--{e}")))?;
        }
        if self.resume.is_some() {
            return Ok(());
        }
        let message_passing = matches!(self.model, Model::MpVin | Model::SymMpVin);
        let unused = [
            (
                self.variant.is_some() && !message_passing,
                "--variant",
                "mp-vin or sym-mp-vin",
            ),
            (
                self.aggregation.is_some() && !message_passing,
                "--aggregation",
                "mp-vin or sym-mp-vin",
            ),
            (
                self.group.is_some() && !matches!(self.model, Model::SymMpVin | Model::SymVin),
                "--group",
                "sym-mp-vin or sym-vin",
            ),
        ];
        match unused.iter().find(|(given, ..)| *given) {
            Some((_, flag, models)) => Err(CliError(format!(
                "{flag}: expected --model {models}, the planners it applies to, found --model {}",
                self.model
            ))),
            None => Ok(()),
        }
    }
}

/// `e2plan train`.
pub fn run(args: &TrainArgs) -> CliResult {
    train(args).map(|_| ())
}

/// Trains as `e2plan train` does and returns the best checkpoint's test metrics.
pub fn train(args: &TrainArgs) -> CliResult<(EvalReport, PathBuf)> {
    // Refuse a device this build lacks, and flags without use, before anything is written.
    args.device.device()?;
    args.check()?;
    let (run, data) = if let Some(dir) = &args.resume {
        let mut run = Run::open(dir)?;
        if let Some(e) = args.epochs {
            run.config.epochs = e;
        }
        let mut data = Dataset::read(args.data.as_deref().unwrap_or(&run.config.data))?;
        if let Some(views) = args.views.as_ref().or(run.config.views.as_ref()) {
            attach_views(views, &mut data)?;
        }
        (run, data)
    } else {
        let data_path = args
            .data
            .clone()
            .ok_or_else(|| CliError("--data expected a dataset file, found none".into()))?;
        let mut data = Dataset::read(&data_path)?;
        if let Some(views) = &args.views {
            attach_views(views, &mut data)?;
        }
        if let Generator::MiniworldSemantic(_) = &data.meta.generator {
            // Its goal must be found in the images: training on the goal flag would be
            // another task.
            if args.views.is_none() {
                return Err(CliError(format!(
                    "{}: expected --views with a miniworld-semantic layout, whose goal is given only by images, found none",
                    data_path.display()
                )));
            }
        }
        let config = new_config(args, &data, &data_path)?;
        fits_one_step(&config, &data)?;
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
    let mut history: Vec<(f32, f64)> = run
        .metrics()
        .iter()
        .map(|m| (m.train_loss, m.val_success))
        .collect();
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
            let _ = write_picture(&run.dir().join("curves.png"), |tmp| {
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

/// The configuration of a new run of `args` on `data` (read from `data_path`): the preset's
/// hyperparameters with the flags' changes.
///
/// # Errors
/// A flag that does not fit the planner or the data.
pub fn new_config(args: &TrainArgs, data: &Dataset, data_path: &Path) -> CliResult<RunConfig> {
    let head = args.head.unwrap_or(match data.meta.world {
        WorldKind::GridWorld => PolicyHead::Discrete,
        WorldKind::GraphWorld => PolicyHead::Continuous,
    });
    if head == PolicyHead::Discrete && data.meta.world != WorldKind::GridWorld {
        return Err(CliError(format!(
            "{}: --head discrete expected a grid-world dataset, found {}",
            data_path.display(),
            data.meta.world.name()
        )));
    }
    let choice = ModelChoice {
        model: args.model,
        variant: args.variant.unwrap_or(Variant::R2),
        head,
        aggregation: args.aggregation,
        grid: if args.model.on_grid() {
            Some(vin_grid(args.model, data, data_path)?)
        } else {
            None
        },
        group: args.group(),
    };
    let mut planner = args.preset.planner(&choice)?;
    if let Some(policy) = args.policy {
        planner.set_policy(policy)?;
    }
    if let Some(k) = args.k {
        planner.set_k(k);
    }
    if args.recompute_edges {
        planner.set_recompute_edges(true)?;
    }
    if args.views.is_some() {
        let mut visual = VisualConfig::new(planner);
        if let Some(mapper) = args.mapper {
            visual.mapper = mapper;
        }
        if let Some(w) = args.map_weight {
            if !(w.is_finite() && w >= 0.0) {
                return Err(CliError(format!(
                    "--map-weight: expected a finite weight ≥ 0, found {w}"
                )));
            }
            visual.map_weight = w;
        }
        fit_to_data(&mut visual, &data.meta.generator, &data.train);
        visual.check()?;
        planner = PlannerConfig::Visual(visual);
        // Views of the wrong shape are refused before the run directory exists.
        planner.prepare(&data.train, args.seed)?;
        planner.prepare(&data.val, args.seed)?;
    }
    Ok(RunConfig {
        preset: args.preset,
        planner,
        optimizer: OptimizerSettings {
            batch_size: args
                .batch_size
                .unwrap_or(args.preset.optimizer().batch_size),
            ..args.preset.optimizer()
        },
        epochs: args.epochs.unwrap_or(args.preset.epochs()),
        seed: args.seed,
        data: std::path::absolute(data_path).unwrap_or(data_path.to_owned()),
        data_fingerprint: Some(data.fingerprint()),
        backend: args.device,
        precise_bn: args.precise_bn,
        views: args
            .views
            .as_ref()
            .map(|v| std::path::absolute(v).unwrap_or(v.to_owned())),
    })
}

/// Fits a visual planner's configuration to the data it reads: the cameras of the views
/// `samples` carry, the width of precomputed features when they are not images (the mapper
/// reads them, no image encoder), and for the semantic task (`generator`) its goal, success
/// radius and, at level b, the target categories given beside the views.
pub fn fit_to_data(
    visual: &mut VisualConfig,
    generator: &Generator,
    samples: &[e2plan_worlds::Sample],
) {
    let first = samples.first().and_then(|s| s.views());
    if let Some(v) = first {
        visual.cameras = v.cameras();
        if let ViewKind::Features { width } = v.kind() {
            visual.features = Some(width);
        }
    }
    if let Generator::MiniworldSemantic(c) = generator {
        visual.task = VisualTask::Goal {
            success_radius: f64::from(c.success_radius),
        };
        visual.targets = first.and_then(|v| v.target()).map_or(0, |t| t.of);
    }
}

/// Opens the views file `path` against `data` (its layout) and attaches every graph's images
/// to its sample.
///
/// # Errors
/// The views reader's one-line refusals (another layout, shapes, rendered ⇔ free).
pub fn attach_views(path: &Path, data: &mut Dataset) -> CliResult {
    let mut views = Views::open(path, data)?;
    views.attach(data)?;
    Ok(())
}

/// Refuses a planner whose training step on a batch of the dataset's largest training graphs
/// would not fit in this machine's memory.
pub fn fits_one_step(config: &RunConfig, data: &Dataset) -> CliResult {
    let batch = largest_batch(config, data);
    let largest = data
        .train
        .iter()
        .map(|s| (s.graph().num_nodes() as u64, s.graph().num_edges() as u64))
        .max()
        .unwrap_or((0, 0));
    let need = config.planner.step_bytes(
        batch,
        largest.0.saturating_mul(batch),
        largest.1.saturating_mul(batch),
    );
    ensure_fits(
        need,
        format!(
            "a training step of {} (its widths, K = {}, and batches of {batch} graphs)",
            config.planner.name(),
            config.planner.k()
        ),
    )
}

/// The largest batch training makes: the batch size, or the whole training split when it
/// is smaller.
pub fn largest_batch(config: &RunConfig, data: &Dataset) -> u64 {
    (config.optimizer.batch_size.max(1) as u64).min(data.train.len().max(1) as u64)
}

/// "sym-mp-vin r2-D8, cpu preset, seed 0: g128-r2d8-s0" (the variant left out where it is "-").
fn curves_title(run: &Run) -> String {
    let c = &run.config;
    let variant = match c.planner.variant_label() {
        label if label == "-" => String::new(),
        label => format!(" {label}"),
    };
    let name = run
        .dir()
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!(
        "{}{variant}, {} preset, seed {}: {name}",
        c.planner.name(),
        c.preset,
        c.seed
    )
}
