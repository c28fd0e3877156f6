//! Equivariant layers on burn (SPEC §2.2, §5.3), built from the symmetry crate's cached
//! bases of `Hom_G(ρ_in, ρ_out)`.
//!
//! * [`EquivariantLinear`]: a linear map between two [`FieldType`]s that commutes with the
//!   group, `W ρ_in(g) = ρ_out(g) W`. The learned scalars are basis coefficients; the dense
//!   weight is assembled from them once per forward call, differentiably. Regular → regular
//!   blocks are group convolutions `W[g, h] = w(g⁻¹h)`, assembled by one gather from the
//!   parameter vector; other blocks by one small product of coefficients and basis.
//! * [`FieldBatchNorm`]: batch normalisation per field (mean and variance over the batch and
//!   the field's channels, one scale and one shift per field), for permutation fields.
//! * [`max_over_copies`]: group pooling over field copies, keeping the group channels.
//! * `export`: the same layers as plain burn [`Linear`]s and per-channel batch norms for inference.
//! * [`Lift`]: camera-array features to regular fields, equivariant under `C_K ≤ G` only.
//!
//! Pointwise nonlinearities (ELU, ReLU) commute with permutation representations only, so
//! [`FieldBatchNorm`] — which every hidden layer goes through before its nonlinearity —
//! refuses any other field type.

use std::sync::Arc;

use burn::module::{Flag, Module, Param, RunningState};
use burn::nn::Linear;
use burn::tensor::{Device, Distribution, Int, Tensor, TensorData};
use e2plan_symmetry::{Embedding, FieldType, Group, Representation, SymmetryError, hom_basis};

use crate::fused::{Normalisation, statistics_row, update_running};
use crate::message_passing::BIAS_INIT;

/// Consecutive fields of one representation.
#[derive(Clone, Debug)]
struct Run {
    rep: Representation,
    count: usize,
}

impl Run {
    fn channels(&self) -> usize {
        self.count * self.rep.dim()
    }
}

fn runs(t: &FieldType) -> Vec<Run> {
    let mut out: Vec<Run> = Vec::new();
    for f in t.fields() {
        match out.last_mut() {
            Some(r) if &r.rep == f => r.count += 1,
            _ => out.push(Run {
                rep: f.clone(),
                count: 1,
            }),
        }
    }
    out
}

/// How one (output run, input run) block of the weight is assembled.
#[derive(Clone, Debug)]
enum BlockKind {
    /// Regular → regular: `W[g, h] = w[index(g⁻¹h)]`, indices `[|G|²]`.
    Convolution { indices: Vec<i64> },
    /// `Σ_k c_k B_k` with the orthonormal basis `[b, d_out·d_in]` (row-major `B_k[a, c]`).
    Basis { basis: Vec<f32>, len: usize },
}

#[derive(Clone, Debug)]
struct Block {
    out_run: usize,
    in_run: usize,
    kind: BlockKind,
}

/// The fixed structure of an [`EquivariantLinear`]: which blocks exist and their bases.
#[derive(Clone, Debug)]
pub struct LinearLayout {
    in_type: FieldType,
    out_type: FieldType,
    in_runs: Vec<Run>,
    out_runs: Vec<Run>,
    blocks: Vec<Block>,
}

/// A `G`-equivariant linear layer between two field types.
#[derive(Module, Debug)]
pub struct EquivariantLinear {
    /// One coefficient tensor `[n_out, n_in, basis]` per non-empty block (for a group
    /// convolution, `basis = |G|` raw kernel entries).
    pub weights: Vec<Param<Tensor<3>>>,
    /// One scalar per invariant direction of each output field.
    pub bias: Option<EquivariantBias>,
    #[module(skip)]
    layout: Arc<LinearLayout>,
}

/// Where an equivariant layer cannot be built.
fn no_map(in_type: &FieldType, out_type: &FieldType) -> SymmetryError {
    SymmetryError::InvalidRepresentation(format!(
        "no non-zero equivariant linear map from {} to {}",
        describe(in_type),
        describe(out_type)
    ))
}

/// `2×trivial + 1×standard`-style summary of a field type.
pub fn describe(t: &FieldType) -> String {
    let parts: Vec<String> = runs(t)
        .iter()
        .map(|r| format!("{}×{}", r.count, r.rep.name()))
        .collect();
    format!("[{}] of {}", parts.join(" + "), t.group())
}

