//! One message-passing layer (the paper's Sec. IV-A; `docs/planners.md`):
//!
//! ```text
//! m_ij = ψ(p_j − p_i, f_i, f_j)        (absolute variant: ψ(p_i, p_j, f_i, f_j))
//! f'_i = φ(f_i, Σ_j m_ij)
//! ψ, φ = Linear → BatchNorm → ReLU → Linear → BatchNorm → ReLU → Linear
//! ```
//!
//! The fast form computes exactly the same function with less per-edge work: ψ's first linear
//! layer splits into per-node projections of `f_i` and `f_j` (gathered per edge) plus a small
//! per-edge position term, and ψ's last linear layer commutes with the sum, so it is applied
//! once per node after aggregating (`Σ_j (h_ij W + b) = (Σ_j h_ij) W + deg_i b`; the same
//! for the mean; max aggregation keeps the last layer per edge, since max does not commute
//! with it). φ's first linear layer is split the same way, so `[f_i, m_i]` is never
//! concatenated; where the messages are wide (Sym-MP-VIN), ψ's last layer and φ's first can
//! be folded into one product ([`MessagePassing::folded_weights`]).
//! [`MessagePassing::forward_reference`] is the plain per-edge version, kept as the oracle.

use burn::config::Config;
use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::batch::{Aggregation, GraphBatch};
use crate::kernels::matmul::matmul;
use crate::kernels::norm_act::{Activation, EdgeRows, NormInput, ProjectedRows, edge_mlp_summed};
use crate::nn::batch_norm::FieldBatchNorm;
use crate::nn::init::linear;

/// Which positions the messages see.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PositionMode {
    /// Only `p_j − p_i`: translation invariant (the R² variants).
    Relative,
    /// `p_i` and `p_j` (the NoT / No-Sym variants).
    Absolute,
}

/// Configuration of a [`MessagePassing`] layer.
#[derive(Config, Debug)]
pub struct MessagePassingConfig {
    /// Input channels per node.
    pub d_input: usize,
    /// Output channels per node.
    pub d_output: usize,
    /// Hidden width of ψ and φ.
    pub hidden: usize,
    /// Relative or absolute positions.
    pub positions: PositionMode,
    /// How messages are combined at a node.
    #[config(default = "Aggregation::Sum")]
    pub aggregation: Aggregation,
    /// How many times the layer is applied in one forward pass (the value-iteration layer:
    /// `K`); each application keeps its own batch-norm running statistics.
    #[config(default = 1)]
    pub steps: usize,
    /// Training keeps nothing per edge for the backward (summed or mean messages): ψ's
    /// per-edge hidden rows and product are recomputed there — one more product per
    /// application (of three) for a training step's per-edge memory. The same function and
    /// gradients to the bit.
    #[config(default = false)]
    pub recompute_edges: bool,
}

/// Linear → BatchNorm → ReLU → Linear → BatchNorm → ReLU → Linear.
#[derive(Module, Debug)]
pub struct Mlp {
    l1: Linear,
    n1: FieldBatchNorm,
    l2: Linear,
    n2: FieldBatchNorm,
    l3: Linear,
    /// Whether training keeps nothing per edge (summed messages): the hidden rows and
    /// product are recomputed in the backward ([`MessagePassingConfig::recompute_edges`]).
    #[module(skip)]
    recompute_edges: bool,
}

/// `x W[rows]`: a product with a block of rows of a weight `[d_in, d_out]` (fast form only,
/// by the copy-free product of `kernels::matmul`).
fn rows_matmul(x: Tensor<2>, w: &Tensor<2>, rows: std::ops::Range<usize>) -> Tensor<2> {
    let d_out = w.dims()[1];
    matmul(x, w.clone().slice([rows, 0..d_out]))
}

impl Mlp {
    fn new(d_in: usize, hidden: usize, d_out: usize, steps: usize, device: &Device) -> Self {
        Self {
            l1: linear(d_in, hidden, device),
            n1: FieldBatchNorm::channels(hidden, steps, device),
            l2: linear(hidden, hidden, device),
            n2: FieldBatchNorm::channels(hidden, steps, device),
            l3: linear(hidden, d_out, device),
            recompute_edges: false,
        }
    }
}

