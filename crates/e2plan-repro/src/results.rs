//! The numbers of the runs a [`Plan`] made: one [`ResultRow`] per cell and seed (the rows of
//! `results.csv`), their means and spreads per cell (the tables of `results.md`), and the
//! learning curves and summaries the pictures draw. Everything is read from the small
//! summary files of each run — `config.json`, `metrics.csv`, `state.json`, `repro.json` and
//! the evaluation reports — never from checkpoints, so that committed summaries are enough.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use e2plan_planners::{MapReport, Run, Walls};
use e2plan_worlds::EvalReport;
use serde::{Deserialize, Serialize};

use crate::experiment::{Budget, ColumnSpec, Experiment, Generation};
use crate::paper::PaperNumbers;
use crate::plan::{Cell, EVAL_SEED, Plan, RunJob};
use crate::provenance::Provenance;
use crate::{Error, Result};

/// One row of `results.csv`: one seed of one cell.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResultRow {
    /// The experiment.
    pub experiment: String,
    /// The method.
    pub method: String,
    /// The column.
    pub column: String,
    /// The seed.
    pub seed: u64,
    /// The budget.
    pub budget: String,
    /// Epochs trained.
    pub epochs: usize,
    /// Optimizer steps taken.
    pub steps: usize,
    /// Wall time of the run's epochs (training and validation), in seconds.
    pub wall_seconds: f64,
    /// Test success from the seeded random start, in % (the paper's metric).
    pub success: f64,
    /// Test success over all valid starts, in %.
    pub success_all_starts: f64,
    /// SPL over the random starts.
    pub spl: f64,
    /// Agreement of the chosen moves with the expert's, in %.
    pub action_agreement: f64,
    /// Test success from the same starts with the walls not blocking (the authors' rollout
    /// of the visual tasks), in %, when the column asks for it.
    pub success_walls_ignored: Option<f64>,
    /// A visual planner's predicted occupancy: accuracy over the test nodes, in %.
    pub map_accuracy: Option<f64>,
    /// … over the rendered (free) nodes alone, in %.
    pub map_accuracy_rendered: Option<f64>,
    /// … F1 of the obstacle class, in %.
    pub map_f1: Option<f64>,
    /// The epoch of the checkpoint scored (chosen by validation success).
    pub best_epoch: usize,
    /// The mean training loss of the last epoch.
    pub final_loss: f64,
    /// How the training loss moved over the last quarter of the epochs, in % of its value
    /// then ([`loss_change`]): negative while the run was still learning.
    pub loss_change: Option<f64>,
    /// The commits of the e2plan that trained it (several if it was resumed by another).
    pub commit: String,
    /// The machines it was trained on.
    pub machine: String,
    /// When its training finished (UTC).
    pub finished: String,
    /// The run directory, relative to the output directory.
    pub run: String,
}

/// What a run directory's summary files say, as far as they go.
#[derive(Clone, Debug, Default)]
pub struct RunSummary {
    /// Epochs finished.
    pub epochs_done: usize,
    /// Whether training finished (`test.json` is there).
    pub trained: bool,
    /// The evaluation reports present, by file name.
    pub evals: BTreeMap<String, EvalFile>,
}

impl RunSummary {
    /// Reads the summary of `dir` (empty for a directory without a run).
    ///
    /// # Errors
    /// [`Error::File`] for a summary file that exists but does not parse.
    pub fn read(dir: &Path, job: &RunJob) -> Result<Self> {
        let mut s = RunSummary::default();
        if !dir.join("config.json").exists() {
            return Ok(s);
        }
        let run = Run::open(dir).map_err(|e| Error::file(dir, e.to_string()))?;
        s.epochs_done = run
            .state()
            .map_err(|e| Error::file(dir, e.to_string()))?
            .map_or(0, |st| st.epochs_done);
        s.trained = dir.join("test.json").exists();
        for eval in &job.evals {
            let path = dir.join(&eval.file_name);
            if path.exists() {
                s.evals.insert(eval.file_name.clone(), read_report(&path)?);
            }
        }
        Ok(s)
    }

    /// Whether nothing is left to do for `job`: trained, and every evaluation written.
    pub fn done(&self, job: &RunJob) -> bool {
        self.trained
            && job
                .evals
                .iter()
                .all(|e| self.evals.contains_key(&e.file_name))
    }
}

/// An evaluation report as `e2plan repro` writes it: the report and how it was made.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalFile {
    /// The dataset scored.
    pub data: PathBuf,
    /// Its split.
    pub split: String,
    /// The rollout seed.
    pub rollout_seed: u64,
    /// The value-iteration steps K used.
    pub k: usize,
    /// The checkpoint's epoch.
    pub epoch: usize,
    /// Whether walls blocked the rollouts.
    #[serde(default)]
    pub rollout_walls: Walls,
    /// The metrics.
    pub report: EvalReport,
    /// A visual planner's predicted occupancy against the true walls.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<MapReport>,
}

fn read_report(path: &Path) -> Result<EvalFile> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::file(path, e.to_string()))?;
    let file: EvalFile = serde_json::from_str(&text)
        .map_err(|e| Error::file(path, format!("expected an evaluation report: {e}")))?;
    if file.rollout_seed != EVAL_SEED {
        return Err(Error::file(
            path,
            format!(
                "field `rollout_seed`: expected {EVAL_SEED}, found {}",
                file.rollout_seed
            ),
        ));
    }
    Ok(file)
}

