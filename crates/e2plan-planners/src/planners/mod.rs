//! Every planner behind one type: [`PlannerConfig`] (what a run's `config.json` holds)
//! builds a [`Planner`] (what is trained and saved as safetensors). One file per planner;
//! all of them run the skeleton of [`value_iteration`].

pub(crate) mod gnn_vin;
pub(crate) mod mp_vin;
pub(crate) mod sym_mp_vin;
pub(crate) mod sym_vin;
pub(crate) mod value_iteration;
pub(crate) mod vin;
pub(crate) mod visual;

use std::borrow::Cow;
use std::fmt;
use std::str::FromStr;

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use e2plan_symmetry::Group;
use e2plan_worlds::discretise::{discretise, grid_policy_on_graph};
use e2plan_worlds::seed::{Purpose, stream};
use e2plan_worlds::{ActionField, Sample};
use serde::{Deserialize, Serialize};

use crate::batch::{Aggregation, GraphBatch};
use crate::nn::{BatchNormed, FieldBatchNorm, PositionMode};
use crate::{Error, Result};
use gnn_vin::{GnnKind, GnnVin, GnnVinConfig};
use mp_vin::{MpVin, MpVinConfig};
use sym_mp_vin::{DenseSymMpVin, PolicyKind, SymMpVin, SymMpVinConfig};
use sym_vin::{SymVin, SymVinConfig};
use value_iteration::PlannerOutput;
use vin::{Vin, VinConfig};
use visual::{VisualConfig, VisualPlanner};

/// The largest group order the equivariant layers are built for (D16, C32; the paper uses D8,
/// of order 16). Their bases are solved as dense systems of `|G|²` unknowns per pair of
/// regular fields, which grows out of reach beyond it.
pub const MAX_GROUP_ORDER: usize = 32;

/// The most value-iteration steps K a planner is built with: far beyond any experiment's
/// (the paper's largest is 40; a graph's diameter in hops bounds what more steps can add),
/// so that a mistyped `k` in a configuration is refused instead of planning for ever.
pub const MAX_K: usize = 10_000;

/// Refuses `k = 0` and `k` above [`MAX_K`].
///
/// # Errors
/// [`Error::Setting`] naming `k`.
pub fn check_k(k: usize) -> Result<()> {
    if k == 0 || k > MAX_K {
        return Err(Error::setting(
            "k",
            format!("between 1 and {MAX_K} value-iteration steps"),
            k,
        ));
    }
    Ok(())
}

/// Refuses a group larger than [`MAX_GROUP_ORDER`].
///
/// # Errors
/// [`Error::Setting`] naming the group.
pub fn check_group_order(group: Group) -> Result<()> {
    if group.order() > MAX_GROUP_ORDER {
        return Err(Error::setting(
            "group",
            format!("a group of order at most {MAX_GROUP_ORDER} (up to C32 and D16)"),
            format!("{group} of order {}", group.order()),
        ));
    }
    Ok(())
}

/// The planners, as the command line (`--model`) and the paper name them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Model {
    /// MP-VIN: value iteration by message passing (No-Sym or R²).
    MpVin,
    /// GCN-VIN: a graph convolution per layer (baseline).
    GcnVin,
    /// GAT-VIN: graph attention per layer (baseline).
    GatVin,
    /// VIN: convolutions on a grid (baseline; graphs are discretised).
    Vin,
    /// Sym-MP-VIN: equivariant message passing (R²⋊G or G), the paper's method.
    SymMpVin,
    /// SymVIN: steerable convolutions on a grid (baseline).
    SymVin,
}

impl Model {
    /// Every planner, in the order of the command line's help.
    pub const ALL: [Model; 6] = [
        Self::MpVin,
        Self::GcnVin,
        Self::GatVin,
        Self::Vin,
        Self::SymMpVin,
        Self::SymVin,
    ];

    /// The name on the command line and in `config.json` (`mp-vin`, …).
    pub fn name(self) -> &'static str {
        match self {
            Self::MpVin => "mp-vin",
            Self::GcnVin => "gcn-vin",
            Self::GatVin => "gat-vin",
            Self::Vin => "vin",
            Self::SymMpVin => "sym-mp-vin",
            Self::SymVin => "sym-vin",
        }
    }

    /// The name in the paper's tables (`MP-VIN`, …).
    pub fn title(self) -> &'static str {
        match self {
            Self::MpVin => "MP-VIN",
            Self::GcnVin => "GCN-VIN",
            Self::GatVin => "GAT-VIN",
            Self::Vin => "VIN",
            Self::SymMpVin => "Sym-MP-VIN",
            Self::SymVin => "SymVIN",
        }
    }

    /// Whether the planner runs on an `m×m` grid (VIN, SymVIN) rather than on the graph.
    pub fn on_grid(self) -> bool {
        matches!(self, Self::Vin | Self::SymVin)
    }
}

impl fmt::Display for Model {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(self.name())
    }
}

impl FromStr for Model {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|m| m.name()).collect();
                Error::setting("model", format!("one of {}", names.join(", ")), s)
            })
    }
}

/// The policy head's output.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum PolicyHead {
    /// A displacement per node (Graph World, the paper's setting).
    Continuous,
    /// 4 logits per node in the 4abs-cc order (grids).
    Discrete,
}

