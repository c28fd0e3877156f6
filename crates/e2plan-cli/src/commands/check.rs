//! `e2plan check-equivariance`: the equivariance checker (`docs/equivariance.md`) on a fresh
//! or trained planner.

use std::path::{Path, PathBuf};

use clap::Args;
use e2plan_planners::burn::tensor::Device;
use e2plan_planners::{
    CheckOptions, EquivarianceReport, MapperKind, Mode, Model, ModelChoice, PlannerConfig,
    PolicyHead, PolicyKind, Preset, Run, Transform, Variant, VisualConfig, calibrate_batch_norm,
    check_equivariance,
};
use e2plan_symmetry::Group;
use e2plan_worlds::dataset::Generator;
use e2plan_worlds::{
    Dataset, GraphWorldConfig, GridWorldConfig, Sample, SplitName, SplitSizes, WorldKind, generate,
};

use crate::commands::train::attach_views;
use crate::files::ensure_fits;
use crate::{CliError, CliResult};

/// Training-mode passes that set a fresh planner's running statistics (momentum 0.1: the
/// initial values keep a weight of 0.9³⁰ ≈ 4 %).
const CALIBRATION_PASSES: usize = 30;

/// `e2plan check-equivariance`.
#[derive(Args)]
pub struct CheckArgs {
    /// The planner (ignored with --run, which names its own): a graph planner, sym-mp-vin,
    /// mp-vin, gcn-vin or gat-vin (the grid planners' tests turn their mazes instead).
    #[arg(long, value_enum, default_value_t = Model::SymMpVin)]
    pub model: Model,
    /// sym-mp-vin: r2 (R²⋊G) or g; mp-vin: r2 or no-sym.
    #[arg(long, value_enum, default_value_t = Variant::R2)]
    pub variant: Variant,
    /// The group to check under (for sym-mp-vin also the planner's group; default: a run's
    /// own group, else D8).
    #[arg(long)]
    pub group: Option<Group>,
    /// A trained run to check (default: fresh weights of the chosen preset).
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// Graphs to check on: the test split of this dataset (default: generated Graph World
    /// graphs, or Grid World mazes as graphs for a discrete head).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// How many graphs.
    #[arg(long, default_value_t = 2)]
    pub graphs: usize,
    /// Preset of the fresh weights.
    #[arg(long, value_enum, default_value_t = Preset::Cpu)]
    pub preset: Preset,
    /// Value-iteration steps K of the fresh weights (default: the preset's).
    #[arg(long)]
    pub k: Option<usize>,
    /// Action head of the fresh weights.
    #[arg(long, value_enum, default_value_t = PolicyHead::Continuous)]
    pub head: PolicyHead,
    /// train (batch statistics) or eval (running statistics); default: both, in turn.
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
    /// Seed of the weights, generated graphs, centres and translations.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Relative error below which a check passes.
    #[arg(long, default_value_t = 1e-4)]
    pub tolerance: f64,
    /// Exit with status 1 unless every group element and translation passes.
    #[arg(long)]
    pub strict: bool,
    /// Check the per-edge reference message passing instead of the fast form.
    #[arg(long)]
    pub reference: bool,
    /// Print one JSON object per mode instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Policy layer of fresh Sym-MP-VIN weights: equivariant (default) or plain (not
    /// equivariant: the checker then shows the actions failing).
    #[arg(long, value_enum)]
    pub policy: Option<PolicyKind>,
    /// The views file of the layout --data names (default with --run: the run's own, for a
    /// visual run): the planner is checked from its images, under the rotations by whole
    /// camera steps (positions turned, every node's views shifted) and translations.
    #[arg(long)]
    pub views: Option<PathBuf>,
    /// With --views and fresh weights: the mapper (default: lift for sym-mp-vin, plain for
    /// the others).
    #[arg(long, value_enum, requires = "views")]
    pub mapper: Option<MapperKind>,
}

