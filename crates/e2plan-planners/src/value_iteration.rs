//! The value-iteration skeleton shared by every planner (SPEC §5.1):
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
//! supplies its four layers as one function of the [`Stage`].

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

/// The values and policy output of one value-iteration run.
pub struct PlannerOutput<const D: usize = 2> {
    /// `V = max_c Q` after the last iteration (one channel).
    pub values: Tensor<D>,
    /// The policy head's output.
    pub actions: Tensor<D>,
}

/// Runs `K` steps of value iteration with the given layers.
pub fn value_iteration<const D: usize>(
    k: usize,
    input: Tensor<D>,
    mut layer: impl FnMut(Stage, Tensor<D>) -> Tensor<D>,
) -> PlannerOutput<D> {
    let h = layer(Stage::Embed, input);
    let r = layer(Stage::Reward, h);
    let mut v = r.zeros_like();
    for _ in 1..k {
        let q = layer(Stage::Q, Tensor::cat(vec![r.clone(), v], 1));
        v = q.max_dim(1);
    }
    let q = layer(Stage::Q, Tensor::cat(vec![r, v], 1));
    let values = q.clone().max_dim(1);
    let actions = layer(Stage::Policy, q);
    PlannerOutput { values, actions }
}