impl PolicyHead {
    /// Output channels.
    pub fn width(self) -> usize {
        match self {
            Self::Continuous => 2,
            Self::Discrete => 4,
        }
    }
}

/// A planner's full configuration.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "kebab-case")]
pub enum PlannerConfig {
    /// MP-VIN (No-Sym or R²).
    MpVin(MpVinConfig),
    /// GCN-VIN or GAT-VIN.
    GnnVin(GnnVinConfig),
    /// VIN on grids.
    Vin(VinConfig),
    /// Sym-MP-VIN (R²⋊G or G).
    SymMpVin(SymMpVinConfig),
    /// SymVIN on grids.
    SymVin(SymVinConfig),
    /// Any of the others behind an image encoder and a mapper (the visual tasks).
    Visual(VisualConfig),
}

/// A planner.
// Built once per run and passed by reference: the size of MP-VIN's variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Planner {
    /// MP-VIN.
    MpVin(MpVin),
    /// GCN-VIN / GAT-VIN.
    GnnVin(GnnVin),
    /// VIN.
    Vin(Vin),
    /// Sym-MP-VIN.
    SymMpVin(SymMpVin),
    /// SymVIN.
    SymVin(SymVin),
    /// A planner behind an image encoder and a mapper.
    Visual(VisualPlanner),
}

/// Sym-MP-VIN's channels: its message-passing hidden width and its widest node feature.
fn sym_widths(c: &SymMpVinConfig) -> (u64, u64) {
    let g = c.group.order() as u64;
    let fields = |w: usize| crate::nn::regular_fields(w, c.group) as u64;
    (
        fields(c.mp_h.max(c.mp_q)).saturating_mul(g),
        fields(c.l_h.max(c.l_q)).saturating_mul(g),
    )
}

/// A planner ready for evaluation ([`Planner::for_inference`]).
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum Inference {
    /// Sym-MP-VIN with its weights exported to dense ones.
    Dense(DenseSymMpVin),
    /// Any other planner, in evaluation mode.
    Planner(Planner),
}

impl Inference {
    /// Plans on a batch, as [`Planner::forward`] in evaluation mode.
    ///
    /// # Shapes
    /// As [`Planner::forward`].
    pub fn forward(&self, batch: &GraphBatch) -> PlannerOutput {
        match self {
            Self::Dense(m) => m.forward(batch),
            Self::Planner(m) => m.forward(batch),
        }
    }
}

impl PlannerConfig {
    /// Builds the planner with fresh weights.
    ///
    /// # Errors
    /// [`Error::Symmetry`] when an equivariant configuration has no valid field types (a
    /// discrete head on a group whose rotation order is not a multiple of 4).
    pub fn init(&self, device: &Device) -> Result<Planner> {
        if let Self::SymMpVin(SymMpVinConfig { group, .. })
        | Self::SymVin(SymVinConfig { group, .. }) = self
        {
            check_group_order(*group)?;
        }
        check_k(self.k())?;
        let symmetry = |model, group| {
            move |source| Error::Symmetry {
                model,
                group,
                source,
            }
        };
        Ok(match self {
            Self::MpVin(c) => Planner::MpVin(c.init(device)),
            Self::GnnVin(c) => Planner::GnnVin(c.init(device)),
            Self::Vin(c) => Planner::Vin(c.init(device)),
            Self::SymMpVin(c) => {
                Planner::SymMpVin(c.init(device).map_err(symmetry(Model::SymMpVin, c.group))?)
            }
            Self::SymVin(c) => {
                Planner::SymVin(c.init(device).map_err(symmetry(Model::SymVin, c.group))?)
            }
            Self::Visual(c) => Planner::Visual(c.init(device)?),
        })
    }

    /// The planner.
    pub fn model(&self) -> Model {
        match self {
            Self::MpVin(_) => Model::MpVin,
            Self::GnnVin(c) if c.kind == GnnKind::Gcn => Model::GcnVin,
            Self::GnnVin(_) => Model::GatVin,
            Self::Vin(_) => Model::Vin,
            Self::SymMpVin(_) => Model::SymMpVin,
            Self::SymVin(_) => Model::SymVin,
            Self::Visual(c) => c.planner.model(),
        }
    }

    /// The visual configuration, for a planner behind a mapper.
    pub fn visual(&self) -> Option<&VisualConfig> {
        match self {
            Self::Visual(c) => Some(c),
            _ => None,
        }
    }

    /// The planner itself: behind the mapper for a visual one, else `self`.
    pub fn base(&self) -> &PlannerConfig {
        match self {
            Self::Visual(c) => &c.planner,
            other => other,
        }
    }

