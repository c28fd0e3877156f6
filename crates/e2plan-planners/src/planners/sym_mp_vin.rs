//! Sym-MP-VIN: the equivariant message-passing planner (the paper's Sec. IV-B), variants **R²⋊G**
//! (relative positions only: the paper's method) and **G** (absolute positions, rotations
//! and reflections about the origin), for any `C_N` / `D_N`.
//!
//! The skeleton and the fast message passing are those of the plain MP-VIN; only the
//! features are typed:
//!
//! | quantity | field type |
//! |---|---|
//! | relative / absolute position, continuous action | standard |
//! | goal, obstacle | trivial each |
//! | latent `h`, message, MLP hidden | `n` × regular |
//! | `R`, `V` | 1 × regular |
//! | `Q` | `n_q` × regular |
//! | 4 discrete actions | [`Representation::grid_actions`] of the 90° subgroup (regular for C4) |
//!
//! A plain width `w` becomes `int(w / √|G|) + 1` regular fields (D8: 256 → 65, 150 → 38,
//! 40 → 11). ψ and φ are `EqLinear → FieldBatchNorm → ELU → EqLinear`; messages are
//! hidden-width regular fields; φ never sees positions, so R²⋊G is exactly
//! translation invariant. `V` is the max over `Q`'s copies, keeping the `|G|` group channels.
//!
//! The 4 grid moves have no image under a 45° (or 60°, …) rotation, and no action of C8 on 4
//! moves turns them by a quarter on a 90° turn (C8's quotient onto C4 turns them by a half
//! there, against the expert's labels). So a discrete head is equivariant under the group's
//! 90° subgroup [`Group::grid_subgroup`] (C4 in C8, D4 in D8): the policy layer is a
//! message passing over that subgroup from `Q` restricted to it (hidden fields with the same
//! channels), to the 4 moves with their geometric action. For C4 and D4 it is the whole group.

use burn::config::Config;
use burn::module::Module;
use burn::tensor::{Device, Tensor};
use e2plan_symmetry::{FieldType, Group, Representation, SymmetryError};
use serde::{Deserialize, Serialize};

use super::PolicyHead;
use super::value_iteration::{PlannerOutput, Stage, value_iteration_pooled};
use crate::batch::{Aggregation, GraphBatch};
use crate::nn::{
    DenseMlp, EdgeMlp, FieldBatchNorm, MessagePassing, MessagePassingConfig, PositionMode, SymMlp,
    max_over_copies, regular_fields, sym_message_passing,
};

/// Sym-MP-VIN hyperparameters; the widths are the plain model's (the paper's defaults),
/// converted to regular fields by [`regular_fields`].
#[derive(Config, Debug)]
pub struct SymMpVinConfig {
    /// The symmetry group `G` (C_N or D_N).
    pub group: Group,
    /// Plain latent width `l_h`.
    #[config(default = 150)]
    pub l_h: usize,
    /// Plain Q width `l_q`.
    #[config(default = 40)]
    pub l_q: usize,
    /// Plain hidden width of H, Rw and Π.
    #[config(default = 256)]
    pub mp_h: usize,
    /// Plain hidden width of Qw.
    #[config(default = 256)]
    pub mp_q: usize,
    /// Value-iteration steps K.
    #[config(default = 20)]
    pub k: usize,
    /// Relative (R²⋊G) or absolute (G) positions.
    pub positions: PositionMode,
    /// Continuous (one standard field) or discrete (4 grid actions) policy.
    pub head: PolicyHead,
    /// Message aggregation of every layer.
    #[config(default = "Aggregation::Sum")]
    pub aggregation: Aggregation,
    /// The policy layer Π: equivariant (`None`, the default, or `Some(Equivariant)`), or a
    /// plain message passing on `Q`'s channels, as the authors' release offers.
    pub policy: Option<PolicyKind>,
    /// `Some(true)`: training recomputes Qw's first-layer rows (one per node, of the hidden
    /// width) in the backward instead of keeping them (`train --recompute-edges`): less
    /// memory, two more narrow products per application, the same function to round-off.
    /// `None` (runs written before the choice existed) keeps them.
    pub recompute_edges: Option<bool>,
    /// `Some(true)` (the default): every layer folds ψ's last linear layer into φ's first
    /// where that is cheaper ([`MessagePassing::folded_weights`]): the same function to
    /// float32 round-off with one product of the node rows per application instead of two
    /// (two backward instead of four) and no messages tensor kept. `None` (runs written before
    /// the fold existed) or `Some(false)` apply them one after the other, as those runs trained.
    #[config(default = "Some(true)")]
    pub fold_messages: Option<bool>,
}