/// A weight `[d_in, d_out]` and an optional bias `[d_out]`.
pub type Affine = (Tensor<2>, Option<Tensor<1>>);

/// A linear layer as the MLPs read it: its weight `[d_in, d_out]` and bias.
pub trait AffineLayer: Module + burn::module::ModuleDisplay + core::fmt::Debug {
    /// The weight and bias of `y = x W + b`.
    fn affine(&self) -> Affine;
}

impl AffineLayer for Linear {
    fn affine(&self) -> Affine {
        (self.weight.val(), self.bias.as_ref().map(|b| b.val()))
    }
}

/// The first and last affine layers of a [`MessagePassing`] layer's ψ and φ, as
/// [`MessagePassing::forward_with`] reads them.
#[derive(Clone, Debug)]
pub struct LayerWeights {
    psi: (Affine, Affine),
    phi: (Affine, Affine),
    /// ψ's last layer folded into φ's first on the messages
    /// ([`MessagePassing::folded_weights`]): `W_ψ V_m` and `b_ψ V_m`.
    folded: Option<Affine>,
}

/// `x W + b`.
pub fn apply_affine(x: Tensor<2>, (w, b): &Affine) -> Tensor<2> {
    add_bias(x.matmul(w.clone()), b)
}

/// `x W + b` by the copy-free product of `kernels::matmul`: the fast form's products (the per-edge reference
/// keeps burn's matmul, so the tests comparing the two also check the product).
fn fast_affine(x: Tensor<2>, (w, b): &Affine) -> Tensor<2> {
    add_bias(matmul(x, w.clone()), b)
}

/// `y + b`, the bias broadcast over the rows.
pub(crate) fn add_bias(y: Tensor<2>, b: &Option<Tensor<1>>) -> Tensor<2> {
    match b {
        Some(b) => y + b.clone().unsqueeze_dim(0),
        None => y,
    }
}

/// The MLPs ψ and φ of a [`MessagePassing`] layer as the fast form needs them: a first
/// affine layer, a nonlinear middle, and a last affine layer, `last(middle(first(x)))`.
/// The plain [`Mlp`] and the equivariant [`crate::nn::SymMlp`] implement it, so both
/// planners run the same fast message passing.
pub trait EdgeMlp: Module + core::fmt::Debug {
    /// The first layer's weight `[d_in, hidden]` and bias.
    fn first(&self) -> Affine;
    /// From the first layer's output to the input of the last layer, in the `step`-th
    /// application of the layer in a forward pass (batch norms keep running statistics per
    /// application).
    fn middle(&self, pre: Tensor<2>, step: usize) -> Tensor<2>;
    /// The last layer's weight `[hidden, d_out]` and bias.
    fn last(&self) -> Affine;
    /// Its batch norms (for [`crate::nn::recalibrate_batch_norm`]).
    fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm>;

    /// The MLP on rows, as the `step`-th application.
    ///
    /// # Shapes
    /// - x: `[rows, d_in]`
    /// - returns: `[rows, d_out]`
    fn forward(&self, x: Tensor<2>, step: usize) -> Tensor<2> {
        apply_affine(
            self.middle(apply_affine(x, &self.first()), step),
            &self.last(),
        )
    }

    /// `last(middle(pre))` on node rows, as the fast form's φ computes it (`last` assembled
    /// beforehand). The planners' MLPs override this with the fused kernels of
    /// `kernels::norm_act`, which recompute their normalised activations in the backward
    /// instead of keeping them; the per-edge reference keeps [`EdgeMlp::forward`].
    fn middle_last(&self, pre: Tensor<2>, step: usize, last: &Affine) -> Tensor<2> {
        fast_affine(self.middle(pre, step), last)
    }