    /// About how many bytes one training step takes on a batch of `graphs` graphs with
    /// `nodes` nodes and `edges` message edges (self-loops included) in all: the activations
    /// kept for the backward pass of every layer application, and the weights. An estimate
    /// (at or above the measured peaks of `docs/performance.md`, Memory), for refusing a step
    /// that cannot fit before it is tried.
    pub fn step_bytes(&self, graphs: u64, nodes: u64, edges: u64) -> u64 {
        let f32s = |x: u64| x.saturating_mul(4);
        // Per application of a message-passing layer, rows kept for the backward: per edge
        // of the hidden width, and per node of the widest width (projections, the
        // normalisations' inputs, gradients in flight, the allocator's slack: bounds fitted to
        // the measured peaks). Plain MP-VIN keeps its hidden product's output per edge (two
        // rows with the slack; none with `recompute_edges`), and its backward holds three
        // per-edge rows at a time. Sym-MP-VIN's fused kernel sums its per-edge rows into the
        // nodes and keeps none (except with max aggregation, which forms them).
        let layers =
            |applications: usize, per_edge: u64, per_node: u64, hidden: u64, width: u64| {
                let edge_rows = edges.saturating_mul(hidden);
                let kept = edge_rows.saturating_mul(per_edge).saturating_add(
                    nodes
                        .saturating_mul(width.max(hidden))
                        .saturating_mul(per_node),
                );
                let in_flight = if per_edge > 0 || self.base().recomputes_edges() {
                    edge_rows.saturating_mul(3)
                } else {
                    0
                };
                f32s(
                    (applications as u64)
                        .saturating_mul(kept)
                        .saturating_add(in_flight),
                )
            };
        match self {
            Self::MpVin(c) => {
                let hidden = c.mp_h.max(c.mp_q) as u64;
                let weights = f32s(16 * hidden * hidden);
                let per_edge = if c.recompute_edges == Some(true) {
                    0
                } else {
                    2
                };
                let width = c.l_h.max(c.l_q) as u64;
                layers(c.k.saturating_add(3), per_edge, 13, hidden, width).saturating_add(weights)
            }
            Self::SymMpVin(c) => {
                let (hidden, width) = sym_widths(c);
                // Every equivariant weight is assembled densely once per pass.
                let weights = f32s(hidden.saturating_mul(hidden).saturating_mul(16));
                let per_edge = if c.aggregation == Aggregation::Max {
                    2
                } else {
                    0
                };
                // Per node: ψ's summed rows and φ's input; ψ's first-layer rows unless
                // recomputed; the messages unless folded into φ (two rows each with the slack).
                let rows = |kept: bool| if kept { 2 } else { 0 };
                let per_node =
                    6 + rows(c.recompute_edges != Some(true)) + rows(c.fold_messages != Some(true));
                layers(c.k.saturating_add(3), per_edge, per_node, hidden, width)
                    .saturating_add(weights)
            }
            Self::GnnVin(c) => {
                let width = (c.l_h.max(c.l_q) + 2) as u64;
                let per = edges
                    .saturating_mul(4)
                    .saturating_add(nodes.saturating_mul(width * 4));
                f32s((c.k.saturating_add(3) as u64).saturating_mul(per))
            }
            Self::Vin(c) => {
                let cells = graphs.saturating_mul((c.grid_size as u64).saturating_pow(2));
                let width = c.l_h.max(c.l_q) as u64;
                f32s((c.k.saturating_add(3) as u64).saturating_mul(cells.saturating_mul(width * 4)))
            }
            Self::SymVin(c) => {
                let cells = graphs.saturating_mul((c.grid_size as u64).saturating_pow(2));
                let g = c.group.order() as u64;
                let q = crate::nn::regular_fields(c.l_q, c.group) as u64;
                let width = q.saturating_mul(g).max(c.l_h as u64);
                f32s((c.k.saturating_add(3) as u64).saturating_mul(cells.saturating_mul(width * 4)))
            }
            // Per view the encoder holds the image (3·32·32 floats) and each convolution's
            // output with the batch norm's and ReLU's copies (3·(32·64 + 64·16 + 256)), and
            // as much again in gradients; the unfolded inputs are blocks of a few MB, made
            // again by the backward (`kernels::conv`), not kept.
            // Precomputed features have no encoder: a view is its vector and the copy the
            // mapper gathers.
            // About two nodes in three are free and rendered in the Miniworld layouts (62 %
            // of the cells of 15×15 mazes, 63 % of Miniworld-Graph's nodes).
            Self::Visual(c) => {
                let views = nodes.saturating_mul(c.cameras as u64).saturating_mul(2) / 3;
                let per_view = match c.features {
                    Some(width) => 2 * width as u64,
                    None => 2 * (3 * 32 * 32 + 3 * (32 * 64 + 64 * 16 + 256)),
                };
                c.planner
                    .step_bytes(graphs, nodes, edges)
                    .saturating_add(f32s(views.saturating_mul(per_view)))
            }
        }
    }