/// Whether Sym-MP-VIN's policy layer is equivariant.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum PolicyKind {
    /// Π is a Sym-MP-VIN layer from `Q` to the action field: the planner is equivariant.
    Equivariant,
    /// Π is a plain MP-VIN layer (Linear, batch norm, ReLU) from `Q`'s `n_q·|G|` channels,
    /// seen as untyped, to the action (the authors' "non-equivariant policy"), with
    /// `int(mp_h / √|G|) + 1` hidden channels — the equivariant layer's field count, which
    /// keeps the planner near the authors' size. Only `R`, `V` and `Q` stay equivariant.
    Plain,
}

/// The field types of the planner's quantities.
#[derive(Clone, Debug)]
pub struct SymTypes {
    /// Node input: goal, obstacle (trivial each).
    pub input: FieldType,
    /// Latent `h`.
    pub latent: FieldType,
    /// `R` and `V`: one regular field.
    pub value: FieldType,
    /// `Q`.
    pub q: FieldType,
    /// The policy output: one standard field of `G`, or the 4 grid actions as a field of
    /// `G`'s 90° subgroup ([`Group::grid_subgroup`]).
    pub action: FieldType,
}

impl SymMpVinConfig {
    /// The policy layer this configuration builds (`policy` absent: equivariant).
    pub fn policy_kind(&self) -> PolicyKind {
        self.policy.unwrap_or(PolicyKind::Equivariant)
    }

    /// The field types for this configuration.
    ///
    /// # Errors
    /// [`SymmetryError::InvalidRepresentation`] for a discrete head on a group whose
    /// rotation order is not a multiple of 4.
    pub fn types(&self) -> Result<SymTypes, SymmetryError> {
        let g = self.group;
        let regular = Representation::regular(g);
        let action = match self.head {
            PolicyHead::Continuous => Representation::standard(g),
            PolicyHead::Discrete => Representation::grid_actions(g.grid_subgroup().sub())?,
        };
        Ok(SymTypes {
            input: FieldType::repeated(&Representation::trivial(g), 2),
            latent: FieldType::repeated(&regular, regular_fields(self.l_h, g)),
            value: FieldType::repeated(&regular, 1),
            q: FieldType::repeated(&regular, regular_fields(self.l_q, g)),
            action: FieldType::repeated(&action, 1),
        })
    }

    /// Builds the planner.
    ///
    /// # Errors
    /// As [`SymMpVinConfig::types`].
    pub fn init(&self, device: &Device) -> Result<SymMpVin, SymmetryError> {
        let t = self.types()?;
        let g = self.group;
        let (h, hq) = (regular_fields(self.mp_h, g), regular_fields(self.mp_q, g));
        let fold = self.fold_messages == Some(true);
        let mp = |i: &FieldType, o: &FieldType, hidden, steps| {
            let (p, a) = (self.positions, self.aggregation);
            sym_message_passing(i, o, hidden, p, a, steps, device)
                .map(|layer| layer.with_folded_messages(fold))
        };
        Ok(SymMpVin {
            embed: mp(&t.input, &t.latent, h, 1)?,
            reward: mp(&t.latent, &t.value, h, 1)?,
            // Qw's input is narrow (two value fields), so its rows are cheap to recompute; the
            // layers applied once keep theirs.
            q: mp(&t.value.concat(&t.value)?, &t.q, hq, self.k)?
                .with_recomputed_projections(self.recompute_edges == Some(true)),
            policy: if self.policy_kind() == PolicyKind::Plain {
                PolicyLayer::Plain(
                    MessagePassingConfig::new(t.q.dim(), t.action.dim(), h, self.positions)
                        .with_aggregation(self.aggregation)
                        .init(device),
                )
            } else if t.action.group() == g {
                PolicyLayer::Equivariant(mp(&t.q, &t.action, h, 1)?)
            } else {
                // A discrete head of a group larger than its 90° subgroup H: Q restricted to
                // H, and as many hidden channels as over G (|G|/|H| regular fields of H each).
                let exact = g.grid_subgroup();
                let q = FieldType::repeated(
                    &Representation::regular(g).restrict(&exact)?,
                    t.q.fields().len(),
                );
                let copies = g.order() / exact.sub().order();
                PolicyLayer::Equivariant(mp(&q, &t.action, h * copies, 1)?)
            },
            k: self.k,
            group_order: g.order(),
        })
    }
}