/// The rows of every cell of `plan` whose run is trained and scored, read from `out`, and the
/// cells still missing.
///
/// # Errors
/// [`Error::File`] for a summary file that does not parse.
pub fn collect(plan: &Plan, out: &Path) -> Result<(Vec<ResultRow>, Vec<Cell>)> {
    let budget = plan.budget.map_or("", |b| b.name());
    let mut rows = Vec::new();
    let mut missing = Vec::new();
    let mut summaries: BTreeMap<&Path, (RunSummary, Option<Run>)> = BTreeMap::new();
    for cell in &plan.cells {
        let job = plan
            .runs
            .iter()
            .find(|r| r.dir == cell.run)
            .expect("every cell names a run of the plan");
        let dir = out.join(&job.dir);
        if !summaries.contains_key(job.dir.as_path()) {
            let summary = RunSummary::read(&dir, job)?;
            let run = if summary.trained {
                Some(Run::open(&dir).map_err(|e| Error::file(&dir, e.to_string()))?)
            } else {
                None
            };
            summaries.insert(job.dir.as_path(), (summary, run));
        }
        let (summary, run) = &summaries[job.dir.as_path()];
        let (Some(file), Some(run)) = (summary.evals.get(&cell.eval), run) else {
            missing.push(cell.clone());
            continue;
        };
        let ignored = match &cell.eval_walls_ignored {
            Some(name) => match summary.evals.get(name) {
                Some(f) => Some(100.0 * f.report.success_rate),
                None => {
                    missing.push(cell.clone());
                    continue;
                }
            },
            None => None,
        };
        let report = &file.report;
        let map = |f: fn(&MapReport) -> f64| file.map.as_ref().map(|m| 100.0 * f(m));
        let metrics = run.metrics();
        let losses: Vec<f64> = metrics.iter().map(|m| f64::from(m.train_loss)).collect();
        let state = run
            .state()
            .map_err(|e| Error::file(&dir, e.to_string()))?
            .ok_or_else(|| Error::file(&dir, "expected state.json beside test.json, found none"))?;
        let batch = run.config.optimizer.batch_size.max(1);
        let steps_per_epoch = job.generation.train_graphs().div_ceil(batch);
        let provenance = Provenance::read(&dir)?;
        rows.push(ResultRow {
            experiment: cell.experiment.clone(),
            method: cell.method.clone(),
            column: cell.column.clone(),
            seed: cell.seed,
            budget: budget.to_owned(),
            epochs: state.epochs_done,
            steps: state.epochs_done * steps_per_epoch,
            wall_seconds: metrics.iter().map(|m| m.seconds).sum(),
            success: 100.0 * report.success_rate,
            success_all_starts: 100.0 * report.success_rate_all_starts,
            spl: report.spl,
            action_agreement: 100.0 * report.action_agreement,
            success_walls_ignored: ignored,
            map_accuracy: map(|m| m.accuracy),
            map_accuracy_rendered: map(|m| m.rendered_accuracy),
            map_f1: map(|m| m.f1),
            best_epoch: state.best_epoch,
            final_loss: losses.last().copied().unwrap_or(f64::NAN),
            loss_change: loss_change(&losses),
            commit: provenance.commits(),
            machine: provenance.machines(),
            finished: provenance.finished().unwrap_or_default(),
            run: job.dir.display().to_string(),
        });
    }
    Ok((rows, missing))
}

/// The relative change of the training loss over the last quarter of a run's epochs, in %:
/// `100 · (l_E − l_{E−q}) / l_{E−q}` with `q = max(1, ⌊E/4⌋)` for `E` epochs (`None` for a
/// single epoch). A run whose loss still falls by more than [`STILL_LEARNING`] % at the end
/// of its budget had not converged: a gap to a longer-trained number is then, at least in
/// part, the budget.
pub fn loss_change(losses: &[f64]) -> Option<f64> {
    let n = losses.len();
    if n < 2 {
        return None;
    }
    let q = (n / 4).max(1);
    let (then, last) = (losses[n - 1 - q], losses[n - 1]);
    Some(100.0 * (last - then) / then)
}

/// The fall of the training loss over the last quarter of the epochs, in %, beyond which a
/// run counts as still learning at its budget's end ([`loss_change`]).
pub const STILL_LEARNING: f64 = 1.0;

/// The rise of the training loss over the last quarter of the epochs, in %, beyond which a
/// run's training counts as having become unstable ([`loss_change`]).
pub const UNSTABLE: f64 = 10.0;

/// `ceilings/<stem>.json`: the rollout of a dataset's own expert labels on its test split.
pub fn ceiling_path(out: &Path, generation: &Generation) -> PathBuf {
    out.join("ceilings")
        .join(format!("{}.json", generation.stem()))
}

