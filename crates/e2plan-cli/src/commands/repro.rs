//! `e2plan repro`: the paper's experiments, one command each (`docs/reproduce.md`). The
//! harness crate (`e2plan-repro`) says what an experiment asks for; this command does it:
//! generates the datasets, trains the runs in child processes (`e2plan repro-job`, one
//! thread each, `--jobs` at once), scores them, and writes `results.csv`, `results.md` and
//! the pictures from whatever the output directory holds.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use clap::Args;
use e2plan_planners::{
    Backend, MapReport, MapperKind, PlannerConfig, Run, RunConfig, Walls, choose_actions,
    map_scores, score_actions,
};
use e2plan_repro::experiment::{Generation, WorldConfig};
use e2plan_repro::plan::EVAL_SEED;
use e2plan_repro::results::{self, EvalFile, Report, ResultRow};
use e2plan_repro::{
    Budget, DatasetJob, Experiment, PaperNumbers, Plan, Provenance, RunJob, RunSummary,
};
use e2plan_worlds::atomic::write_atomically;
use e2plan_worlds::dataset::Generator;
use e2plan_worlds::metric::{Budget as MoveBudget, evaluate_within};
use e2plan_worlds::{ActionField, Dataset, EvalReport, WorldKind, generate};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use super::train::{TrainArgs, attach_views, fits_one_step, largest_batch, new_config, train};
use crate::charts::{draw_bars, draw_lines, draw_method_curves};
use crate::files::available_memory;
use crate::plot::write_picture;
use crate::{CliError, CliResult};

/// `e2plan repro`.
#[derive(Args)]
pub struct ReproArgs {
    /// Experiments: built-in names (see --list), `all`, or experiment files (`.toml`).
    #[arg(required_unless_present = "list")]
    pub experiments: Vec<String>,
    /// smoke (a test of the pipeline), cpu (the committed results' budget) or paper.
    #[arg(long, value_enum, default_value_t = Budget::Cpu)]
    pub budget: Budget,
    /// Seeds per cell (default: the budget's).
    #[arg(long)]
    pub seeds: Option<usize>,
    /// Only these methods, by the experiments' names, separated by a comma without a space
    /// (`--methods "VIN,MP-VIN R²⋊D8, plain mapper"`: a name may hold ", "), or by repeating
    /// the flag; the tables then show only them.
    #[arg(long)]
    pub methods: Vec<String>,
    /// Runs trained at once, one thread each.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// The output directory: datasets, runs, results.csv, results.md, pictures.
    #[arg(long, default_value = "results")]
    pub out: PathBuf,
    /// Write the tables and pictures from what the output directory holds; train nothing.
    #[arg(long)]
    pub report_only: bool,
    /// Also write the tables to this markdown file, the pictures linked relative to it
    /// (e.g. docs/results.md).
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// Also replace the summary table in this file (e.g. README.md): the text between the
    /// lines `<!-- e2plan repro summary: begin -->` and `<!-- e2plan repro summary: end -->`.
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// With --summary: the block to replace is the named one, between
    /// `<!-- e2plan repro summary NAME: begin -->` and `<!-- e2plan repro summary NAME: end -->`
    /// (a file can hold several summaries, e.g. one per output directory).
    #[arg(long, requires = "summary", value_name = "NAME")]
    pub summary_block: Option<String>,
    /// List the built-in experiments and exit.
    #[arg(long)]
    pub list: bool,
    /// Say what the command would do — the dataset and views files to make, and every run
    /// done, begun (at which epoch) or to start — and exit, writing nothing.
    #[arg(long, conflicts_with = "report_only")]
    pub dry_run: bool,
    /// The Python that renders the Miniworld layouts' views (`pip install miniworld==2.1.0`;
    /// default: $E2PLAN_PYTHON, else python3).
    #[arg(long)]
    pub python: Option<PathBuf>,
}

/// What a child process trains and scores: one run of the plan, with absolute paths.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JobSpec {
    /// The run directory.
    pub dir: PathBuf,
    /// The dataset trained on.
    pub data: PathBuf,
    /// `e2plan train` flags.
    pub model: e2plan_planners::Model,
    /// `--variant`.
    pub variant: Option<e2plan_planners::Variant>,
    /// `--group`.
    pub group: Option<e2plan_symmetry::Group>,
    /// `--aggregation`.
    pub aggregation: Option<e2plan_planners::Aggregation>,
    /// `--policy`.
    pub policy: Option<e2plan_planners::PolicyKind>,
    /// `--preset`.
    pub preset: e2plan_planners::Preset,
    /// `--epochs`.
    pub epochs: usize,
    /// `--k`.
    pub k: Option<usize>,
    /// `--seed`.
    pub seed: u64,
    /// `--views`.
    #[serde(default)]
    pub views: Option<PathBuf>,
    /// `--mapper`.
    #[serde(default)]
    pub mapper: Option<MapperKind>,
    /// `--map-weight`.
    #[serde(default)]
    pub map_weight: Option<f32>,
    /// `--recompute-edges` (a new run only: a resumed one keeps its own).
    #[serde(default)]
    pub recompute_edges: bool,
    /// The evaluations of the best checkpoint.
    pub evals: Vec<EvalSpec>,
}

