//! Batch normalisation, all of it: [`FieldBatchNorm`] (per field of a permutation
//! representation, or per channel for the plain planners) with one set of running statistics
//! per application of a layer inside value iteration, its fused form for the per-edge rows of
//! message passing, and *precise batch norm* — re-estimating the running statistics for the
//! current weights ([`recalibrate_batch_norm`]).
//!
//! In training mode the statistics are the batch's: the mean and the biased variance over the
//! rows and over each field's channels; in evaluation mode the running averages
//! `(1 − momentum) · old + momentum · batch` of application `step`.

use burn::module::{Flag, Module, Param, RunningState};
use burn::nn::BatchNorm;
use burn::tensor::{Device, Tensor};
use e2plan_symmetry::{FieldType, SymmetryError};
use e2plan_worlds::Sample;
use e2plan_worlds::seed::{Purpose, stream};
use rand::seq::SliceRandom;

use crate::batch::GraphBatch;
use crate::kernels::norm_act::{Activation, NormInput, NormParams, norm_act, norm_act_matmul};

/// Batch normalisation per field of `n` copies of one permutation representation:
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
/// iterations — would normalise the early ones wrongly in evaluation mode (the measurement is
/// in `docs/results-by-hand.md`, *Batch norm inside value iteration*). The training-mode function is
/// unchanged; momentum 0.1, ε 1e-5 as burn's [`burn::nn::BatchNorm`].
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
        let r = field_type.runs();
        if r.len() != 1 || !r[0].rep.is_permutation() {
            return Err(SymmetryError::InvalidRepresentation(format!(
                "batch normalisation and pointwise nonlinearities need copies of one \
                 permutation representation (trivial, regular, quotient), found {field_type}"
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

    /// The normalisation as the `step`-th application in a forward pass.
    ///
    /// # Shapes
    /// - x: `[rows, n · d]` (`n` fields of `d` channels)
    /// - returns: `[rows, n · d]`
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

    /// `act(norm(input))` as the `step`-th application, optionally summed into the
    /// destination nodes of `sum_into`'s edges, by the fused kernel of
    /// `kernels::norm_act`: batch statistics (and an update of the running ones) when
    /// training on an autodiff device, else the running statistics — the same function and
    /// running-statistics update as [`FieldBatchNorm::forward`] followed by `act`.
    pub(crate) fn norm_act(
        &self,
        step: usize,
        input: NormInput<'_>,
        act: Activation,
        sum_into: Option<&GraphBatch>,
    ) -> Tensor<2> {
        let device = input.device();
        self.normalised(step, &device, |params| {
            norm_act(input, params, act, sum_into)
        })
    }

    /// `act(norm(input)) · w` as the `step`-th application, by
    /// `kernels::norm_act::norm_act_matmul`: the same values as [`FieldBatchNorm::norm_act`]
    /// followed by the product, with `act(norm(input))` recomputed in the backward instead of
    /// kept.
    pub(crate) fn norm_act_matmul(
        &self,
        step: usize,
        input: NormInput<'_>,
        act: Activation,
        w: Tensor<2>,
    ) -> Tensor<2> {
        let device = input.device();
        self.normalised(step, &device, |params| {
            norm_act_matmul(input, params, act, w)
        })
    }

    /// `kernel(params)` with this normalisation's parameters as the `step`-th application,
    /// and the running statistics updated from the batch statistics it returns.
    fn normalised(
        &self,
        step: usize,
        device: &Device,
        kernel: impl FnOnce(&NormParams) -> (Tensor<2>, Option<(Tensor<1>, Tensor<1>)>),
    ) -> Tensor<2> {
        let (y, stats) = kernel(&self.kernel_params(step, device));
        self.record_batch_stats(step, stats);
        y
    }

    /// The kernels' parameters of this normalisation as the `step`-th application: batch
    /// statistics when training on an autodiff device, else the running ones.
    pub(crate) fn kernel_params(&self, step: usize, device: &Device) -> NormParams {
        let row = self.row(step);
        let training = device.is_autodiff() && self.training.is_enabled();
        NormParams {
            gamma: self.gamma.val(),
            beta: self.beta.val(),
            field_dim: self.field_dim,
            epsilon: self.epsilon,
            running: (!training).then(|| {
                let stats =
                    |t: &RunningState<Tensor<2>>| statistics_row(t.value().to_device(device), row);
                (stats(&self.running_mean), stats(&self.running_var))
            }),
        }
    }

    /// Updates the running statistics of application `step` from a kernel's batch
    /// statistics (none in evaluation).
    pub(crate) fn record_batch_stats(&self, step: usize, stats: Option<(Tensor<1>, Tensor<1>)>) {
        if let Some((mean, var)) = stats {
            let row = self.row(step);
            update_running(&self.running_mean, row, mean, self.momentum);
            update_running(&self.running_var, row, var, self.momentum);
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

/// burn's [`BatchNorm`] over rows `[rows, channels]` followed by `act`, by the fused kernel
/// (`kernels::norm_act`): the same function — batch statistics (biased variance) when
/// training on an autodiff device and the layer is not frozen, else the running ones, which
/// training updates as burn does, `(1 − momentum) · old + momentum · batch` — without burn's
/// separate passes (its per-channel statistics of a rank-2 input transpose the rows first).
/// Tested against `relu(bn.forward(x + bias))`.
pub(crate) fn batch_norm_act(
    bn: &BatchNorm,
    x: Tensor<2>,
    bias: Option<Tensor<1>>,
    act: Activation,
) -> Tensor<2> {
    let device = x.device();
    let training = device.is_autodiff() && bn.training.is_enabled();
    let params = NormParams {
        gamma: bn.gamma.val(),
        beta: bn.beta.val(),
        field_dim: 1,
        epsilon: bn.epsilon,
        running: (!training).then(|| {
            let stats = |t: &RunningState<Tensor<1>>| t.value().to_device(&device);
            (stats(&bn.running_mean), stats(&bn.running_var))
        }),
    };
    let (y, stats) = norm_act(NormInput::Dense { x, bias }, &params, act, None);
    if let Some((mean, var)) = stats {
        let update = |state: &RunningState<Tensor<1>>, batch: Tensor<1>| {
            let old = state.value_sync().to_device(&device);
            let new = old.mul_scalar(1.0 - bn.momentum) + batch.detach().mul_scalar(bn.momentum);
            state.update(new.detach());
        };
        update(&bn.running_mean, mean);
        update(&bn.running_var, var);
    }
    y
}

/// Row `row` of running statistics `[steps, n]`, as `[n]`.
fn statistics_row(all: Tensor<2>, row: usize) -> Tensor<1> {
    let n = all.dims()[1];
    all.slice([row..row + 1, 0..n]).reshape([n])
}

/// Replaces row `row` of running statistics `[steps, n]` by
/// `(1 − momentum) · old + momentum · batch`.
fn update_running(state: &RunningState<Tensor<2>>, row: usize, batch: Tensor<1>, momentum: f64) {
    let all = state.value_sync().to_device(&batch.device());
    let n = all.dims()[1];
    let rows = row..row + 1;
    let old = all.clone().slice([rows.clone(), 0..n]);
    let new = old * (1.0 - momentum) + batch.detach().reshape([1, n]) * momentum;
    state.update(all.slice_assign([rows, 0..n], new.detach()).detach());
}

/// A module built with [`FieldBatchNorm`]s that runs on graph batches: what precise batch
/// norm needs to reach (every planner is one).
pub trait BatchNormed: Module + Clone {
    /// Every batch norm of the module, in a fixed order (empty when it has none).
    fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm>;

    /// One forward pass on `batch` whose output is discarded: in training mode, its only
    /// effect is on the running statistics.
    fn calibration_pass(&self, batch: &GraphBatch);
}

/// `samples` in seeded random batches of `batch_size` (round `round` of the stream), for
/// [`recalibrate_batch_norm`].
pub fn calibration_batches(
    samples: &[Sample],
    batch_size: usize,
    seed: u64,
    round: u64,
) -> Vec<Vec<&Sample>> {
    let mut order: Vec<usize> = (0..samples.len()).collect();
    order.shuffle(&mut stream(seed, Purpose::BatchNormCalibration, round, 0));
    order
        .chunks(batch_size.max(1))
        .map(|c| c.iter().map(|&i| &samples[i]).collect())
        .collect()
}

/// Precise batch norm: replaces every batch norm's per-step running statistics by the
/// average of its batch statistics over `passes` training-mode forward passes with the
/// model's *current* weights (over `batches` in turn; no backward pass, no weight change).
/// The running averages kept during training trail weights that still move (momentum 0.1:
/// the last ≈ 10 batches); here pass `t` enters with weight `1/(t+1)`, so nothing of the old
/// statistics is left. Returns a copy in training mode on `device` (autodiff), its momenta
/// restored; `.valid()` is the inference model. To keep training the original, move the
/// statistics into it with [`copy_batch_norm_statistics`] rather than training the copy. A
/// module without batch norm comes back with the same outputs.
pub fn recalibrate_batch_norm<M: BatchNormed>(
    model: &M,
    batches: &[Vec<&Sample>],
    passes: usize,
    device: &Device,
) -> M {
    // Training mode, but untracked: no autodiff graph is kept for passes with no backward.
    let mut model = model.clone().fork(device).train().set_require_grad(false);
    let momenta: Vec<f64> = model.batch_norms_mut().iter().map(|n| n.momentum).collect();
    let batches = batches
        .iter()
        .filter(|b| !b.is_empty())
        .cycle()
        .take(passes);
    for (t, refs) in batches.enumerate() {
        for norm in model.batch_norms_mut() {
            norm.momentum = 1.0 / (t as f64 + 1.0);
        }
        model.calibration_pass(&GraphBatch::new(refs, device));
    }
    for (norm, m) in model.batch_norms_mut().into_iter().zip(momenta) {
        norm.momentum = m;
    }
    model.set_require_grad(true)
}

/// Gives every batch norm of `to` the running statistics of its counterpart in `from` (a copy
/// of the same module, e.g. from [`recalibrate_batch_norm`]), leaving `to`'s parameters as
/// they are — and with them an optimizer's state for them: a module forked or re-flagged for
/// the passes trains differently afterwards (measured: another loss after the next epoch).
pub fn copy_batch_norm_statistics<M: BatchNormed>(to: &mut M, from: &mut M) {
    for (dst, src) in to.batch_norms_mut().into_iter().zip(from.batch_norms_mut()) {
        dst.running_mean = src.running_mean.clone();
        dst.running_var = src.running_var.clone();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::BatchNormConfig;
    use burn::tensor::Distribution;
    use burn::tensor::activation::relu;

    fn vec(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()))
    }

    /// The fused batch norm and ReLU of burn's module is `relu(bn.forward(x + bias))`:
    /// outputs and the input's, bias's, scale's and shift's gradients in training, the
    /// running statistics after three batches, and the outputs in evaluation.
    #[test]
    fn the_fused_batch_norm_of_burns_module_is_burns_forward_and_a_relu() {
        let device = Device::flex().autodiff();
        let config = BatchNormConfig::new(6)
            .with_epsilon(1e-5)
            .with_momentum(0.1);
        let (fused, burns) = (config.init(&device), config.init(&device));
        let weights = Tensor::<2>::random([50, 6], Distribution::Normal(0.0, 1.0), &device);
        for round in 0..3 {
            let x = Tensor::<2>::random(
                [50, 6],
                Distribution::Normal(2.0 - round as f64, 1.0 + round as f64),
                &device,
            )
            .require_grad();
            let bias =
                Tensor::<1>::random([6], Distribution::Normal(0.0, 1.0), &device).require_grad();
            let a = batch_norm_act(&fused, x.clone(), Some(bias.clone()), Activation::Relu);
            let b = relu(burns.forward(x.clone() + bias.clone().unsqueeze_dim(0)));
            assert!(
                max_diff(&vec(a.clone()), &vec(b.clone())) < 1e-5,
                "output, round {round}"
            );
            let ga = (a * weights.clone()).sum().backward();
            let gb = (b * weights.clone()).sum().backward();
            let grad = |t: Tensor<1>, g: &burn::tensor::Gradients| {
                t.grad(g).unwrap().into_data().try_to_vec::<f32>().unwrap()
            };
            let gx = |g| vec(x.grad(g).unwrap());
            assert!(
                max_diff(&gx(&ga), &gx(&gb)) < 1e-4,
                "input gradient, round {round}"
            );
            assert!(max_diff(&grad(bias.clone(), &ga), &grad(bias.clone(), &gb)) < 1e-4);
            assert!(max_diff(&grad(fused.gamma.val(), &ga), &grad(burns.gamma.val(), &gb)) < 1e-4);
            assert!(max_diff(&grad(fused.beta.val(), &ga), &grad(burns.beta.val(), &gb)) < 1e-4);
        }
        let stats =
            |t: &RunningState<Tensor<1>>| t.value_sync().into_data().try_to_vec::<f32>().unwrap();
        for (a, b) in [
            (&fused.running_mean, &burns.running_mean),
            (&fused.running_var, &burns.running_var),
        ] {
            assert!(
                stats(a) != vec![0.0; 6] && stats(a) != vec![1.0; 6],
                "updated"
            );
            assert!(max_diff(&stats(a), &stats(b)) < 1e-5, "running statistics");
        }
        let (fused, burns) = (fused.valid(), burns.valid());
        let x = Tensor::<2>::random([30, 6], Distribution::Normal(1.0, 2.0), &Device::flex());
        let a = batch_norm_act(&fused, x.clone(), None, Activation::Relu);
        let b = relu(burns.forward(x));
        assert!(max_diff(&vec(a), &vec(b)) < 1e-5, "evaluation");
    }

    /// With one application per pass, the plain batch norm of the MLPs is burn's
    /// [`BatchNorm`] (biased variance for the running statistics too, as burn has it); with
    /// several, each application's statistics are burn's on that application's batches.
    #[test]
    fn row_batch_norm_is_burns_batch_norm_per_application_in_both_modes() {
        let _serial = crate::serial();
        let device = Device::flex().autodiff();
        device.seed(1);
        let mine = FieldBatchNorm::channels(5, 2, &device);
        let burns: [BatchNorm; 2] = [
            BatchNormConfig::new(5).init(&device),
            BatchNormConfig::new(5).init(&device),
        ];
        // Shifted, scaled data, as absolute positions give; application 1 sees another scale.
        for round in 0..3 {
            for (step, bn) in burns.iter().enumerate() {
                let x: Tensor<2> = Tensor::random(
                    [40, 5],
                    Distribution::Normal(7.0 - 5.0 * step as f64, 0.5 + round as f64),
                    &device,
                );
                let a = vec(mine.forward(x.clone(), step));
                let b = vec(bn.forward(x));
                assert!(
                    max_diff(&a, &b) < 1e-4,
                    "training output, round {round} step {step}"
                );
            }
        }
        let to_vec = |t: Tensor<1>| t.into_data().try_to_vec::<f32>().unwrap();
        for (step, bn) in burns.iter().enumerate() {
            let (mean, var) = mine.running(step, &device);
            let (m, v) = (bn.running_mean.value_sync(), bn.running_var.value_sync());
            assert!(
                max_diff(&to_vec(mean), &to_vec(m)) < 1e-5,
                "running mean, step {step}"
            );
            assert!(
                max_diff(&to_vec(var), &to_vec(v)) < 1e-5,
                "running variance, step {step}"
            );
        }
        let mine = mine.valid();
        for (step, bn) in burns.iter().enumerate() {
            let x: Tensor<2> =
                Tensor::random([30, 5], Distribution::Normal(3.0, 2.0), &Device::flex());
            let a = vec(mine.forward(x.clone(), step));
            let b = vec(bn.valid().forward(x.clone()));
            assert!(max_diff(&a, &b) < 1e-4, "inference output, step {step}");
            // A later application than the layer has statistics for uses the last one's.
            if step == 1 {
                assert_eq!(vec(mine.forward(x.clone(), 7)), a);
            }
        }
    }
}
