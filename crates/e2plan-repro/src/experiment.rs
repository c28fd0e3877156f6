//! Experiment files (`experiments/*.toml`): the datasets an experiment generates, the methods
//! it trains, the columns it scores them in, and three budgets. The file format is described
//! in `docs/reproduce.md`; the built-in experiments are the files of the repository's
//! `experiments/` folder, compiled into the program.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::path::Path;
use std::str::FromStr;

use e2plan_planners::{Aggregation, MapperKind, Model, PolicyKind, Preset, Variant};
use e2plan_symmetry::Group;
use e2plan_worlds::{
    GraphWorldConfig, GridWorldConfig, LabelRule, MiniworldGraphConfig, MiniworldSemanticConfig,
    ObstacleRule, SemanticLevel, SplitSizes,
};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// How much an experiment trains: a test of the pipeline, this project's CPU budget, or the
/// paper's.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Budget {
    /// A few steps on a few graphs, one seed, two cells: the pipeline end to end (CI).
    Smoke,
    /// The budget of the committed results: hours of a 2-core CPU per experiment.
    Cpu,
    /// The paper's data sizes, epochs and widths (a GPU, or much time).
    Paper,
}

impl Budget {
    /// Every budget, in order.
    pub const ALL: [Budget; 3] = [Self::Smoke, Self::Cpu, Self::Paper];

    /// The name on the command line and in the files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Smoke => "smoke",
            Self::Cpu => "cpu",
            Self::Paper => "paper",
        }
    }
}

impl fmt::Display for Budget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(self.name())
    }
}

impl FromStr for Budget {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|b| b.name() == s)
            .ok_or_else(|| format!("expected smoke, cpu or paper, found `{s}`"))
    }
}

/// A summary picture beside the learning curves.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SummaryPlot {
    /// Grouped bars: test success per column and method (data efficiency).
    Bars,
    /// Lines over the columns' `x` (size generalisation).
    Lines,
}

/// One experiment file.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    /// The name (`table1-graph128`); a file's name must match it.
    pub name: String,
    /// The heading of its table.
    pub title: String,
    /// The part of the paper it reproduces (`§V-B, Table I`).
    pub section: String,
    /// A paragraph printed under the heading (what differs from the paper, and why).
    #[serde(default)]
    pub note: Option<String>,
    /// A summary picture over the columns, if any.
    #[serde(default)]
    pub plot: Option<SummaryPlot>,
    /// The label of the columns' `x` in that picture.
    #[serde(default)]
    pub x_label: Option<String>,
    /// The datasets, by key.
    pub datasets: BTreeMap<String, DatasetSpec>,
    /// The three budgets.
    pub budgets: Budgets,
    /// The planners, as rows of the table.
    pub methods: Vec<MethodSpec>,
    /// Where each planner is trained and scored, as columns of the table.
    pub columns: Vec<ColumnSpec>,
}

/// The generator of a dataset (`e2plan generate NAME`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum World {
    /// Grid World mazes.
    GridWorld,
    /// Graph World kNN graphs.
    GraphWorld,
    /// Grid World mazes as a Miniworld layout: rendered into views for the visual task.
    MiniworldGrid,
    /// Random graphs in mazes as a Miniworld layout (Miniworld-Graph).
    MiniworldGraph,
    /// Semantic-goal graphs in mazes with objects (level a: one target category).
    MiniworldSemantic,
}

impl World {
    /// The kebab-case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::GridWorld => "grid-world",
            Self::GraphWorld => "graph-world",
            Self::MiniworldGrid => "miniworld-grid",
            Self::MiniworldGraph => "miniworld-graph",
            Self::MiniworldSemantic => "miniworld-semantic",
        }
    }

    /// Whether its datasets are Miniworld layouts, rendered into a views file.
    pub fn is_layout(self) -> bool {
        !matches!(self, Self::GridWorld | Self::GraphWorld)
    }
}