/// The expert ceilings written for the plan's datasets, by dataset stem.
///
/// # Errors
/// [`Error::File`] for a ceiling file that does not parse.
pub fn ceilings(plan: &Plan, out: &Path) -> Result<BTreeMap<String, EvalReport>> {
    let mut all = BTreeMap::new();
    for d in &plan.datasets {
        let path = ceiling_path(out, &d.generation);
        if let Ok(text) = std::fs::read_to_string(&path) {
            let report = serde_json::from_str(&text)
                .map_err(|e| Error::file(&path, format!("expected an evaluation report: {e}")))?;
            all.insert(d.generation.stem(), report);
        }
    }
    Ok(all)
}

/// `results.csv`: a header and one line per row.
///
/// # Errors
/// Never for these rows; the `csv` writer's error otherwise.
pub fn csv(rows: &[ResultRow]) -> Result<String> {
    let mut w = csv::Writer::from_writer(Vec::new());
    for r in rows {
        w.serialize(r)
            .map_err(|e| Error::file("results.csv", e.to_string()))?;
    }
    let bytes = w
        .into_inner()
        .map_err(|e| Error::file("results.csv", e.to_string()))?;
    Ok(String::from_utf8(bytes).expect("the csv of UTF-8 rows is UTF-8"))
}

/// Mean and sample standard deviation (0 for one value).
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 {
        xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var.sqrt())
}

/// The rows of one cell (experiment, method, column), over seeds.
fn cell_rows<'a>(
    rows: &'a [ResultRow],
    experiment: &str,
    method: &str,
    column: &str,
) -> Vec<&'a ResultRow> {
    rows.iter()
        .filter(|r| r.experiment == experiment && r.method == method && r.column == column)
        .collect()
}

/// `mean ± std` of `f` over the rows, with the count of seeds when it falls short of `planned`.
fn summary(rows: &[&ResultRow], planned: usize, f: fn(&ResultRow) -> f64, digits: usize) -> String {
    if rows.is_empty() {
        return format!("– (0 of {planned} seeds)");
    }
    mean_std_cell(
        &rows.iter().map(|r| f(r)).collect::<Vec<_>>(),
        planned,
        digits,
    )
}

/// A figure some rows have (the map of a visual planner, the walls-ignored success).
type OptionalFigure = fn(&ResultRow) -> Option<f64>;

/// [`summary`] of an optional figure over the rows that have it; `–` when none has.
fn optional_summary(
    rows: &[&ResultRow],
    planned: usize,
    f: OptionalFigure,
    digits: usize,
) -> String {
    let values: Vec<f64> = rows.iter().filter_map(|r| f(r)).collect();
    if values.is_empty() {
        return "–".into();
    }
    mean_std_cell(&values, planned, digits)
}

/// `mean ± std` of one or more values (the mean alone for one), with the count of seeds when
/// it falls short of `planned`.
fn mean_std_cell(values: &[f64], planned: usize, digits: usize) -> String {
    let (m, s) = mean_std(values);
    let value = if values.len() > 1 {
        format!("{m:.digits$} ± {s:.digits$}")
    } else {
        format!("{m:.digits$}")
    };
    if values.len() < planned {
        format!("{value} ({} of {planned} seeds)", values.len())
    } else {
        value
    }
}

/// [`span`] of numbers, in numeric order (as text, 80 would follow 320).
fn span_numbers(mut values: Vec<usize>) -> String {
    values.sort_unstable();
    values.dedup();
    match values.as_slice() {
        [] => "–".into(),
        _ => values
            .iter()
            .map(usize::to_string)
            .collect::<Vec<_>>()
            .join(", "),
    }
}

/// The sentence under a detail table: what its loss column means, the methods still
/// learning when the budget ended, and the seeds whose loss rose (unstable training).
fn loss_note(learning: &[&str], unstable: &[String]) -> String {
    let mut note = "\"Training loss, last ¼\" is how the training loss moved over the last \
                    quarter of each run's epochs, in % (the final loss in `results.csv`): a \
                    loss still falling says the run had not converged at this budget."
        .to_owned();
    if !learning.is_empty() {
        note += &format!(
            " **Still learning when the budget ended** (a fall of more than {STILL_LEARNING} % \
             in every seed): {}. Their distance to the paper's numbers is, at least in part, \
             the budget.",
            learning.join("; ")
        );
    }
    if !unstable.is_empty() {
        note += &format!(
            " **The loss rose** by more than {UNSTABLE} % over the last quarter in {}: training \
             became unstable there (the score is that of the run's best checkpoint by \
             validation, its best epoch).",
            unstable.join("; ")
        );
    }
    note
}

/// The loss changes of the rows, seed by seed (`−3.1 %, −0.4 %`), `–` when none has one.
fn loss_changes(rows: &[&ResultRow]) -> String {
    let changes: Vec<String> = rows
        .iter()
        .filter_map(|r| r.loss_change)
        .map(|c| format!("{c:+.1} %").replace('-', "−"))
        .collect();
    if changes.is_empty() {
        "–".into()
    } else {
        changes.join(", ")
    }
}

/// `a`–`b` of the values, or `a` when they agree.
fn span(mut values: Vec<String>) -> String {
    values.sort();
    values.dedup();
    values.retain(|v| !v.is_empty());
    match values.as_slice() {
        [] => "–".into(),
        [one] => one.clone(),
        many => many.join(", "),
    }
}