impl EquivariantLinear {
    /// A layer from `in_type` to `out_type` with the fan-in normalised initialisation of
    /// SPEC §6: every coefficient is uniform with variance `1 / E`, where `E` sums
    /// `n_in · dim Hom(ρ_in, ρ_out) / d_out` over the blocks feeding an output field, so each
    /// output channel has unit variance for unit-variance independent inputs. Biases start at
    /// the projection of `0.01 · 1` onto the invariant directions (0.01 on every channel of a
    /// trivial or regular field, as the plain layers).
    ///
    /// # Errors
    /// [`SymmetryError::GroupMismatch`] for types of different groups;
    /// [`SymmetryError::InvalidRepresentation`] when no non-zero equivariant map exists.
    pub fn new(
        in_type: &FieldType,
        out_type: &FieldType,
        device: &Device,
    ) -> Result<Self, SymmetryError> {
        if in_type.group() != out_type.group() {
            return Err(SymmetryError::GroupMismatch {
                expected: in_type.group(),
                found: out_type.group(),
            });
        }
        let group = in_type.group();
        let regular = Representation::regular(group);
        let convolution_indices: Vec<i64> = e2plan_symmetry::regular_convolution_indices(group)
            .into_iter()
            .map(|k| k as i64)
            .collect();
        let (in_runs, out_runs) = (runs(in_type), runs(out_type));
        let mut blocks = Vec::new();
        let mut weights = Vec::new();
        for (o, out) in out_runs.iter().enumerate() {
            let d_out = out.rep.dim();
            let mut fan_in = 0.0;
            let mut pending = Vec::new();
            for (i, inp) in in_runs.iter().enumerate() {
                let basis = hom_basis(&inp.rep, &out.rep)?;
                if basis.is_empty() {
                    continue;
                }
                fan_in += (inp.count * basis.len()) as f64 / d_out as f64;
                let kind = if inp.rep == regular && out.rep == regular {
                    BlockKind::Convolution {
                        indices: convolution_indices.clone(),
                    }
                } else {
                    let basis_flat = basis
                        .iter()
                        .flat_map(|b| {
                            // nalgebra is column-major: write B[a, c] row by row.
                            (0..b.nrows())
                                .flat_map(move |a| (0..b.ncols()).map(move |c| b[(a, c)] as f32))
                        })
                        .collect();
                    BlockKind::Basis {
                        basis: basis_flat,
                        len: basis.len(),
                    }
                };
                let len = match &kind {
                    BlockKind::Convolution { .. } => group.order(),
                    BlockKind::Basis { len, .. } => *len,
                };
                pending.push((i, kind, [out.count, inp.count, len]));
            }
            let variance = 1.0 / fan_in.max(f64::MIN_POSITIVE);
            for (i, kind, shape) in pending {
                // A group convolution stores raw entries `W = Σ_k w_k P_k` with permutation
                // matrices of norm √|G|: the orthonormal coefficient is `w_k √|G|`.
                let var = match kind {
                    BlockKind::Convolution { .. } => variance / group.order() as f64,
                    BlockKind::Basis { .. } => variance,
                };
                let a = (3.0 * var).sqrt();
                weights.push(Param::from_tensor(Tensor::random(
                    shape,
                    Distribution::Uniform(-a, a),
                    device,
                )));
                blocks.push(Block {
                    out_run: o,
                    in_run: i,
                    kind,
                });
            }
        }
        if weights.is_empty() {
            return Err(no_map(in_type, out_type));
        }
        Ok(Self {
            weights,
            bias: EquivariantBias::new(&out_runs, device)?,
            layout: Arc::new(LinearLayout {
                in_type: in_type.clone(),
                out_type: out_type.clone(),
                in_runs,
                out_runs,
                blocks,
            }),
        })
    }

    /// The input field type.
    pub fn in_type(&self) -> &FieldType {
        &self.layout.in_type
    }

    /// The output field type.
    pub fn out_type(&self) -> &FieldType {
        &self.layout.out_type
    }

    fn device(&self) -> Device {
        self.weights[0].val().device()
    }

