//! The reproduction harness of e2plan: experiments as files, the grid of work they ask for,
//! and the tables and curves of what was measured.
//!
//! An [`Experiment`] (one file of the repository's `experiments/` folder, or a user's) names
//! datasets, methods (the rows of its table), columns (where each method is trained and
//! scored) and three budgets. [`Plan::new`] expands experiments at a budget into datasets to
//! generate, runs to train and evaluations to make, each named by its content so that
//! experiments share them and a finished one is never redone; [`results::collect`] reads
//! what the runs wrote into [`ResultRow`]s, and [`results::Report`] writes `results.md` from
//! them with the paper's numbers ([`PaperNumbers`]) beside. Executing the plan — generating,
//! training in child processes, scoring — is the `e2plan repro` command's job
//! (`docs/reproduce.md`).
//!
//! ```
//! use e2plan_repro::{Budget, Experiment, Plan};
//!
//! let table = Experiment::load("table1-graph128")?;
//! let plan = Plan::new(&[table], Budget::Smoke, None);
//! assert_eq!(plan.cells.len(), 2); // two methods, one seed
//! # Ok::<(), e2plan_repro::Error>(())
//! ```
#![warn(missing_docs)]

mod error;
pub mod experiment;
pub mod paper;
pub mod plan;
pub mod provenance;
pub mod results;

pub use error::{Error, Result};
pub use experiment::{Budget, Experiment};
pub use paper::PaperNumbers;
pub use plan::{Cell, DatasetJob, EvalJob, Plan, RunJob};
pub use provenance::Provenance;
pub use results::{ResultRow, RunSummary};