/// The picture files of an experiment's column at a budget, relative to the output directory.
pub fn curves_picture(experiment: &str, budget: Budget, column: &str) -> PathBuf {
    PathBuf::from("pictures").join(format!("{experiment}-{budget}-{}-curves.png", slug(column)))
}

/// The summary picture of an experiment at a budget, relative to the output directory.
pub fn summary_picture(experiment: &str, budget: Budget) -> PathBuf {
    PathBuf::from("pictures").join(format!("{experiment}-{budget}-summary.png"))
}

/// Lower-case ASCII letters, digits and dashes of a name.
pub fn slug(name: &str) -> String {
    let mut s = String::new();
    for c in name.chars() {
        match c {
            'a'..='z' | '0'..='9' => s.push(c),
            'A'..='Z' => s.push(c.to_ascii_lowercase()),
            '²' => s.push('2'),
            '⋊' => s.push('x'),
            '×' => s.push('x'),
            _ if !s.ends_with('-') && !s.is_empty() => s.push('-'),
            _ => {}
        }
    }
    s.trim_end_matches('-').to_owned()
}

/// How `results.md` introduces itself and links its pictures.
pub struct Report<'a> {
    /// The experiments, in the order of their tables.
    pub experiments: &'a [Experiment],
    /// The plan they made.
    pub plan: &'a Plan,
    /// Its rows.
    pub rows: &'a [ResultRow],
    /// The paper's numbers.
    pub paper: &'a PaperNumbers,
    /// The expert ceilings, by dataset stem ([`ceilings`]).
    pub ceilings: &'a BTreeMap<String, EvalReport>,
    /// The pictures drawn, relative to the output directory: only these are linked.
    pub pictures: &'a BTreeSet<PathBuf>,
    /// The path from the markdown file's folder to the output directory (`""` when the file
    /// is in it), for the pictures' links.
    pub link_prefix: String,
    /// The output directory as the commands at the head of each table name it.
    pub out_name: String,
    /// Seeds per cell, if `--seeds` set them.
    pub seeds: Option<usize>,
    /// The methods `--methods` kept (empty: all).
    pub methods: &'a [String],
}

