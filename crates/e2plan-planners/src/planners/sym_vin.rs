//! SymVIN (the paper's equivariant grid baseline): VIN with steerable convolutions on the pixel grid, exactly equivariant
//! for the 90° groups C4 and D4 (D4 by default, as the paper's baseline) and approximately for
//! the 45° groups C8 and D8.
//!
//! ```text
//! h = conv3×3([free, goal]) (2 trivial → l_h trivial, bias)   R = conv1×1(h) (→ 1 regular)
//! Q = conv3×3([R, V]) (2 regular → n_q regular)               V = max over Q's copies
//! logits = conv1×1(Q) (→ the 4 grid actions)
//! ```
//!
//! Every kernel is a combination of [`e2plan_symmetry::conv_basis`] kernels, which satisfy
//! `K(g·x) = ρ_out(g) K(x) ρ_in(g)⁻¹` on the 3×3 offsets. A grid map has no exact 45° rotation:
//! for C8 and D8 the 45° rotation turns the ring of 8 neighbours by one cell
//! ([`e2plan_symmetry::grid_offset`]), so the planner is exactly equivariant under its 90°
//! subgroup (C4 in C8, D4 in D8) and only approximately under 45° — the 8 neighbours are
//! weighted as if they were equally far. The policy head maps `Q`, restricted to that
//! subgroup, to the 4 grid actions, on which the subgroup acts geometrically (a permutation
//! action of C8 on 4 moves cannot turn them by a quarter on a 90° turn). `n_q` is
//! `int(l_q / √|G|) + 1` regular fields (D4: 40 → 15, D8: 40 → 11).

use burn::config::Config;
use burn::module::Module;
use burn::tensor::{Device, Tensor};
use e2plan_symmetry::{FieldType, Group, Representation, SymmetryError};

use super::value_iteration::{PlannerOutput, Stage, value_iteration_pooled};
use super::vin::{grid_maps, per_node};
use crate::batch::GraphBatch;
use crate::nn::{EquivariantConv2d, regular_fields};

/// SymVIN hyperparameters; the defaults are the paper's.
#[derive(Config, Debug)]
pub struct SymVinConfig {
    /// The group: C4 or D4 (exact), C8 or D8 (exact on the 90° subgroup).
    pub group: Group,
    /// The grid side `m`.
    pub grid_size: usize,
    /// Whether the data are graphs discretised onto the grid (`docs/worlds.md`) rather than
    /// grids.
    #[config(default = false)]
    pub discretise: bool,
    /// Trivial fields of `h`.
    #[config(default = 150)]
    pub l_h: usize,
    /// Plain Q width `l_q`.
    #[config(default = 40)]
    pub l_q: usize,
    /// Value-iteration steps K.
    #[config(default = 20)]
    pub k: usize,
}

/// The SymVIN planner.
#[derive(Module, Debug)]
pub struct SymVin {
    h: EquivariantConv2d,
    r: EquivariantConv2d,
    q: EquivariantConv2d,
    policy: EquivariantConv2d,
    k: usize,
    grid_size: usize,
    group_order: usize,
}

impl SymVinConfig {
    /// Whether the group can be built into a SymVIN, without building one.
    ///
    /// # Errors
    /// As [`SymVinConfig::init`].
    pub fn validate(&self) -> Result<(), SymmetryError> {
        let trivial = Representation::trivial(self.group);
        e2plan_symmetry::conv_basis(&trivial, &trivial, 3)?;
        Representation::grid_actions(self.group.grid_subgroup().sub())?;
        Ok(())
    }