    /// `middle(u_i + v_j)` for every edge `j → i` of the batch: `[num_edges, hidden]`.
    /// The planners' MLPs override this with the fused kernel of `kernels::norm_act`.
    fn middle_edges(
        &self,
        batch: &GraphBatch,
        u: Tensor<2>,
        v: Tensor<2>,
        step: usize,
    ) -> Tensor<2> {
        let pre = u.select(0, batch.dst.clone()) + v.select(0, batch.src.clone());
        self.middle(pre, step)
    }

    /// [`EdgeMlp::middle_summed`] with `u = xu · w + bias` and `v = xv · w` formed from
    /// narrow node rows; the equivariant MLP overrides this so that training recomputes `u`
    /// and `v` in the backward instead of keeping them (`kernels::norm_act::projected_summed`).
    fn middle_summed_projected(&self, rows: ProjectedRows<'_>, step: usize) -> Tensor<2> {
        let EdgeRows { u, v, batch } = rows.into_edge_rows();
        self.middle_summed(batch, u, v, step)
    }

    /// `Σ_{j → i} middle(u_i + v_j)` per node: `[num_nodes, hidden]`.
    fn middle_summed(
        &self,
        batch: &GraphBatch,
        u: Tensor<2>,
        v: Tensor<2>,
        step: usize,
    ) -> Tensor<2> {
        batch.scatter_sum(self.middle_edges(batch, u, v, step))
    }
}

impl EdgeMlp for Mlp {
    fn first(&self) -> Affine {
        self.l1.affine()
    }

    fn middle(&self, pre: Tensor<2>, step: usize) -> Tensor<2> {
        let h = relu(self.n1.forward(pre, step));
        relu(self.n2.forward(self.l2.forward(h), step))
    }

    fn last(&self) -> Affine {
        self.l3.affine()
    }

    fn middle_edges(&self, b: &GraphBatch, u: Tensor<2>, v: Tensor<2>, step: usize) -> Tensor<2> {
        self.fused_middle(b, u, v, step, false)
    }

    fn middle_summed(&self, b: &GraphBatch, u: Tensor<2>, v: Tensor<2>, step: usize) -> Tensor<2> {
        self.fused_middle(b, u, v, step, true)
    }

    fn middle_last(&self, pre: Tensor<2>, step: usize, (w, b): &Affine) -> Tensor<2> {
        let relu = Activation::Relu;
        let input = NormInput::Dense { x: pre, bias: None };
        let x = self
            .n1
            .norm_act_matmul(step, input, relu, self.l2.weight.val());
        let bias = self.l2.bias.as_ref().map(|b| b.val());
        let input = NormInput::Dense { x, bias };
        add_bias(self.n2.norm_act_matmul(step, input, relu, w.clone()), b)
    }

    fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm> {
        vec![&mut self.n1, &mut self.n2]
    }
}

impl Mlp {
    /// [`EdgeMlp::middle`] on `u_i + v_j` per edge, optionally summed per node: two fused
    /// normalise-and-ReLU kernels around the hidden layer's product (copy-free; its
    /// bias goes into the second kernel's input). The first kernel's per-edge output is
    /// recomputed in the backward rather than kept (`norm_act_matmul`), so a training step
    /// keeps one `[edges, hidden]` tensor per application, the product's output.
    fn fused_middle(
        &self,
        batch: &GraphBatch,
        u: Tensor<2>,
        v: Tensor<2>,
        step: usize,
        summed: bool,
    ) -> Tensor<2> {
        let relu = Activation::Relu;
        let bias = self.l2.bias.as_ref().map(|b| b.val());
        // Training with `recompute_edges`, or evaluation (where the kernel tiles the edges).
        let device = u.device();
        if summed && (self.recompute_edges || !device.is_autodiff()) {
            let (first, second) = (
                self.n1.kernel_params(step, &device),
                self.n2.kernel_params(step, &device),
            );
            let edges = EdgeRows { u, v, batch };
            let w = self.l2.weight.val();
            let (y, [s1, s2]) = edge_mlp_summed(edges, &first, w, bias, &second, relu);
            self.n1.record_batch_stats(step, s1);
            self.n2.record_batch_stats(step, s2);
            return y;
        }
        let input = NormInput::Edges { u, v, batch };
        let x = self
            .n1
            .norm_act_matmul(step, input, relu, self.l2.weight.val());
        let sum_into = summed.then_some(batch);
        self.n2
            .norm_act(step, NormInput::Dense { x, bias }, relu, sum_into)
    }
}