impl Report<'_> {
    /// `results.md`: the protocol, then per experiment its budget, command, provenance, main
    /// table and pictures.
    pub fn markdown(&self) -> String {
        let Some(budget) = self.plan.budget else {
            return String::new();
        };
        let mut md = String::new();
        let _ = writeln!(md, "# Results ({budget} budget)\n");
        let _ = writeln!(
            md,
            "Written by `e2plan repro` from the runs under `{}/`; do not edit by hand. \
             `results.csv` beside it has one row per run with every figure below per seed.\n",
            self.out_name
        );
        let _ = writeln!(
            md,
            "**Protocol.** Test success is the paper's metric: one seeded random start per test \
             graph (rollout seed {EVAL_SEED}, the same starts for every run), a budget of 2·N \
             moves, the rollout on the graph itself. Each run is scored at its best checkpoint \
             by validation success. Cells are mean ± sample standard deviation over seeds. \
             **The paper's numbers are at the paper's budget**, named in each table; the \
             {budget} budget is smaller unless it says otherwise, so the two columns are not a \
             comparison at equal budget.\n"
        );
        for e in self.experiments {
            self.experiment(&mut md, e, budget);
        }
        md
    }

    fn experiment(&self, md: &mut String, e: &Experiment, budget: Budget) {
        let spec = e.budgets.get(budget);
        let planned = self.seeds.unwrap_or(spec.seeds);
        let rows: Vec<&ResultRow> = self
            .rows
            .iter()
            .filter(|r| r.experiment == e.name)
            .collect();
        let _ = writeln!(md, "## {}\n", e.title);
        let mut flags = self
            .seeds
            .map(|s| format!(" --seeds {s}"))
            .unwrap_or_default();
        if !self.methods.is_empty() {
            flags += &format!(" --methods \"{}\"", self.methods.join(","));
        }
        let _ = writeln!(
            md,
            "`e2plan repro {} --budget {budget}{flags} --out {}` · the paper: {}\n",
            e.name, self.out_name, e.section
        );
        let columns: Vec<_> = e.columns_of(budget).collect();
        let sizes: Vec<String> = columns
            .iter()
            .map(|c| e.datasets[&c.train].resolve(budget, spec).sizes_label())
            .collect();
        let steps = span_numbers(rows.iter().map(|r| r.steps).collect());
        let _ = writeln!(
            md,
            "**Budget {budget}:** the {} preset, {} epochs ({steps} steps), {} train/val/test \
             graphs, {}. **Commit** {}; **trained** {}; **machine** {}.\n",
            spec.preset.name(),
            spec.epochs,
            span(sizes),
            match planned {
                1 => "seed 0".to_owned(),
                n => format!("seeds 0–{}", n - 1),
            },
            span(rows.iter().map(|r| r.commit.clone()).collect()),
            date_range(&rows),
            span(rows.iter().map(|r| r.machine.clone()).collect()),
        );
        if let Some(note) = &e.note {
            let _ = writeln!(md, "{}\n", note.trim());
        }
        if columns.len() == 1 {
            self.detail_table(md, e, columns[0], budget, planned);
        } else {
            self.pivot_table(md, e, &columns, budget, planned);
        }
        for c in &columns {
            let picture = curves_picture(&e.name, budget, &c.name);
            if self.pictures.contains(&picture) {
                let _ = writeln!(
                    md,
                    "![learning curves, {}]({}{})\n",
                    c.name,
                    self.link_prefix,
                    picture.display()
                );
            }
        }
        let picture = summary_picture(&e.name, budget);
        if e.plot.is_some() && self.pictures.contains(&picture) {
            let _ = writeln!(
                md,
                "![summary]({}{})\n",
                self.link_prefix,
                picture.display()
            );
        }
    }

    fn detail_table(
        &self,
        md: &mut String,
        e: &Experiment,
        column: &ColumnSpec,
        budget: Budget,
        planned: usize,
    ) {
        let paper = column.paper.as_deref().and_then(|k| self.paper.column(k));
        let paper_head = paper.map_or(String::new(), |p| format!(" the paper ({}) |", p.budget));
        let visual = e.methods_of(column, budget).any(|m| m.views);
        // Optional columns: the authors' rollout, and the mappers' occupancy.
        let mut extra: Vec<(&str, OptionalFigure)> = Vec::new();
        if column.walls_ignored {
            extra.push(("success, walls ignored %", |r| r.success_walls_ignored));
        }
        if visual {
            extra.push(("map accuracy, rendered nodes %", |r| {
                r.map_accuracy_rendered
            }));
            extra.push(("map F1 %", |r| r.map_f1));
        }
        let extra_head: String = extra.iter().map(|(h, _)| format!(" {h} |")).collect();
        let _ = writeln!(
            md,
            "| method | test success % | all starts % | SPL | action agreement % |{extra_head} best epoch | training loss, last ¼ of the epochs | wall time per run |{paper_head}"
        );
        let _ = writeln!(
            md,
            "|---|---|---|---|---|{}---|---|---|{}",
            "---|".repeat(extra.len()),
            if paper.is_some() { "---|" } else { "" }
        );
        // Methods and seeds named under the table, separated by "; " (a name may hold ", ").
        let (mut learning, mut unstable) = (Vec::new(), Vec::new());
        for m in e.methods_of(column, budget) {
            let rows = cell_rows(self.rows, &e.name, &m.name, &column.name);
            let paper_cell = paper.map_or(String::new(), |p| {
                format!(" {} |", p.cell(&m.name).unwrap_or_else(|| "–".into()))
            });
            let extra_cells: String = extra
                .iter()
                .map(|(_, f)| format!(" {} |", optional_summary(&rows, planned, *f, 2)))
                .collect();
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} |{extra_cells} {} | {} | {} |{paper_cell}",
                m.name,
                summary(&rows, planned, |r| r.success, 2),
                summary(&rows, planned, |r| r.success_all_starts, 2),
                summary(&rows, planned, |r| r.spl, 3),
                summary(&rows, planned, |r| r.action_agreement, 2),
                span(rows.iter().map(|r| r.best_epoch.to_string()).collect()),
                loss_changes(&rows),
                seconds_span(&rows),
            );
            if !rows.is_empty()
                && rows
                    .iter()
                    .all(|r| r.loss_change.is_some_and(|c| c < -STILL_LEARNING))
            {
                learning.push(m.name.as_str());
            }
            for r in &rows {
                if let Some(c) = r.loss_change.filter(|&c| c > UNSTABLE) {
                    unstable.push(format!("{} seed {} ({c:+.1} %)", m.name, r.seed));
                }
            }
        }
        let stem = e.datasets[column.test_key()]
            .resolve(budget, e.budgets.get(budget))
            .stem();
        if let Some(c) = self.ceilings.get(&stem) {
            let _ = writeln!(
                md,
                "| *the expert's own labels (ceiling)* | {:.2} | {:.2} | {:.3} | {:.2} |{} – | – | – |{}",
                100.0 * c.success_rate,
                100.0 * c.success_rate_all_starts,
                c.spl,
                100.0 * c.action_agreement,
                " – |".repeat(extra.len()),
                if paper.is_some() { " – |" } else { "" }
            );
        }
        let _ = writeln!(md, "\n{}", loss_note(&learning, &unstable));
        if visual {
            let _ = writeln!(
                md,
                "\nThe map columns score the mapper's predicted occupancy against the true walls. \
                 Wall cells are not rendered, so a mapper sees them as one black image, which \
                 reveals them (inherent in the paper's design): the rendered nodes are the free \
                 ones, where the images must be read. Rollouts and every success number use the \
                 true walls and edges, never the prediction."
            );
        }
        if column.walls_ignored {
            let _ = writeln!(
                md,
                "\n\"Walls ignored\" lets the agents enter obstacle nodes, as the authors' release \
                 of the visual tasks does — for comparison with the paper only; \"test success\" \
                 is the metric with walls blocking."
            );
        }
        if let Some(p) = paper {
            let _ = writeln!(md, "\nThe paper's numbers: {}.", p.source);
        }
        let _ = writeln!(md);
    }

    fn pivot_table(
        &self,
        md: &mut String,
        e: &Experiment,
        columns: &[&ColumnSpec],
        budget: Budget,
        planned: usize,
    ) {
        let _ = write!(md, "| method |");
        for c in columns {
            let _ = write!(md, " {} |", c.name);
        }
        let _ = writeln!(md);
        let _ = writeln!(md, "|---|{}", "---|".repeat(columns.len()));
        for m in &e.methods {
            if !columns
                .iter()
                .any(|c| e.methods_of(c, budget).any(|x| x == m))
            {
                continue;
            }
            let _ = write!(md, "| {} |", m.name);
            for c in columns {
                if !e.methods_of(c, budget).any(|x| x == m) {
                    let _ = write!(md, " |");
                    continue;
                }
                let rows = cell_rows(self.rows, &e.name, &m.name, &c.name);
                let paper = c
                    .paper
                    .as_deref()
                    .and_then(|k| self.paper.column(k))
                    .and_then(|p| p.cell(&m.name))
                    .map_or(String::new(), |p| format!(" (paper {p})"));
                let _ = write!(
                    md,
                    " {}{paper} |",
                    summary(&rows, planned, |r| r.success, 2)
                );
            }
            let _ = writeln!(md);
        }
        let _ = write!(md, "| *the expert's own labels (ceiling)* |");
        for c in columns {
            let stem = e.datasets[c.test_key()]
                .resolve(budget, e.budgets.get(budget))
                .stem();
            match self.ceilings.get(&stem) {
                Some(r) => {
                    let _ = write!(md, " {:.2} |", 100.0 * r.success_rate);
                }
                None => {
                    let _ = write!(md, " – |");
                }
            }
        }
        let _ = writeln!(md);
        let sources: Vec<String> = columns
            .iter()
            .filter_map(|c| c.paper.as_deref().and_then(|k| self.paper.column(k)))
            .map(|p| format!("{} ({})", p.source, p.budget))
            .collect();
        let _ = writeln!(
            md,
            "\nTest success in %; per-seed figures, all starts, SPL and wall times in `results.csv`.{}\n",
            if sources.is_empty() {
                String::new()
            } else {
                format!(" The paper's numbers: {}.", span(sources))
            }
        );
    }
}