/// A dataset: a generator, its parameters and seed. The split sizes are the budget's unless
/// the dataset fixes some (a data-efficiency dataset its training split; a test-only dataset
/// `train = 0`). A Miniworld layout is also rendered into its views file.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    /// `grid-world`, `graph-world`, `miniworld-grid`, `miniworld-graph` or
    /// `miniworld-semantic`.
    pub world: World,
    /// Grid World and the Miniworld layouts: the maze side (default 15 for the layouts).
    #[serde(default)]
    pub size: Option<usize>,
    /// Graph World and the graph layouts: nodes (positions) per graph.
    #[serde(default)]
    pub nodes: Option<usize>,
    /// Graph World and the graph layouts: nearest neighbours (default 10).
    #[serde(default)]
    pub k: Option<usize>,
    /// Miniworld-Semantic: graphs per maze (default 20); its split sizes count mazes.
    #[serde(default)]
    pub graphs_per_maze: Option<usize>,
    /// Miniworld-Semantic: distractor objects per maze (default 3).
    #[serde(default)]
    pub distractors: Option<usize>,
    /// Miniworld-Semantic: `a` (one target category, the paper's) or `b` (a target category
    /// per graph, given as a one-hot beside the views); default `a`.
    #[serde(default)]
    pub level: Option<SemanticLevel>,
    /// Graph World: side of the square (default 15).
    #[serde(default)]
    pub extent: Option<f32>,
    /// Graph World: the expert's obstacle rule (default symmetric).
    #[serde(default)]
    pub obstacle_rule: Option<ObstacleRule>,
    /// Graph World: the expert's label rule (default shortest-path).
    #[serde(default)]
    pub label_rule: Option<LabelRule>,
    /// The generator's seed (default 0).
    #[serde(default)]
    pub seed: u64,
    /// Training graphs, overriding the budget's.
    #[serde(default)]
    pub train: Option<usize>,
    /// Validation graphs, overriding the budget's.
    #[serde(default)]
    pub val: Option<usize>,
    /// Test graphs, overriding the budget's.
    #[serde(default)]
    pub test: Option<usize>,
    /// Train/val/test graphs at one budget, overriding the budget's and the fields above:
    /// `splits = { cpu = [256, 100, 100] }`.
    #[serde(default)]
    pub splits: BTreeMap<Budget, [usize; 3]>,
}

/// A dataset resolved for one budget: everything `e2plan generate` needs.
#[derive(Clone, Debug, PartialEq)]
pub struct Generation {
    /// The world and its parameters.
    pub world: WorldConfig,
    /// Graphs per split.
    pub sizes: SplitSizes,
    /// The generator's seed.
    pub seed: u64,
}

/// A generator's parameters.
#[derive(Clone, Debug, PartialEq)]
pub enum WorldConfig {
    /// Grid World mazes.
    Grid(GridWorldConfig),
    /// Graph World graphs.
    Graph(GraphWorldConfig),
    /// Grid World mazes as a Miniworld layout.
    MiniworldGrid(GridWorldConfig),
    /// Miniworld-Graph.
    MiniworldGraph(MiniworldGraphConfig),
    /// Miniworld-Semantic (split sizes count mazes).
    MiniworldSemantic(MiniworldSemanticConfig),
}

impl Generation {
    /// The dataset's file name without `.npz`, made of everything that decides its bytes, so
    /// that experiments asking for the same data share one file
    /// (`graph-world-128-k10-s15-symmetric-seed0-500-100-200`).
    pub fn stem(&self) -> String {
        let s = self.sizes;
        let world = match &self.world {
            WorldConfig::Grid(c) => format!("grid-world-{}", c.size),
            WorldConfig::Graph(c) => {
                let labels = match c.label_rule {
                    LabelRule::ShortestPath => String::new(),
                    other => format!("-{}", other.name()),
                };
                format!(
                    "graph-world-{}-k{}-s{}-{}{labels}",
                    c.nodes,
                    c.k,
                    c.extent,
                    c.obstacle_rule.name()
                )
            }
            WorldConfig::MiniworldGrid(c) => format!("miniworld-grid-{}", c.size),
            WorldConfig::MiniworldGraph(c) => {
                format!("miniworld-graph-{}-n{}-k{}", c.maze_size, c.nodes, c.k)
            }
            WorldConfig::MiniworldSemantic(c) => format!(
                "miniworld-semantic-{}-n{}-k{}-g{}-d{}{}",
                c.maze_size,
                c.nodes,
                c.k,
                c.graphs_per_maze,
                c.distractors,
                match c.level {
                    SemanticLevel::A => "",
                    SemanticLevel::B => "-b",
                }
            ),
        };
        format!("{world}-seed{}-{}-{}-{}", self.seed, s.train, s.val, s.test)
    }

    /// The generator's own check of the parameters.
    ///
    /// # Errors
    /// The generator's message.
    pub fn validate(&self) -> std::result::Result<(), e2plan_worlds::Error> {
        match &self.world {
            WorldConfig::Grid(c) | WorldConfig::MiniworldGrid(c) => c.validate(),
            WorldConfig::Graph(c) => c.validate(),
            WorldConfig::MiniworldGraph(c) => c.validate(),
            WorldConfig::MiniworldSemantic(c) => c.validate(),
        }
    }

    /// Whether the dataset is a Miniworld layout, rendered into a views file.
    pub fn is_layout(&self) -> bool {
        !matches!(self.world, WorldConfig::Grid(_) | WorldConfig::Graph(_))
    }