/// A message-passing layer with MLPs ψ (messages) and φ (update).
#[derive(Module, Debug)]
pub struct MessagePassing<M: EdgeMlp = Mlp> {
    psi: M,
    phi: M,
    d_input: usize,
    absolute: bool,
    #[module(skip)]
    aggregation: Aggregation,
    /// Whether training recomputes ψ's first-layer rows `u`, `v` in the backward
    /// ([`MessagePassing::with_recomputed_projections`]).
    #[module(skip)]
    recompute_projections: bool,
    /// Whether the forward folds ψ's last layer into φ's first where that is cheaper
    /// ([`MessagePassing::with_folded_messages`]).
    #[module(skip)]
    fold_messages: bool,
}

impl MessagePassingConfig {
    /// Builds the layer (Xavier-uniform weights, biases 0.01; `docs/planners.md`).
    pub fn init(&self, device: &Device) -> MessagePassing {
        let pos = 2 * self.positions.fields();
        let steps = self.steps;
        let mut psi = Mlp::new(
            pos + 2 * self.d_input,
            self.hidden,
            self.d_input,
            steps,
            device,
        );
        psi.recompute_edges = self.recompute_edges;
        MessagePassing::from_mlps(
            psi,
            Mlp::new(2 * self.d_input, self.hidden, self.d_output, steps, device),
            self.d_input,
            self.positions,
            self.aggregation,
        )
    }
}

impl PositionMode {
    /// How many 2-d position vectors each message sees: `p_j − p_i`, or `p_i` and `p_j`.
    pub fn fields(self) -> usize {
        match self {
            Self::Relative => 1,
            Self::Absolute => 2,
        }
    }
}

impl<M: EdgeMlp> MessagePassing<M> {
    /// The batch norms of ψ and φ.
    pub fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm> {
        let mut all = self.psi.batch_norms_mut();
        all.extend(self.phi.batch_norms_mut());
        all
    }

    /// The batch norms of several layers (a planner's H, Rw, Qw and Π).
    pub fn batch_norms_of<const L: usize>(layers: [&mut Self; L]) -> Vec<&mut FieldBatchNorm> {
        layers.into_iter().flat_map(Self::batch_norms_mut).collect()
    }

    /// A layer from its MLPs: ψ on `[positions, f_i, f_j]` (positions first, as
    /// [`PositionMode::fields`] says), φ on `[f_i, m_i]`; `d_input` is the width of `f`.
    pub fn from_mlps(
        psi: M,
        phi: M,
        d_input: usize,
        positions: PositionMode,
        aggregation: Aggregation,
    ) -> Self {
        Self {
            psi,
            phi,
            d_input,
            absolute: positions == PositionMode::Absolute,
            aggregation,
            recompute_projections: false,
            fold_messages: false,
        }
    }

    /// The same layer, training with ψ's first-layer rows `u` and `v` (one per node, of the
    /// hidden width) recomputed in the backward from the node features and positions instead
    /// of kept (summed or mean messages; the equivariant MLP): less memory for two more
    /// products of the input width per application. The same function to float32 round-off.
    pub fn with_recomputed_projections(self, on: bool) -> Self {
        Self {
            recompute_projections: on,
            ..self
        }
    }

    /// The same layer, folding ψ's last layer into φ's first
    /// ([`MessagePassing::folded_weights`]) in every forward pass where
    /// [`MessagePassing::fold_pays`]: the same function to float32 round-off, fewer products
    /// and no messages tensor.
    pub fn with_folded_messages(self, on: bool) -> Self {
        Self {
            fold_messages: on,
            ..self
        }
    }