/// The markers between which [`Report::summary`] replaces a file's text (`--summary`).
pub const SUMMARY_BEGIN: &str = "<!-- e2plan repro summary: begin -->";
/// See [`SUMMARY_BEGIN`].
pub const SUMMARY_END: &str = "<!-- e2plan repro summary: end -->";

impl Report<'_> {
    /// One table over every experiment's columns: a row per method, the test success of
    /// each column with rows, and the paper's number beside it where the paper has one
    /// (the README's summary).
    pub fn summary(&self, command: &str) -> String {
        let Some(budget) = self.plan.budget else {
            return String::new();
        };
        let mut columns: Vec<(&Experiment, &ColumnSpec)> = Vec::new();
        for e in self.experiments {
            for c in e.columns_of(budget) {
                if self
                    .rows
                    .iter()
                    .any(|r| r.experiment == e.name && r.column == c.name)
                {
                    columns.push((e, c));
                }
            }
        }
        let mut methods: Vec<&str> = Vec::new();
        for (e, c) in &columns {
            for m in e.methods_of(c, budget) {
                if !methods.contains(&m.name.as_str()) {
                    methods.push(&m.name);
                }
            }
        }
        let paper_of = |c: &ColumnSpec| c.paper.as_deref().and_then(|k| self.paper.column(k));
        let mut md = String::new();
        let _ = write!(md, "| method |");
        for (_, c) in &columns {
            let _ = write!(md, " {} |", c.name);
            if c.walls_ignored {
                let _ = write!(md, " {}, walls ignored |", c.name);
            }
            if paper_of(c).is_some() {
                let _ = write!(md, " paper |");
            }
        }
        let _ = writeln!(md);
        let _ = write!(md, "|---|");
        for (_, c) in &columns {
            let subcolumns = 1 + usize::from(c.walls_ignored) + usize::from(paper_of(c).is_some());
            let _ = write!(md, "{}", "---|".repeat(subcolumns));
        }
        let _ = writeln!(md);
        for m in methods {
            let _ = write!(md, "| {m} |");
            for (e, c) in &columns {
                let planned = self.seeds.unwrap_or(e.budgets.get(budget).seeds);
                // A method the column does not run gets empty cells.
                let (blocking, ignored) = if e.methods_of(c, budget).any(|x| x.name == m) {
                    let rows = cell_rows(self.rows, &e.name, m, &c.name);
                    (
                        summary(&rows, planned, |r| r.success, 2),
                        if c.walls_ignored {
                            optional_summary(&rows, planned, |r| r.success_walls_ignored, 2)
                        } else {
                            String::new()
                        },
                    )
                } else {
                    Default::default()
                };
                let _ = write!(md, " {blocking} |");
                if c.walls_ignored {
                    let _ = write!(md, " {ignored} |");
                }
                if let Some(p) = paper_of(c) {
                    let _ = write!(md, " {} |", p.cell(m).unwrap_or_else(|| "–".into()));
                }
            }
            let _ = writeln!(md);
        }
        let walls = if columns.iter().any(|(_, c)| c.walls_ignored) {
            " \"Walls ignored\" is the same planners' success when walls do not stop the agent \
             (the authors' rollout of the visual tasks, under which the paper's visual numbers \
             were measured); e2plan's own metric has walls blocking."
        } else {
            ""
        };
        let _ = writeln!(
            md,
            "\nTest success in %, mean ± std over seeds, e2plan at the **{budget} budget**; the \
             paper's columns are at the paper's budget, not the same one.{walls} Written by \
             `{command}`."
        );
        md
    }
}

