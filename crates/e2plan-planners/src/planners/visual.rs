//! Navigation from images (the paper's §V-C; `docs/visual.md`): a [`VisualPlanner`] is an
//! image encoder shared by every camera of every node, a mapper that turns each node's views
//! into one occupancy logit, and any planner, which reads the predicted occupancy
//! `sigmoid(logit)` in place of the true obstacle flag. Trained end to end with the planner's
//! imitation loss plus `λ ·` the mapper's binary cross-entropy against the true occupancy.
//!
//! The rollout and every metric still use the dataset's own graph — its true walls and
//! edges —, never the predicted map.

use burn::module::Module;
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::value_iteration::PlannerOutput;
use super::{Model, Planner, PlannerConfig};
use crate::batch::{GraphBatch, ViewInput};
use crate::nn::boxed::Boxed;
use crate::nn::{
    GraphMapper, GridMapper, IMAGE_SIDE, ImageEncoder, LiftMapper, MAPPER_HIDDEN, VIEW_FEATURES,
};
use crate::{Error, Result};
use e2plan_worlds::ViewKind;

/// Which mapper turns a node's views into its occupancy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum MapperKind {
    /// The views' features concatenated → an MLP (graph planners; not invariant to turning
    /// the robot).
    Plain,
    /// The views' features as `C_K`-regular fields lifted to `G` → an invariant head
    /// (Sym-MP-VIN: the whole planner stays `G`-equivariant).
    Lift,
    /// Per grid cell, the features as channels → two convolutions (VIN and SymVIN on
    /// Miniworld grids, and on Miniworld graphs discretised onto their maze's cells, each cell
    /// the mean of its rendered nodes' features).
    Grid,
}

impl MapperKind {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Plain => "plain",
            Self::Lift => "lift",
            Self::Grid => "grid",
        }
    }

    /// The mapper a planner takes unless told otherwise: the grid mapper for the grid
    /// planners, the lift for Sym-MP-VIN, the plain one for the others.
    pub fn default_for(model: Model) -> Self {
        match model {
            Model::Vin | Model::SymVin => Self::Grid,
            Model::SymMpVin => Self::Lift,
            _ => Self::Plain,
        }
    }
}

/// What the mapper reads from the images.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum VisualTask {
    /// Occupancy (Miniworld grids and graphs): the logit replaces the obstacle flag, and is
    /// trained also by the map loss against the true occupancy.
    #[default]
    Occupancy,
    /// The goal (the semantic task): the logit replaces the goal flag, which the data
    /// withhold, and is trained by the planner's loss alone; there are no obstacle nodes.
    /// Success is entering a node within `success_radius` of path length of the goal.
    Goal {
        /// The success radius.
        success_radius: f64,
    },
}

/// A visual planner's configuration: the mapper, the cameras per node, the weight `λ` of the
/// map loss, and the planner.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct VisualConfig {
    /// The mapper.
    pub mapper: MapperKind,
    /// Cameras per node (4 for Miniworld: N, W, S, E).
    pub cameras: usize,
    /// `λ`, the weight of the map loss (the paper's 1).
    pub map_weight: f32,
    /// The planner that reads the predicted map.
    pub planner: Box<PlannerConfig>,
    /// What the mapper predicts (runs written before the semantic task: occupancy).
    #[serde(default)]
    pub task: VisualTask,
    /// Target categories the task names, given to every node as a one-hot beside its
    /// views (semantic level b); 0 when the task names none.
    #[serde(default)]
    pub targets: usize,
    /// The width of precomputed per-view features, when the views file holds features
    /// instead of images: the image encoder is left out and the mapper reads them. Absent:
    /// images through the encoder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features: Option<usize>,
}

impl VisualConfig {
    /// A visual form of `planner` with its default mapper, 4 cameras and `λ = 1`.
    pub fn new(planner: PlannerConfig) -> Self {
        Self {
            mapper: MapperKind::default_for(planner.model()),
            cameras: 4,
            map_weight: 1.0,
            planner: Box::new(planner),
            task: VisualTask::Occupancy,
            targets: 0,
            features: None,
        }
    }

    /// What the planner reads per view: images of the encoder's size, or the features.
    pub fn view_kind(&self) -> ViewKind {
        match self.features {
            Some(width) => ViewKind::Features { width },
            None => ViewKind::Images {
                height: IMAGE_SIDE,
                width: IMAGE_SIDE,
            },
        }
    }

