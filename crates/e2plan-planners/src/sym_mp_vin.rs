//! Sym-MP-VIN: the equivariant message-passing planner (SPEC §5.3), variants **R²⋊G**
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
use burn::nn::Linear;
use burn::tensor::activation::elu;
use burn::tensor::{Device, Tensor};
use e2plan_symmetry::{FieldType, Group, Representation, SymmetryError};
use serde::{Deserialize, Serialize};

use crate::batch::{Aggregation, GraphBatch};
use crate::equivariant::{EquivariantLinear, FieldBatchNorm, max_over_copies};
use crate::fused::{Activation, NormInput};
use crate::message_passing::{Affine, EdgeMlp, MessagePassing, MessagePassingConfig, PositionMode};
use crate::mp_vin::PolicyHead;
use crate::value_iteration::{PlannerOutput, Stage, value_iteration_pooled};

/// `EqLinear → FieldBatchNorm → ELU → EqLinear`.
#[derive(Module, Debug)]
pub struct SymMlp {
    /// First layer, to the hidden regular fields.
    pub l1: EquivariantLinear,
    /// Normalisation of the hidden fields.
    pub norm: FieldBatchNorm,
    /// Last layer.
    pub l2: EquivariantLinear,
}

impl SymMlp {
    /// An MLP `input → hidden → output`, applied `steps` times per forward pass; `hidden`
    /// must be copies of a permutation field.
    ///
    /// # Errors
    /// As [`EquivariantLinear::new`] and [`FieldBatchNorm::new`].
    pub fn new(
        input: &FieldType,
        hidden: &FieldType,
        output: &FieldType,
        steps: usize,
        device: &Device,
    ) -> Result<Self, SymmetryError> {
        Ok(Self {
            l1: EquivariantLinear::new(input, hidden, device)?,
            norm: FieldBatchNorm::new(hidden, steps, device)?,
            l2: EquivariantLinear::new(hidden, output, device)?,
        })
    }
}

impl EdgeMlp for SymMlp {
    fn first(&self) -> Affine {
        (self.l1.weight(), self.l1.bias())
    }

    fn middle(&self, pre: Tensor<2>, step: usize) -> Tensor<2> {
        elu(self.norm.forward(pre, step), 1.0)
    }

    fn last(&self) -> Affine {
        (self.l2.weight(), self.l2.bias())
    }

    fn middle_edges(&self, b: &GraphBatch, u: Tensor<2>, v: Tensor<2>, step: usize) -> Tensor<2> {
        elu_edges(&self.norm, b, u, v, step, false)
    }

    fn middle_summed(&self, b: &GraphBatch, u: Tensor<2>, v: Tensor<2>, step: usize) -> Tensor<2> {
        elu_edges(&self.norm, b, u, v, step, true)
    }

    fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm> {
        vec![&mut self.norm]
    }
}

/// A [`SymMlp`] exported to plain dense weights: `Linear → batch norm → ELU → Linear` in
/// evaluation mode (running statistics), the same function as the equivariant MLP there.
#[derive(Module, Debug)]
pub struct DenseMlp {
    /// First layer.
    pub l1: Linear,
    /// Per-channel normalisation (γ, β and the running statistics repeated over each
    /// field's channels).
    pub norm: FieldBatchNorm,
    /// Last layer.
    pub l2: Linear,
}

impl SymMlp {
    /// The same MLP with plain dense weights, for inference.
    pub fn export(&self) -> DenseMlp {
        DenseMlp {
            l1: self.l1.export(),
            norm: self.norm.export(),
            l2: self.l2.export(),
        }
    }
}

impl EdgeMlp for DenseMlp {
    fn first(&self) -> Affine {
        (self.l1.weight.val(), self.l1.bias.as_ref().map(|b| b.val()))
    }

    fn middle(&self, pre: Tensor<2>, step: usize) -> Tensor<2> {
        elu(self.norm.forward(pre, step), 1.0)
    }

    fn last(&self) -> Affine {
        (self.l2.weight.val(), self.l2.bias.as_ref().map(|b| b.val()))
    }