/// The lines around a summary block: [`SUMMARY_BEGIN`] and [`SUMMARY_END`], or for a named
/// block `<!-- e2plan repro summary NAME: begin -->` and its `end`.
pub fn summary_markers(name: Option<&str>) -> (String, String) {
    match name {
        None => (SUMMARY_BEGIN.to_owned(), SUMMARY_END.to_owned()),
        Some(n) => (
            format!("<!-- e2plan repro summary {n}: begin -->"),
            format!("<!-- e2plan repro summary {n}: end -->"),
        ),
    }
}

/// `text` with the part between the markers of the summary block `name`
/// ([`summary_markers`]) replaced by `block`.
///
/// # Errors
/// A message when the markers are missing or out of order.
pub fn splice_summary(
    text: &str,
    block: &str,
    name: Option<&str>,
) -> std::result::Result<String, String> {
    let (open, close) = summary_markers(name);
    let begin = text.find(&open);
    let end = text.find(&close);
    match (begin, end) {
        (Some(b), Some(e)) if b < e => Ok(format!(
            "{}{open}\n{}\n{}",
            &text[..b],
            block.trim_end(),
            &text[e..]
        )),
        _ => Err(format!(
            "expected the lines `{open}` and then `{close}`, found {}",
            match (begin, end) {
                (None, None) => "neither",
                (None, Some(_)) => "only the second",
                (Some(_), None) => "only the first",
                _ => "them in the wrong order",
            }
        )),
    }
}

fn seconds_span(rows: &[&ResultRow]) -> String {
    if rows.is_empty() {
        return "–".into();
    }
    let lo = rows
        .iter()
        .map(|r| r.wall_seconds)
        .fold(f64::INFINITY, f64::min);
    let hi = rows.iter().map(|r| r.wall_seconds).fold(0.0, f64::max);
    if (hi - lo) < 0.5 {
        format!("{lo:.0} s")
    } else {
        format!("{lo:.0}–{hi:.0} s")
    }
}

fn date_range(rows: &[&ResultRow]) -> String {
    let mut days: Vec<&str> = rows.iter().filter_map(|r| r.finished.get(..10)).collect();
    days.sort();
    days.dedup();
    match days.as_slice() {
        [] => "–".into(),
        [one] => (*one).to_owned(),
        [first, .., last] => format!("{first} to {last}"),
    }
}

/// One point of a learning curve: an epoch, over the seeds that reached it.
#[derive(Clone, Debug, PartialEq)]
pub struct CurvePoint {
    /// Optimizer steps at the end of the epoch.
    pub steps: usize,
    /// Validation success in %, mean and std.
    pub val: (f64, f64),
    /// Training loss, mean and std.
    pub loss: (f64, f64),
}

/// A method's learning curve in one column.
#[derive(Clone, Debug, PartialEq)]
pub struct Curve {
    /// The method.
    pub method: String,
    /// Its points, epoch by epoch, as long as every seed has the epoch.
    pub points: Vec<CurvePoint>,
}

/// The learning curves of every method of `column` of `experiment`, from the metrics of its
/// finished runs.
pub fn curves(plan: &Plan, out: &Path, experiment: &str, column: &str) -> Vec<Curve> {
    let mut by_method: BTreeMap<&str, Vec<&RunJob>> = BTreeMap::new();
    let mut order = Vec::new();
    for cell in plan
        .cells
        .iter()
        .filter(|c| c.experiment == experiment && c.column == column)
    {
        let job = plan
            .runs
            .iter()
            .find(|r| r.dir == cell.run)
            .expect("a run of the plan");
        if !by_method.contains_key(cell.method.as_str()) {
            order.push(cell.method.as_str());
        }
        by_method.entry(cell.method.as_str()).or_default().push(job);
    }
    order
        .into_iter()
        .map(|method| {
            let runs: Vec<(Vec<e2plan_planners::MetricsRow>, usize)> = by_method[method]
                .iter()
                // Finished runs only: a run still training would draw a curve that the
                // table beside it does not count, and change under a committed picture.
                .filter(|job| out.join(&job.dir).join("test.json").exists())
                .filter_map(|job| {
                    let run = Run::open(&out.join(&job.dir)).ok()?;
                    let per_epoch = job
                        .generation
                        .train_graphs()
                        .div_ceil(run.config.optimizer.batch_size.max(1));
                    Some((run.metrics(), per_epoch))
                })
                .filter(|(m, _)| !m.is_empty())
                .collect();
            let epochs = runs.iter().map(|(m, _)| m.len()).min().unwrap_or(0);
            let points = (0..epochs)
                .map(|i| {
                    let val: Vec<f64> =
                        runs.iter().map(|(m, _)| 100.0 * m[i].val_success).collect();
                    let loss: Vec<f64> = runs.iter().map(|(m, _)| m[i].train_loss as f64).collect();
                    CurvePoint {
                        steps: (i + 1) * runs[0].1,
                        val: mean_std(&val),
                        loss: mean_std(&loss),
                    }
                })
                .collect();
            Curve {
                method: method.to_owned(),
                points,
            }
        })
        .collect()
}