    /// The success radius of the metric (0: the goal node itself).
    pub fn success_radius(&self) -> f64 {
        match self.task {
            VisualTask::Occupancy => 0.0,
            VisualTask::Goal { success_radius } => success_radius,
        }
    }

    /// Refuses combinations that cannot be built: a planner that is itself visual, the grid
    /// mapper off the grid planners or on the semantic task, the plain or lift mapper for a
    /// grid planner, and the lift without a group that holds the cameras' rotations.
    ///
    /// # Errors
    /// [`Error::Setting`] naming `mapper` (or `model`) with what was expected.
    pub fn check(&self) -> Result<()> {
        let planner = &*self.planner;
        if matches!(planner, PlannerConfig::Visual(_)) {
            return Err(Error::setting(
                "model",
                "a planner to put behind the mapper",
                "a visual planner",
            ));
        }
        if self.cameras == 0 {
            return Err(Error::setting("cameras", "at least one camera", 0));
        }
        if self.features == Some(0) {
            return Err(Error::setting("features", "at least one value per view", 0));
        }
        if self.targets > 0 && !matches!(self.task, VisualTask::Goal { .. }) {
            return Err(Error::setting(
                "targets",
                "none for the occupancy task (target categories are the semantic task's)",
                self.targets,
            ));
        }
        let name = planner.name();
        match (self.mapper, planner.grid()) {
            (MapperKind::Grid, Some(_)) if matches!(self.task, VisualTask::Goal { .. }) => {
                Err(Error::setting(
                    "model",
                    "a graph planner for the semantic task (the grid mapper predicts occupancy)",
                    name,
                ))
            }
            (MapperKind::Grid, Some(_)) => Ok(()),
            (MapperKind::Grid, None) => Err(Error::setting(
                "mapper",
                "plain or lift for a graph planner (grid is VIN's and SymVIN's)",
                format!("grid for {name}"),
            )),
            (_, Some(_)) => Err(Error::setting(
                "mapper",
                format!("grid for {name}, which plans on a grid"),
                self.mapper.name(),
            )),
            (MapperKind::Lift, None) => match planner {
                PlannerConfig::SymMpVin(c)
                    if c.group.rotation_order().is_multiple_of(self.cameras) =>
                {
                    Ok(())
                }
                PlannerConfig::SymMpVin(c) => Err(Error::setting(
                    "mapper",
                    format!(
                        "a group whose rotations hold the cameras' C{} for the lift",
                        self.cameras
                    ),
                    c.group,
                )),
                _ => Err(Error::setting(
                    "mapper",
                    "plain for a planner without a symmetry group (the lift feeds Sym-MP-VIN)",
                    format!("lift for {name}"),
                )),
            },
            (MapperKind::Plain, None) => Ok(()),
        }
    }

    /// Builds the visual planner with fresh weights.
    ///
    /// # Errors
    /// As [`VisualConfig::check`] and [`PlannerConfig::init`].
    pub fn init(&self, device: &Device) -> Result<VisualPlanner> {
        self.check()?;
        let planner = self.planner.init(device)?;
        let k = self.cameras;
        let width = self.features.unwrap_or(VIEW_FEATURES);
        let mapper = match (self.mapper, &*self.planner) {
            (MapperKind::Plain, _) => {
                OccupancyMapper::Plain(GraphMapper::new(k, width, self.targets, device))
            }
            (MapperKind::Grid, _) => OccupancyMapper::Grid(GridMapper::new(k, width, device)),
            (MapperKind::Lift, PlannerConfig::SymMpVin(c)) => {
                let fields = crate::nn::regular_fields(MAPPER_HIDDEN, c.group);
                OccupancyMapper::Lift(
                    LiftMapper::new(k, width, c.group, fields, self.targets, device).map_err(
                        |source| Error::Symmetry {
                            model: self.planner.model(),
                            group: c.group,
                            source,
                        },
                    )?,
                )
            }
            (MapperKind::Lift, _) => unreachable!("refused by check"),
        };
        Ok(VisualPlanner {
            encoder: self.features.is_none().then(|| ImageEncoder::new(device)),
            occupancy: mapper,
            planner: Boxed::new(planner),
            map_weight: match self.task {
                VisualTask::Occupancy => self.map_weight,
                VisualTask::Goal { .. } => 0.0,
            },
            finds_goal: matches!(self.task, VisualTask::Goal { .. }),
        })
    }
}