    /// The dense weight `[d_in, d_out]` (burn's layout: `y = x W + b`).
    pub fn weight(&self) -> Tensor<2> {
        let layout = &self.layout;
        let device = self.device();
        let mut columns = Vec::with_capacity(layout.out_runs.len());
        for (o, out) in layout.out_runs.iter().enumerate() {
            let mut rows = Vec::with_capacity(layout.in_runs.len());
            for (i, inp) in layout.in_runs.iter().enumerate() {
                let found = layout
                    .blocks
                    .iter()
                    .position(|b| b.out_run == o && b.in_run == i);
                rows.push(match found {
                    Some(k) => self.block(k, out, inp, &device),
                    None => Tensor::zeros([inp.channels(), out.channels()], &device),
                });
            }
            columns.push(cat_or_single(rows, 0));
        }
        cat_or_single(columns, 1)
    }

    /// Block `k` as `[n_in·d_in, n_out·d_out]`.
    fn block(&self, k: usize, out: &Run, inp: &Run, device: &Device) -> Tensor<2> {
        let c = self.weights[k].val(); // [n_o, n_i, len]
        let (n_o, n_i) = (out.count, inp.count);
        let (d_o, d_i) = (out.rep.dim(), inp.rep.dim());
        let entries = match &self.layout.blocks[k].kind {
            BlockKind::Convolution { indices } => {
                let idx: Tensor<1, Int> =
                    Tensor::from_data(TensorData::new(indices.clone(), [indices.len()]), device);
                c.reshape([n_o * n_i, d_o]).select(1, idx)
            }
            BlockKind::Basis { basis, len } => {
                let b: Tensor<2> =
                    Tensor::from_data(TensorData::new(basis.clone(), [*len, d_o * d_i]), device);
                c.reshape([n_o * n_i, *len]).matmul(b)
            }
        };
        // [n_o·n_i, d_o·d_i] = W[(o, a), (i, c)] → [(i, c), (o, a)]
        entries
            .reshape([n_o, n_i, d_o, d_i])
            .permute([1, 3, 0, 2])
            .reshape([n_i * d_i, n_o * d_o])
    }

    /// The bias `[d_out]`: one learned scalar per invariant direction of each output field.
    pub fn bias(&self) -> Option<Tensor<1>> {
        self.bias.as_ref().map(|b| b.value(&self.device()))
    }

    /// `[rows, d_in] → [rows, d_out]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let y = x.matmul(self.weight());
        match self.bias() {
            Some(b) => y + b.unsqueeze_dim(0),
            None => y,
        }
    }

    /// The same map as a plain [`Linear`] (detached weights), for inference.
    pub fn export(&self) -> Linear {
        Linear {
            weight: Param::from_tensor(self.weight().detach()),
            bias: self.bias().map(|b| Param::from_tensor(b.detach())),
        }
    }
}

fn cat_or_single<const D: usize>(mut parts: Vec<Tensor<D>>, dim: usize) -> Tensor<D> {
    if parts.len() == 1 {
        parts.pop().expect("one part")
    } else {
        Tensor::cat(parts, dim)
    }
}

/// Batch normalisation per field of `n` copies of one permutation representation (SPEC §5.3):
/// the mean and the (biased) variance are taken over the batch and the field's channels —
/// both invariant, since the group only permutes those channels — with one scale and one
/// shift per field. With one channel per field ([`FieldBatchNorm::channels`]) it is a plain
/// batch norm over rows, the plain MP-VIN's.
///
/// **Running statistics per step.** A layer applied `steps` times in one forward pass (the
/// value-iteration layer, `K` times) keeps one set of running statistics per application, as
/// recurrent batch normalisation does (Cooijmans et al., 2017): training normalises each
/// application by its own batch statistics, whose distribution changes with the iteration
/// (`V` starts at zero and grows), so one shared running average — dominated by the last
/// iterations — would normalise the early ones wrongly in evaluation mode. (Measured: a
/// planner scoring 50 % with batch statistics scored 7 % with one shared average.) The
/// training-mode function is unchanged; momentum 0.1, ε 1e-5 as burn's [`burn::nn::BatchNorm`].
#[derive(Module, Debug)]
pub struct FieldBatchNorm {
    /// Scale per field `[n]`.
    pub gamma: Param<Tensor<1>>,
    /// Shift per field `[n]`.
    pub beta: Param<Tensor<1>>,
    /// Training (batch statistics) or evaluation (running statistics).
    pub training: Param<Flag>,
    /// Running mean per application and field `[steps, n]`.
    pub running_mean: RunningState<Tensor<2>>,
    /// Running variance per application and field `[steps, n]`.
    pub running_var: RunningState<Tensor<2>>,
    /// Channels per field.
    pub field_dim: usize,
    /// Weight of the newest batch in the running statistics.
    pub momentum: f64,
    /// Added to the variance.
    pub epsilon: f64,
}

