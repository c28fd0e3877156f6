//! Presets: every hyperparameter of a model and its training, explicit.
//!
//! - `paper`: the paper's widths (SPEC §5.2, §5.4, §5.5) and recipe (SPEC §6), 30 epochs.
//! - `cpu`: for a 2-core CPU. MP-VIN gets narrower latents and MLPs (l_h 32, l_q 16,
//!   mp_h = mp_q 64; same K 20 and recipe), 10 epochs. GCN-VIN, GAT-VIN and VIN are already
//!   small and keep the paper's widths; only the epochs drop to 10. Sym-MP-VIN takes
//!   MP-VIN's plain widths and turns each into `int(w / √|G|) + 1` regular fields. MP-VIN
//!   and Sym-MP-VIN aggregate messages by their **mean** at the cpu preset (the paper sums):
//!   with sum aggregation MP-VIN R² did not learn Graph World 128 (10 nearest neighbours,
//!   ≈ 13 messages per node) in 320 steps — 2.00 % test success — and with the mean it reached
//!   80.00 % in the same steps (README, *Measured success*).

use crate::batch::Aggregation;
use crate::gnn::{GnnKind, GnnVinConfig};
use crate::message_passing::PositionMode;
use crate::mp_vin::{MpVinConfig, PolicyHead};
use crate::planner::PlannerConfig;
use crate::sym_mp_vin::SymMpVinConfig;
use crate::sym_vin::SymVinConfig;
use crate::train::OptimizerSettings;
use crate::vin::VinConfig;
use crate::{Error, Result};
use e2plan_symmetry::Group;

/// What a user asks for.
#[derive(Clone, Debug)]
pub struct ModelChoice {
    /// `mp-vin`, `gcn-vin`, `gat-vin` or `vin`.
    pub model: String,
    /// `no-sym` or `r2` (MP-VIN only).
    pub variant: String,
    /// The action head (VIN is always discrete).
    pub head: PolicyHead,
    /// Message aggregation of MP-VIN and Sym-MP-VIN; `None` for the preset's: sum at the
    /// paper preset (the paper's), mean at the cpu preset.
    pub aggregation: Option<Aggregation>,
    /// For VIN: the grid side, and whether the data are graphs to discretise.
    pub grid: Option<(usize, bool)>,
    /// For the equivariant models: the group.
    pub group: Option<Group>,
}

/// The models `e2plan train --model` accepts.
pub const MODELS: [&str; 6] = [
    "mp-vin",
    "gcn-vin",
    "gat-vin",
    "vin",
    "sym-mp-vin",
    "sym-vin",
];

/// A preset's planner, optimizer settings and epoch count.
///
/// # Errors
/// [`Error::Input`] for an unknown preset or model, or VIN without a grid.
pub fn preset(
    name: &str,
    choice: &ModelChoice,
) -> Result<(PlannerConfig, OptimizerSettings, usize)> {
    let paper = match name {
        "paper" => true,
        "cpu" => false,
        other => {
            return Err(Error::Input(format!(
                "expected the preset paper or cpu, found {other}"
            )));
        }
    };
    let epochs = if paper { 30 } else { 10 };
    let aggregation = choice.aggregation.unwrap_or(if paper {
        Aggregation::Sum
    } else {
        Aggregation::Mean
    });
    let planner = match choice.model.as_str() {
        "mp-vin" => {
            let positions = match choice.variant.as_str() {
                "r2" => PositionMode::Relative,
                "no-sym" => PositionMode::Absolute,
                other => {
                    return Err(Error::Input(format!(
                        "expected the MP-VIN variant no-sym or r2, found {other}"
                    )));
                }
            };
            let [l_h, l_q, mp_h, mp_q, k] = mp_widths(paper);
            PlannerConfig::MpVin(
                MpVinConfig::new(positions, choice.head)
                    .with_aggregation(aggregation)
                    .with_l_h(l_h)
                    .with_l_q(l_q)
                    .with_mp_h(mp_h)
                    .with_mp_q(mp_q)
                    .with_k(k),
            )
        }
        "sym-mp-vin" => {
            let positions = match choice.variant.as_str() {
                "r2" => PositionMode::Relative,
                "g" => PositionMode::Absolute,
                other => {
                    return Err(Error::Input(format!(
                        "expected the Sym-MP-VIN variant r2 (R²⋊G) or g, found {other}"
                    )));
                }
            };
            let group = choice.group.ok_or_else(|| {
                Error::Input("sym-mp-vin expected a group (c4, d4, c8, d8, …), found none".into())
            })?;
            let [l_h, l_q, mp_h, mp_q, k] = mp_widths(paper);
            let c = SymMpVinConfig::new(group, positions, choice.head)
                .with_aggregation(aggregation)
                .with_l_h(l_h)
                .with_l_q(l_q)
                .with_mp_h(mp_h)
                .with_mp_q(mp_q)
                .with_k(k);
            c.types()
                .map_err(|e| Error::Input(format!("sym-mp-vin {group}: {e}")))?;
            PlannerConfig::SymMpVin(c)
        }
        "gcn-vin" | "gat-vin" => {
            let kind = if choice.model == "gcn-vin" {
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
        "sym-vin" => {
            let (m, discretise) = choice.grid.ok_or_else(|| {
                Error::Input("SymVIN expected a grid size, found none".to_string())
            })?;
            let group = choice.group.ok_or_else(|| {
                Error::Input("sym-vin expected a group (c4, d4, c8 or d8), found none".into())
            })?;
            let c = SymVinConfig::new(group, m)
                .with_discretise(discretise)
                .with_l_h(150)
                .with_l_q(40)
                .with_k(20);
            // Checked here so that a bad group is one line before any data is read.
            c.validate()
                .map_err(|e| Error::Input(format!("sym-vin {group}: {e}")))?;
            PlannerConfig::SymVin(c)
        }
        "vin" => {
            let (m, discretise) = choice
                .grid
                .ok_or_else(|| Error::Input("VIN expected a grid size, found none".to_string()))?;
            PlannerConfig::Vin(
                VinConfig::new(m)
                    .with_discretise(discretise)
                    .with_l_h(150)
                    .with_l_q(40)
                    .with_k(20),
            )
        }
        other => {
            return Err(Error::Input(format!(
                "expected a model among {}, found {other}",
                MODELS.join(", ")
            )));
        }
    };
    Ok((planner, OptimizerSettings::paper(), epochs))
}

/// `[l_h, l_q, mp_h, mp_q, K]` of MP-VIN and Sym-MP-VIN (whose widths are the plain ones,
/// converted to regular fields).
fn mp_widths(paper: bool) -> [usize; 5] {
    if paper {
        [150, 40, 256, 256, 20]
    } else {
        [32, 16, 64, 64, 20]
    }
}