/// Sym-MP-VIN's policy layer Π, as [`PolicyKind`] chose it.
///
/// In a checkpoint its tensors are named `policy.Equivariant.…` or `policy.Plain.…`;
/// checkpoints written before this enum (`policy.…` and `plain_policy.…`) are renamed on
/// loading (`crate::train::load_weights`).
// One per planner, built once: the size of the plain variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum PolicyLayer<M: EdgeMlp = SymMlp> {
    /// An equivariant message passing from `Q` to the action field.
    Equivariant(MessagePassing<M>),
    /// A plain MP-VIN message passing on `Q`'s channels.
    Plain(MessagePassing),
}

impl<M: EdgeMlp> PolicyLayer<M> {
    fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm> {
        match self {
            Self::Equivariant(p) => p.batch_norms_mut(),
            Self::Plain(p) => p.batch_norms_mut(),
        }
    }

    fn apply(&self, batch: &GraphBatch, x: Tensor<2>, step: usize, reference: bool) -> Tensor<2> {
        match self {
            Self::Equivariant(p) => apply(p, batch, x, step, reference),
            Self::Plain(p) => apply(p, batch, x, step, reference),
        }
    }
}

/// The planner.
#[derive(Module, Debug)]
pub struct SymMpVin {
    embed: MessagePassing<SymMlp>,
    reward: MessagePassing<SymMlp>,
    q: MessagePassing<SymMlp>,
    policy: PolicyLayer,
    k: usize,
    group_order: usize,
}

impl SymMpVin {
    /// Every batch norm of the planner.
    pub fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm> {
        let mut all =
            MessagePassing::batch_norms_of([&mut self.embed, &mut self.reward, &mut self.q]);
        all.extend(self.policy.batch_norms_mut());
        all
    }

    /// Plans on a batch with the fast message passing.
    ///
    /// # Shapes
    /// - reward, values: `[num_nodes, |G|]` (one regular field)
    /// - q: `[num_nodes, n_q · |G|]` (the last `Q`)
    /// - actions: `[num_nodes, 2]` (a standard field) or `[num_nodes, 4]` (logits)
    pub fn forward(&self, batch: &GraphBatch) -> PlannerOutput {
        self.run(batch, false)
    }

    /// Plans with the per-edge reference message passing (the tests' oracle).
    ///
    /// # Shapes
    /// As [`SymMpVin::forward`].
    pub fn forward_reference(&self, batch: &GraphBatch) -> PlannerOutput {
        self.run(batch, true)
    }

    /// Whether Π is the plain layer of [`PolicyKind::Plain`].
    pub fn plain_policy(&self) -> bool {
        matches!(self.policy, PolicyLayer::Plain(_))
    }

    /// The whole planner with plain dense weights for inference: every equivariant linear
    /// layer assembled once into a [`burn::nn::Linear`], every field batch norm into a per-channel
    /// [`FieldBatchNorm`] (one channel per field) in evaluation mode. The same outputs as this planner in evaluation
    /// mode, without the per-call weight assembly; no symmetry library needed to run it.
    pub fn export(&self) -> DenseSymMpVin {
        let dense = |mp: &MessagePassing<SymMlp>| mp.map_mlps(SymMlp::export);
        DenseSymMpVin {
            embed: dense(&self.embed),
            reward: dense(&self.reward),
            q: dense(&self.q),
            policy: match &self.policy {
                PolicyLayer::Equivariant(p) => PolicyLayer::Equivariant(dense(p)),
                PolicyLayer::Plain(p) => PolicyLayer::Plain(p.clone()),
            },
            k: self.k,
            group_order: self.group_order,
        }
    }