    /// About how many bytes one forward pass in evaluation mode takes on `graphs` graphs with
    /// `nodes` nodes and `edges` message edges in all: nothing is kept for a backward, so
    /// about two layer applications' activations of [`PlannerConfig::step_bytes`] are alive
    /// at once (with sum or mean aggregation only per-node ones and, for MP-VIN, a bounded
    /// number of edge rows: Sym-MP-VIN's fused kernel never forms per-edge rows, MP-VIN's
    /// evaluation forms them in tiles; a visual planner's encoder holds its views once,
    /// without gradients). An estimate, for refusing a graph too large to plan on before it
    /// is tried (measured on one 100 000-node graph: `docs/performance.md`).
    pub fn inference_bytes(&self, graphs: u64, nodes: u64, edges: u64) -> u64 {
        match self {
            // ψ's hidden rows are summed into the nodes by the fused kernel: no per-edge
            // tensor of the hidden width, only per-node ones, and the dense weights.
            Self::SymMpVin(c) if c.aggregation != Aggregation::Max => {
                let (hidden, width) = sym_widths(c);
                let per_node = nodes.saturating_mul(hidden.max(width)).saturating_mul(16);
                let weights = hidden.saturating_mul(hidden).saturating_mul(16);
                per_node.saturating_add(weights).saturating_mul(4)
            }
            Self::Visual(v) => {
                let planner = v.planner.inference_bytes(graphs, nodes, edges);
                let step = self.step_bytes(graphs, nodes, edges);
                let views = step.saturating_sub(v.planner.step_bytes(graphs, nodes, edges)) / 2;
                planner.saturating_add(views)
            }
            // Two applications' per-node rows at a time and, with max aggregation or a hidden
            // layer too wide to tile, their per-edge rows (the first kernel's output and the
            // product's); otherwise evaluation on burn-flex forms ψ's edges in tiles, a
            // bounded number of rows at once (on a GPU backend the per-edge rows are in the
            // GPU's memory).
            Self::MpVin(c) => {
                let hidden = c.mp_h.max(c.mp_q) as u64;
                let width = (c.l_h.max(c.l_q) as u64).max(hidden);
                let tiled = crate::kernels::norm_act::tiles_pay(hidden as usize, hidden as usize);
                let per_edge = if c.aggregation == Aggregation::Max || !tiled {
                    edges.saturating_mul(hidden).saturating_mul(3)
                } else {
                    (crate::kernels::norm_act::TILED_ROWS as u64).saturating_mul(hidden)
                };
                let per_node = nodes.saturating_mul(width).saturating_mul(8);
                let weights = hidden.saturating_mul(hidden).saturating_mul(2);
                per_edge
                    .saturating_add(per_node)
                    .saturating_mul(2)
                    .saturating_add(weights)
                    .saturating_mul(4)
            }
            other => {
                let applications = other.k().saturating_add(3) as u64;
                other.step_bytes(graphs, nodes, edges) / applications * 2
            }
        }
    }

    /// Whether training recomputes plain MP-VIN's per-edge rows instead of keeping them.
    fn recomputes_edges(&self) -> bool {
        matches!(self, Self::MpVin(c) if c.recompute_edges == Some(true))
    }

