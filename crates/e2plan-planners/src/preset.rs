//! Presets: every hyperparameter of a model and its training, explicit.
//!
//! - `paper`: the paper's widths (SPEC §5.2, §5.4, §5.5) and recipe (SPEC §6), 30 epochs.
//! - `cpu`: for a 2-core CPU. MP-VIN gets narrower latents and MLPs (l_h 32, l_q 16,
//!   mp_h = mp_q 64; same K 20 and recipe), 10 epochs. GCN-VIN, GAT-VIN and VIN are already
//!   small and keep the paper's widths; only the epochs drop to 10.

use crate::batch::Aggregation;
use crate::gnn::{GnnKind, GnnVinConfig};
use crate::message_passing::PositionMode;
use crate::mp_vin::{MpVinConfig, PolicyHead};
use crate::planner::PlannerConfig;
use crate::train::OptimizerSettings;
use crate::vin::VinConfig;
use crate::{Error, Result};

/// What a user asks for.
#[derive(Clone, Debug)]
pub struct ModelChoice {
    /// `mp-vin`, `gcn-vin`, `gat-vin` or `vin`.
    pub model: String,
    /// `no-sym` or `r2` (MP-VIN only).
    pub variant: String,
    /// The action head (VIN is always discrete).
    pub head: PolicyHead,
    /// Message aggregation (MP-VIN only).
    pub aggregation: Aggregation,
    /// For VIN: the grid side, and whether the data are graphs to discretise.
    pub grid: Option<(usize, bool)>,
}

/// The models `e2plan train --model` accepts.
pub const MODELS: [&str; 4] = ["mp-vin", "gcn-vin", "gat-vin", "vin"];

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
            let c = MpVinConfig::new(positions, choice.head).with_aggregation(choice.aggregation);
            let c = if paper {
                c.with_l_h(150)
                    .with_l_q(40)
                    .with_mp_h(256)
                    .with_mp_q(256)
                    .with_k(20)
            } else {
                c.with_l_h(32)
                    .with_l_q(16)
                    .with_mp_h(64)
                    .with_mp_q(64)
                    .with_k(20)
            };
            PlannerConfig::MpVin(c)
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