    /// The split sizes as the tables write them: `1000/200/200`, or for a semantic layout
    /// `24/4/7 mazes × 20`.
    pub fn sizes_label(&self) -> String {
        let s = self.sizes;
        match &self.world {
            WorldConfig::MiniworldSemantic(c) => format!(
                "{}/{}/{} mazes × {}",
                s.train, s.val, s.test, c.graphs_per_maze
            ),
            _ => format!("{}/{}/{}", s.train, s.val, s.test),
        }
    }

    /// Graphs in each split, as the dataset file counts them (a semantic layout's sizes
    /// count mazes, each with its `graphs_per_maze` graphs).
    pub fn graph_counts(&self) -> SplitSizes {
        let per = match &self.world {
            WorldConfig::MiniworldSemantic(c) => c.graphs_per_maze,
            _ => 1,
        };
        let s = self.sizes;
        SplitSizes {
            train: s.train * per,
            val: s.val * per,
            test: s.test * per,
        }
    }

    /// Graphs in the training split (a semantic layout's sizes count mazes).
    pub fn train_graphs(&self) -> usize {
        self.graph_counts().train
    }

    /// The grid side VIN and SymVIN see for this dataset: the maze's, or the discretisation
    /// `⌈S⌉` of the graph's square.
    pub fn grid_side(&self) -> usize {
        match &self.world {
            WorldConfig::Grid(c) | WorldConfig::MiniworldGrid(c) => c.size,
            WorldConfig::Graph(c) => c.extent.ceil() as usize,
            WorldConfig::MiniworldGraph(c) => c.maze_size,
            WorldConfig::MiniworldSemantic(c) => c.maze_size,
        }
    }

    /// Nodes per graph (for a maze, its cells; for a semantic layout, the positions drawn).
    pub fn nodes(&self) -> usize {
        match &self.world {
            WorldConfig::Grid(c) | WorldConfig::MiniworldGrid(c) => c.size * c.size,
            WorldConfig::Graph(c) => c.nodes,
            WorldConfig::MiniworldGraph(c) => c.nodes,
            WorldConfig::MiniworldSemantic(c) => c.nodes,
        }
    }
}

/// The three budgets of an experiment.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Budgets {
    /// The pipeline test.
    pub smoke: BudgetSpec,
    /// The committed results' budget.
    pub cpu: BudgetSpec,
    /// The paper's.
    pub paper: BudgetSpec,
}

impl Budgets {
    /// The spec of `budget`.
    pub fn get(&self, budget: Budget) -> &BudgetSpec {
        match budget {
            Budget::Smoke => &self.smoke,
            Budget::Cpu => &self.cpu,
            Budget::Paper => &self.paper,
        }
    }
}

/// What one budget trains.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BudgetSpec {
    /// Seeds 0, 1, … of every run (`--seeds` overrides).
    pub seeds: usize,
    /// The hyperparameter preset of every planner.
    pub preset: Preset,
    /// Epochs of every run.
    pub epochs: usize,
    /// Training graphs of every dataset that does not fix its own.
    pub train: usize,
    /// Validation graphs, likewise.
    pub val: usize,
    /// Test graphs, likewise.
    pub test: usize,
    /// Only these methods (by name); all when absent.
    #[serde(default)]
    pub methods: Option<Vec<String>>,
    /// Only these columns (by name); all when absent.
    #[serde(default)]
    pub columns: Option<Vec<String>>,
}

/// A planner: a row of the table.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodSpec {
    /// The row's name, as the paper's tables write it (`MP-VIN R²⋊D8`).
    pub name: String,
    /// `e2plan train --model`.
    pub model: Model,
    /// `--variant` (MP-VIN and Sym-MP-VIN: required).
    #[serde(default)]
    pub variant: Option<Variant>,
    /// `--group` (Sym-MP-VIN and SymVIN: required).
    #[serde(default)]
    pub group: Option<Group>,
    /// `--aggregation` (MP-VIN and Sym-MP-VIN; default the preset's).
    #[serde(default)]
    pub aggregation: Option<Aggregation>,
    /// `--policy` (Sym-MP-VIN; default equivariant).
    #[serde(default)]
    pub policy: Option<PolicyKind>,
    /// Navigate from the layout's rendered views (`--views`) instead of the known map: an
    /// image encoder and a mapper predict the occupancy the planner plans on.
    #[serde(default)]
    pub views: bool,
    /// With `views`: `--mapper` (default: grid for VIN and SymVIN, lift for Sym-MP-VIN,
    /// plain otherwise).
    #[serde(default)]
    pub mapper: Option<MapperKind>,
    /// With `views`: `--map-weight` λ of the occupancy loss (default 1, the paper's).
    #[serde(default)]
    pub map_weight: Option<f32>,
    /// `--recompute-edges` (MP-VIN and Sym-MP-VIN): training recomputes activations in the
    /// backward instead of keeping them — less memory, so more runs fit at once. Not another
    /// planner (MP-VIN's numbers are the same to the bit, Sym-MP-VIN's to round-off), so the
    /// run directory's name does not say it; a run keeps the choice it started with.
    #[serde(default)]
    pub recompute_edges: bool,
}

