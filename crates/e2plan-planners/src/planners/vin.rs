//! VIN (Tamar et al., 2016; the paper's grid baseline): value iteration by convolutions on an
//! `m×m` grid.
//!
//! ```text
//! h = conv3×3([free, goal]) (2 → l_h, bias)     R = conv1×1(h) (l_h → 1)
//! Q = conv3×3([R, V]) (2 → l_q)                 V = max_c Q      (K times)
//! logits = conv1×1(Q) (l_q → 4) per cell
//! ```
//!
//! The planner reads a [`GraphBatch`] of grid graphs (node `r·m + c` at `(r, c)`, as Grid
//! World stores its mazes; Graph World samples are first discretised by
//! [`e2plan_worlds::discretise`]) and returns per-node outputs like the graph planners, so the
//! same loss, metric and tools apply.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor};

use super::value_iteration::{PlannerOutput, Stage, value_iteration};
use crate::batch::GraphBatch;
use crate::nn::init::{KAIMING_NORMAL, PYTORCH_DEFAULT, conv2d};

/// VIN hyperparameters; the defaults are the paper's.
#[derive(Config, Debug)]
pub struct VinConfig {
    /// The grid side `m`.
    pub grid_size: usize,
    /// Whether the data are graphs discretised onto the grid (`docs/worlds.md`) rather than
    /// grids.
    #[config(default = false)]
    pub discretise: bool,
    /// Hidden channels of `h`.
    #[config(default = 150)]
    pub l_h: usize,
    /// Q channels `l_q`.
    #[config(default = 40)]
    pub l_q: usize,
    /// Value-iteration steps K.
    #[config(default = 20)]
    pub k: usize,
}

/// The VIN planner.
#[derive(Module, Debug)]
pub struct Vin {
    h: Conv2d,
    r: Conv2d,
    q: Conv2d,
    policy: Conv2d,
    k: usize,
    grid_size: usize,
}

impl VinConfig {
    /// Builds the planner (Kaiming-normal kernels except `q`, whose kernel is PyTorch's
    /// default, uniform in ±1/√fan_in: applied K times, a Kaiming-normal one doubles the
    /// values at every step; bias 0.01 on `h`; `r`, `q` and the policy have no bias, as in
    /// the reference VIN).
    pub fn init(&self, device: &Device) -> Vin {
        Vin {
            h: conv2d(2, self.l_h, 3, true, KAIMING_NORMAL, device),
            r: conv2d(self.l_h, 1, 1, false, KAIMING_NORMAL, device),
            q: conv2d(2, self.l_q, 3, false, PYTORCH_DEFAULT, device),
            policy: conv2d(self.l_q, 4, 1, false, KAIMING_NORMAL, device),
            k: self.k,
            grid_size: self.grid_size,
        }
    }
}

impl Vin {
    /// Plans on a batch of `m×m` grid graphs; the outputs are per node (node `r·m + c`).
    ///
    /// # Shapes
    /// - reward, values: `[num_nodes, 1]`
    /// - q: `[num_nodes, l_q]`
    /// - actions: `[num_nodes, 4]` (logits)
    ///
    /// # Panics
    /// If a graph of the batch does not have `m²` nodes (the planner's callers check that
    /// with [`crate::PlannerConfig::prepare`]).
    pub fn forward(&self, batch: &GraphBatch) -> PlannerOutput {
        let maps = grid_maps(batch, self.grid_size);
        let out = value_iteration(self.k, maps, |stage, _, x| match stage {
            Stage::Embed => self.h.forward(x),
            Stage::Reward => self.r.forward(x),
            Stage::Q => self.q.forward(x),
            Stage::Policy => self.policy.forward(x),
        });
        per_node(out)
    }
}

/// `[N, (goal, obstacle)]` of a batch of `m×m` grid graphs → maps `[B, (free, goal), m, m]`.
///
/// # Panics
/// If a graph of the batch does not have `m²` nodes.
pub(crate) fn grid_maps(batch: &GraphBatch, m: usize) -> Tensor<4> {
    let graphs = batch.node_offsets.len() - 1;
    assert_eq!(
        batch.num_nodes(),
        graphs * m * m,
        "a grid planner needs {m}×{m} grids"
    );
    let f = batch.features.clone();
    let goal = f.clone().slice([0..batch.num_nodes(), 0..1]);
    let free = f.slice([0..batch.num_nodes(), 1..2]).neg().add_scalar(1.0);
    Tensor::cat(vec![free, goal], 1)
        .reshape([graphs, m, m, 2])
        .permute([0, 3, 1, 2])
}

/// Grid outputs `[B, C, m, m]` → per-node outputs `[B·m·m, C]` (node `r·m + c`).
pub(crate) fn per_node(out: PlannerOutput<4>) -> PlannerOutput {
    let node = |t: Tensor<4>| {
        let [b, c, m, n] = t.dims();
        t.permute([0, 2, 3, 1]).reshape([b * m * n, c])
    };
    PlannerOutput {
        reward: node(out.reward),
        values: node(out.values),
        q: node(out.q),
        actions: node(out.actions),
    }
}

impl Vin {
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
    use e2plan_worlds::{GridWorldConfig, Sample, SplitSizes, generate};

    #[test]
    fn value_iteration_keeps_the_values_bounded_at_initialisation() {
        // With a Kaiming-normal q kernel (gain √2) the values doubled at every one of the K
        // steps: logits near 1e5 on 15×15 mazes at K = 20, an initial loss in the hundreds
        // and a VIN that collapsed to uniform actions at the cpu budget.
        let device = Device::flex();
        let sizes = SplitSizes {
            train: 4,
            val: 0,
            test: 0,
        };
        let data = generate::grid_world(&GridWorldConfig { size: 15 }, sizes, 0, &|_| {}).unwrap();
        let samples: Vec<&Sample> = data.train.iter().collect();
        let batch = GraphBatch::new(&samples, &device);
        for seed in 0..4 {
            device.seed(seed);
            let out = VinConfig::new(15).init(&device).forward(&batch);
            let q = out.q.abs().max().into_scalar::<f32>();
            let logits = out.actions.abs().max().into_scalar::<f32>();
            assert!(
                q < 100.0 && logits < 100.0,
                "seed {seed}: |q| ≤ {q}, |logits| ≤ {logits}"
            );
        }
    }
}