    /// The weights a forward pass of `applications` applications on `nodes` node rows uses:
    /// folded ([`MessagePassing::with_folded_messages`]) where that is cheaper, else
    /// [`MessagePassing::weights`].
    pub fn weights_for(&self, nodes: usize, applications: usize) -> LayerWeights {
        let weights = self.weights();
        if self.fold_messages && self.pays(&weights, nodes, applications) {
            self.fold(weights)
        } else {
            weights
        }
    }

    /// Whether training recomputes ψ's first-layer rows
    /// ([`MessagePassing::with_recomputed_projections`]).
    pub fn recompute_projections(&self) -> bool {
        self.recompute_projections
    }

    /// The same layer with ψ and φ replaced by `f(ψ)` and `f(φ)` (e.g. exported to dense
    /// weights).
    pub fn map_mlps<N: EdgeMlp>(&self, f: impl Fn(&M) -> N) -> MessagePassing<N> {
        MessagePassing {
            psi: f(&self.psi),
            phi: f(&self.phi),
            d_input: self.d_input,
            absolute: self.absolute,
            aggregation: self.aggregation,
            recompute_projections: self.recompute_projections,
            fold_messages: self.fold_messages,
        }
    }

    /// The affine layers the fast form reads, assembled from their parameters (for the
    /// equivariant MLPs, from basis coefficients).
    pub fn weights(&self) -> LayerWeights {
        LayerWeights {
            psi: (self.psi.first(), self.psi.last()),
            phi: (self.phi.first(), self.phi.last()),
            folded: None,
        }
    }

    /// [`MessagePassing::weights`] with ψ's last layer folded into φ's first (summed or
    /// mean messages; max keeps them apart). The messages `m_i = s_i W_ψ + deg_i b_ψ` (`s_i`
    /// the sum of ψ's hidden rows) only ever meet φ's first layer on its message rows `V_m`,
    /// so `m_i V_m = s_i (W_ψ V_m) + deg_i (b_ψ V_m)`: the fold costs one product of the
    /// weights per forward pass and saves, in every application, a product of the node rows
    /// (two more in the backward) and the messages tensor a training step would keep. The
    /// same function to float32 round-off. [`MessagePassing::fold_pays`] says when it is
    /// cheaper.
    pub fn folded_weights(&self) -> LayerWeights {
        self.fold(self.weights())
    }

    /// `weights` with ψ's last layer folded into φ's first ([`MessagePassing::folded_weights`]).
    fn fold(&self, mut weights: LayerWeights) -> LayerWeights {
        if self.aggregation != Aggregation::Max {
            let (w_last, b_last) = weights.psi.1.clone();
            let (v, _) = &weights.phi.0;
            let v_m = v.clone().slice([self.d_input..v.dims()[0], 0..v.dims()[1]]);
            let b = b_last.map(|b| matmul(b.unsqueeze_dim(0), v_m.clone()).squeeze_dim(0));
            weights.folded = Some((matmul(w_last, v_m), b));
        }
        weights
    }

    /// Whether [`MessagePassing::folded_weights`] costs fewer multiply-adds than the plain
    /// weights for `applications` forward applications on `nodes` node rows: the fold's one
    /// product `h_ψ · d_m · h_φ` against, per application, `nodes · d_m · (h_ψ + h_φ)`
    /// unfolded and `nodes · h_ψ · h_φ` folded (`h` the hidden widths, `d_m` the messages').
    pub fn fold_pays(&self, nodes: usize, applications: usize) -> bool {
        self.pays(&self.weights(), nodes, applications)
    }

    /// [`MessagePassing::fold_pays`] on weights already assembled (their sizes only).
    fn pays(&self, weights: &LayerWeights, nodes: usize, applications: usize) -> bool {
        if self.aggregation == Aggregation::Max {
            return false;
        }
        let [h_psi, d_m] = weights.psi.1.0.dims();
        let h_phi = weights.phi.0.0.dims()[1];
        let unfolded = nodes * d_m * (h_psi + h_phi);
        let folded = nodes * h_psi * h_phi;
        applications * unfolded.saturating_sub(folded) > h_psi * d_m * h_phi
    }

