//! The worlds of e2plan, with no deep-learning dependency: Grid World and Graph World
//! generators, the Dijkstra expert, the rollout metric, and the dataset and graph files.
//!
//! Data flows one way: generator → [`Sample`] (graph + expert) → [`Dataset`] file →
//! planner → [`ActionField`] → [`metric::evaluate`].
//!
//! ```
//! use e2plan_worlds::{generate, GraphWorldConfig, SplitSizes, ActionField, metric};
//! let sizes = SplitSizes { train: 2, val: 1, test: 3 };
//! let data = generate::graph_world(&GraphWorldConfig::default(), sizes, 0, &|_| {}).unwrap();
//! let labels: Vec<ActionField> = data.test.iter().map(ActionField::expert_continuous).collect();
//! let report = metric::evaluate(&data.test, &labels, 0, metric::Budget::TwiceNodes).unwrap();
//! assert_eq!(report.success_rate, 1.0); // the expert is perfect under the symmetric rule
//! ```

pub mod atomic;
pub mod dataset;
pub mod discretise;
pub mod error;
pub mod expert;
pub mod generate;
pub mod gppn;
pub mod graph;
pub mod graph_world;
pub mod grid;
pub mod interchange;
pub mod layout;
pub mod metric;
pub mod npz;
pub mod sample;
pub mod seed;
pub mod semantic;
pub mod views;

pub use dataset::{Dataset, Metadata, SplitName, SplitSizes, WorldKind};
pub use error::{Error, GraphError, Result};
pub use expert::{ExpertSolution, LabelRule, ObstacleRule};
pub use graph::Graph;
pub use graph_world::GraphWorldConfig;
pub use grid::{GridAction, GridWorldConfig, Maze};
pub use interchange::GraphJson;
pub use layout::{Layout, LayoutKind, MiniworldGraphConfig};
pub use metric::{ActionField, EvalReport};
pub use sample::Sample;
pub use semantic::{MiniworldSemanticConfig, SceneInfo, SemanticLevel};
pub use views::{CellViews, NodeViews, Target, ViewData, ViewKind, Views};