    fn run(&self, batch: &GraphBatch, reference: bool) -> PlannerOutput {
        let layers = [&self.embed, &self.reward, &self.q];
        plan_pooled(
            layers,
            &self.policy,
            self.k,
            self.group_order,
            batch,
            reference,
        )
    }
}

/// One layer in the fast form, or in the per-edge reference form.
fn apply<N: EdgeMlp>(
    layer: &MessagePassing<N>,
    batch: &GraphBatch,
    x: Tensor<2>,
    step: usize,
    reference: bool,
) -> Tensor<2> {
    if reference {
        layer.forward_reference(batch, x, step)
    } else {
        layer.forward(batch, x, step)
    }
}

/// The Sym-MP-VIN skeleton on its layers H, Rw, Qw and Π (equivariant or plain): value
/// iteration with `V` the max over `Q`'s copies, keeping the `order` group channels.
fn plan_pooled<M: EdgeMlp>(
    [embed, reward, q]: [&MessagePassing<M>; 3],
    policy: &PolicyLayer<M>,
    k: usize,
    order: usize,
    batch: &GraphBatch,
    reference: bool,
) -> PlannerOutput {
    // Qw's weights assembled once for its K applications (the reference assembles per call).
    let nodes = batch.positions.dims()[0];
    let q_weights = (!reference).then(|| q.weights_for(nodes, k));
    value_iteration_pooled(
        k,
        batch.features.clone(),
        |stage, step, x| match stage {
            Stage::Embed => apply(embed, batch, x, step, reference),
            Stage::Reward => apply(reward, batch, x, step, reference),
            Stage::Q => match &q_weights {
                Some(w) => q.forward_with(batch, x, step, w),
                None => q.forward_reference(batch, x, step),
            },
            Stage::Policy => policy.apply(batch, x, step, reference),
        },
        |values| max_over_copies(values, order),
    )
}

/// A Sym-MP-VIN exported to plain dense weights by [`SymMpVin::export`].
#[derive(Module, Debug)]
pub struct DenseSymMpVin {
    embed: MessagePassing<DenseMlp>,
    reward: MessagePassing<DenseMlp>,
    q: MessagePassing<DenseMlp>,
    policy: PolicyLayer<DenseMlp>,
    k: usize,
    group_order: usize,
}

impl DenseSymMpVin {
    /// Plans on a batch (the fast message passing), as [`SymMpVin::forward`].
    ///
    /// # Shapes
    /// As [`SymMpVin::forward`].
    pub fn forward(&self, batch: &GraphBatch) -> PlannerOutput {
        let layers = [&self.embed, &self.reward, &self.q];
        plan_pooled(layers, &self.policy, self.k, self.group_order, batch, false)
    }
}