    /// The model's name on the command line.
    pub fn name(&self) -> &'static str {
        self.model().name()
    }

    /// The variant as the tables name it: `no-sym` / `r2` for MP-VIN, `r2-D8` / `g-D8` (with
    /// `-plain-policy` for a plain policy layer) for Sym-MP-VIN, the group for SymVIN, `-` for
    /// the others.
    pub fn variant_label(&self) -> String {
        let positions = |p: PositionMode, relative: &str, absolute: &str| match p {
            PositionMode::Relative => relative.to_owned(),
            PositionMode::Absolute => absolute.to_owned(),
        };
        match self {
            Self::MpVin(c) => positions(c.positions, "r2", "no-sym"),
            Self::SymMpVin(c) => {
                let plain = match c.policy_kind() {
                    PolicyKind::Plain => "-plain-policy",
                    PolicyKind::Equivariant => "",
                };
                format!("{}-{}{plain}", positions(c.positions, "r2", "g"), c.group)
            }
            Self::SymVin(c) => c.group.to_string(),
            Self::GnnVin(_) | Self::Vin(_) => "-".into(),
            Self::Visual(c) => match c.planner.variant_label().as_str() {
                "-" => format!("{}-mapper", c.mapper.name()),
                inner => format!("{inner}+{}-mapper", c.mapper.name()),
            },
        }
    }

    /// The policy head.
    pub fn head(&self) -> PolicyHead {
        match self {
            Self::MpVin(c) => c.head,
            Self::GnnVin(c) => c.head,
            Self::Vin(_) | Self::SymVin(_) => PolicyHead::Discrete,
            Self::SymMpVin(c) => c.head,
            Self::Visual(c) => c.planner.head(),
        }
    }

    /// Value-iteration steps K.
    pub fn k(&self) -> usize {
        match self {
            Self::MpVin(c) => c.k,
            Self::GnnVin(c) => c.k,
            Self::Vin(c) => c.k,
            Self::SymMpVin(c) => c.k,
            Self::SymVin(c) => c.k,
            Self::Visual(c) => c.planner.k(),
        }
    }

    /// Sets the value-iteration steps K.
    pub fn set_k(&mut self, k: usize) {
        match self {
            Self::MpVin(c) => c.k = k,
            Self::GnnVin(c) => c.k = k,
            Self::Vin(c) => c.k = k,
            Self::SymMpVin(c) => c.k = k,
            Self::SymVin(c) => c.k = k,
            Self::Visual(c) => c.planner.set_k(k),
        }
    }

    /// Sets the side of the grid VIN and SymVIN plan on (their weights do not depend on it).
    ///
    /// # Errors
    /// [`Error::Setting`] for a side of 0, or for the graph planners, which have no grid.
    pub fn set_grid_size(&mut self, m: usize) -> Result<()> {
        if m == 0 {
            return Err(Error::setting("grid", "a side of at least 1 cell", 0));
        }
        match self {
            Self::Vin(c) => c.grid_size = m,
            Self::SymVin(c) => c.grid_size = m,
            Self::Visual(c) => return c.planner.set_grid_size(m),
            other => {
                return Err(Error::setting(
                    "grid",
                    "vin or sym-vin, the planners on a grid",
                    other.name(),
                ));
            }
        }
        Ok(())
    }

    /// Makes training recompute the message passing's wide rows in the backward instead of
    /// keeping them: MP-VIN's per-edge rows ([`MpVinConfig::recompute_edges`]), Sym-MP-VIN's
    /// per-node first-layer rows of Qw ([`SymMpVinConfig::recompute_edges`]).
    ///
    /// # Errors
    /// [`Error::Setting`] for any other planner.
    pub fn set_recompute_edges(&mut self, on: bool) -> Result<()> {
        match self {
            Self::MpVin(c) => {
                c.recompute_edges = Some(on);
                Ok(())
            }
            Self::SymMpVin(c) => {
                c.recompute_edges = Some(on);
                Ok(())
            }
            Self::Visual(c) => c.planner.set_recompute_edges(on),
            other => Err(Error::setting(
                "recompute-edges",
                "--model mp-vin or sym-mp-vin, the message-passing planners",
                other.name(),
            )),
        }
    }

    /// Sets Sym-MP-VIN's policy layer (equivariant or plain).
    ///
    /// # Errors
    /// [`Error::Setting`] for any other planner, which has no such choice.
    pub fn set_policy(&mut self, kind: PolicyKind) -> Result<()> {
        match self {
            Self::SymMpVin(c) => {
                c.policy = Some(kind);
                Ok(())
            }
            Self::Visual(c) => c.planner.set_policy(kind),
            other => Err(Error::setting(
                "policy",
                "--model sym-mp-vin, the one planner with a choice of policy layer",
                other.name(),
            )),
        }
    }

    /// The samples the planner reads for `samples`: the samples themselves, or for VIN on
    /// graphs their discretisations (`docs/worlds.md`; grid-expert ties seeded by `seed` and
    /// the sample's index).
    ///
    /// # Errors
    /// [`Error::Data`] when VIN or SymVIN is given something other than its `m×m` grids.
    pub fn prepare<'a>(&self, samples: &'a [Sample], seed: u64) -> Result<Cow<'a, [Sample]>> {
        if let Self::Visual(c) = self {
            c.check()?;
            let kind = c.view_kind();
            for (i, s) in samples.iter().enumerate() {
                let found = match s.views() {
                    None => "has none".to_owned(),
                    Some(v) if v.target().map_or(0, |t| t.of) != c.targets => {
                        return Err(Error::Data {
                            model: self.model(),
                            expected: match c.targets {
                                0 => "graphs without a target category (a planner trained on level a; level b gives one)".to_owned(),
                                n => format!("graphs naming one of {n} target categories (semantic level b)"),
                            },
                            graph: i,
                            found: match v.target() {
                                None => "none named".to_owned(),
                                Some(t) => format!("one of {} named", t.of),
                            },
                        });
                    }
                    Some(v) if v.cameras() == c.cameras && v.kind() == kind => {
                        continue;
                    }
                    Some(v) => format!("has {} views, {}", v.cameras(), v.kind()),
                };
                return Err(Error::Data {
                    model: self.model(),
                    expected: format!(
                        "graphs with {} camera views per free node, {kind} (the layout's views file, `--views`)",
                        c.cameras
                    ),
                    graph: i,
                    found,
                });
            }
        }
        let Some((m, onto_grid)) = self.grid() else {
            return Ok(Cow::Borrowed(samples));
        };
        if onto_grid {
            return Ok(Cow::Owned(
                samples
                    .iter()
                    .enumerate()
                    .map(|(i, s)| {
                        discretise(s, m, &mut stream(seed, Purpose::Discretise, i as u64, 0))
                    })
                    .collect(),
            ));
        }
        for (i, s) in samples.iter().enumerate() {
            let g = s.graph();
            let is_grid = g.num_nodes() == m * m
                && g.positions()
                    .iter()
                    .enumerate()
                    .all(|(k, p)| *p == [(k / m) as f32, (k % m) as f32]);
            if !is_grid {
                return Err(Error::Data {
                    model: self.model(),
                    expected: format!("{m}×{m} Grid World mazes (node r·{m}+c at (r, c))"),
                    graph: i,
                    found: format!(
                        "has {} nodes that are not laid out so (train on Graph World data with its discretisation instead)",
                        g.num_nodes()
                    ),
                });
            }
        }
        Ok(Cow::Borrowed(samples))
    }

    /// Turns the planner's action fields on the prepared samples back into fields on the
    /// original samples (for VIN on graphs: each node takes its cell's action).
    pub fn fields_on(&self, samples: &[Sample], fields: Vec<ActionField>) -> Vec<ActionField> {
        match self.grid() {
            Some((m, true)) => samples
                .iter()
                .zip(&fields)
                .map(|(s, f)| grid_policy_on_graph(s, m, f))
                .collect(),
            _ => fields,
        }
    }

    /// For the grid planners (VIN, SymVIN): the grid side and whether the data are graphs
    /// to discretise.
    pub fn grid(&self) -> Option<(usize, bool)> {
        match self {
            Self::Vin(c) => Some((c.grid_size, c.discretise)),
            Self::SymVin(c) => Some((c.grid_size, c.discretise)),
            Self::Visual(c) => c.planner.grid(),
            _ => None,
        }
    }
}