/// One evaluation of a job.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalSpec {
    /// The report's file name in the run directory.
    pub file_name: String,
    /// The dataset whose test split is scored.
    pub data: PathBuf,
    /// Value-iteration steps K (`None`: the run's).
    pub k: Option<usize>,
    /// The grid side VIN and SymVIN plan on for this dataset.
    pub grid_side: usize,
    /// The dataset's views, for a run that navigates from views.
    #[serde(default)]
    pub views: Option<PathBuf>,
    /// Whether walls block the rollouts.
    #[serde(default)]
    pub walls: Walls,
}

impl JobSpec {
    fn new(out: &Path, job: &RunJob) -> Self {
        let m = &job.method;
        Self {
            dir: out.join(&job.dir),
            data: out.join(&job.data),
            model: m.model,
            variant: m.variant,
            group: m.group,
            aggregation: m.aggregation,
            policy: m.policy,
            preset: job.preset,
            epochs: job.epochs,
            k: job.k,
            seed: job.seed,
            views: job.views.as_ref().map(|v| out.join(v)),
            mapper: m.views.then(|| m.mapper()),
            map_weight: m.map_weight,
            recompute_edges: m.recompute_edges,
            evals: job
                .evals
                .iter()
                .map(|e| EvalSpec {
                    file_name: e.file_name.clone(),
                    data: out.join(&e.data),
                    k: e.k,
                    grid_side: e.generation.grid_side(),
                    views: e.views.as_ref().map(|v| out.join(v)),
                    walls: e.walls,
                })
                .collect(),
        }
    }

    /// The `e2plan train` arguments of a new run.
    fn train_args(&self) -> TrainArgs {
        let mut a = TrainArgs::new(self.model, self.data.clone(), self.dir.clone());
        a.variant = self.variant;
        a.group = self.group;
        a.aggregation = self.aggregation;
        a.policy = self.policy;
        a.preset = self.preset;
        a.epochs = Some(self.epochs);
        a.k = self.k;
        a.seed = self.seed;
        a.views = self.views.clone();
        a.mapper = self.mapper;
        a.map_weight = self.map_weight;
        a.recompute_edges = self.recompute_edges;
        a
    }
}

/// `e2plan repro`.
pub fn run(args: &ReproArgs) -> CliResult {
    if args.list {
        for name in Experiment::built_in_names() {
            let e = Experiment::load(name)?;
            say!("{name:<28} {}", e.title);
        }
        return Ok(());
    }
    if args.jobs == 0 || args.seeds == Some(0) {
        return Err(CliError(format!(
            "--jobs, --seeds: expected at least 1, found {} and {}",
            args.jobs,
            args.seeds.unwrap_or(1)
        )));
    }
    let mut names = Vec::new();
    for n in &args.experiments {
        if n == "all" {
            names.extend(Experiment::built_in_names().into_iter().map(String::from));
        } else {
            names.push(n.clone());
        }
    }
    let mut experiments = names
        .iter()
        .map(|n| Experiment::load(n))
        .collect::<Result<Vec<_>, _>>()?;
    let methods = method_names(&args.methods);
    keep_methods(&mut experiments, &methods)?;
    let paper = PaperNumbers::built_in()?;
    let plan = Plan::new(&experiments, args.budget, args.seeds);
    let out = &args.out;
    if args.dry_run {
        return dry_run(out, &plan);
    }
    std::fs::create_dir_all(out).map_err(|e| {
        CliError(format!(
            "{}: cannot create the directory: {e}",
            out.display()
        ))
    })?;
    let mut failed = Vec::new();
    if !args.report_only {
        let datasets = prepare_datasets(out, &plan, args)?;
        let pending = pending_runs(out, &plan, &datasets)?;
        drop(datasets);
        failed = execute(&pending, args.jobs)?;
    }
    let done = report(args, &experiments, &plan, &paper)?;
    say!(
        "{done} of {} cells scored → {}",
        plan.cells.len(),
        out.join("results.md").display()
    );
    if failed.is_empty() {
        Ok(())
    } else {
        Err(CliError(format!(
            "{} run(s) failed (their job.log says why; run the same command again to resume): {}",
            failed.len(),
            failed.join(", ")
        )))
    }
}

/// `--dry-run`: each file to make and each run's state, one line each, then the counts.
fn dry_run(out: &Path, plan: &Plan) -> CliResult {
    let mut to_make = 0;
    for d in &plan.datasets {
        for file in std::iter::once(&d.file).chain(&d.views) {
            if !out.join(file).exists() {
                to_make += 1;
                say!("{:<12} {}", "to make", file.display());
            }
        }
    }
    let (mut done, mut begun, mut fresh) = (0, 0, 0);
    for job in &plan.runs {
        let summary = RunSummary::read(&out.join(&job.dir), job)?;
        let state = if summary.done(job) {
            done += 1;
            "done".to_owned()
        } else if summary.trained {
            begun += 1;
            "to score".to_owned()
        } else if summary.epochs_done > 0 {
            begun += 1;
            format!("epoch {}/{}", summary.epochs_done, job.epochs)
        } else {
            fresh += 1;
            "to start".to_owned()
        };
        say!("{state:<12} {}", job.dir.display());
    }
    say!(
        "{} run(s): {done} done, {begun} begun, {fresh} to start; {to_make} file(s) to make; \
         nothing written (--dry-run)",
        plan.runs.len()
    );
    Ok(())
}

/// The method names of `--methods`: each value split at every comma not followed by a space,
/// since the experiments' names use ", " within a name (`VIN, known map`).
fn method_names(values: &[String]) -> Vec<String> {
    let mut names = Vec::new();
    for value in values {
        let mut name = String::new();
        let mut chars = value.chars().peekable();
        while let Some(c) = chars.next() {
            if c == ',' && chars.peek() != Some(&' ') {
                names.push(std::mem::take(&mut name));
            } else {
                name.push(c);
            }
        }
        names.push(name);
    }
    names
}