impl SymMpVin {
    /// Sets the value-iteration steps K of the trained planner.
    pub(crate) fn set_k(&mut self, k: usize) {
        self.k = k;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planners::tests::{assert_same_outputs_and_gradients, parameter_gradients};
    use e2plan_worlds::{GraphWorldConfig, Sample, SplitSizes, generate};

    /// The planner as it ran before its Qw weights were assembled once per pass: every
    /// application of every layer assembles its own.
    fn per_call(p: &SymMpVin, batch: &GraphBatch) -> PlannerOutput {
        value_iteration_pooled(
            p.k,
            batch.features.clone(),
            |stage, step, x| match stage {
                Stage::Policy => p.policy.apply(batch, x, step, false),
                _ => stage
                    .pick(&p.embed, &p.reward, &p.q, &p.q)
                    .forward(batch, x, step),
            },
            |values| max_over_copies(values, p.group_order),
        )
    }

    /// Two Graph World graphs of 20 nodes, generated with `seed`.
    fn small_batch(seed: u64, device: &Device) -> GraphBatch {
        let cfg = GraphWorldConfig {
            nodes: 20,
            k: 6,
            extent: 8.0,
            ..Default::default()
        };
        let sizes = SplitSizes {
            train: 2,
            val: 0,
            test: 0,
        };
        let data = generate::graph_world(&cfg, sizes, seed, &|_| {}).unwrap();
        let samples: Vec<&Sample> = data.train.iter().collect();
        GraphBatch::new(&samples, device)
    }

    /// A small D4 planner's configuration.
    fn small_config(positions: PositionMode) -> SymMpVinConfig {
        SymMpVinConfig::new(
            Group::dihedral(4).unwrap(),
            positions,
            PolicyHead::Continuous,
        )
        .with_l_h(12)
        .with_l_q(8)
        .with_mp_h(16)
        .with_mp_q(16)
        .with_k(4)
    }

    #[test]
    fn assembling_qw_once_per_pass_keeps_the_outputs_and_every_gradient() {
        let device = Device::flex().autodiff();
        let batch = small_batch(3, &device);
        device.seed(5);
        let planner = small_config(PositionMode::Relative).init(&device).unwrap();
        let once = parameter_gradients(&planner, planner.forward(&batch));
        let each = parameter_gradients(&planner, per_call(&planner, &batch));
        assert_same_outputs_and_gradients(&once, &each, 11);
    }

    /// Qw's first-layer rows recomputed in the backward (`recompute_edges`) instead of kept:
    /// the same outputs and every parameter's gradient, relative and absolute positions.
    #[test]
    fn recomputing_qws_rows_keeps_the_outputs_and_every_gradient() {
        let device = Device::flex().autodiff();
        let batch = small_batch(4, &device);
        for positions in [PositionMode::Relative, PositionMode::Absolute] {
            let config =
                |recompute: bool| small_config(positions).with_recompute_edges(Some(recompute));
            device.seed(9);
            let kept = config(false).init(&device).unwrap();
            let recomputing = SymMpVin {
                q: kept.q.clone().with_recomputed_projections(true),
                ..kept.clone()
            };
            assert!(
                config(true)
                    .init(&device)
                    .unwrap()
                    .q
                    .recompute_projections()
            );
            let a = parameter_gradients(&kept, kept.forward(&batch));
            let b = parameter_gradients(&recomputing, recomputing.forward(&batch));
            assert_same_outputs_and_gradients(&a, &b, 11);
        }
    }

    /// ψ's last layer folded into φ's first (`fold_messages`, the default) against the two
    /// layers applied one after the other: the same outputs and every parameter's gradient,
    /// summed and mean messages, relative and absolute positions; and the planner folds Qw.
    #[test]
    fn folding_the_messages_keeps_the_outputs_and_every_gradient() {
        let device = Device::flex().autodiff();
        let batch = small_batch(6, &device);
        let nodes = batch.positions.dims()[0];
        for (positions, aggregation) in [
            (PositionMode::Relative, Aggregation::Sum),
            (PositionMode::Absolute, Aggregation::Sum),
            (PositionMode::Relative, Aggregation::Mean),
        ] {
            let config = small_config(positions)
                .with_aggregation(aggregation)
                .with_fold_messages(Some(true));
            device.seed(13);
            let folding = config.init(&device).unwrap();
            assert!(folding.q.fold_pays(nodes, folding.k), "{nodes} nodes");
            // The same weights, every layer unfolded (a second init from the seed could
            // draw other weights while the other tests draw from the device too).
            let unfold = |p: &MessagePassing<SymMlp>| p.clone().with_folded_messages(false);
            let plain = SymMpVin {
                embed: unfold(&folding.embed),
                reward: unfold(&folding.reward),
                q: unfold(&folding.q),
                policy: match &folding.policy {
                    PolicyLayer::Equivariant(p) => PolicyLayer::Equivariant(unfold(p)),
                    PolicyLayer::Plain(p) => PolicyLayer::Plain(p.clone()),
                },
                ..folding.clone()
            };
            let a = parameter_gradients(&folding, folding.forward(&batch));
            let b = parameter_gradients(&plain, plain.forward(&batch));
            assert_same_outputs_and_gradients(&a, &b, 11);
            assert_ne!(a.0, b.0, "the fold changes the rounding, so it ran");
        }
    }
}