    /// The fast exact form, as the layer's `step`-th application in a forward pass (which
    /// running statistics its batch norms use and update; 0 for a layer applied once).
    ///
    /// # Shapes
    /// - features: `[num_nodes, d_input]`
    /// - returns: `[num_nodes, d_output]`
    pub fn forward(&self, batch: &GraphBatch, features: Tensor<2>, step: usize) -> Tensor<2> {
        let weights = self.weights_for(features.dims()[0], 1);
        self.forward_with(batch, features, step, &weights)
    }

    /// [`MessagePassing::forward`] with the weights assembled beforehand by
    /// [`MessagePassing::weights`]: a layer applied K times in a forward pass assembles them
    /// once, and the gradient reaches their parameters through one assembly.
    ///
    /// # Shapes
    /// As [`MessagePassing::forward`].
    pub fn forward_with(
        &self,
        batch: &GraphBatch,
        features: Tensor<2>,
        step: usize,
        weights: &LayerWeights,
    ) -> Tensor<2> {
        let (w, b1) = weights.psi.0.clone(); // rows: positions, f_i, f_j
        let d = self.d_input;
        let pos = w.dims()[0] - 2 * d;
        if self.recompute_projections && self.aggregation != Aggregation::Max {
            let rows = self.projected_rows(batch, features.clone(), w, b1);
            let summed = self.psi.middle_summed_projected(rows, step);
            return self.update_summed(batch, features, summed, step, weights);
        }
        // ψ's first layer is linear in [positions, f_i, f_j], and so is its position input
        // (p_j − p_i, or p_i and p_j): everything folds into one projection per destination
        // node (f_i, p_i, bias) and one per source node (f_j, p_j), gathered and added per edge.
        // In the relative form u takes −q by a subtraction (the same bits as adding −q, one
        // pass over the rows fewer).
        let p = batch.positions.clone();
        let (mut u, p_src) = if self.absolute {
            let u = rows_matmul(features.clone(), &w, pos..pos + d);
            (
                u + rows_matmul(p.clone(), &w, 0..2),
                rows_matmul(p, &w, 2..4),
            )
        } else {
            let q = rows_matmul(p, &w, 0..pos);
            (
                rows_matmul(features.clone(), &w, pos..pos + d) - q.clone(),
                q,
            )
        };
        if let Some(b) = b1 {
            u = u + b.unsqueeze_dim(0);
        }
        let v = rows_matmul(features.clone(), &w, pos + d..pos + 2 * d) + p_src;
        match self.aggregation {
            Aggregation::Max => {
                let (w_last, b_last) = weights.psi.1.clone();
                let h = self.psi.middle_edges(batch, u, v, step); // [E, hidden]
                let messages = batch.segment_max(fast_affine(h, &(w_last, b_last)));
                self.update(features, messages, step, weights)
            }
            Aggregation::Sum | Aggregation::Mean => {
                let summed = self.psi.middle_summed(batch, u, v, step);
                self.update_summed(batch, features, summed, step, weights)
            }
        }
    }