/// Keeps only the methods named in `only` (all when it is empty), refusing a name that no
/// experiment has, and an experiment left without any.
fn keep_methods(experiments: &mut [Experiment], only: &[String]) -> CliResult {
    if only.is_empty() {
        return Ok(());
    }
    for name in only {
        if !experiments
            .iter()
            .any(|e| e.methods.iter().any(|m| &m.name == name))
        {
            let known: Vec<&str> = experiments
                .iter()
                .flat_map(|e| e.methods.iter().map(|m| m.name.as_str()))
                .collect();
            return Err(CliError(format!(
                "--methods: expected names of the experiments' methods ({}), found `{name}`",
                known.join(", ")
            )));
        }
    }
    for e in experiments {
        e.methods.retain(|m| only.contains(&m.name));
        if e.methods.is_empty() {
            return Err(CliError(format!(
                "--methods: expected at least one method of {} among {}, found none",
                e.name,
                only.join(", ")
            )));
        }
    }
    Ok(())
}

/// Generates the datasets the plan needs (or checks those already there), renders the views
/// of the Miniworld layouts, and writes the expert ceilings; returns the datasets, by file.
fn prepare_datasets(
    out: &Path,
    plan: &Plan,
    args: &ReproArgs,
) -> CliResult<BTreeMap<PathBuf, Dataset>> {
    let mut all = BTreeMap::new();
    for job in &plan.datasets {
        let path = out.join(&job.file);
        let data = if path.exists() {
            let d = Dataset::read(&path)?;
            check_dataset(&path, &d, job)?;
            d
        } else {
            say!("generating {}", job.file.display());
            let d = generate_dataset(&job.generation)?;
            make_parent(&path)?;
            d.write(&path)?;
            d
        };
        if let Some(views) = &job.views {
            render_views(out, &job.file, views, args)?;
        }
        write_ceiling(out, job, &data)?;
        all.insert(job.file.clone(), data);
    }
    Ok(all)
}

/// The renderer of the Miniworld layouts, compiled in so that the harness renders with the
/// script of its own commit.
const RENDERER: &str = include_str!("../../../../scripts/miniworld_render.py");

/// Renders `layout`'s views into `views` (both relative to `out`) unless the file is there:
/// the repository's `scripts/miniworld_render.py`, run by `--python` (headless), one worker
/// per job, its output in `<views>.log`.
fn render_views(out: &Path, layout: &Path, views: &Path, args: &ReproArgs) -> CliResult {
    let target = out.join(views);
    if target.exists() {
        return Ok(());
    }
    say!("rendering {}", views.display());
    let script = out.join("data").join("miniworld_render.py");
    write_text(&script, RENDERER)?;
    let python = args
        .python
        .clone()
        .or_else(|| std::env::var_os("E2PLAN_PYTHON").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("python3"));
    let log_path = target.with_extension("log");
    let log = File::create(&log_path).map_err(|e| {
        CliError(format!(
            "{}: cannot create the log: {e}",
            log_path.display()
        ))
    })?;
    let err = log
        .try_clone()
        .map_err(|e| CliError(format!("{}: {e}", log_path.display())))?;
    let mut command = Command::new(&python);
    command
        .arg(&script)
        .arg(out.join(layout))
        .arg("--out")
        .arg(&target)
        .arg("--workers")
        .arg(args.jobs.to_string())
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err);
    if std::env::var_os("PYGLET_HEADLESS").is_none() {
        command.env("PYGLET_HEADLESS", "true");
    }
    let status = command.status().map_err(|e| {
        CliError(format!(
            "{}: cannot start the renderer's Python: {e} (install it with `pip install miniworld==2.1.0` and name it with --python; docs/visual.md)",
            python.display()
        ))
    })?;
    if !status.success() || !target.exists() {
        return Err(CliError(format!(
            "{}: the renderer failed ({status}): {} (it needs `pip install miniworld==2.1.0` in the Python of --python; the whole output is in {})",
            layout.display(),
            last_line(&log_path),
            log_path.display()
        )));
    }
    Ok(())
}

/// The dataset an experiment's generation describes.
fn generate_dataset(g: &Generation) -> CliResult<Dataset> {
    let (sizes, seed, none) = (g.sizes, g.seed, &|_| {});
    Ok(match &g.world {
        WorldConfig::Grid(c) => generate::grid_world(c, sizes, seed, none)?,
        WorldConfig::Graph(c) => generate::graph_world(c, sizes, seed, none)?,
        WorldConfig::MiniworldGrid(c) => generate::miniworld_grid(c, sizes, seed, none)?,
        WorldConfig::MiniworldGraph(c) => generate::miniworld_graph(c, sizes, seed, none)?,
        WorldConfig::MiniworldSemantic(c) => generate::miniworld_semantic(c, sizes, seed, none)?,
    })
}

