//! Presets: every hyperparameter of a model and its training, explicit
//! (`docs/planners.md`, *Presets*).
//!
//! - [`Preset::Paper`]: the paper's widths and recipe, 30 epochs.
//! - [`Preset::Cpu`]: for a 2-core CPU. MP-VIN gets narrower latents and MLPs (l_h 32,
//!   l_q 16, mp_h = mp_q 64; the same K 20 and recipe), 10 epochs. GCN-VIN, GAT-VIN and VIN
//!   are already small and keep the paper's widths; only the epochs drop to 10. Sym-MP-VIN
//!   takes MP-VIN's plain widths and turns each into `int(w / √|G|) + 1` regular fields.
//!   MP-VIN and Sym-MP-VIN aggregate messages by their **mean** at the cpu preset (the paper
//!   sums): with the sum, MP-VIN R² did not learn Graph World 128 within the cpu budget, with
//!   the mean it did (`docs/results-by-hand.md`).

use std::fmt;

use e2plan_symmetry::Group;
use serde::{Deserialize, Serialize};

use super::OptimizerSettings;
use crate::batch::Aggregation;
use crate::nn::PositionMode;
use crate::planners::gnn_vin::{GnnKind, GnnVinConfig};
use crate::planners::mp_vin::MpVinConfig;
use crate::planners::sym_mp_vin::SymMpVinConfig;
use crate::planners::sym_vin::SymVinConfig;
use crate::planners::vin::VinConfig;
use crate::planners::{Model, PlannerConfig, PolicyHead, check_group_order};
use crate::{Error, Result};

/// A named setting of every hyperparameter.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Preset {
    /// The paper's widths and recipe, 30 epochs.
    Paper,
    /// Narrower message-passing planners, mean aggregation and 10 epochs, for a small CPU.
    #[default]
    Cpu,
}

impl Preset {
    /// The name on the command line and in `config.json`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Cpu => "cpu",
        }
    }

    /// Training epochs.
    pub fn epochs(self) -> usize {
        match self {
            Self::Paper => 30,
            Self::Cpu => 10,
        }
    }

    /// Message aggregation of MP-VIN and Sym-MP-VIN: the sum (the paper's), or the mean.
    pub fn aggregation(self) -> Aggregation {
        match self {
            Self::Paper => Aggregation::Sum,
            Self::Cpu => Aggregation::Mean,
        }
    }

    /// The optimizer: the paper's recipe at both presets.
    pub fn optimizer(self) -> OptimizerSettings {
        OptimizerSettings::paper()
    }

    /// `[l_h, l_q, mp_h, mp_q, K]` of MP-VIN and Sym-MP-VIN (whose widths are the plain
    /// ones, converted to regular fields).
    fn mp_widths(self) -> [usize; 5] {
        match self {
            Self::Paper => [150, 40, 256, 256, 20],
            Self::Cpu => [32, 16, 64, 64, 20],
        }
    }

    /// The planner this preset builds for `choice`.
    ///
    /// # Errors
    /// [`Error::Setting`] for a variant the model does not have, or an equivariant or grid
    /// planner without its group or grid; [`Error::Symmetry`] for a group the planner cannot
    /// be built over.
    pub fn planner(self, choice: &ModelChoice) -> Result<PlannerConfig> {
        let aggregation = choice.aggregation.unwrap_or(self.aggregation());
        let [l_h, l_q, mp_h, mp_q, k] = self.mp_widths();
        let model = choice.model;
        let group = |examples: &str| {
            let group = choice.group.ok_or_else(|| {
                Error::setting("group", format!("a group ({examples}) for {model}"), "none")
            })?;
            check_group_order(group)?;
            Ok::<Group, Error>(group)
        };
        let grid = || {
            choice
                .grid
                .ok_or_else(|| Error::setting("grid", format!("a grid size for {model}"), "none"))
        };
        Ok(match model {
            Model::MpVin => PlannerConfig::MpVin(
                MpVinConfig::new(choice.variant.positions(model)?, choice.head)
                    .with_aggregation(aggregation)
                    .with_l_h(l_h)
                    .with_l_q(l_q)
                    .with_mp_h(mp_h)
                    .with_mp_q(mp_q)
                    .with_k(k),
            ),
            Model::SymMpVin => {
                let positions = choice.variant.positions(model)?;
                let group = group("c4, d4, c8, d8, …")?;
                let c = SymMpVinConfig::new(group, positions, choice.head)
                    .with_aggregation(aggregation)
                    .with_l_h(l_h)
                    .with_l_q(l_q)
                    .with_mp_h(mp_h)
                    .with_mp_q(mp_q)
                    .with_k(k);
                c.types().map_err(|source| Error::Symmetry {
                    model,
                    group,
                    source,
                })?;
                PlannerConfig::SymMpVin(c)
            }
            Model::GcnVin | Model::GatVin => {
                let kind = if model == Model::GcnVin {
                    GnnKind::Gcn
                } else {
                    GnnKind::Gat
                };
                PlannerConfig::GnnVin(
                    GnnVinConfig::new(kind, choice.head)
                        .with_l_h(150)
                        .with_l_q(40)
                        .with_k(20),
                )
            }
            Model::SymVin => {
                let (m, discretise) = grid()?;
                let group = group("c4, d4, c8 or d8")?;
                let c = SymVinConfig::new(group, m)
                    .with_discretise(discretise)
                    .with_l_h(150)
                    .with_l_q(40)
                    .with_k(20);
                // Checked here so that a bad group is one line before any data is read.
                c.validate().map_err(|source| Error::Symmetry {
                    model,
                    group,
                    source,
                })?;
                PlannerConfig::SymVin(c)
            }
            Model::Vin => {
                let (m, discretise) = grid()?;
                PlannerConfig::Vin(
                    VinConfig::new(m)
                        .with_discretise(discretise)
                        .with_l_h(150)
                        .with_l_q(40)
                        .with_k(20),
                )
            }
        })
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(self.name())
    }
}