/// The graphs to check on, and the generator of the dataset they come from (none for the
/// graphs drawn here).
fn samples(
    args: &CheckArgs,
    head: PolicyHead,
    data: Option<&Path>,
    views: Option<&Path>,
) -> CliResult<(Vec<Sample>, Option<Generator>)> {
    if views.is_some() && data.is_none() {
        return Err(CliError(
            "--views: expected --data, the layout the views were rendered from, found none".into(),
        ));
    }
    if let Some(path) = data {
        let mut data = Dataset::read(path)?;
        if let Some(views) = views {
            attach_views(views, &mut data)?;
        }
        let test: Vec<Sample> = data.test.into_iter().take(args.graphs).collect();
        if test.is_empty() {
            return Err(CliError(format!(
                "{}: expected graphs in the test split, found none",
                path.display()
            )));
        }
        if head == PolicyHead::Discrete && data.meta.world != WorldKind::GridWorld {
            return Err(CliError(format!(
                "{}: a discrete head expected a grid-world dataset, found {}",
                path.display(),
                data.meta.world.name()
            )));
        }
        return Ok((test, Some(data.meta.generator)));
    }
    if head == PolicyHead::Discrete {
        let sizes = SplitSizes {
            train: 0,
            val: 0,
            test: args.graphs,
        };
        let mazes = generate::grid_world(&GridWorldConfig { size: 15 }, sizes, args.seed, &|_| {})?;
        return Ok((mazes.test, None));
    }
    let graphs = (0..args.graphs)
        .map(|i| {
            Ok(generate::graph_world_sample(
                &GraphWorldConfig::default(),
                args.seed,
                SplitName::Test,
                i,
            )?)
        })
        .collect::<CliResult<_>>()?;
    Ok((graphs, None))
}

/// Refuses a grid planner (VIN, SymVIN), named by `flag`: the checker turns graphs, and the
/// grid planners' own tests turn their mazes.
fn graph_planner_only(flag: &str, model: Model) -> CliResult {
    if model.on_grid() {
        return Err(CliError(format!(
            "{flag}: expected a graph planner (sym-mp-vin, mp-vin, gcn-vin, gat-vin), found {model} (a grid planner: its tests turn the mazes instead)"
        )));
    }
    Ok(())
}

/// `e2plan check-equivariance`.
pub fn run(args: &CheckArgs) -> CliResult {
    let device = Device::flex().autodiff();
    device.seed(args.seed);
    // The planner's configuration first: what it would take is checked before it is built.
    let own_group = |c: &PlannerConfig| match c.base() {
        PlannerConfig::SymMpVin(s) => Some(s.group),
        _ => None,
    };
    let d8 = Group::dihedral(8).expect("D8 exists");
    let mut group = args.group;
    let (mut config, run) = match &args.run {
        Some(dir) => {
            let run = Run::open(dir)?;
            graph_planner_only(
                &format!("--run {}", dir.display()),
                run.config.planner.model(),
            )?;
            group = group.or_else(|| own_group(&run.config.planner));
            (run.config.planner.clone(), Some(run))
        }
        None => {
            graph_planner_only("--model", args.model)?;
            let choice = ModelChoice {
                variant: args.variant,
                group: Some(group.unwrap_or(d8)),
                ..ModelChoice::new(args.model, args.head)
            };
            let mut config = args.preset.planner(&choice)?;
            if let Some(k) = args.k {
                config.set_k(k);
            }
            if let Some(policy) = args.policy {
                config.set_policy(policy)?;
            }
            if args.views.is_some() {
                let mut visual = VisualConfig::new(config);
                if let Some(mapper) = args.mapper {
                    visual.mapper = mapper;
                }
                visual.check()?;
                config = PlannerConfig::Visual(visual);
            }
            (config, None)
        }
    };
    let group = group.unwrap_or(d8);
    let run_views = run
        .as_ref()
        .and_then(|r| r.config.views.clone())
        .filter(|_| config.visual().is_some());
    let views = args.views.clone().or(run_views);
    let data = args.data.clone().or_else(|| {
        views
            .is_some()
            .then(|| run.as_ref().map(|r| r.config.data.clone()))
            .flatten()
    });
    let (graphs, generator) = samples(args, config.head(), data.as_deref(), views.as_deref())?;
    if let (None, PlannerConfig::Visual(visual), Some(generator)) = (&run, &mut config, &generator)
    {
        super::train::fit_to_data(visual, generator, &graphs);
    }
    // Views of the other kind or shape than the planner reads are refused in one line.
    config.prepare(&graphs, 0)?;
    let nodes: u64 = graphs.iter().map(|s| s.graph().num_nodes() as u64).sum();
    let edges: u64 = graphs.iter().map(|s| s.graph().num_edges() as u64).sum();
    ensure_fits(
        config.step_bytes(graphs.len() as u64, nodes, edges),
        format!(
            "a forward pass of {} (K = {}) on {} graph(s)",
            config.name(),
            config.k(),
            graphs.len()
        ),
    )?;
    let model = match &run {
        Some(run) => run.best_model(&device)?,
        None => config.init(&device)?,
    };
    let model = if args.run.is_none() {
        if !args.json {
            say!(
                "fresh weights: batch-norm running statistics estimated by {CALIBRATION_PASSES} training-mode passes over the check graphs"
            );
        }
        calibrate_batch_norm(&model, &graphs, CALIBRATION_PASSES)
    } else {
        model
    };
    let modes: &[Mode] = match args.mode {
        Some(Mode::Train) => &[Mode::Train],
        Some(Mode::Eval) => &[Mode::Eval],
        None => &[Mode::Train, Mode::Eval],
    };
    let options = CheckOptions {
        seed: args.seed,
        reference: args.reference,
        ..CheckOptions::default()
    };
    let mut all_pass = true;
    for &mode in modes {
        let report = check_equivariance(&config, &model, &graphs, group, mode, &options)?;
        all_pass &= report.passes(args.tolerance);
        if args.json {
            say!("{}", serde_json::to_string(&report)?);
        } else {
            print_report(&report, args.tolerance, graphs.len());
        }
    }
    if args.strict && !all_pass {
        return Err(CliError(format!(
            "{}: not equivariant under {} within relative error {:e}",
            config.name(),
            group,
            args.tolerance
        )));
    }
    Ok(())
}