    fn middle_edges(&self, b: &GraphBatch, u: Tensor<2>, v: Tensor<2>, step: usize) -> Tensor<2> {
        elu_edges(&self.norm, b, u, v, step, false)
    }

    fn middle_summed(&self, b: &GraphBatch, u: Tensor<2>, v: Tensor<2>, step: usize) -> Tensor<2> {
        elu_edges(&self.norm, b, u, v, step, true)
    }

    fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm> {
        vec![&mut self.norm]
    }
}

/// `ELU(norm(u_i + v_j))` per edge of the batch, or summed per node: the fused kernel of
/// both MLPs' middle.
fn elu_edges(
    norm: &FieldBatchNorm,
    batch: &GraphBatch,
    u: Tensor<2>,
    v: Tensor<2>,
    step: usize,
    summed: bool,
) -> Tensor<2> {
    let input = NormInput::Edges { u, v, batch };
    let sum_into = summed.then_some(batch);
    norm.normalisation(step)
        .apply(input, Activation::Elu, sum_into)
}

/// The number of regular fields replacing a plain width: `int(width / √|G|) + 1`.
pub fn regular_fields(width: usize, group: Group) -> usize {
    (width as f64 / (group.order() as f64).sqrt()) as usize + 1
}

/// An equivariant message-passing layer `in_type → out_type` with `hidden` regular fields in
/// ψ and φ and as messages.
///
/// # Errors
/// As [`SymMlp::new`].
pub fn sym_message_passing(
    in_type: &FieldType,
    out_type: &FieldType,
    hidden: usize,
    positions: PositionMode,
    aggregation: Aggregation,
    steps: usize,
    device: &Device,
) -> Result<MessagePassing<SymMlp>, SymmetryError> {
    let group = in_type.group();
    let pos = FieldType::repeated(&Representation::standard(group), positions.fields());
    let hidden = FieldType::repeated(&Representation::regular(group), hidden);
    let psi_in = pos.concat(in_type)?.concat(in_type)?;
    let psi = SymMlp::new(&psi_in, &hidden, &hidden, steps, device)?;
    let phi = SymMlp::new(&in_type.concat(&hidden)?, &hidden, out_type, steps, device)?;
    Ok(MessagePassing::from_mlps(
        psi,
        phi,
        in_type.dim(),
        positions,
        aggregation,
    ))
}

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
}

/// Whether Sym-MP-VIN's policy layer is equivariant.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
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
        let mp = |i: &FieldType, o: &FieldType, hidden, steps| {
            let (p, a) = (self.positions, self.aggregation);
            sym_message_passing(i, o, hidden, p, a, steps, device)
        };
        let plain = self.policy_kind() == PolicyKind::Plain;
        Ok(SymMpVin {
            embed: mp(&t.input, &t.latent, h, 1)?,
            reward: mp(&t.latent, &t.value, h, 1)?,
            q: mp(&t.value.concat(&t.value)?, &t.q, hq, self.k)?,
            plain_policy: plain.then(|| {
                MessagePassingConfig::new(t.q.dim(), t.action.dim(), h, self.positions)
                    .with_aggregation(self.aggregation)
                    .init(device)
            }),
            policy: if plain {
                None
            } else if t.action.group() == g {
                Some(mp(&t.q, &t.action, h, 1)?)
            } else {
                // A discrete head of a group larger than its 90° subgroup H: Q restricted to
                // H, and as many hidden channels as over G (|G|/|H| regular fields of H each).
                let exact = g.grid_subgroup();
                let q = FieldType::repeated(
                    &Representation::regular(g).restrict(&exact)?,
                    t.q.fields().len(),
                );
                let copies = g.order() / exact.sub().order();
                Some(mp(&q, &t.action, h * copies, 1)?)
            },
            k: self.k,
            group_order: g.order(),
        })
    }
}

/// The planner.
#[derive(Module, Debug)]
pub struct SymMpVin {
    embed: MessagePassing<SymMlp>,
    reward: MessagePassing<SymMlp>,
    q: MessagePassing<SymMlp>,
    /// The equivariant Π (absent with a plain policy; an absent module adds no name to the
    /// checkpoint, so its tensors keep the names they had before the plain option).
    policy: Option<MessagePassing<SymMlp>>,
    /// The plain Π of [`PolicyKind::Plain`].
    plain_policy: Option<MessagePassing>,
    k: usize,
    group_order: usize,
}