impl BatchNormed for Planner {
    /// Every batch norm of the planner (none for VIN, SymVIN, GCN-VIN and GAT-VIN).
    fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm> {
        match self {
            Self::MpVin(m) => m.batch_norms_mut(),
            Self::SymMpVin(m) => m.batch_norms_mut(),
            Self::Visual(m) => m.planner_mut().batch_norms_mut(),
            Self::GnnVin(_) | Self::Vin(_) | Self::SymVin(_) => Vec::new(),
        }
    }

    fn calibration_pass(&self, batch: &GraphBatch) {
        let _ = self.forward(batch).values.into_data();
    }
}

impl Planner {
    /// Carries a trained planner, and its `config`, to `k` value-iteration steps and (VIN and
    /// SymVIN) a grid of side `grid`, for scoring it beyond the sizes it was trained on; the
    /// weights are unchanged. A batch norm that keeps statistics per value-iteration step
    /// uses its last step's for the steps beyond those it was trained with.
    ///
    /// # Errors
    /// As [`PlannerConfig::set_grid_size`] and [`check_k`].
    pub fn retarget(
        &mut self,
        config: &mut PlannerConfig,
        k: Option<usize>,
        grid: Option<usize>,
    ) -> Result<()> {
        if let Some(m) = grid {
            config.set_grid_size(m)?;
            match self.base_mut() {
                Self::Vin(p) => p.set_grid_size(m),
                Self::SymVin(p) => p.set_grid_size(m),
                _ => {}
            }
        }
        if let Some(k) = k {
            check_k(k)?;
            config.set_k(k);
            match self.base_mut() {
                Self::MpVin(p) => p.set_k(k),
                Self::GnnVin(p) => p.set_k(k),
                Self::Vin(p) => p.set_k(k),
                Self::SymMpVin(p) => p.set_k(k),
                Self::SymVin(p) => p.set_k(k),
                // A visual planner's own planner is never visual (refused by its config).
                Self::Visual(_) => {}
            }
        }
        Ok(())
    }

    /// The planner itself: behind the mapper for a visual one, else `self`.
    pub fn base(&self) -> &Planner {
        match self {
            Self::Visual(v) => v.planner(),
            other => other,
        }
    }

    fn base_mut(&mut self) -> &mut Planner {
        match self {
            Self::Visual(v) => v.planner_mut(),
            other => other,
        }
    }

    /// The weight of the map loss: `λ` for a visual planner, 0 for the others.
    pub fn map_weight(&self) -> f32 {
        match self {
            Self::Visual(v) => v.map_weight(),
            _ => 0.0,
        }
    }

    /// The planner as evaluation runs it: [`Module::valid`] (no autodiff, running
    /// batch-norm statistics), with Sym-MP-VIN's equivariant weights assembled once into
    /// dense ones ([`SymMpVin::export`]) — the same function, without the assembly on every
    /// forward call. Built once per evaluation, so it cannot outlive a parameter change.
    ///
    /// [`Module::valid`]: burn::module::Module::valid
    pub fn for_inference(&self) -> Inference {
        match self.valid() {
            Self::SymMpVin(m) => Inference::Dense(m.export()),
            other => Inference::Planner(other),
        }
    }

    /// Plans, and for a visual planner also returns the occupancy logits `[num_nodes]` its
    /// mapper predicted from the views.
    pub fn forward_mapped(&self, batch: &GraphBatch) -> (PlannerOutput, Option<Tensor<1>>) {
        match self {
            Self::Visual(v) => {
                let (out, logits) = v.forward_mapped(batch);
                (out, Some(logits))
            }
            other => (other.forward(batch), None),
        }
    }

    /// Plans on a batch (of prepared samples: [`PlannerConfig::prepare`]).
    ///
    /// # Shapes
    /// Per node of the batch, channels as each planner documents: `reward` and `values`
    /// `[num_nodes, 1]` (one regular field `[num_nodes, |G|]` for the equivariant planners),
    /// `q` `[num_nodes, l_q]` (`[num_nodes, n_q · |G|]`), `actions` `[num_nodes, 2]`
    /// (continuous) or `[num_nodes, 4]` (logits).
    pub fn forward(&self, batch: &GraphBatch) -> PlannerOutput {
        match self {
            Self::MpVin(m) => m.forward(batch),
            Self::GnnVin(m) => m.forward(batch),
            Self::Vin(m) => m.forward(batch),
            Self::SymMpVin(m) => m.forward(batch),
            Self::SymVin(m) => m.forward(batch),
            Self::Visual(m) => m.forward_mapped(batch).0,
        }
    }

    /// Plans with MP-VIN's (or Sym-MP-VIN's) per-edge reference message passing (the other
    /// planners have a single form and run [`Planner::forward`]).
    ///
    /// # Shapes
    /// As [`Planner::forward`].
    pub fn forward_reference(&self, batch: &GraphBatch) -> PlannerOutput {
        match self {
            Self::MpVin(m) => m.forward_reference(batch),
            Self::SymMpVin(m) => m.forward_reference(batch),
            _ => self.forward(batch),
        }
    }

    /// The number of learned scalars: burn's [`Module::num_params`] without the batch norms'
    /// running statistics, which burn counts as parameters (PyTorch's count, the one the
    /// paper's authors report, leaves buffers out; MP-VIN keeps one set per application of
    /// its value-iteration layer, so burn's count would grow with `K`).
    pub fn num_parameters(&self) -> usize {
        learned_parameters(self)
    }
}