/// The paper's variants of the message-passing planners: which positions the messages see.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Variant {
    /// MP-VIN with absolute positions (no translation symmetry).
    NoSym,
    /// Relative positions only: MP-VIN R², and Sym-MP-VIN R²⋊G (the paper's method).
    #[default]
    R2,
    /// Sym-MP-VIN with absolute positions: equivariant about the origin only.
    G,
}

impl Variant {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::NoSym => "no-sym",
            Self::R2 => "r2",
            Self::G => "g",
        }
    }

    /// The positions the messages of `model` see with this variant.
    ///
    /// # Errors
    /// [`Error::Setting`] for a variant `model` does not have (`g` for MP-VIN, `no-sym` for
    /// Sym-MP-VIN).
    pub fn positions(self, model: Model) -> Result<PositionMode> {
        match (model, self) {
            (_, Self::R2) => Ok(PositionMode::Relative),
            (Model::MpVin, Self::NoSym) | (Model::SymMpVin, Self::G) => Ok(PositionMode::Absolute),
            (Model::SymMpVin, _) => Err(Error::setting(
                "variant",
                "r2 (R²⋊G) or g for sym-mp-vin",
                self.name(),
            )),
            _ => Err(Error::setting(
                "variant",
                format!("no-sym or r2 for {model}"),
                self.name(),
            )),
        }
    }
}

impl fmt::Display for Variant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(self.name())
    }
}

/// What a user asks for; a [`Preset`] fills in the rest.
#[derive(Clone, Debug)]
pub struct ModelChoice {
    /// The planner.
    pub model: Model,
    /// The positions its messages see (MP-VIN and Sym-MP-VIN; ignored by the others).
    pub variant: Variant,
    /// The action head (VIN and SymVIN are always discrete).
    pub head: PolicyHead,
    /// Message aggregation of MP-VIN and Sym-MP-VIN; `None` for the preset's: sum at the
    /// paper preset (the paper's), mean at the cpu preset.
    pub aggregation: Option<Aggregation>,
    /// For VIN and SymVIN: the grid side, and whether the data are graphs to discretise.
    pub grid: Option<(usize, bool)>,
    /// For the equivariant models: the group.
    pub group: Option<Group>,
}

impl ModelChoice {
    /// `model` with the paper's relative positions, no group and no grid.
    pub fn new(model: Model, head: PolicyHead) -> Self {
        Self {
            model,
            variant: Variant::R2,
            head,
            aggregation: None,
            grid: None,
            group: None,
        }
    }

    /// `model` on a Miniworld layout's `maze`×`maze` cells (`grid`: a grid layout, else a
    /// graph one, which VIN and SymVIN see discretised onto the cells) as `e2plan bench
    /// --visual` measures it: the discrete head on grids, the continuous one on graphs (VIN
    /// and SymVIN: always discrete), and `group`, or D8 for Sym-MP-VIN and D4 for SymVIN.
    ///
    /// # Errors
    /// Never for these groups (their orders are valid).
    pub fn miniworld(
        model: Model,
        grid: bool,
        maze: usize,
        group: Option<Group>,
    ) -> Result<Self, e2plan_symmetry::SymmetryError> {
        let head = if grid {
            PolicyHead::Discrete
        } else {
            PolicyHead::Continuous
        };
        let group = match (model, group) {
            (Model::SymMpVin | Model::SymVin, Some(g)) => Some(g),
            (Model::SymMpVin, None) => Some(Group::dihedral(8)?),
            (Model::SymVin, None) => Some(Group::dihedral(4)?),
            _ => None,
        };
        Ok(Self {
            grid: model.on_grid().then_some((maze, !grid)),
            group,
            ..Self::new(model, head)
        })
    }
}
