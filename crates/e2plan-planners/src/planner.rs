//! Every planner behind one type: [`PlannerConfig`] (what is saved in a run's
//! `config.json`) builds a [`Planner`] (what is trained and saved as safetensors).

use std::borrow::Cow;

use burn::module::Module;
use burn::tensor::Device;
use e2plan_worlds::discretise::{cell_of, discretise, grid_policy_on_graph};
use e2plan_worlds::seed::{Purpose, stream};
use e2plan_worlds::{ActionField, Sample};
use serde::{Deserialize, Serialize};

use crate::batch::GraphBatch;
use crate::equivariant::FieldBatchNorm;
use crate::gnn::{GnnKind, GnnVin, GnnVinConfig};
use crate::mp_vin::{MpVin, MpVinConfig, PolicyHead};
use crate::sym_mp_vin::{PolicyKind, SymMpVin, SymMpVinConfig};
use crate::sym_vin::{SymVin, SymVinConfig};
use crate::train::action_fields;
use crate::value_iteration::PlannerOutput;
use crate::vin::{Vin, VinConfig};
use crate::{Error, Result};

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
}

impl PlannerConfig {
    /// Builds the planner with fresh weights.
    ///
    /// # Errors
    /// [`Error::Input`] when an equivariant configuration has no valid field types (a
    /// discrete head on a group whose rotation order is not a multiple of 4).
    pub fn init(&self, device: &Device) -> Result<Planner> {
        Ok(match self {
            Self::MpVin(c) => Planner::MpVin(c.init(device)),
            Self::GnnVin(c) => Planner::GnnVin(c.init(device)),
            Self::Vin(c) => Planner::Vin(c.init(device)),
            Self::SymMpVin(c) => Planner::SymMpVin(
                c.init(device)
                    .map_err(|e| Error::Input(format!("sym-mp-vin {}: {e}", c.group)))?,
            ),
            Self::SymVin(c) => Planner::SymVin(
                c.init(device)
                    .map_err(|e| Error::Input(format!("sym-vin {}: {e}", c.group)))?,
            ),
        })
    }

    /// The model's name on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            Self::MpVin(_) => "mp-vin",
            Self::GnnVin(c) if c.kind == GnnKind::Gcn => "gcn-vin",
            Self::GnnVin(_) => "gat-vin",
            Self::Vin(_) => "vin",
            Self::SymMpVin(_) => "sym-mp-vin",
            Self::SymVin(_) => "sym-vin",
        }
    }

    /// The policy head.
    pub fn head(&self) -> PolicyHead {
        match self {
            Self::MpVin(c) => c.head,
            Self::GnnVin(c) => c.head,
            Self::Vin(_) | Self::SymVin(_) => PolicyHead::Discrete,
            Self::SymMpVin(c) => c.head,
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
        }
    }

    /// Sets Sym-MP-VIN's policy layer (equivariant or plain).
    ///
    /// # Errors
    /// [`Error::Input`] for any other planner, which has no such choice.
    pub fn set_policy(&mut self, kind: PolicyKind) -> Result<()> {
        match self {
            Self::SymMpVin(c) => {
                c.policy = Some(kind);
                Ok(())
            }
            other => Err(Error::Input(format!(
                "expected --model sym-mp-vin for a choice of policy layer, found {}",
                other.name()
            ))),
        }
    }

    /// The samples the planner reads for `samples`: the samples themselves, or for VIN on
    /// graphs their discretisations (SPEC §4.2; grid-expert ties seeded by `seed` and the
    /// sample's index).
    ///
    /// # Errors
    /// [`Error::Input`] when VIN is given something other than its `m×m` grids.
    pub fn prepare<'a>(&self, samples: &'a [Sample], seed: u64) -> Result<Cow<'a, [Sample]>> {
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
                return Err(Error::Input(format!(
                    "VIN expects {m}×{m} Grid World mazes (node r·{m}+c at (r, c)); graph {i} has {} nodes that are not laid out so (train VIN on Graph World data with its discretisation instead)",
                    g.num_nodes()
                )));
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
            _ => None,
        }
    }
}

impl PlannerConfig {
    /// Runs `model` (inference mode) on one sample: its action field and one value per node
    /// of the sample's own graph (for VIN on graphs: the values and actions of each node's
    /// cell).
    ///
    /// # Errors
    /// As [`PlannerConfig::prepare`].
    pub fn plan(
        &self,
        model: &Planner,
        sample: &Sample,
        device: &Device,
    ) -> Result<(ActionField, Vec<f32>)> {
        let samples = std::slice::from_ref(sample);
        let inputs = self.prepare(samples, 0)?;
        let refs: Vec<&Sample> = inputs.iter().collect();
        let batch = GraphBatch::new(&refs, device);
        let out = model.valid().forward(&batch);
        // One value per node: V itself, or for an equivariant planner the max over V's group
        // channels (invariant).
        let cell_values = out
            .values
            .clone()
            .max_dim(1)
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32 output");
        let fields = action_fields(&out, self.head(), &batch.node_offsets);
        let field = self.fields_on(samples, fields).remove(0);
        let values = match self.grid() {
            Some((m, true)) => sample
                .graph()
                .positions()
                .iter()
                .map(|&p| {
                    let (r, col) = cell_of(p, m);
                    cell_values[r * m + col]
                })
                .collect(),
            _ => cell_values,
        };
        Ok((field, values))
    }
}

impl Planner {
    /// Every batch norm of the planner (none for VIN, SymVIN, GCN-VIN and GAT-VIN).
    pub fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm> {
        match self {
            Self::MpVin(m) => m.batch_norms_mut(),
            Self::SymMpVin(m) => m.batch_norms_mut(),
            Self::GnnVin(_) | Self::Vin(_) | Self::SymVin(_) => Vec::new(),
        }
    }

    /// Plans on a batch (of prepared samples).
    pub fn forward(&self, batch: &GraphBatch) -> PlannerOutput {
        match self {
            Self::MpVin(m) => m.forward(batch),
            Self::GnnVin(m) => m.forward(batch),
            Self::Vin(m) => m.forward(batch),
            Self::SymMpVin(m) => m.forward(batch),
            Self::SymVin(m) => m.forward(batch),
        }
    }

    /// Plans with MP-VIN's (or Sym-MP-VIN's) per-edge reference message passing (the other planners have a
    /// single form and run [`Planner::forward`]).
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
pub fn learned_parameters<M: Module>(module: &M) -> usize {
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