impl MethodSpec {
    /// The part of a run directory's name that says which planner it trains
    /// (`sym-mp-vin-r2-d8`), made of every setting the file gives.
    pub fn slug(&self) -> String {
        let mut parts = vec![self.model.name().to_owned()];
        if let Some(v) = self.variant {
            parts.push(v.name().to_owned());
        }
        if let Some(g) = self.group {
            parts.push(g.to_string().to_lowercase());
        }
        if let Some(a) = self.aggregation {
            parts.push(format!("{a:?}").to_lowercase());
        }
        if let Some(p) = self.policy {
            parts.push(format!("{p:?}-policy").to_lowercase());
        }
        if self.views {
            parts.push(format!("views-{}", self.mapper().name()));
        }
        if let Some(w) = self.map_weight {
            parts.push(format!("lambda{w}"));
        }
        parts.join("-")
    }

    /// The mapper of a method that navigates from views: the file's, or the model's default.
    pub fn mapper(&self) -> MapperKind {
        self.mapper
            .unwrap_or_else(|| MapperKind::default_for(self.model))
    }
}

/// A column: where a method is trained, and what it is scored on.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColumnSpec {
    /// The column's name (`Graph World 128`).
    pub name: String,
    /// The dataset trained on (a key of `datasets`).
    pub train: String,
    /// The dataset whose test split is scored (default: `train`'s).
    #[serde(default)]
    pub test: Option<String>,
    /// Value-iteration steps K of training (default: the preset's, 20).
    #[serde(default)]
    pub k: Option<usize>,
    /// Value-iteration steps K at test time (default: training's).
    #[serde(default)]
    pub k_test: Option<usize>,
    /// The column's position in the summary picture.
    #[serde(default)]
    pub x: Option<f64>,
    /// The column of the paper's numbers (`experiments/paper.toml`) beside it.
    #[serde(default)]
    pub paper: Option<String>,
    /// Only these methods (by name); all when absent.
    #[serde(default)]
    pub methods: Option<Vec<String>>,
    /// Also score with the walls not blocking (`--rollout-walls ignore`, the authors' rollout
    /// of the visual tasks), for comparison beside the true-walls number.
    #[serde(default)]
    pub walls_ignored: bool,
}

impl ColumnSpec {
    /// The key of the dataset scored.
    pub fn test_key(&self) -> &str {
        self.test.as_deref().unwrap_or(&self.train)
    }
}

/// The experiment files of the repository, compiled in: `(name, text)`.
pub const BUILT_IN: &[(&str, &str)] = include!(concat!(env!("OUT_DIR"), "/experiments.rs"));

impl Experiment {
    /// A built-in experiment by name, or an experiment file by path (anything ending in
    /// `.toml`).
    ///
    /// # Errors
    /// [`Error::Experiment`] for an unknown name, a file that cannot be read or parsed, or an
    /// experiment that does not make sense ([`Experiment::validate`]).
    pub fn load(name_or_path: &str) -> Result<Self> {
        if name_or_path.ends_with(".toml") {
            let path = Path::new(name_or_path);
            let text = std::fs::read_to_string(path)
                .map_err(|e| Error::experiment(name_or_path, format!("cannot read it: {e}")))?;
            let experiment = Self::parse(name_or_path, &text)?;
            let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            if stem != experiment.name {
                return Err(Error::experiment(
                    name_or_path,
                    format!(
                        "field `name`: expected the file's name `{stem}`, found `{}`",
                        experiment.name
                    ),
                ));
            }
            return Ok(experiment);
        }
        match BUILT_IN.iter().find(|(n, _)| *n == name_or_path) {
            Some((name, text)) => Self::parse(&format!("experiments/{name}.toml"), text),
            None => Err(Error::experiment(
                name_or_path,
                format!(
                    "expected a built-in experiment ({}) or a .toml file, found neither",
                    Self::built_in_names().join(", ")
                ),
            )),
        }
    }