    /// ψ's first layer as narrow rows times its whole weight: `u = xu · w + b` and
    /// `v = xv · w`, with `xu`, `xv` the positions (negated for `u` in the relative form),
    /// the features and zeros, laid out as the weight's rows `[positions, f_i, f_j]`.
    fn projected_rows<'a>(
        &self,
        batch: &'a GraphBatch,
        features: Tensor<2>,
        w: Tensor<2>,
        bias: Option<Tensor<1>>,
    ) -> ProjectedRows<'a> {
        let [n, d] = features.dims();
        let device = features.device();
        let zeros = |width: usize| Tensor::<2>::zeros([n, width], &device);
        let p = batch.positions.clone();
        let (xu, xv) = if self.absolute {
            (
                vec![p.clone(), zeros(2), features.clone(), zeros(d)],
                vec![zeros(2), p, zeros(d), features],
            )
        } else {
            (
                vec![p.clone().neg(), features.clone(), zeros(d)],
                vec![p, zeros(d), features],
            )
        };
        ProjectedRows {
            xu: Tensor::cat(xu, 1),
            xv: Tensor::cat(xv, 1),
            w,
            bias,
            batch,
        }
    }

    /// φ after ψ's hidden rows summed per node (`summed`): ψ's last layer then φ, or with
    /// [`MessagePassing::folded_weights`] both at once.
    fn update_summed(
        &self,
        batch: &GraphBatch,
        features: Tensor<2>,
        summed: Tensor<2>,
        step: usize,
        weights: &LayerWeights,
    ) -> Tensor<2> {
        let mean = self.aggregation == Aggregation::Mean;
        let Some((w_folded, b_folded)) = &weights.folded else {
            // ψ's last layer after the sum (or mean): `Σ_j (h_ij W + b) = s_i W + deg_i b`.
            let (w_last, b_last) = weights.psi.1.clone();
            let mut m = matmul(summed, w_last);
            if let Some(bias) = b_last {
                m = m + matmul(batch.degree.clone(), bias.unsqueeze_dim(0));
            }
            if mean {
                m = m / batch.degree.clone();
            }
            return self.update(features, m, step, weights);
        };
        let d = self.d_input;
        let (v, b1) = weights.phi.0.clone();
        let summed = if mean {
            summed / batch.degree.clone()
        } else {
            summed
        };
        let mut pre = rows_matmul(features, &v, 0..d) + matmul(summed, w_folded.clone());
        if let Some(b) = b_folded {
            let b = b.clone().unsqueeze_dim(0);
            pre = pre
                + if mean {
                    b
                } else {
                    matmul(batch.degree.clone(), b)
                };
        }
        if let Some(b) = b1 {
            pre = pre + b.unsqueeze_dim(0);
        }
        self.phi.middle_last(pre, step, &weights.phi.1)
    }

    /// φ on `[f_i, m_i]`.
    fn update(
        &self,
        features: Tensor<2>,
        messages: Tensor<2>,
        step: usize,
        weights: &LayerWeights,
    ) -> Tensor<2> {
        let d = self.d_input;
        // φ's first layer on [f_i, m_i] without the concatenation.
        let (v, b1) = weights.phi.0.clone();
        let rows = v.dims()[0];
        let pre = rows_matmul(features, &v, 0..d) + rows_matmul(messages, &v, d..rows);
        let pre = match b1 {
            Some(b) => pre + b.unsqueeze_dim(0),
            None => pre,
        };
        self.phi.middle_last(pre, step, &weights.phi.1)
    }

    /// The plain per-edge form: the oracle for [`MessagePassing::forward`].
    ///
    /// # Shapes
    /// As [`MessagePassing::forward`].
    pub fn forward_reference(
        &self,
        batch: &GraphBatch,
        features: Tensor<2>,
        step: usize,
    ) -> Tensor<2> {
        let f_i = features.clone().select(0, batch.dst.clone());
        let f_j = features.clone().select(0, batch.src.clone());
        let input = Tensor::cat(vec![self.edge_positions(batch), f_i, f_j], 1);
        let m = self.psi.forward(input, step); // [E, d_input]
        let aggregated = batch.aggregate(m, self.aggregation);
        self.phi
            .forward(Tensor::cat(vec![features, aggregated], 1), step)
    }

    /// `[p_j − p_i]` or `[p_i, p_j]` per edge (`i` = destination, `j` = source).
    fn edge_positions(&self, batch: &GraphBatch) -> Tensor<2> {
        let p_i = batch.positions.clone().select(0, batch.dst.clone());
        let p_j = batch.positions.clone().select(0, batch.src.clone());
        if self.absolute {
            Tensor::cat(vec![p_i, p_j], 1)
        } else {
            p_j - p_i
        }
    }
}