/// Refuses a dataset file that is not what the experiment would generate.
fn check_dataset(path: &Path, d: &Dataset, job: &DatasetJob) -> CliResult {
    let g = &job.generation;
    let layout = d.meta.layout.as_ref().map(|l| l.kind);
    let generator_matches = match (&g.world, &d.meta.generator) {
        (WorldConfig::Grid(c), Generator::GridWorld(f)) => c == f && layout.is_none(),
        (WorldConfig::MiniworldGrid(c), Generator::GridWorld(f)) => {
            c == f && layout == Some(e2plan_worlds::LayoutKind::MiniworldGrid)
        }
        (WorldConfig::Graph(c), Generator::GraphWorld(f)) => c == f,
        (WorldConfig::MiniworldGraph(c), Generator::MiniworldGraph(f)) => c == f,
        (WorldConfig::MiniworldSemantic(c), Generator::MiniworldSemantic(f)) => c == f,
        _ => false,
    };
    if !generator_matches || d.meta.seed != Some(g.seed) || d.meta.splits != g.graph_counts() {
        return Err(CliError(format!(
            "{}: expected the dataset its name describes (generator, seed {}, {} graphs), found other metadata; remove the file to regenerate it",
            path.display(),
            g.seed,
            g.sizes_label()
        )));
    }
    Ok(())
}

/// `ceilings/<stem>.json`: the rollout of the expert's own labels on the test split.
fn write_ceiling(out: &Path, job: &DatasetJob, data: &Dataset) -> CliResult {
    let path = results::ceiling_path(out, &job.generation);
    if path.exists() || data.test.is_empty() {
        return Ok(());
    }
    let fields: Vec<ActionField> = data
        .test
        .iter()
        .map(match data.meta.world {
            WorldKind::GridWorld => ActionField::expert_discrete,
            WorldKind::GraphWorld => ActionField::expert_continuous,
        })
        .collect();
    let radius = match &data.meta.generator {
        Generator::MiniworldSemantic(c) => f64::from(c.success_radius),
        _ => 0.0,
    };
    let report = evaluate_within(
        &data.test,
        &fields,
        EVAL_SEED,
        MoveBudget::TwiceNodes,
        radius,
    )?;
    write_json(&path, &report)
}

fn write_json(path: &Path, value: &impl Serialize) -> CliResult {
    make_parent(path)?;
    let text = serde_json::to_string_pretty(value)?;
    write_atomically(path, |w| std::io::Write::write_all(w, text.as_bytes()))?;
    Ok(())
}

/// A run left to do, with the relative cost of training it.
struct Pending {
    spec: JobSpec,
    name: String,
    weight: f64,
    epochs: usize,
    /// The estimated memory of one training step.
    step_bytes: u64,
}