/// The float parameters of `module` that are not running statistics of a
/// [`FieldBatchNorm`].
pub(crate) fn learned_parameters<M: Module>(module: &M) -> usize {
    struct Count {
        path: Vec<String>,
        total: usize,
    }
    impl burn::module::ModuleVisitor for Count {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_owned());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(
            &mut self,
            param: &burn::module::Param<burn::tensor::Tensor<D>>,
        ) {
            let running = matches!(
                self.path.last().map(String::as_str),
                Some("running_mean" | "running_var")
            );
            if !running {
                self.total += param.lazy_shape().num_elements();
            }
        }
    }
    let mut count = Count {
        path: Vec::new(),
        total: 0,
    };
    module.visit(&mut count);
    count.total
}

#[cfg(test)]
pub(crate) mod tests {
    use burn::module::{Module, ModuleVisitor, Param};
    use burn::tensor::{Gradients, Tensor};

    use super::value_iteration::PlannerOutput;

    /// Every float parameter's gradient, in visiting order.
    struct Collect<'a>(&'a Gradients, Vec<Vec<f32>>);

    impl ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = param.val().grad(self.0) {
                self.1.push(g.into_data().try_to_vec::<f32>().unwrap());
            }
        }
    }

    /// The actions of `out`, and the gradient of every parameter of `module` for the loss
    /// `Σ actions² + Σ q`.
    pub(crate) fn parameter_gradients<M: Module>(
        module: &M,
        out: PlannerOutput,
    ) -> (Vec<f32>, Vec<Vec<f32>>) {
        let actions = out.actions.clone().into_data().try_to_vec::<f32>().unwrap();
        let grads = (out.actions.powf_scalar(2.0).sum() + out.q.sum()).backward();
        let mut collect = Collect(&grads, Vec::new());
        module.visit(&mut collect);
        (actions, collect.1)
    }

    /// A forward pass in evaluation holds about two of a step's K + 3 layer applications: far
    /// less than a training step, and linear in the edges.
    #[test]
    fn inference_needs_a_fraction_of_a_step_and_grows_with_the_edges() {
        use crate::{Model, ModelChoice, PolicyHead, Preset};
        for model in [Model::MpVin, Model::SymMpVin, Model::GcnVin] {
            let mut choice = ModelChoice::new(model, PolicyHead::Continuous);
            if model == Model::SymMpVin {
                choice.group = Some(e2plan_symmetry::Group::dihedral(8).unwrap());
            }
            let config = Preset::Paper.planner(&choice).unwrap();
            let (nodes, edges) = (100_000, 1_238_382);
            let step = config.step_bytes(1, nodes, edges);
            let once = config.inference_bytes(1, nodes, edges);
            assert!(once * 10 < step, "{model:?}: {once} of {step}");
            let twice = config.inference_bytes(1, 2 * nodes, 2 * edges);
            let ratio = twice as f64 / once as f64;
            assert!((1.9..2.1).contains(&ratio), "{model:?}: ×{ratio}");
        }
    }

    /// Plain MP-VIN's evaluation estimate stays at or above the peaks `e2plan bench` measured
    /// on one 100 000-node graph (`docs/performance.md`, Evaluation: ψ's edges in tiles:
    /// 0.26 GB at the cpu preset, 0.68 GB at the paper's, the whole process) and within 4× of
    /// them, so that `plan` refuses no graph that fits by far.
    #[test]
    fn the_inference_estimate_bounds_the_measured_peaks() {
        use crate::{Model, ModelChoice, PolicyHead, Preset};
        let choice = ModelChoice::new(Model::MpVin, PolicyHead::Continuous);
        for (preset, peak_gb) in [(Preset::Cpu, 0.26), (Preset::Paper, 0.68)] {
            let config = preset.planner(&choice).unwrap();
            let estimate = config.inference_bytes(1, 100_000, 1_238_382) as f64 / 1e9;
            assert!(
                (peak_gb..4.0 * peak_gb).contains(&estimate),
                "{preset:?}: {estimate} GB against {peak_gb} GB"
            );
        }
    }

    /// A training step's estimate stays at or above the peaks `e2plan bench` measured
    /// (`docs/performance.md`, Memory: 32 Graph World graphs, 4 096 nodes and 52 346 edges at
    /// 128 nodes, 8 192 and 103 500 at 256), and within 2× of them, so that runs are neither
    /// started where they cannot fit nor refused where they can.
    #[test]
    fn a_step_estimate_bounds_the_measured_peaks() {
        use crate::{Model, ModelChoice, PolicyHead, Preset};
        let mb = 1e6;
        use Model::{MpVin, SymMpVin};
        use Preset::{Cpu, Paper};
        // (model, preset, options (`recompute`, Sym-MP-VIN's `fold`), nodes, edges, measured
        // peak in MB)
        let measured = [
            (MpVin, Paper, "", 4_096, 52_346, 2_590),
            (MpVin, Paper, "recompute", 4_096, 52_346, 1_270),
            (MpVin, Paper, "", 8_192, 103_500, 4_550),
            (MpVin, Paper, "recompute", 8_192, 103_500, 2_630),
            (MpVin, Cpu, "", 4_096, 52_346, 630),
            (SymMpVin, Paper, "", 4_096, 52_346, 3_340),
            (SymMpVin, Paper, "recompute", 4_096, 52_346, 2_720),
            (SymMpVin, Paper, "fold", 4_096, 52_346, 2_750),
            (SymMpVin, Paper, "recompute fold", 4_096, 52_346, 2_110),
            (SymMpVin, Cpu, "", 4_096, 52_346, 870),
            (SymMpVin, Cpu, "fold", 4_096, 52_346, 720),
            (SymMpVin, Cpu, "recompute fold", 4_096, 52_346, 570),
        ];
        for (model, preset, options, nodes, edges, peak) in measured {
            let peak = f64::from(peak);
            let mut choice = ModelChoice::new(model, PolicyHead::Continuous);
            if model == SymMpVin {
                choice.group = Some(e2plan_symmetry::Group::dihedral(8).unwrap());
            }
            let mut config = preset.planner(&choice).unwrap();
            if options.contains("recompute") {
                config.set_recompute_edges(true).unwrap();
            }
            if let crate::PlannerConfig::SymMpVin(c) = &mut config {
                c.fold_messages = options.contains("fold").then_some(true);
            }
            let what = format!("{model:?} {preset:?} [{options}] {nodes} nodes");
            let estimate = config.step_bytes(32, nodes, edges) as f64 / mb;
            assert!(
                (peak..2.0 * peak).contains(&estimate),
                "{what}: estimated {estimate:.0} MB, measured {peak} MB"
            );
        }
    }

    /// A visual step's estimate stays at or above the peaks `e2plan bench --visual --preset
    /// cpu` measured (`docs/visual.md`, Speed: batches of 32, the bench's own data) and within
    /// 2× of them.
    #[test]
    fn a_visual_step_estimate_bounds_the_measured_peaks() {
        use crate::{Model, ModelChoice, Preset, VisualConfig};
        use e2plan_worlds::{GridWorldConfig, MiniworldGraphConfig, SplitSizes, generate};
        let sizes = SplitSizes {
            train: 32,
            val: 0,
            test: 0,
        };
        let grid =
            generate::miniworld_grid(&GridWorldConfig { size: 15 }, sizes, 0, &|_| {}).unwrap();
        let graph =
            generate::miniworld_graph(&MiniworldGraphConfig::default(), sizes, 0, &|_| {}).unwrap();
        use Model::{MpVin, SymMpVin, SymVin, Vin};
        // (data, model, measured peak in MB)
        let measured = [
            (&grid, Vin, 1_330),
            (&grid, SymVin, 1_380),
            (&grid, MpVin, 1_740),
            (&grid, SymMpVin, 2_040),
            (&graph, MpVin, 2_500),
            (&graph, SymMpVin, 2_550),
        ];
        for (data, model, peak) in measured {
            let on_grid = data.meta.grid_size.is_some();
            let choice = ModelChoice::miniworld(model, on_grid, 15, None).unwrap();
            let config = crate::PlannerConfig::Visual(VisualConfig::new(
                Preset::Cpu.planner(&choice).unwrap(),
            ));
            let nodes: u64 = data
                .train
                .iter()
                .map(|s| s.graph().num_nodes() as u64)
                .sum();
            let edges: u64 = data
                .train
                .iter()
                .map(|s| s.graph().num_edges() as u64)
                .sum();
            let estimate = config.step_bytes(32, nodes, edges) as f64 / 1e6;
            let peak = f64::from(peak);
            assert!(
                (peak..2.0 * peak).contains(&estimate),
                "{model:?} on grid {on_grid}: estimated {estimate:.0} MB, measured {peak} MB"
            );
            // Precomputed features leave the encoder out: the planner's own estimate plus
            // each view's vector twice.
            let crate::PlannerConfig::Visual(mut visual) = config else {
                unreachable!()
            };
            visual.features = Some(64);
            let planner = visual.planner.step_bytes(32, nodes, edges);
            let views = nodes * 4 * 2 / 3;
            assert_eq!(
                crate::PlannerConfig::Visual(visual).step_bytes(32, nodes, edges),
                planner + views * 2 * 64 * 4
            );
        }
    }

    /// Two [`parameter_gradients`] of one planner agree: outputs within 1e-5 and every one
    /// of at least `min_gradients` gradients within 1e-4 (relative to max(max |b|, 1)).
    pub(crate) fn assert_same_outputs_and_gradients(
        (out_a, grads_a): &(Vec<f32>, Vec<Vec<f32>>),
        (out_b, grads_b): &(Vec<f32>, Vec<Vec<f32>>),
        min_gradients: usize,
    ) {
        let gap = relative_gap(out_a, out_b);
        assert!(gap < 1e-5, "outputs: {gap}");
        assert_eq!(grads_a.len(), grads_b.len());
        assert!(
            grads_a.len() >= min_gradients,
            "{} gradients",
            grads_a.len()
        );
        for (i, (a, b)) in grads_a.iter().zip(grads_b).enumerate() {
            let gap = relative_gap(a, b);
            assert!(gap < 1e-4, "parameter {i}: {gap}");
        }
    }

    /// max |a − b| / max(max |b|, 1).
    fn relative_gap(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(1f32, |m, x| m.max(x.abs()));
        a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    }
}