impl SymMpVin {
    /// Every batch norm of the planner.
    pub fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm> {
        let mut all =
            MessagePassing::batch_norms_of([&mut self.embed, &mut self.reward, &mut self.q]);
        if let Some(p) = &mut self.policy {
            all.extend(p.batch_norms_mut());
        }
        if let Some(p) = &mut self.plain_policy {
            all.extend(p.batch_norms_mut());
        }
        all
    }

    /// Plans on a batch with the fast message passing. `values` is the regular field `V`
    /// `[N, |G|]`, `q` the `n_q` regular fields of the last `Q`.
    pub fn forward(&self, batch: &GraphBatch) -> PlannerOutput {
        self.run(batch, false)
    }

    /// Plans with the per-edge reference message passing (the tests' oracle).
    pub fn forward_reference(&self, batch: &GraphBatch) -> PlannerOutput {
        self.run(batch, true)
    }

    /// Whether Π is the plain layer of [`PolicyKind::Plain`].
    pub fn plain_policy(&self) -> bool {
        self.plain_policy.is_some()
    }

    /// The whole planner with plain dense weights for inference: every equivariant linear
    /// layer assembled once into a [`Linear`], every field batch norm into a per-channel
    /// [`FieldBatchNorm`] (one channel per field) in evaluation mode. The same outputs as this planner in evaluation
    /// mode, without the per-call weight assembly; no symmetry library needed to run it.
    pub fn export(&self) -> DenseSymMpVin {
        let dense = |mp: &MessagePassing<SymMlp>| mp.map_mlps(SymMlp::export);
        DenseSymMpVin {
            embed: dense(&self.embed),
            reward: dense(&self.reward),
            q: dense(&self.q),
            policy: self.policy.as_ref().map(dense),
            plain_policy: self.plain_policy.clone(),
            k: self.k,
            group_order: self.group_order,
        }
    }

    fn run(&self, batch: &GraphBatch, reference: bool) -> PlannerOutput {
        let layers = [&self.embed, &self.reward, &self.q];
        let policy = (self.policy.as_ref(), self.plain_policy.as_ref());
        plan_pooled(layers, policy, self.k, self.group_order, batch, reference)
    }
}

/// The Sym-MP-VIN skeleton on its layers H, Rw, Qw and Π (equivariant or plain): value
/// iteration with `V` the max over `Q`'s copies, keeping the `order` group channels.
fn plan_pooled<M: EdgeMlp>(
    [embed, reward, q]: [&MessagePassing<M>; 3],
    (policy, plain_policy): (Option<&MessagePassing<M>>, Option<&MessagePassing>),
    k: usize,
    order: usize,
    batch: &GraphBatch,
    reference: bool,
) -> PlannerOutput {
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
    value_iteration_pooled(
        k,
        batch.features.clone(),
        |stage, step, x| match stage {
            Stage::Embed => apply(embed, batch, x, step, reference),
            Stage::Reward => apply(reward, batch, x, step, reference),
            Stage::Q => apply(q, batch, x, step, reference),
            Stage::Policy => match (policy, plain_policy) {
                (Some(p), _) => apply(p, batch, x, step, reference),
                (None, Some(p)) => apply(p, batch, x, step, reference),
                (None, None) => unreachable!("a Sym-MP-VIN is built with one policy layer"),
            },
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
    policy: Option<MessagePassing<DenseMlp>>,
    plain_policy: Option<MessagePassing>,
    k: usize,
    group_order: usize,
}

impl DenseSymMpVin {
    /// Plans on a batch (the fast message passing), as [`SymMpVin::forward`].
    pub fn forward(&self, batch: &GraphBatch) -> PlannerOutput {
        let layers = [&self.embed, &self.reward, &self.q];
        let policy = (self.policy.as_ref(), self.plain_policy.as_ref());
        plan_pooled(layers, policy, self.k, self.group_order, batch, false)
    }
}