/// One method's test success in one column: mean and standard deviation over seeds, in %.
#[derive(Debug, Clone, PartialEq)]
pub struct ColumnPoint {
    /// The column's name.
    pub column: String,
    /// Its position on a summary picture's x axis (the column's `x`, or its index).
    pub x: f64,
    /// Mean test success over seeds, in %.
    pub mean: f64,
    /// Sample standard deviation over seeds, in %.
    pub std: f64,
}

/// One method's test success over an experiment's columns.
#[derive(Debug, Clone, PartialEq)]
pub struct MethodSummary {
    /// The method's name.
    pub method: String,
    /// One point per column that has rows.
    pub points: Vec<ColumnPoint>,
}

/// Every method's test success per column, for the columns with rows; methods without any
/// row are left out.
pub fn column_summary(e: &Experiment, budget: Budget, rows: &[ResultRow]) -> Vec<MethodSummary> {
    e.methods
        .iter()
        .map(|m| {
            let points = e
                .columns_of(budget)
                .enumerate()
                .filter_map(|(i, c)| {
                    let rows = cell_rows(rows, &e.name, &m.name, &c.name);
                    if rows.is_empty() {
                        return None;
                    }
                    let (mean, std) = mean_std(&rows.iter().map(|r| r.success).collect::<Vec<_>>());
                    Some(ColumnPoint {
                        column: c.name.clone(),
                        x: c.x.unwrap_or(i as f64),
                        mean,
                        std,
                    })
                })
                .collect();
            MethodSummary {
                method: m.name.clone(),
                points,
            }
        })
        .filter(|s| !s.points.is_empty())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_summary_replaces_only_the_text_between_its_markers() {
        let text = format!("# e2plan\n\n{SUMMARY_BEGIN}\nold table\n{SUMMARY_END}\n\nmore\n");
        let new = splice_summary(&text, "| a |\n", None).unwrap();
        assert_eq!(
            new,
            format!("# e2plan\n\n{SUMMARY_BEGIN}\n| a |\n{SUMMARY_END}\n\nmore\n")
        );
        assert_eq!(splice_summary(&new, "| a |", None).unwrap(), new);
        let e = splice_summary("no markers", "x", None).unwrap_err();
        assert!(e.contains("found neither"), "{e}");
        let reversed = format!("{SUMMARY_END}\n{SUMMARY_BEGIN}");
        assert!(
            splice_summary(&reversed, "x", None)
                .unwrap_err()
                .contains("wrong order")
        );
        // A named block beside the unnamed one: each is replaced alone.
        let (open, close) = summary_markers(Some("visual"));
        let both = format!("{new}{open}\nold\n{close}\n");
        let spliced = splice_summary(&both, "| b |", Some("visual")).unwrap();
        assert_eq!(spliced, format!("{new}{open}\n| b |\n{close}\n"));
        assert_eq!(splice_summary(&spliced, "| a |", None).unwrap(), spliced);
        let e = splice_summary(&new, "x", Some("visual")).unwrap_err();
        assert!(e.contains("summary visual: begin"), "{e}");
    }

    #[test]
    fn the_loss_change_compares_the_last_epoch_with_a_quarter_of_the_epochs_before() {
        assert_eq!(loss_change(&[]), None);
        assert_eq!(loss_change(&[1.0]), None);
        // Two epochs: the last against the first.
        assert!((loss_change(&[2.0, 1.5]).unwrap() + 25.0).abs() < 1e-12);
        // Ten epochs: q = 2, epoch 10 against epoch 8; earlier epochs do not count.
        let mut ten = vec![9.0; 7];
        ten.extend([1.0, 0.5, 0.9]);
        assert!((loss_change(&ten).unwrap() + 10.0).abs() < 1e-12);
        // A loss that rose reads positive.
        assert!(loss_change(&[1.0, 1.0, 1.0, 1.0, 1.1]).unwrap() > 9.9);
    }

    #[test]
    fn slugs_are_ascii() {
        assert_eq!(slug("Graph World 128"), "graph-world-128");
        assert_eq!(slug("MP-VIN R²⋊D8"), "mp-vin-r2xd8");
        assert_eq!(slug("Grid World 15×15"), "grid-world-15x15");
    }

    #[test]
    fn step_counts_are_listed_in_numeric_order() {
        assert_eq!(span_numbers(vec![320, 80, 160, 80]), "80, 160, 320");
        assert_eq!(span_numbers(vec![320, 320]), "320");
        assert_eq!(span_numbers(vec![]), "–");
    }

    #[test]
    fn the_spread_is_the_sample_standard_deviation() {
        let (m, s) = mean_std(&[1.0, 2.0, 3.0]);
        assert_eq!(m, 2.0);
        assert!((s - 1.0).abs() < 1e-12);
        assert_eq!(mean_std(&[4.0]), (4.0, 0.0));
    }
}