impl FieldBatchNorm {
    /// Normalisation for `field_type`, applied `steps` times per forward pass.
    ///
    /// # Errors
    /// [`SymmetryError::InvalidRepresentation`] unless the type is `n` copies of one
    /// permutation representation (trivial, regular, quotient), the only fields a pointwise
    /// nonlinearity may follow.
    pub fn new(
        field_type: &FieldType,
        steps: usize,
        device: &Device,
    ) -> Result<Self, SymmetryError> {
        let r = runs(field_type);
        if r.len() != 1 || !r[0].rep.is_permutation() {
            return Err(SymmetryError::InvalidRepresentation(format!(
                "batch normalisation and pointwise nonlinearities need copies of one \
                 permutation representation (trivial, regular, quotient), found {}",
                describe(field_type)
            )));
        }
        Ok(Self::with_fields(r[0].count, r[0].rep.dim(), steps, device))
    }

    /// A plain batch norm of `n` channels (one channel per field), applied `steps` times per
    /// forward pass.
    pub fn channels(n: usize, steps: usize, device: &Device) -> Self {
        Self::with_fields(n, 1, steps, device)
    }

    fn with_fields(n: usize, field_dim: usize, steps: usize, device: &Device) -> Self {
        let steps = steps.max(1);
        Self {
            gamma: Param::from_tensor(Tensor::ones([n], device)),
            beta: Param::from_tensor(Tensor::zeros([n], device)),
            training: Param::from_bool(true),
            running_mean: RunningState::new(Tensor::zeros([steps, n], device)),
            running_var: RunningState::new(Tensor::ones([steps, n], device)),
            field_dim,
            momentum: 0.1,
            epsilon: 1e-5,
        }
    }

    /// How many applications have their own running statistics.
    pub fn steps(&self) -> usize {
        self.running_mean.value().dims()[0]
    }

    /// The statistics row of application `step` (the last one for any later step).
    fn row(&self, step: usize) -> usize {
        step.min(self.steps() - 1)
    }

    /// `[rows, n·d] → [rows, n·d]`, as the `step`-th application in a forward pass.
    pub fn forward(&self, x: Tensor<2>, step: usize) -> Tensor<2> {
        let [rows, c] = x.dims();
        let d = self.field_dim;
        let n = c / d;
        if !(x.device().is_autodiff() && self.training.is_enabled()) {
            let (scale, shift) = self.inference_affine(step, &x.device());
            return x * scale.unsqueeze_dim(0) + shift.unsqueeze_dim(0);
        }
        let x = x.reshape([rows, n, d]);
        let mean = x.clone().mean_dim(2).mean_dim(0); // [1, n, 1]
        // Centred first: E[x²] − E[x]² saves a pass but cancels catastrophically when a
        // channel's mean dwarfs its spread (absolute positions up to S = 15 do that).
        let centred = x - mean.clone();
        let var = centred.clone().square().mean_dim(2).mean_dim(0);
        let scale =
            (var.clone() + self.epsilon).sqrt().recip() * self.gamma.val().reshape([1, n, 1]);
        let out = centred * scale + self.beta.val().reshape([1, n, 1]);
        let row = self.row(step);
        update_running(&self.running_mean, row, mean.reshape([n]), self.momentum);
        update_running(&self.running_var, row, var.reshape([n]), self.momentum);
        out.reshape([rows, c])
    }