/// The runs of the plan that are not finished, each checked against what it would be if
/// started now (a directory trained with other settings is refused, not reused), in the
/// order they are started.
fn pending_runs(
    out: &Path,
    plan: &Plan,
    datasets: &BTreeMap<PathBuf, Dataset>,
) -> CliResult<Vec<Pending>> {
    let mut pending = Vec::new();
    let mut with_views: BTreeMap<&Path, Dataset> = BTreeMap::new();
    for job in &plan.runs {
        let spec = JobSpec::new(out, job);
        let data = match &job.views {
            None => &datasets[&job.data],
            Some(views) => {
                if !with_views.contains_key(views.as_path()) {
                    let mut d = datasets[&job.data].clone();
                    attach_views(&out.join(views), &mut d)?;
                    with_views.insert(views, d);
                }
                &with_views[views.as_path()]
            }
        };
        let expected = new_config(&spec.train_args(), data, &spec.data)?;
        let summary = RunSummary::read(&spec.dir, job)?;
        if spec.dir.join("config.json").exists() {
            let found = Run::open(&spec.dir)?.config;
            check_config(&spec.dir, &expected, &found)?;
        }
        if summary.done(job) {
            continue;
        }
        fits_one_step(&expected, data)?;
        let batch = largest_batch(&expected, data);
        let (nodes, edges) = data
            .train
            .first()
            .map_or((1, 1), |s| (s.graph().num_nodes(), s.graph().num_edges()));
        let step = expected
            .planner
            .step_bytes(batch, nodes as u64 * batch, edges as u64 * batch)
            as f64;
        let steps = (data.train.len() as f64 / batch as f64).ceil() * job.epochs as f64;
        pending.push(Pending {
            name: job.dir.display().to_string(),
            weight: step * steps.max(1.0),
            epochs: job.epochs,
            step_bytes: step as u64,
            spec,
        });
    }
    // Seed by seed, the cheapest first: an interrupted grid leaves whole rows of one seed and
    // every cheap cell scored, not many seeds of a few expensive cells.
    pending.sort_by(|a, b| {
        (a.spec.seed, a.weight)
            .partial_cmp(&(b.spec.seed, b.weight))
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    Ok(pending)
}

/// Planner options that choose how it computes, not what: a run trained with or without them
/// is the same run. `fold_messages` (absent from Sym-MP-VIN runs written before it, which
/// resume unfolded, as they trained) and `recompute_edges` (memory against time).
const HOW_NOT_WHAT: [&str; 2] = ["fold_messages", "recompute_edges"];

/// A planner's settings without [`HOW_NOT_WHAT`], at its top level and in the planner a
/// visual one wraps (`planner.planner`), where Sym-MP-VIN's `fold_messages` of a visual run
/// lives.
fn what_not_how(mut planner: serde_json::Value) -> serde_json::Value {
    if let Some(fields) = planner.as_object_mut() {
        for option in HOW_NOT_WHAT {
            fields.remove(option);
        }
        if let Some(inner) = fields.remove("planner") {
            fields.insert("planner".into(), what_not_how(inner));
        }
    }
    planner
}

/// Refuses a run directory whose settings differ from the plan's, naming the first field.
fn check_config(dir: &Path, expected: &RunConfig, found: &RunConfig) -> CliResult {
    let key = |c: &RunConfig| {
        let planner = what_not_how(serde_json::json!(c.planner));
        serde_json::json!({
            "preset": c.preset,
            "planner": planner,
            "optimizer": c.optimizer,
            "epochs": c.epochs,
            "seed": c.seed,
            "data_fingerprint": c.data_fingerprint,
            "precise_bn": c.precise_bn,
        })
    };
    let (e, f) = (key(expected), key(found));
    if e == f {
        return Ok(());
    }
    let field = e
        .as_object()
        .and_then(|o| o.iter().find(|(k, v)| f.get(k.as_str()) != Some(v)))
        .map_or("settings", |(k, _)| k.as_str());
    Err(CliError(format!(
        "{}: expected a run of the experiment's settings, found one whose `{field}` in config.json differs (remove the directory, or use another --out)",
        dir.display()
    )))
}

/// A child process at work on a run.
struct Running {
    child: Child,
    index: usize,
    started: Instant,
}

/// Trains and scores the pending runs, `jobs` at once, with one progress display; returns the
/// runs that failed.
fn execute(pending: &[Pending], jobs: usize) -> CliResult<Vec<String>> {
    if pending.is_empty() {
        return Ok(Vec::new());
    }
    let exe = std::env::current_exe()
        .map_err(|e| CliError(format!("cannot find this program to start runs: {e}")))?;
    let total: f64 = pending.iter().map(|p| p.weight).sum();
    let bar = ProgressBar::new(1000);
    bar.set_style(
        ProgressStyle::with_template("[{bar:30}] {msg}")
            .expect("template")
            .progress_chars("=> "),
    );
    let started = Instant::now();
    let mut started_runs = vec![false; pending.len()];
    let mut running: Vec<Running> = Vec::new();
    let mut finished_weight = 0.0;
    let mut done = 0;
    let mut failed = Vec::new();
    loop {
        let mut waiting = false;
        while running.len() < jobs {
            let ages: Vec<Duration> = running.iter().map(|r| r.started.elapsed()).collect();
            let steps: Vec<Option<u64>> = pending
                .iter()
                .zip(&started_runs)
                .map(|(p, &s)| (!s).then_some(p.step_bytes))
                .collect();
            let (choice, waits) = next_run(&steps, &ages, available_memory());
            waiting = waits;
            let Some(index) = choice else { break };
            let p = &pending[index];
            running.push(Running {
                child: spawn(&exe, &p.spec)?,
                index,
                started: Instant::now(),
            });
            bar.suspend(|| {
                say!(
                    "started {} (a step needs about {:.1} GB)",
                    p.name,
                    p.step_bytes as f64 / 1e9
                )
            });
            started_runs[index] = true;
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_millis(250));
        let mut still = Vec::new();
        for mut r in running {
            match r.child.try_wait() {
                Ok(None) => still.push(r),
                Ok(Some(status)) => {
                    let p = &pending[r.index];
                    finished_weight += p.weight;
                    let secs = r.started.elapsed().as_secs_f64();
                    if status.success() {
                        done += 1;
                        bar.suspend(|| {
                            say!(
                                "done    {} ({} of {}, {secs:.0} s){}",
                                p.name,
                                done,
                                pending.len(),
                                test_line(&p.spec)
                            )
                        });
                    } else {
                        bar.suspend(|| {
                            say!(
                                "FAILED  {} ({status}): {}",
                                p.name,
                                last_line(&p.spec.dir.join("job.log"))
                            )
                        });
                        failed.push(p.name.clone());
                    }
                }
                Err(e) => {
                    return Err(CliError(format!(
                        "{}: cannot watch the run's process: {e}",
                        pending[r.index].name
                    )));
                }
            }
        }
        running = still;
        let partial: f64 = running
            .iter()
            .map(|r| {
                let p = &pending[r.index];
                p.weight * epochs_done(&p.spec.dir) as f64 / p.epochs.max(1) as f64
            })
            .sum();
        let fraction = ((finished_weight + partial) / total).clamp(0.0, 1.0);
        let elapsed = started.elapsed().as_secs_f64();
        let left = if fraction > 0.0 {
            format!(
                ", about {} left",
                duration(elapsed * (1.0 - fraction) / fraction)
            )
        } else {
            String::new()
        };
        bar.set_position((fraction * 1000.0) as u64);
        bar.set_message(format!(
            "runs {done} done, {} running{}, {} left; {} elapsed{left}",
            running.len(),
            if waiting {
                " (a run waits for memory)"
            } else {
                ""
            },
            started_runs.iter().filter(|s| !**s).count(),
            duration(elapsed)
        ));
    }
    bar.finish_and_clear();
    Ok(failed)
}

/// The run to start next among `steps` (each run's estimated step bytes, `None` once
/// started), beside runs going for `ages`, with `available` bytes of memory (if known); and
/// whether some run waits for memory. A run fits when its step fits in the memory available;
/// a large one (over 1 GB) also waits until the runs going are a minute old, past their first
/// steps, so that `MemAvailable` has counted them. With nothing running, the first run starts
/// whatever it needs; a run that must wait lets a later one that fits go first.
fn next_run(
    steps: &[Option<u64>],
    ages: &[Duration],
    available: Option<u64>,
) -> (Option<usize>, bool) {
    let mut waiting = false;
    for (index, step) in steps.iter().enumerate() {
        let Some(step) = *step else { continue };
        let settled = step <= 1_000_000_000 || ages.iter().all(|a| *a >= Duration::from_secs(60));
        let fits = available.is_none_or(|have| step <= have);
        if ages.is_empty() || (settled && fits) {
            return (Some(index), waiting);
        }
        waiting = true;
    }
    (None, waiting)
}

/// Starts `e2plan repro-job` on a run: one thread, its output appended to `job.log`.
fn spawn(exe: &Path, spec: &JobSpec) -> CliResult<Child> {
    std::fs::create_dir_all(&spec.dir).map_err(|e| {
        CliError(format!(
            "{}: cannot create the run directory: {e}",
            spec.dir.display()
        ))
    })?;
    let spec_path = spec.dir.join("job.json");
    write_json(&spec_path, spec)?;
    let log_path = spec.dir.join("job.log");
    let log = File::options()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(|e| CliError(format!("{}: cannot open the log: {e}", log_path.display())))?;
    let err = log
        .try_clone()
        .map_err(|e| CliError(format!("{}: {e}", log_path.display())))?;
    let mut command = Command::new(exe);
    command
        .arg("repro-job")
        .arg(&spec_path)
        .env("RAYON_NUM_THREADS", "1")
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err);
    // The tests' hook: stop each run at its N-th file replacement (docs/reproduce.md).
    if let Ok(n) = std::env::var("E2PLAN_REPRO_ABORT_AT_RENAME") {
        command.env("E2PLAN_ABORT_AT_RENAME", n);
    }
    command
        .spawn()
        .map_err(|e| CliError(format!("{}: cannot start the run: {e}", exe.display())))
}

fn epochs_done(dir: &Path) -> usize {
    Run::open(dir)
        .ok()
        .and_then(|r| r.state().ok().flatten())
        .map_or(0, |s| s.epochs_done)
}

/// The finished run's score as the tables read it: its first evaluation (rollout seed
/// `EVAL_SEED`, the same starts for every run), else the test split training scored with the
/// run's own starts.
fn test_line(spec: &JobSpec) -> String {
    let read = |name: &str| -> Option<serde_json::Value> {
        let text = std::fs::read_to_string(spec.dir.join(name)).ok()?;
        serde_json::from_str(&text).ok()
    };
    if let Some(eval) = spec.evals.first()
        && let Some(file) =
            read(&eval.file_name).and_then(|v| serde_json::from_value::<EvalFile>(v).ok())
    {
        return format!(
            ": test success {:.2} % ({})",
            100.0 * file.report.success_rate,
            eval.file_name
        );
    }
    read("test.json")
        .and_then(|v| serde_json::from_value::<EvalReport>(v.get("test")?.clone()).ok())
        .map(|r| {
            format!(
                ": test success {:.2} % (the run's own starts)",
                100.0 * r.success_rate
            )
        })
        .unwrap_or_default()
}

fn last_line(path: &Path) -> String {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| {
            t.lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .map(str::to_owned)
        })
        .unwrap_or_else(|| format!("no output in {}", path.display()))
}