    /// The names of the built-in experiments.
    pub fn built_in_names() -> Vec<&'static str> {
        BUILT_IN.iter().map(|(n, _)| *n).collect()
    }

    /// Parses and validates an experiment's text; `source_name` names it in errors.
    ///
    /// # Errors
    /// [`Error::Experiment`] with the parser's line and column, or [`Experiment::validate`]'s.
    pub fn parse(source_name: &str, text: &str) -> Result<Self> {
        let experiment: Experiment =
            toml::from_str(text).map_err(|e| toml_error(source_name, text, &e))?;
        experiment.validate(source_name)?;
        Ok(experiment)
    }

    /// Checks what the parser cannot: names unique, references resolve, every method names
    /// the settings its planner needs and no others, every dataset its world's parameters.
    ///
    /// # Errors
    /// [`Error::Experiment`] naming the field.
    pub fn validate(&self, source_name: &str) -> Result<()> {
        let fail = |message: String| Err(Error::experiment(source_name, message));
        let mut names = BTreeSet::new();
        for (i, m) in self.methods.iter().enumerate() {
            if !names.insert(m.name.as_str()) {
                return fail(format!(
                    "methods[{i}].name: expected a name used once, found `{}` again",
                    m.name
                ));
            }
            if let Err(message) = check_method(m) {
                return fail(format!("methods[{i}] ({}): {message}", m.name));
            }
        }
        if self.methods.is_empty() || self.columns.is_empty() {
            return fail(
                "expected at least one [[methods]] and one [[columns]], found none".into(),
            );
        }
        let mut columns = BTreeSet::new();
        for (i, c) in self.columns.iter().enumerate() {
            if !columns.insert(c.name.as_str()) {
                return fail(format!(
                    "columns[{i}].name: expected a name used once, found `{}` again",
                    c.name
                ));
            }
            for (field, key) in [("train", c.train.as_str()), ("test", c.test_key())] {
                if !self.datasets.contains_key(key) {
                    return fail(format!(
                        "columns[{i}].{field}: expected a key of [datasets] ({}), found `{key}`",
                        self.datasets.keys().cloned().collect::<Vec<_>>().join(", ")
                    ));
                }
            }
            for (field, k) in [("k", c.k), ("k_test", c.k_test)] {
                if k == Some(0) {
                    return fail(format!(
                        "columns[{i}].{field}: expected at least 1, found 0"
                    ));
                }
            }
            if self.plot == Some(SummaryPlot::Lines) && c.x.is_none() {
                return fail(format!(
                    "columns[{i}].x: expected a position for the lines picture, found none"
                ));
            }
            for m in c.methods.iter().flatten() {
                if !names.contains(m.as_str()) {
                    return fail(format!(
                        "columns[{i}].methods: expected names of [[methods]], found `{m}`"
                    ));
                }
            }
            let worlds = [c.train.as_str(), c.test_key()].map(|k| self.datasets[k].world);
            for m in &self.methods {
                if c.methods.as_ref().is_some_and(|o| !o.contains(&m.name)) {
                    continue;
                }
                if m.views && !worlds.iter().all(|w| w.is_layout()) {
                    return fail(format!(
                        "columns[{i}] ({}): method `{}` navigates from views, expected miniworld datasets, found {}",
                        c.name,
                        m.name,
                        worlds.map(World::name).join(" and ")
                    ));
                }
                if !m.views && worlds.contains(&World::MiniworldSemantic) {
                    return fail(format!(
                        "columns[{i}] ({}): method `{}`: expected views = true on a miniworld-semantic dataset (its goal is given only by images), found none",
                        c.name, m.name
                    ));
                }
            }
            if c.walls_ignored && !worlds.iter().all(|w| w.is_layout()) {
                return fail(format!(
                    "columns[{i}].walls_ignored: expected miniworld datasets (the authors' rollout of the visual tasks), found {}",
                    worlds.map(World::name).join(" and ")
                ));
            }
        }
        for (key, d) in &self.datasets {
            if let Err(message) = check_dataset(d) {
                return fail(format!("datasets.{key}: {message}"));
            }
        }
        for budget in Budget::ALL {
            let b = self.budgets.get(budget);
            let field = format!("budgets.{budget}");
            if b.seeds == 0 || b.epochs == 0 {
                return fail(format!(
                    "{field}: expected at least one seed and one epoch, found {} and {}",
                    b.seeds, b.epochs
                ));
            }
            for m in b.methods.iter().flatten() {
                if !names.contains(m.as_str()) {
                    return fail(format!(
                        "{field}.methods: expected names of [[methods]], found `{m}`"
                    ));
                }
            }
            for c in b.columns.iter().flatten() {
                if !columns.contains(c.as_str()) {
                    return fail(format!(
                        "{field}.columns: expected names of [[columns]], found `{c}`"
                    ));
                }
            }
            for (key, d) in &self.datasets {
                let g = d.resolve(budget, b);
                if let Err(e) = g.validate() {
                    return fail(format!("datasets.{key} at the {budget} budget: {e}"));
                }
            }
            for (i, c) in self.columns.iter().enumerate() {
                let train = self.datasets[&c.train].resolve(budget, b).sizes;
                if train.train == 0 || train.val == 0 {
                    return fail(format!(
                        "columns[{i}].train at the {budget} budget: expected a dataset with training and validation graphs, found {} and {}",
                        train.train, train.val
                    ));
                }
                if self.datasets[c.test_key()].resolve(budget, b).sizes.test == 0 {
                    return fail(format!(
                        "columns[{i}].test at the {budget} budget: expected a dataset with test graphs, found none"
                    ));
                }
            }
        }
        Ok(())
    }

    /// The methods of `column` that `budget` trains, in the file's order.
    pub fn methods_of<'a>(
        &'a self,
        column: &'a ColumnSpec,
        budget: Budget,
    ) -> impl Iterator<Item = &'a MethodSpec> + 'a {
        let only = self.budgets.get(budget).methods.as_ref();
        self.methods.iter().filter(move |m| {
            only.is_none_or(|o| o.contains(&m.name))
                && column.methods.as_ref().is_none_or(|o| o.contains(&m.name))
        })
    }

    /// The columns that `budget` scores, in the file's order.
    pub fn columns_of(&self, budget: Budget) -> impl Iterator<Item = &ColumnSpec> + '_ {
        let only = self.budgets.get(budget).columns.as_ref();
        self.columns
            .iter()
            .filter(move |c| only.is_none_or(|o| o.contains(&c.name)))
    }
}