    /// This normalisation as the `step`-th application, for the fused kernels of
    /// [`crate::fused`] (the same function and running-statistics update as
    /// [`FieldBatchNorm::forward`]).
    pub fn normalisation(&self, step: usize) -> Normalisation<'_> {
        Normalisation {
            gamma: self.gamma.val(),
            beta: self.beta.val(),
            field_dim: self.field_dim,
            epsilon: self.epsilon,
            momentum: self.momentum,
            training: self.training.is_enabled(),
            running_mean: &self.running_mean,
            running_var: &self.running_var,
            row: self.row(step),
        }
    }

    /// Per-channel `x · s + t` of evaluation mode for application `step`.
    fn inference_affine(&self, step: usize, device: &Device) -> (Tensor<1>, Tensor<1>) {
        let (mean, var) = self.running(step, device);
        let scale = (var + self.epsilon).sqrt().recip() * self.gamma.val();
        let shift = self.beta.val() - mean * scale.clone();
        (self.per_channel(scale), self.per_channel(shift))
    }

    /// The running mean and variance `[n]` of application `step` (with every pending update
    /// applied).
    pub fn running(&self, step: usize, device: &Device) -> (Tensor<1>, Tensor<1>) {
        let row = |t: &RunningState<Tensor<2>>| {
            statistics_row(t.value_sync().to_device(device), self.row(step))
        };
        (row(&self.running_mean), row(&self.running_var))
    }

    /// `[n] → [n·d]`, each field's value on all its channels.
    fn per_channel(&self, t: Tensor<1>) -> Tensor<1> {
        let n = t.dims()[0];
        t.reshape([n, 1])
            .repeat_dim(1, self.field_dim)
            .reshape([n * self.field_dim])
    }

    /// The same normalisation with one channel per field (γ, β and the running statistics
    /// repeated over each field's channels), in evaluation mode.
    pub fn export(&self) -> FieldBatchNorm {
        let device = self.gamma.val().device();
        let n = self.gamma.val().dims()[0];
        let steps = self.steps();
        let detached = |t: Tensor<1>| self.per_channel(t).detach();
        let repeat = |t: Tensor<2>| {
            t.reshape([steps, n, 1])
                .repeat_dim(2, self.field_dim)
                .reshape([steps, n * self.field_dim])
                .detach()
        };
        let mut bn = FieldBatchNorm::channels(n * self.field_dim, steps, &device);
        bn.gamma = Param::from_tensor(detached(self.gamma.val()));
        bn.beta = Param::from_tensor(detached(self.beta.val()));
        bn.running_mean = RunningState::new(repeat(self.running_mean.value()));
        bn.running_var = RunningState::new(repeat(self.running_var.value()));
        bn.momentum = self.momentum;
        bn.epsilon = self.epsilon;
        bn.valid()
    }
}

/// Group pooling over field copies: `[rows, n·d] → [rows, d]`, the channel-wise max over the
/// `n` fields. Equivariant when all copies carry one permutation representation (they
/// permute alike), e.g. `V = max over Q's regular fields` keeping the `|G|` group channels.
pub fn max_over_copies(x: Tensor<2>, field_dim: usize) -> Tensor<2> {
    let [rows, c] = x.dims();
    x.reshape([rows, c / field_dim, field_dim])
        .max_dim(1)
        .reshape([rows, field_dim])
}

/// The lifting layer of SPEC §5.6: per-view camera features of a `K`-camera robot to
/// `n × regular(G)` fields, equivariant under the subgroup `C_K ≤ G` only.
///
/// The `K` cameras sit at `360°/K` steps, in counter-clockwise order; turning the robot by one
/// step shifts view `v` to `v + 1`, so each feature channel across the views is a regular field
/// of `C_K`. The lift is an [`EquivariantLinear`] over `C_K` from those fields to the
/// restriction `Res^G_{C_K}` of `n` regular fields of `G` — the constraint holds for `h ∈ C_K`
/// and nothing is asked of the other elements of `G`.
#[derive(Module, Debug)]
pub struct Lift {
    /// The `C_K`-equivariant map.
    pub linear: EquivariantLinear,
    /// Cameras `K`.
    pub views: usize,
    /// Features per view.
    pub features: usize,
}

