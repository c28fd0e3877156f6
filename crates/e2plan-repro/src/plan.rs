//! The grid of work an experiment asks for at a budget: the datasets to generate, the runs to
//! train, the evaluations of each run, and the cells of the table they fill.
//!
//! Everything is named by its content, so that experiments share work: a dataset file by
//! every parameter that decides its bytes ([`Generation::stem`]), a run directory by its
//! training data, planner, preset, epochs and seed, an evaluation file by the data scored and
//! K. Paths are relative to the output directory.

use std::path::PathBuf;

use e2plan_planners::{Preset, Walls};

use crate::experiment::{Budget, Experiment, Generation, MethodSpec};

/// A dataset file to generate.
#[derive(Clone, Debug, PartialEq)]
pub struct DatasetJob {
    /// `data/<stem>.npz`.
    pub file: PathBuf,
    /// What to generate.
    pub generation: Generation,
    /// A Miniworld layout's views file, `data/<stem>-views.npz`, rendered from it.
    pub views: Option<PathBuf>,
}

/// A run to train, and what to score with it.
#[derive(Clone, Debug, PartialEq)]
pub struct RunJob {
    /// `runs/<data stem>/<method slug>-<preset>-e<epochs>[-k<K>]-s<seed>`.
    pub dir: PathBuf,
    /// The planner.
    pub method: MethodSpec,
    /// Its hyperparameters.
    pub preset: Preset,
    /// Epochs.
    pub epochs: usize,
    /// Value-iteration steps K (`None`: the preset's).
    pub k: Option<usize>,
    /// Seed of initialisation, batching and the training run's rollout starts.
    pub seed: u64,
    /// The dataset trained on (an entry of [`Plan::datasets`]).
    pub data: PathBuf,
    /// The training data's generation (for the run's size and the grid side of VIN).
    pub generation: Generation,
    /// The views the planner navigates from (a method with `views`).
    pub views: Option<PathBuf>,
    /// The evaluations of the best checkpoint.
    pub evals: Vec<EvalJob>,
}

/// One scoring of a run's best checkpoint on the test split of a dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalJob {
    /// The report's file name in the run directory: `eval-<data stem>[-k<K>].json`.
    pub file_name: String,
    /// The dataset scored.
    pub data: PathBuf,
    /// Its generation (the grid side of VIN on it).
    pub generation: Generation,
    /// Value-iteration steps K (`None`: the trained planner's).
    pub k: Option<usize>,
    /// The dataset's views, for a run that navigates from views.
    pub views: Option<PathBuf>,
    /// Whether walls block the rollouts.
    pub walls: Walls,
}

/// The seed of every rollout start of an evaluation: the same starts for every run.
pub const EVAL_SEED: u64 = 0;

/// One cell of one experiment's table for one seed: a run and one of its evaluations.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    /// The experiment.
    pub experiment: String,
    /// The method (row).
    pub method: String,
    /// The column.
    pub column: String,
    /// The seed.
    pub seed: u64,
    /// The run (an entry of [`Plan::runs`]).
    pub run: PathBuf,
    /// The evaluation file in it.
    pub eval: String,
    /// The evaluation with the walls not blocking, when the column asks for it.
    pub eval_walls_ignored: Option<String>,
}

/// Everything some experiments ask for at one budget.
#[derive(Clone, Debug, Default)]
pub struct Plan {
    /// The budget.
    pub budget: Option<Budget>,
    /// Datasets, each once.
    pub datasets: Vec<DatasetJob>,
    /// Runs, each once, with every evaluation any cell asks of it.
    pub runs: Vec<RunJob>,
    /// The cells, experiment by experiment, in the files' order of columns, methods, seeds.
    pub cells: Vec<Cell>,
}

impl Plan {
    /// The work of `experiments` at `budget`, with `seeds` seeds per cell (default: the
    /// budget's).
    pub fn new(experiments: &[Experiment], budget: Budget, seeds: Option<usize>) -> Self {
        let mut plan = Plan {
            budget: Some(budget),
            ..Plan::default()
        };
        for e in experiments {
            let spec = e.budgets.get(budget);
            let seeds = seeds.unwrap_or(spec.seeds) as u64;
            for column in e.columns_of(budget) {
                let train = e.datasets[&column.train].resolve(budget, spec);
                let test = e.datasets[column.test_key()].resolve(budget, spec);
                let (train_file, train_views) = plan.dataset(&train);
                let (test_file, test_views) = plan.dataset(&test);
                let k_test = column.k_test.or(column.k);
                let eval_file = |walls: Walls| {
                    let k = k_test.map(|k| format!("-k{k}")).unwrap_or_default();
                    let walls = match walls {
                        Walls::Block => "",
                        Walls::Ignore => "-walls-ignore",
                    };
                    format!("eval-{}{k}{walls}.json", test.stem())
                };
                let k_train = column.k.map(|k| format!("-k{k}")).unwrap_or_default();
                for method in e.methods_of(column, budget) {
                    for seed in 0..seeds {
                        let eval = |walls| EvalJob {
                            file_name: eval_file(walls),
                            data: test_file.clone(),
                            generation: test.clone(),
                            k: k_test,
                            views: test_views.clone().filter(|_| method.views),
                            walls,
                        };
                        let run = RunJob {
                            dir: PathBuf::from("runs").join(train.stem()).join(format!(
                                "{}-{}-e{}{k_train}-s{seed}",
                                method.slug(),
                                spec.preset.name(),
                                spec.epochs
                            )),
                            method: method.clone(),
                            preset: spec.preset,
                            epochs: spec.epochs,
                            k: column.k,
                            seed,
                            data: train_file.clone(),
                            generation: train.clone(),
                            views: train_views.clone().filter(|_| method.views),
                            evals: Vec::new(),
                        };
                        let dir = run.dir.clone();
                        let mut evals = vec![eval(Walls::Block)];
                        if column.walls_ignored {
                            evals.push(eval(Walls::Ignore));
                        }
                        plan.run(run, evals);
                        plan.cells.push(Cell {
                            experiment: e.name.clone(),
                            method: method.name.clone(),
                            column: column.name.clone(),
                            seed,
                            run: dir,
                            eval: eval_file(Walls::Block),
                            eval_walls_ignored: column
                                .walls_ignored
                                .then(|| eval_file(Walls::Ignore)),
                        });
                    }
                }
            }
        }
        plan
    }