impl DatasetSpec {
    /// The dataset at `budget`'s split sizes (those the dataset fixes kept).
    pub fn resolve(&self, name: Budget, budget: &BudgetSpec) -> Generation {
        let side = self.size.unwrap_or(15);
        let world = match self.world {
            World::GridWorld => WorldConfig::Grid(GridWorldConfig {
                size: self.size.unwrap_or(0),
            }),
            World::GraphWorld => WorldConfig::Graph(GraphWorldConfig {
                nodes: self.nodes.unwrap_or(0),
                k: self.k.unwrap_or(10),
                extent: self.extent.unwrap_or(15.0),
                obstacle_rule: self.obstacle_rule.unwrap_or_default(),
                label_rule: self.label_rule.unwrap_or_default(),
            }),
            World::MiniworldGrid => WorldConfig::MiniworldGrid(GridWorldConfig { size: side }),
            World::MiniworldGraph => {
                let d = MiniworldGraphConfig::default();
                WorldConfig::MiniworldGraph(MiniworldGraphConfig {
                    maze_size: side,
                    nodes: self.nodes.unwrap_or(d.nodes),
                    k: self.k.unwrap_or(d.k),
                    ..d
                })
            }
            World::MiniworldSemantic => {
                let d = MiniworldSemanticConfig::default();
                WorldConfig::MiniworldSemantic(MiniworldSemanticConfig {
                    maze_size: side,
                    nodes: self.nodes.unwrap_or(d.nodes),
                    k: self.k.unwrap_or(d.k),
                    graphs_per_maze: self.graphs_per_maze.unwrap_or(d.graphs_per_maze),
                    distractors: self.distractors.unwrap_or(d.distractors),
                    level: self.level.unwrap_or(SemanticLevel::A),
                    ..d
                })
            }
        };
        Generation {
            world,
            sizes: match self.splits.get(&name) {
                Some(&[train, val, test]) => SplitSizes { train, val, test },
                None => SplitSizes {
                    train: self.train.unwrap_or(budget.train),
                    val: self.val.unwrap_or(budget.val),
                    test: self.test.unwrap_or(budget.test),
                },
            },
            seed: self.seed,
        }
    }
}

/// A TOML error as one line: where (line and column) and what.
pub(crate) fn toml_error(source_name: &str, text: &str, e: &toml::de::Error) -> Error {
    let at = e.span().map_or(String::new(), |span| {
        let before = &text[..span.start.min(text.len())];
        let line = before.matches('\n').count() + 1;
        let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
        format!("line {line}, column {column}: ")
    });
    let message = e.message().split_whitespace().collect::<Vec<_>>().join(" ");
    Error::experiment(source_name, format!("{at}{message}"))
}