fn duration(seconds: f64) -> String {
    let s = seconds.max(0.0) as u64;
    match s {
        0..60 => format!("{s} s"),
        60..3600 => format!("{} min {} s", s / 60, s % 60),
        _ => format!("{} h {} min", s / 3600, (s % 3600) / 60),
    }
}

/// Writes `results.csv`, `results.md` (and `--markdown`) and the pictures; returns the number
/// of cells with a result.
fn report(
    args: &ReproArgs,
    experiments: &[Experiment],
    plan: &Plan,
    paper: &PaperNumbers,
) -> CliResult<usize> {
    let out = &args.out;
    let (rows, _missing) = results::collect(plan, out)?;
    write_text(&out.join("results.csv"), &results::csv(&rows)?)?;
    let out_name = args.out.display().to_string();
    let ceilings = results::ceilings(plan, out)?;
    let pictures = write_pictures(args, experiments, plan, &rows)?;
    let mut targets = vec![(out.join("results.md"), String::new())];
    if let Some(md) = &args.markdown {
        let from = md.parent().unwrap_or(Path::new(""));
        let prefix = pathdiff::diff_paths(
            std::path::absolute(out)?,
            std::path::absolute(if from.as_os_str().is_empty() {
                Path::new(".")
            } else {
                from
            })?,
        )
        .map(|p| format!("{}/", p.display()))
        .unwrap_or_default();
        targets.push((md.clone(), prefix));
    }
    for (path, link_prefix) in targets {
        let text = Report {
            experiments,
            plan,
            rows: &rows,
            paper,
            ceilings: &ceilings,
            pictures: &pictures,
            link_prefix,
            out_name: out_name.clone(),
            seeds: args.seeds,
            methods: &args.methods,
        }
        .markdown();
        write_text(&path, &text)?;
    }
    if let Some(path) = &args.summary {
        let text = std::fs::read_to_string(path)
            .map_err(|e| CliError(format!("{}: cannot read the file: {e}", path.display())))?;
        let report = Report {
            experiments,
            plan,
            rows: &rows,
            paper,
            ceilings: &ceilings,
            pictures: &pictures,
            link_prefix: String::new(),
            out_name: out_name.clone(),
            seeds: args.seeds,
            methods: &args.methods,
        };
        let block = report.summary(&command_line(args));
        let text = results::splice_summary(&text, &block, args.summary_block.as_deref())
            .map_err(|e| CliError(format!("{}: {e}", path.display())))?;
        write_text(path, &text)?;
    }
    Ok(rows.len())
}