    /// Builds the planner (fan-in normalised kernels, a bias on `h` only, as VIN). Unlike
    /// VIN's, `q` keeps the fan-in scale of the other layers, as escnn's generalised He
    /// initialisation of the authors' SymVIN; `docs/planners.md` says why.
    ///
    /// # Errors
    /// [`SymmetryError::InvalidRepresentation`] for a group whose rotation order is not 4 or 8.
    pub fn init(&self, device: &Device) -> Result<SymVin, SymmetryError> {
        self.validate()?;
        let g = self.group;
        let trivial = Representation::trivial(g);
        let regular = Representation::regular(g);
        let input = FieldType::repeated(&trivial, 2);
        let h = FieldType::repeated(&trivial, self.l_h);
        let value = FieldType::repeated(&regular, 1);
        let n_q = regular_fields(self.l_q, g);
        let q = FieldType::repeated(&regular, n_q);
        let exact = g.grid_subgroup();
        let q_exact = FieldType::repeated(&regular.restrict(&exact)?, n_q);
        let actions = FieldType::repeated(&Representation::grid_actions(exact.sub())?, 1);
        Ok(SymVin {
            h: EquivariantConv2d::new(&input, &h, 3, true, device)?,
            r: EquivariantConv2d::new(&h, &value, 1, false, device)?,
            q: EquivariantConv2d::new(&value.concat(&value)?, &q, 3, false, device)?,
            policy: EquivariantConv2d::new(&q_exact, &actions, 1, false, device)?,
            k: self.k,
            grid_size: self.grid_size,
            group_order: g.order(),
        })
    }
}

impl SymVin {
    /// Plans on a batch of `m×m` grid graphs; the outputs are per node (node `r·m + c`).
    ///
    /// # Shapes
    /// - reward, values: `[num_nodes, |G|]` (one regular field)
    /// - q: `[num_nodes, n_q · |G|]`
    /// - actions: `[num_nodes, 4]` (logits)
    ///
    /// # Panics
    /// If a graph of the batch does not have `m²` nodes (checked beforehand by
    /// [`crate::PlannerConfig::prepare`]).
    pub fn forward(&self, batch: &GraphBatch) -> PlannerOutput {
        let maps = grid_maps(batch, self.grid_size);
        let order = self.group_order;
        // Assembled once for the K applications of `q`.
        let q_kernel = self.q.kernel();
        let out = value_iteration_pooled(
            self.k,
            maps,
            |stage, _, x| match stage {
                Stage::Q => self.q.forward_with(x, q_kernel.clone()),
                _ => stage
                    .pick(&self.h, &self.r, &self.q, &self.policy)
                    .forward(x),
            },
            |q| max_over_group_copies(q, order),
        );
        per_node(out)
    }
}

/// `V` from `Q` `[B, n_q·|G|, m, m]`: the maximum over `Q`'s copies of the regular field,
/// keeping its `order` group channels: `[B, |G|, m, m]`.
fn max_over_group_copies(q: Tensor<4>, order: usize) -> Tensor<4> {
    let [b, c, m, n] = q.dims();
    q.reshape([b, c / order, order, m, n])
        .max_dim(1)
        .reshape([b, order, m, n])
}

impl SymVin {
    /// Sets the value-iteration steps K of the trained planner.
    pub(crate) fn set_k(&mut self, k: usize) {
        self.k = k;
    }
    /// Sets the side of the grid the trained planner plans on.
    pub(crate) fn set_grid_size(&mut self, m: usize) {
        self.grid_size = m;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planners::tests::{assert_same_outputs_and_gradients, parameter_gradients};
    use e2plan_worlds::{GridWorldConfig, Sample, SplitSizes, generate};

    #[test]
    fn assembling_q_once_per_pass_keeps_the_outputs_and_every_gradient() {
        let device = Device::flex().autodiff();
        let sizes = SplitSizes {
            train: 2,
            val: 0,
            test: 0,
        };
        let data = generate::grid_world(&GridWorldConfig { size: 11 }, sizes, 1, &|_| {}).unwrap();
        let samples: Vec<&Sample> = data.train.iter().collect();
        let batch = GraphBatch::new(&samples, &device);
        device.seed(2);
        let planner = SymVinConfig::new(Group::dihedral(4).unwrap(), 11)
            .with_l_h(6)
            .with_l_q(8)
            .with_k(4)
            .init(&device)
            .unwrap();
        // Every application assembling its own kernel, as before.
        let per_call = value_iteration_pooled(
            planner.k,
            grid_maps(&batch, 11),
            |stage, _, x| {
                stage
                    .pick(&planner.h, &planner.r, &planner.q, &planner.policy)
                    .forward(x)
            },
            |q| max_over_group_copies(q, planner.group_order),
        );
        let once = parameter_gradients(&planner, planner.forward(&batch));
        let each = parameter_gradients(&planner, per_node(per_call));
        assert_same_outputs_and_gradients(&once, &each, 4);
    }
}
