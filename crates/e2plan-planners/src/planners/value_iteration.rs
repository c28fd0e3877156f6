//! The value-iteration skeleton shared by every planner (the paper's Sec. IV-A):
//!
//! ```text
//! h = H(p, f)                     # l_h channels
//! R = Rw(p, h)                    # reward
//! V = 0
//! repeat K − 1 times:
//!     Q = Qw(p, [R, V])           # l_q channels, shared weights
//!     V = max_c Q
//! Q = Qw(p, [R, V])
//! out = Π(p, Q)                   # 2-vector or 4 logits
//! ```
//!
//! The loop is written once, generic over the tensor layout: channels are dimension 1 both
//! for graph features `[nodes, C]` and for grid maps `[batch, C, rows, cols]`. Each planner
//! supplies its four layers as one function of the [`Stage`] and the application's index
//! within the pass (`0..K` for `Qw`, 0 for the others), by which layers with batch
//! normalisation pick their running statistics.

use burn::tensor::Tensor;

/// Which of the four layers is being applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// `H`: the embedding of the input features.
    Embed,
    /// `Rw`: the reward.
    Reward,
    /// `Qw`: the action values from `[R, V]`.
    Q,
    /// `Π`: the policy from the last `Q`.
    Policy,
}

impl Stage {
    /// The one of the four layers (given in skeleton order) that this stage applies.
    pub fn pick<T>(self, embed: T, reward: T, q: T, policy: T) -> T {
        match self {
            Self::Embed => embed,
            Self::Reward => reward,
            Self::Q => q,
            Self::Policy => policy,
        }
    }
}

/// The quantities of one value-iteration run (channels in dimension 1).
pub struct PlannerOutput<const D: usize = 2> {
    /// `R`, the reward.
    pub reward: Tensor<D>,
    /// `V`, the pooled last `Q` (one channel; for equivariant planners one group field).
    pub values: Tensor<D>,
    /// The last `Q`.
    pub q: Tensor<D>,
    /// The policy head's output.
    pub actions: Tensor<D>,
}

/// Runs `K` steps of value iteration with the given layers, `V = max_c Q`.
pub fn value_iteration<const D: usize>(
    k: usize,
    input: Tensor<D>,
    layer: impl FnMut(Stage, usize, Tensor<D>) -> Tensor<D>,
) -> PlannerOutput<D> {
    value_iteration_pooled(k, input, layer, |q| q.max_dim(1))
}

/// [`value_iteration`] with another pooling `V = pool(Q)` (for equivariant planners: the
/// max over `Q`'s field copies, keeping the group channels). `V` starts at zero, shaped as
/// `R`.
pub fn value_iteration_pooled<const D: usize>(
    k: usize,
    input: Tensor<D>,
    mut layer: impl FnMut(Stage, usize, Tensor<D>) -> Tensor<D>,
    pool: impl Fn(Tensor<D>) -> Tensor<D>,
) -> PlannerOutput<D> {
    let h = layer(Stage::Embed, 0, input);
    let r = layer(Stage::Reward, 0, h);
    let mut v = r.zeros_like();
    for step in 0..k.saturating_sub(1) {
        let q = layer(Stage::Q, step, Tensor::cat(vec![r.clone(), v], 1));
        v = pool(q);
    }
    let q = layer(
        Stage::Q,
        k.saturating_sub(1),
        Tensor::cat(vec![r.clone(), v], 1),
    );
    let values = pool(q.clone());
    let actions = layer(Stage::Policy, 0, q.clone());
    PlannerOutput {
        reward: r,
        values,
        q,
        actions,
    }
}