/// Draws the learning curves of every column and the summary pictures under `out`, and
/// returns the pictures drawn (relative to `out`). A picture with nothing to draw is removed
/// if an earlier report left one, so no table links a picture of runs it no longer holds.
fn write_pictures(
    args: &ReproArgs,
    experiments: &[Experiment],
    plan: &Plan,
    rows: &[ResultRow],
) -> CliResult<BTreeSet<PathBuf>> {
    let out = &args.out;
    let budget = args.budget;
    let mut drawn = BTreeSet::new();
    for e in experiments {
        for c in e.columns_of(budget) {
            let relative = results::curves_picture(&e.name, budget, &c.name);
            let path = out.join(&relative);
            let curves = results::curves(plan, out, &e.name, &c.name);
            if curves.iter().all(|c| c.points.is_empty()) {
                remove_stale(&path)?;
                continue;
            }
            let title = format!("{}: {} ({budget} budget)", e.name, c.name);
            make_parent(&path)?;
            write_picture(&path, |tmp| draw_method_curves(&curves, &title, tmp))?;
            drawn.insert(relative);
        }
        if let Some(kind) = e.plot {
            let relative = results::summary_picture(&e.name, budget);
            let path = out.join(&relative);
            let summary = results::column_summary(e, budget, rows);
            if summary.is_empty() {
                remove_stale(&path)?;
                continue;
            }
            make_parent(&path)?;
            let x_label = e.x_label.as_deref().unwrap_or("");
            let title = format!("{} ({budget} budget)", e.name);
            write_picture(&path, |tmp| match kind {
                e2plan_repro::experiment::SummaryPlot::Bars => {
                    draw_bars(&summary, x_label, &title, tmp)
                }
                e2plan_repro::experiment::SummaryPlot::Lines => {
                    draw_lines(&summary, x_label, &title, tmp)
                }
            })?;
            drawn.insert(relative);
        }
    }
    Ok(drawn)
}

/// Removes the picture at `path` if there is one.
fn remove_stale(path: &Path) -> CliResult {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(CliError(format!(
            "{}: cannot remove the picture of runs no longer here: {e}",
            path.display()
        ))),
        _ => Ok(()),
    }
}

/// The `e2plan repro` command that writes the tables of `args`, as the summary names it.
fn command_line(args: &ReproArgs) -> String {
    let mut c = format!(
        "e2plan repro {} --budget {}",
        args.experiments.join(" "),
        args.budget
    );
    if let Some(s) = args.seeds {
        c += &format!(" --seeds {s}");
    }
    if !args.methods.is_empty() {
        c += &format!(" --methods \"{}\"", args.methods.join(","));
    }
    c += &format!(" --out {} --report-only", args.out.display());
    if let Some(md) = &args.markdown {
        c += &format!(" --markdown {}", md.display());
    }
    if let Some(s) = &args.summary {
        c += &format!(" --summary {}", s.display());
    }
    if let Some(b) = &args.summary_block {
        c += &format!(" --summary-block {b}");
    }
    c
}

fn make_parent(path: &Path) -> CliResult {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| {
            CliError(format!(
                "{}: cannot create the directory: {e}",
                dir.display()
            ))
        })?;
    }
    Ok(())
}

fn write_text(path: &Path, text: &str) -> CliResult {
    make_parent(path)?;
    write_atomically(path, |w| std::io::Write::write_all(w, text.as_bytes()))?;
    Ok(())
}

/// What a set of moves was chosen on — the test data, K, the grid side and the views —
/// and the map read on the way.
type Scored = (
    (PathBuf, Option<usize>, Option<usize>, Option<PathBuf>),
    Option<MapReport>,
);