fn print_report(report: &EquivarianceReport, tolerance: f64, graphs: usize) {
    say!(
        "{} under {} ({} mode, {} graphs): relative error per transformation",
        report.model,
        report.group,
        match report.mode {
            Mode::Train => "train",
            Mode::Eval => "eval",
        },
        graphs
    );
    for c in &report.checks {
        let what = match &c.transform {
            Transform::Element { element } => format!("element {element}"),
            Transform::Translation { shift } => {
                format!("translation ({:.2}, {:.2})", shift[0], shift[1])
            }
            Transform::Angle { degrees } => format!("angle {degrees}° (not in the group)"),
            Transform::RoundOff => "round-off: positions ± 1 ulp".to_string(),
        };
        let verdict = match c.transform {
            Transform::Angle { .. } | Transform::RoundOff => "",
            _ if c.max_rel <= tolerance => "  ok",
            _ => "  FAILS",
        };
        say!(
            "  {what:<34} max abs {:.3e}  rel {:.3e}  worst {}{verdict}",
            c.max_abs,
            c.max_rel,
            c.worst_quantity
        );
    }
    let floor = report.round_off().unwrap_or(0.0);
    match report.worst() {
        Some(w) if report.passes(tolerance) => say!(
            "  => equivariant: every element{} within {tolerance:e} (worst {:.3e}, {})",
            if report
                .exact()
                .any(|c| matches!(c.transform, Transform::Translation { .. }))
            {
                " and translation"
            } else {
                ""
            },
            w.max_rel,
            w.worst_quantity
        ),
        // Within a few times what one ulp of input round-off does: float32's limit for this
        // planner and these weights, not a defect of the symmetry.
        Some(w) if w.max_rel <= 10.0 * floor => say!(
            "  => equivariant to float32 round-off, not within {tolerance:e}: worst {:.3e} ({}), while moving every position by 1 ulp already changes the output by {floor:.3e}",
            w.max_rel,
            w.worst_quantity
        ),
        Some(w) => {
            let per: Vec<String> = report
                .worst_per_quantity()
                .iter()
                .map(|(name, rel)| format!("{name} {rel:.3e}"))
                .collect();
            say!(
                "  => NOT equivariant under {}: worst relative error {:.3e} ({}; per quantity: {}); 1 ulp of position round-off changes the output by {floor:.3e}",
                report.group,
                w.max_rel,
                w.worst_quantity,
                per.join(", ")
            )
        }
        None => {}
    }
}