/// The settings a method's planner needs, and refuses.
fn check_method(m: &MethodSpec) -> std::result::Result<(), String> {
    let message_passing = matches!(m.model, Model::MpVin | Model::SymMpVin);
    let grouped = matches!(m.model, Model::SymMpVin | Model::SymVin);
    let rules = [
        (
            message_passing && m.variant.is_none(),
            "variant: expected one (no-sym or r2 for mp-vin, r2 or g for sym-mp-vin), found none",
        ),
        (
            !message_passing && m.variant.is_some(),
            "variant: expected none (only mp-vin and sym-mp-vin have variants), found one",
        ),
        (
            grouped && m.group.is_none(),
            "group: expected one (e.g. d8 for sym-mp-vin, d4 for sym-vin), found none",
        ),
        (
            !grouped && m.group.is_some(),
            "group: expected none (only sym-mp-vin and sym-vin have a group), found one",
        ),
        (
            !message_passing && m.aggregation.is_some(),
            "aggregation: expected none (only mp-vin and sym-mp-vin aggregate messages), found one",
        ),
        (
            m.model != Model::SymMpVin && m.policy.is_some(),
            "policy: expected none (only sym-mp-vin has a choice of policy layer), found one",
        ),
        (
            !message_passing && m.recompute_edges,
            "recompute_edges: expected it only for mp-vin and sym-mp-vin, found it",
        ),
    ];
    if let Some((_, message)) = rules.iter().find(|(broken, _)| *broken) {
        return Err((*message).to_owned());
    }
    if let Some(v) = m.variant {
        v.positions(m.model).map_err(|e| e.to_string())?;
    }
    if !m.views && (m.mapper.is_some() || m.map_weight.is_some()) {
        return Err(
            "mapper, map_weight: expected them only with views = true, found them without".into(),
        );
    }
    if let Some(w) = m.map_weight
        && !(w.is_finite() && w >= 0.0)
    {
        return Err(format!(
            "map_weight: expected a finite weight ≥ 0, found {w}"
        ));
    }
    Ok(())
}