impl Lift {
    /// A lift of `features` per view of `views` cameras to `fields` regular fields of `group`.
    ///
    /// # Errors
    /// [`SymmetryError::NotASubgroup`] unless `C_K ≤ G` (`K` divides `G`'s rotation order).
    pub fn new(
        views: usize,
        features: usize,
        group: Group,
        fields: usize,
        device: &Device,
    ) -> Result<Self, SymmetryError> {
        let cameras = Group::cyclic(views)?;
        let embedding = Embedding::new(cameras, group)?;
        let in_type = FieldType::repeated(&Representation::regular(cameras), features);
        let out_rep = Representation::regular(group).restrict(&embedding)?;
        let out_type = FieldType::repeated(&out_rep, fields);
        Ok(Self {
            linear: EquivariantLinear::new(&in_type, &out_type, device)?,
            views,
            features,
        })
    }

    /// `[nodes, views, features] → [nodes, fields · |G|]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<2> {
        let [n, k, c] = x.dims();
        // [views, features] → field-major [features, views]: one C_K-regular field per feature.
        self.linear.forward(x.swap_dims(1, 2).reshape([n, c * k]))
    }
}

/// A `size × size` steerable convolution on the pixel grid between two field types (SPEC
/// §5.5), exact for the 90° groups: every (output run, input run) block is a learned
/// combination of the [`e2plan_symmetry::conv_basis`] kernels, assembled into one dense kernel
/// per forward call; zero padding (equivariant for rotations of a square map about its
/// centre). Fan-in normalised initialisation as [`EquivariantLinear`]; a bias on the invariant
/// directions when asked for.
#[derive(Module, Debug)]
pub struct EquivariantConv2d {
    /// One coefficient tensor `[n_out, n_in, basis]` per non-empty block.
    pub weights: Vec<Param<Tensor<3>>>,
    /// One scalar per invariant direction of each output field, if asked for.
    pub bias: Option<EquivariantBias>,
    #[module(skip)]
    layout: Arc<ConvLayout>,
}

/// The bias of an equivariant layer: one scalar per invariant direction of each output field.
#[derive(Module, Debug)]
pub struct EquivariantBias {
    /// One tensor `[n_out, t]` per output run with `t > 0` invariant directions.
    pub coefficients: Vec<Param<Tensor<2>>>,
    #[module(skip)]
    layout: Arc<Vec<(Run, InvariantDirections)>>,
}

/// A field run's invariant vectors `[t, d]` (row-major) and `t`, when `t > 0`.
type InvariantDirections = Option<(Vec<f32>, usize)>;

impl EquivariantBias {
    /// Starts at the projection of `0.01 · 1` onto the invariant directions (0.01 on every
    /// channel of a trivial or regular field). `None` when no output field has one.
    fn new(out_runs: &[Run], device: &Device) -> Result<Option<Self>, SymmetryError> {
        let mut coefficients = Vec::new();
        let mut layout = Vec::new();
        for out in out_runs {
            let group = out.rep.group();
            let invariant = hom_basis(&Representation::trivial(group), &out.rep)?;
            if invariant.is_empty() {
                layout.push((out.clone(), None));
                continue;
            }
            let vectors: Vec<f32> = invariant
                .iter()
                .flat_map(|v| v.iter().map(|&x| x as f32).collect::<Vec<_>>())
                .collect();
            let init: Vec<f32> = invariant
                .iter()
                .map(|v| BIAS_INIT * v.iter().sum::<f64>() as f32)
                .collect();
            let t = invariant.len();
            let data: Vec<f32> = (0..out.count).flat_map(|_| init.clone()).collect();
            coefficients.push(Param::from_tensor(Tensor::from_data(
                TensorData::new(data, [out.count, t]),
                device,
            )));
            layout.push((out.clone(), Some((vectors, t))));
        }
        Ok((!coefficients.is_empty()).then(|| Self {
            coefficients,
            layout: Arc::new(layout),
        }))
    }

    /// The bias `[d_out]`.
    pub fn value(&self, device: &Device) -> Tensor<1> {
        let mut next = self.coefficients.iter();
        let parts = self
            .layout
            .iter()
            .map(|(out, b)| match b {
                Some((vectors, t)) => {
                    let coef = next.next().expect("one parameter per biased run").val();
                    let v: Tensor<2> = Tensor::from_data(
                        TensorData::new(vectors.clone(), [*t, out.rep.dim()]),
                        device,
                    );
                    coef.matmul(v).reshape([out.channels()])
                }
                None => Tensor::zeros([out.channels()], device),
            })
            .collect();
        cat_or_single(parts, 0)
    }
}