/// `e2plan repro-job JOB`: trains (or resumes) one run of a plan and scores it; the parent
/// `e2plan repro` starts it.
pub fn run_job(spec_path: &Path) -> CliResult {
    let text = std::fs::read_to_string(spec_path)
        .map_err(|e| CliError(format!("{}: cannot read the job: {e}", spec_path.display())))?;
    let spec: JobSpec = serde_json::from_str(&text).map_err(|e| {
        CliError(format!(
            "{}: expected a job of e2plan repro: {e}",
            spec_path.display()
        ))
    })?;
    let dir = &spec.dir;
    let configured = dir.join("config.json").exists();
    let from_epoch = if configured { epochs_done(dir) } else { 0 };
    let provenance = Provenance::start(dir, from_epoch)?;
    if !dir.join("test.json").exists() {
        let mut args = spec.train_args();
        if configured {
            args.out = None;
            args.resume = Some(dir.clone());
            args.recompute_edges = false; // the run's config.json holds it
        }
        train(&args)?;
    }
    let run = Run::open(dir)?;
    let device = Backend::Cpu.device()?;
    let epoch = run.state()?.map_or(0, |s| s.best_epoch);
    // The scorings of one test set at one K differ only in the walls: they share the moves
    // chosen and the map (one pass of a visual planner's encoder, not one per scoring).
    let mut chosen: Option<(Scored, PlannerConfig, Dataset, Vec<ActionField>)> = None;
    for eval in &spec.evals {
        let path = dir.join(&eval.file_name);
        if path.exists() {
            continue;
        }
        let grid = run.config.planner.grid().map(|_| eval.grid_side);
        let key = (eval.data.clone(), eval.k, grid, eval.views.clone());
        if chosen.as_ref().is_none_or(|((k, _), ..)| *k != key) {
            let mut config = run.config.planner.clone();
            let mut model = match run.best_model(&device) {
                Ok(model) => model,
                // A committed summary without its checkpoints (they are not committed), asked
                // for a scoring it does not have yet.
                Err(e) if !dir.join("epochs").is_dir() => {
                    return Err(CliError(format!(
                        "{e}; {} is trained, but only its summary is here, not its checkpoints: \
                         move it away to train it again",
                        dir.display()
                    )));
                }
                Err(e) => return Err(e.into()),
            };
            model.retarget(&mut config, eval.k, grid)?;
            let mut data = Dataset::read(&eval.data)?;
            if let Some(views) = &eval.views {
                attach_views(views, &mut data)?;
            }
            let fields = choose_actions(&config, &model, &data.test, EVAL_SEED, &device)?;
            let map = map_scores(&config, &model, &data.test, &device)?;
            chosen = Some(((key, map), config, data, fields));
        }
        let ((_, map), config, data, fields) = chosen.as_ref().expect("chosen above");
        let map = *map;
        let report = score_actions(config, &data.test, fields, EVAL_SEED, eval.walls)?;
        say!(
            "{}: test success {:.2} % (all starts {:.2} %), SPL {:.3}, K = {}{}",
            eval.file_name,
            100.0 * report.success_rate,
            100.0 * report.success_rate_all_starts,
            report.spl,
            config.k(),
            map.map_or(String::new(), |m| format!(
                ", map accuracy on rendered nodes {:.2} %",
                100.0 * m.rendered_accuracy
            ))
        );
        write_json(
            &path,
            &EvalFile {
                data: eval.data.clone(),
                split: "test".into(),
                rollout_seed: EVAL_SEED,
                k: config.k(),
                epoch,
                rollout_walls: eval.walls,
                report,
                map,
            },
        )?;
    }
    provenance.finish(dir)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{Duration, check_dataset, generate_dataset, method_names, next_run, what_not_how};

    /// A visual Sym-MP-VIN run written before the fold (no `fold_messages` in the planner it
    /// wraps) is the experiment's run; a difference of what it computes is still one.
    #[test]
    fn how_a_wrapped_planner_computes_is_not_what_it_is() {
        let inner = |extra: serde_json::Value| {
            let mut p = serde_json::json!({"model": "sym-mp-vin", "group": "C4", "k": 20});
            p.as_object_mut()
                .unwrap()
                .extend(extra.as_object().unwrap().clone());
            serde_json::json!({"model": "visual", "mapper": "lift", "planner": p})
        };
        let old = inner(serde_json::json!({}));
        let new = inner(serde_json::json!({"fold_messages": true, "recompute_edges": false}));
        assert_eq!(what_not_how(old.clone()), what_not_how(new));
        let other = inner(serde_json::json!({"k": 10}));
        assert_ne!(what_not_how(old), what_not_how(other));
    }
    use e2plan_repro::{Budget, Experiment, Plan};

    #[test]
    fn a_generated_dataset_passes_the_check_an_existing_one_gets() {
        // A resumed experiment checks the files it generated before: the semantic layout's
        // sizes count mazes, its file counts graphs.
        for name in ["semantic", "table1-miniworld-grid15"] {
            let e = Experiment::load(name).unwrap();
            let plan = Plan::new(std::slice::from_ref(&e), Budget::Smoke, None);
            for job in &plan.datasets {
                let d = generate_dataset(&job.generation).unwrap_or_else(|e| panic!("{}", e.0));
                check_dataset(&job.file, &d, job).unwrap_or_else(|e| panic!("{name}: {}", e.0));
                let mut other = job.clone();
                other.generation.seed += 1;
                assert!(
                    check_dataset(&job.file, &d, &other).is_err(),
                    "{name}: another seed"
                );
            }
        }
    }

    const GB: u64 = 1_000_000_000;

    #[test]
    fn method_names_split_at_commas_without_a_space() {
        let values = [
            "VIN,MP-VIN R²⋊D8, plain mapper".to_string(),
            "A, b".to_string(),
        ];
        assert_eq!(
            method_names(&values),
            ["VIN", "MP-VIN R²⋊D8, plain mapper", "A, b"]
        );
    }

    #[test]
    fn a_run_that_does_not_fit_lets_a_later_one_go_first() {
        let old = [Duration::from_secs(120)];
        // Nothing running: the first run starts, whatever it needs.
        assert_eq!(next_run(&[Some(20 * GB)], &[], Some(GB)), (Some(0), false));
        // 11 GB does not fit in 8: the 4 GB run after it starts, and the first waits.
        let steps = [None, Some(11 * GB), Some(4 * GB)];
        assert_eq!(next_run(&steps, &old, Some(8 * GB)), (Some(2), true));
        // Nothing fits: none starts.
        assert_eq!(next_run(&steps, &old, Some(3 * GB)), (None, true));
        // A large run waits for the runs going to settle; a small one does not.
        let young = [Duration::from_secs(5)];
        assert_eq!(next_run(&steps, &young, Some(20 * GB)), (None, true));
        let small = [Some(4 * GB), Some(GB / 2)];
        assert_eq!(next_run(&small, &young, Some(20 * GB)), (Some(1), true));
        // Unknown memory: the first in order, once settled.
        assert_eq!(next_run(&steps, &old, None), (Some(1), false));
    }
}