    /// The file of `generation` and, for a layout, its views file, added to the datasets
    /// once.
    fn dataset(&mut self, generation: &Generation) -> (PathBuf, Option<PathBuf>) {
        let stem = generation.stem();
        let file = PathBuf::from("data").join(format!("{stem}.npz"));
        let views = generation
            .is_layout()
            .then(|| PathBuf::from("data").join(format!("{stem}-views.npz")));
        if !self.datasets.iter().any(|d| d.file == file) {
            self.datasets.push(DatasetJob {
                file: file.clone(),
                generation: generation.clone(),
                views: views.clone(),
            });
        }
        (file, views)
    }

    /// Adds `run` (once) with each of `evals` (once).
    fn run(&mut self, run: RunJob, evals: Vec<EvalJob>) {
        let index = match self.runs.iter().position(|r| r.dir == run.dir) {
            Some(i) => i,
            None => {
                self.runs.push(run);
                self.runs.len() - 1
            }
        };
        let existing = &mut self.runs[index].evals;
        for eval in evals {
            if !existing.iter().any(|e| e.file_name == eval.file_name) {
                existing.push(eval);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn experiments_share_datasets_and_runs_and_each_run_is_scored_once_per_dataset() {
        let table = Experiment::load("table1-graph128").unwrap();
        let plan = Plan::new(std::slice::from_ref(&table), Budget::Cpu, None);
        let methods = table.methods.len();
        assert_eq!(plan.datasets.len(), 1);
        assert_eq!(plan.runs.len(), methods * 3);
        assert_eq!(plan.cells.len(), methods * 3);
        assert!(plan.runs.iter().all(|r| r.evals.len() == 1));
        let twice = Plan::new(&[table.clone(), table], Budget::Cpu, Some(2));
        assert_eq!(twice.runs.len(), methods * 2);
        assert_eq!(twice.cells.len(), methods * 4);
    }

    #[test]
    fn the_smoke_budget_is_two_cells_of_one_seed() {
        let table = Experiment::load("table1-graph128").unwrap();
        let plan = Plan::new(&[table], Budget::Smoke, None);
        assert_eq!(plan.cells.len(), 2);
        assert!(plan.cells.iter().all(|c| c.seed == 0));
    }

    #[test]
    fn a_visual_experiment_renders_its_layout_and_scores_views_runs_twice() {
        let e = Experiment::load("table1-miniworld-grid15").unwrap();
        let plan = Plan::new(std::slice::from_ref(&e), Budget::Cpu, Some(1));
        assert_eq!(plan.datasets.len(), 1);
        let views = plan.datasets[0]
            .views
            .clone()
            .expect("a layout is rendered");
        assert_eq!(
            views,
            PathBuf::from("data/miniworld-grid-15-seed0-200-50-100-views.npz")
        );
        assert_eq!(plan.runs.len(), e.methods.len());
        for run in &plan.runs {
            let from_views = run.method.views;
            assert_eq!(run.views.is_some(), from_views, "{}", run.dir.display());
            let walls: Vec<Walls> = run.evals.iter().map(|v| v.walls).collect();
            assert_eq!(walls, [Walls::Block, Walls::Ignore]);
            assert!(run.evals.iter().all(|v| v.views.is_some() == from_views));
            assert!(run.evals[1].file_name.ends_with("-walls-ignore.json"));
        }
        assert!(plan.cells.iter().all(|c| c.eval_walls_ignored.is_some()));
    }

    #[test]
    fn size_generalisation_trains_once_and_scores_every_size() {
        let e = Experiment::load("size-generalisation").unwrap();
        let plan = Plan::new(std::slice::from_ref(&e), Budget::Cpu, Some(1));
        let train: std::collections::BTreeSet<_> = plan.runs.iter().map(|r| &r.data).collect();
        assert_eq!(train.len(), 1, "one training dataset");
        let sizes = e.columns.len();
        assert!(plan.runs.iter().all(|r| r.evals.len() == sizes));
        assert!(plan.runs[0].evals.iter().any(|v| v.k.is_some()));
    }
}