#[derive(Clone, Debug)]
struct ConvLayout {
    in_runs: Vec<Run>,
    out_runs: Vec<Run>,
    /// `(out_run, in_run, basis [b, d_out·d_in·size²], b)` per parameter tensor.
    blocks: Vec<(usize, usize, Vec<f32>, usize)>,
    size: usize,
}

impl EquivariantConv2d {
    /// A convolution from `in_type` to `out_type` with a `size × size` kernel.
    ///
    /// # Errors
    /// As [`e2plan_symmetry::conv_basis`]; [`SymmetryError::InvalidRepresentation`] when no
    /// non-zero equivariant kernel exists.
    pub fn new(
        in_type: &FieldType,
        out_type: &FieldType,
        size: usize,
        bias: bool,
        device: &Device,
    ) -> Result<Self, SymmetryError> {
        let (in_runs, out_runs) = (runs(in_type), runs(out_type));
        let mut weights = Vec::new();
        let mut blocks = Vec::new();
        for (o, out) in out_runs.iter().enumerate() {
            let mut pending = Vec::new();
            let mut fan_in = 0.0;
            for (i, inp) in in_runs.iter().enumerate() {
                let basis = e2plan_symmetry::conv_basis(&inp.rep, &out.rep, size)?;
                if basis.is_empty() {
                    continue;
                }
                fan_in += (inp.count * basis.len()) as f64 / out.rep.dim() as f64;
                let len = basis.len();
                let flat: Vec<f32> = basis.iter().flatten().map(|&x| x as f32).collect();
                pending.push((i, flat, len, inp.count));
            }
            let a = (3.0 / fan_in.max(f64::MIN_POSITIVE)).sqrt();
            for (i, flat, len, n_in) in pending {
                weights.push(Param::from_tensor(Tensor::random(
                    [out.count, n_in, len],
                    Distribution::Uniform(-a, a),
                    device,
                )));
                blocks.push((o, i, flat, len));
            }
        }
        if weights.is_empty() {
            return Err(no_map(in_type, out_type));
        }
        Ok(Self {
            weights,
            bias: if bias {
                EquivariantBias::new(&out_runs, device)?
            } else {
                None
            },
            layout: Arc::new(ConvLayout {
                in_runs,
                out_runs,
                blocks,
                size,
            }),
        })
    }

    /// The dense kernel `[c_out, c_in, size, size]`.
    pub fn kernel(&self) -> Tensor<4> {
        let l = &self.layout;
        let device = self.weights[0].val().device();
        let k = l.size;
        let mut rows = Vec::with_capacity(l.out_runs.len());
        for (o, out) in l.out_runs.iter().enumerate() {
            let mut cols = Vec::with_capacity(l.in_runs.len());
            for (i, inp) in l.in_runs.iter().enumerate() {
                let (n_o, n_i, d_o, d_i) = (out.count, inp.count, out.rep.dim(), inp.rep.dim());
                let found = l.blocks.iter().position(|b| b.0 == o && b.1 == i);
                cols.push(match found {
                    Some(b) => {
                        let (_, _, basis, len) = &l.blocks[b];
                        let basis: Tensor<2> = Tensor::from_data(
                            TensorData::new(basis.clone(), [*len, d_o * d_i * k * k]),
                            &device,
                        );
                        self.weights[b]
                            .val()
                            .reshape([n_o * n_i, *len])
                            .matmul(basis)
                            .reshape([n_o, n_i, d_o, d_i * k * k])
                            .swap_dims(1, 2)
                            .reshape([n_o * d_o, n_i * d_i, k, k])
                    }
                    None => Tensor::zeros([n_o * d_o, n_i * d_i, k, k], &device),
                });
            }
            rows.push(cat_or_single(cols, 1));
        }
        cat_or_single(rows, 0)
    }

    /// `[batch, c_in, m, m] → [batch, c_out, m, m]` (zero padding, stride 1).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let device = x.device();
        let pad = self.layout.size / 2;
        burn::tensor::module::conv2d(
            x,
            self.kernel(),
            self.bias.as_ref().map(|b| b.value(&device)),
            burn::tensor::ops::ConvOptions::new([1, 1], [pad, pad], [1, 1], 1),
        )
    }
}