/// The parameters a dataset's world needs, and refuses.
fn check_dataset(d: &DatasetSpec) -> std::result::Result<(), String> {
    let given = [
        ("size", d.size.is_some()),
        ("nodes", d.nodes.is_some()),
        ("k", d.k.is_some()),
        ("extent", d.extent.is_some()),
        ("obstacle_rule", d.obstacle_rule.is_some()),
        ("label_rule", d.label_rule.is_some()),
        ("graphs_per_maze", d.graphs_per_maze.is_some()),
        ("distractors", d.distractors.is_some()),
        ("level", d.level.is_some()),
    ];
    let (allowed, required): (&[&str], Option<(&str, &str)>) = match d.world {
        World::GridWorld => (&["size"], Some(("size", "the maze side"))),
        World::GraphWorld => (
            &["nodes", "k", "extent", "obstacle_rule", "label_rule"],
            Some(("nodes", "the nodes per graph")),
        ),
        World::MiniworldGrid => (&["size"], None),
        World::MiniworldGraph => (&["size", "nodes", "k"], None),
        World::MiniworldSemantic => (
            &[
                "size",
                "nodes",
                "k",
                "graphs_per_maze",
                "distractors",
                "level",
            ],
            None,
        ),
    };
    let world = d.world.name();
    if let Some((field, what)) = required
        && !given.iter().any(|(f, g)| *f == field && *g)
    {
        return Err(format!("{field}: expected {what} for {world}, found none"));
    }
    if let Some((field, _)) = given.iter().find(|(f, g)| *g && !allowed.contains(f)) {
        return Err(format!(
            "{field}: expected only {} for {world}, found {field}",
            allowed.join(", ")
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
name = "tiny"
title = "Tiny"
section = "§V-B"

[datasets.g]
world = "graph-world"
nodes = 16
k = 4
extent = 4.0

[budgets.smoke]
seeds = 1
preset = "cpu"
epochs = 1
train = 8
val = 4
test = 4
[budgets.cpu]
seeds = 3
preset = "cpu"
epochs = 2
train = 8
val = 4
test = 4
[budgets.paper]
seeds = 3
preset = "paper"
epochs = 30
train = 1000
val = 200
test = 200

[[methods]]
name = "MP-VIN R²"
model = "mp-vin"
variant = "r2"

[[columns]]
name = "Graph World 16"
train = "g"
"#;

    #[test]
    fn every_built_in_experiment_parses_and_validates() {
        assert!(!BUILT_IN.is_empty());
        for (name, _) in BUILT_IN {
            let e = Experiment::load(name).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(&e.name, name);
        }
    }

    #[test]
    fn a_minimal_experiment_parses_and_its_dataset_names_its_bytes() {
        let e = Experiment::parse("tiny.toml", MINIMAL).unwrap();
        let g = e.datasets["g"].resolve(Budget::Smoke, e.budgets.get(Budget::Smoke));
        assert_eq!(g.stem(), "graph-world-16-k4-s4-symmetric-seed0-8-4-4");
        assert_eq!(e.methods[0].slug(), "mp-vin-r2");
    }

    /// Each broken file is refused with one line naming the field.
    #[test]
    fn broken_experiments_are_refused_naming_the_field() {
        let cases = [
            (
                MINIMAL.replace("variant = \"r2\"", ""),
                "methods[0] (MP-VIN R²): variant: expected one",
            ),
            (
                MINIMAL.replace("variant = \"r2\"", "variant = \"g\""),
                "variant",
            ),
            (
                MINIMAL.replace("variant = \"r2\"", "variant = \"r2\"\ngroup = \"d8\""),
                "group: expected none",
            ),
            (
                MINIMAL.replace("train = \"g\"", "train = \"h\""),
                "columns[0].train: expected a key of [datasets] (g), found `h`",
            ),
            (
                MINIMAL.replace("nodes = 16", ""),
                "datasets.g: nodes: expected",
            ),
            (
                MINIMAL.replace("nodes = 16", "nodes = 16\nsize = 15"),
                "datasets.g: size",
            ),
            (
                MINIMAL.replace("k = 4", "k = 40"),
                "datasets.g at the smoke budget",
            ),
            (
                MINIMAL.replace("variant = \"r2\"", "variant = \"r2\"\nviews = true"),
                "method `MP-VIN R²` navigates from views, expected miniworld datasets, found graph-world and graph-world",
            ),
            (
                MINIMAL.replace("variant = \"r2\"", "variant = \"r2\"\nmapper = \"lift\""),
                "mapper, map_weight: expected them only with views = true",
            ),
            (
                MINIMAL.replace(
                    "model = \"mp-vin\"\nvariant = \"r2\"",
                    "model = \"gcn-vin\"\nrecompute_edges = true",
                ),
                "recompute_edges: expected it only for mp-vin and sym-mp-vin",
            ),
            (
                MINIMAL.replace("train = \"g\"", "train = \"g\"\nwalls_ignored = true"),
                "columns[0].walls_ignored: expected miniworld datasets",
            ),
            (
                MINIMAL.replace(
                    "world = \"graph-world\"",
                    "world = \"miniworld-graph\"\ngraphs_per_maze = 3",
                ),
                "datasets.g: extent: expected only size, nodes, k for miniworld-graph, found extent",
            ),
            (
                MINIMAL.replace("seeds = 1", "seeds = 0"),
                "budgets.smoke: expected at least one seed",
            ),
            (
                MINIMAL.replace("epochs = 1\n", "epochs = 1\nmethods = [\"VIN\"]\n"),
                "budgets.smoke.methods",
            ),
            (
                MINIMAL.replace("title = \"Tiny\"", "title = \"Tiny\"\ncolour = 1"),
                "unknown field `colour`",
            ),
            (
                MINIMAL.replace("model = \"mp-vin\"", "model = \"mp-vim\""),
                "unknown variant `mp-vim`",
            ),
            (
                MINIMAL.replace(
                    "[[columns]]\nname = \"Graph World 16\"\ntrain = \"g\"\n",
                    "",
                ),
                "missing field `columns`",
            ),
        ];
        for (text, expected) in cases {
            let err = Experiment::parse("tiny.toml", &text)
                .unwrap_err()
                .to_string();
            assert!(err.starts_with("tiny.toml: "), "{err}");
            assert!(err.contains(expected), "expected `{expected}` in: {err}");
        }
    }

    #[test]
    fn layouts_name_their_bytes_and_methods_from_views_name_their_mapper() {
        let e = Experiment::load("table1-miniworld-grid15").unwrap();
        let cpu = e.budgets.get(Budget::Cpu);
        let g = e.datasets["mwgrid15"].resolve(Budget::Cpu, cpu);
        assert_eq!(g.stem(), "miniworld-grid-15-seed0-200-50-100");
        assert!(g.is_layout());
        let slugs: Vec<String> = e.methods.iter().map(MethodSpec::slug).collect();
        assert!(slugs.contains(&"vin-views-grid".to_owned()), "{slugs:?}");
        assert!(slugs.contains(&"sym-mp-vin-r2-d8-views-lift".to_owned()));
        assert!(slugs.contains(&"sym-mp-vin-r2-d8-views-plain".to_owned()));
        assert!(
            slugs.contains(&"sym-mp-vin-r2-d8".to_owned()),
            "the known-map control"
        );
        let s = Experiment::load("semantic").unwrap();
        let g = s.datasets["semantic"].resolve(Budget::Cpu, s.budgets.get(Budget::Cpu));
        assert_eq!(
            g.stem(),
            "miniworld-semantic-15-n128-k10-g20-d3-seed0-24-4-7"
        );
        assert_eq!(
            g.train_graphs(),
            24 * 20,
            "a semantic layout's sizes count mazes"
        );
        assert_eq!(g.sizes_label(), "24/4/7 mazes × 20");
        let b = s.datasets["semantic-b"].resolve(Budget::Cpu, s.budgets.get(Budget::Cpu));
        assert_eq!(
            b.stem(),
            "miniworld-semantic-15-n128-k10-g20-d3-b-seed0-24-4-7"
        );
    }

    #[test]
    fn an_unknown_experiment_lists_the_built_in_ones() {
        let err = Experiment::load("table9").unwrap_err().to_string();
        assert!(err.contains("table1-graph128"), "{err}");
    }
}