/// The mapper of a [`VisualPlanner`].
#[derive(Module, Debug)]
pub enum OccupancyMapper {
    /// [`GraphMapper`].
    Plain(GraphMapper),
    /// [`LiftMapper`].
    Lift(LiftMapper),
    /// [`GridMapper`].
    Grid(GridMapper),
}

/// Encoder, mapper and planner (see the module's documentation).
#[derive(Module, Debug)]
pub struct VisualPlanner {
    /// The image encoder; none for precomputed features.
    encoder: Option<ImageEncoder>,
    occupancy: OccupancyMapper,
    planner: Boxed<Planner>,
    map_weight: f32,
    finds_goal: bool,
}

impl VisualPlanner {
    /// The planner behind the mapper.
    pub fn planner(&self) -> &Planner {
        &self.planner
    }

    /// The planner behind the mapper, to change (retargeting `K`, batch norms).
    pub fn planner_mut(&mut self) -> &mut Planner {
        &mut self.planner
    }

    /// `λ`, the weight of the map loss (0 for the semantic task, which has no map).
    pub fn map_weight(&self) -> f32 {
        self.map_weight
    }

    /// Whether the logit is the goal's (the semantic task) rather than occupancy.
    pub fn finds_goal(&self) -> bool {
        self.finds_goal
    }

    /// The mapper's logit of every node of the batch (occupancy, or the goal), from its
    /// views.
    ///
    /// # Shapes
    /// `[num_nodes]`.
    ///
    /// # Panics
    /// If the batch has no views (its samples were not given a views file), or views of the
    /// other kind (images for a planner of features, or the reverse): the command line and
    /// [`crate::Run`] attach them, checked, before they build a batch for a visual planner.
    pub fn occupancy_logits(&self, batch: &GraphBatch) -> Tensor<1> {
        let views = batch
            .views
            .as_ref()
            .expect("a visual planner needs batches whose samples carry views");
        let n = batch.num_nodes();
        let k = views.cameras;
        let per_view = match (&self.encoder, &views.input) {
            (Some(encoder), ViewInput::Images(images)) => encoder.forward(images.clone()),
            (None, ViewInput::Features(features)) => features.clone(),
            _ => panic!(
                "a visual planner is given the views it was built for (checked by PlannerConfig::prepare)"
            ),
        };
        let width = per_view.dims()[1];
        let members = views.rows.dims()[0] / k;
        let per_member = per_view
            .select(0, views.rows.clone())
            .reshape([members, k * width]);
        // The cells of a discretised graph see the mean of their rendered nodes' features.
        let features = match &views.pool {
            Some(pool) => pool.mean(per_member),
            None => per_member,
        }
        .reshape([n, k, width]);
        let targets = views.targets.clone();
        match &self.occupancy {
            OccupancyMapper::Plain(m) => m.forward(features, targets),
            OccupancyMapper::Lift(m) => m.forward(features, targets),
            OccupancyMapper::Grid(m) => {
                let graphs = batch.node_offsets.len() - 1;
                let cells = n / graphs.max(1);
                let side = (cells as f64).sqrt().round() as usize;
                assert_eq!(side * side * graphs, n, "square grids of one size");
                m.forward_rows(features.reshape([n, k * width]), graphs, side, side)
            }
        }
    }

    /// Plans from the views: the output and the mapper's logits `[num_nodes]` — occupancy,
    /// read in place of the obstacle flag (the goal flag is the data's), or for the semantic
    /// task the goal, read in place of the goal flag (no node is an obstacle).
    pub fn forward_mapped(&self, batch: &GraphBatch) -> (PlannerOutput, Tensor<1>) {
        let logits = self.occupancy_logits(batch);
        let n = batch.num_nodes();
        let predicted = sigmoid(logits.clone()).reshape([n, 1]);
        let features = if self.finds_goal {
            Tensor::cat(vec![predicted.clone(), predicted.zeros_like()], 1)
        } else {
            let goal = batch.features.clone().narrow(1, 0, 1);
            Tensor::cat(vec![goal, predicted], 1)
        };
        (self.planner.forward(&batch.with_features(features)), logits)
    }
}

/// The mapper's loss: binary cross-entropy of the logits against the true occupancy (the
/// batch's obstacle flags), the mean over every node.
pub fn map_loss(logits: Tensor<1>, batch: &GraphBatch) -> Tensor<1> {
    let n = batch.num_nodes();
    let truth = batch.features.clone().narrow(1, 1, 1).reshape([n]);
    let bce = burn::tensor::activation::softplus(logits.clone(), 1.0) - logits * truth;
    bce.mean()
}
