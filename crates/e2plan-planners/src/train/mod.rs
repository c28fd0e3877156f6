//! Training by imitation of the expert (`docs/planners.md`, *Training*): RMSprop with
//! PyTorch semantics, global gradient-norm clipping, masked losses; the named presets
//! ([`preset`]); and run directories with checkpoints, metrics and resumption ([`run`]).

pub(crate) mod checkpoint;
pub(crate) mod preset;
pub(crate) mod run;

use std::time::Instant;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{GradientsParams, ModuleOptimizer, RmsPropConfig};
use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Tensor};
use e2plan_worlds::Sample;
use e2plan_worlds::seed::{Purpose, stream};
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::batch::GraphBatch;
use crate::planners::value_iteration::PlannerOutput;
use crate::planners::visual::map_loss;
use crate::planners::{Planner, PolicyHead};
use crate::{Error, Result};

/// Every optimisation hyperparameter, explicit (no framework default is inherited).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OptimizerSettings {
    /// Learning rate.
    pub learning_rate: f64,
    /// RMSprop squared-gradient decay α.
    pub alpha: f32,
    /// RMSprop ε, added to `sqrt(v)`.
    pub epsilon: f32,
    /// RMSprop momentum (PyTorch default 0; burn's default is 0.9).
    pub momentum: f32,
    /// Centered RMSprop.
    pub centered: bool,
    /// L2 weight decay (0 = none).
    pub weight_decay: f32,
    /// Global gradient-norm clipping threshold (over all parameters, like
    /// `torch.nn.utils.clip_grad_norm_`).
    pub clip_norm: f32,
    /// Graphs per batch.
    pub batch_size: usize,
}

impl OptimizerSettings {
    /// The paper's recipe: lr 1e-3, α 0.99, ε 1e-8, no momentum, no weight decay, clip 0.5,
    /// batch 32.
    pub fn paper() -> Self {
        Self {
            learning_rate: 1e-3,
            alpha: 0.99,
            epsilon: 1e-8,
            momentum: 0.0,
            centered: false,
            weight_decay: 0.0,
            clip_norm: 0.5,
            batch_size: 32,
        }
    }

    /// burn's RMSprop with every field set from these settings.
    pub fn optimizer(&self) -> ModuleOptimizer {
        let decay = (self.weight_decay > 0.0)
            .then(|| burn::optim::decay::WeightDecayConfig::new(self.weight_decay));
        RmsPropConfig::new()
            .with_alpha(self.alpha)
            .with_epsilon(self.epsilon)
            .with_momentum(self.momentum)
            .with_centered(self.centered)
            .with_weight_decay(decay)
            .with_grad_clipping(None)
            .init()
    }
}

/// The imitation loss: MSE on the displacement (mean over labelled nodes and both
/// components) or cross-entropy over the 4 actions (mean over labelled nodes). Nodes without
/// an expert move (goal, obstacles, unreachable) are masked out.
pub fn imitation_loss(out: &PlannerOutput, batch: &GraphBatch, head: PolicyHead) -> Tensor<1> {
    let labelled = batch.num_labelled.max(1) as f32;
    match head {
        PolicyHead::Continuous => {
            let err = (out.actions.clone() - batch.targets.clone()).square() * batch.mask.clone();
            err.sum() / (2.0 * labelled)
        }
        PolicyHead::Discrete => {
            let logp = log_softmax(out.actions.clone(), 1);
            let picked = logp.gather(1, batch.actions.clone().unsqueeze_dim(1));
            -(picked * batch.mask.clone()).sum() / labelled
        }
    }
}

/// Scales all gradients by `min(1, max_norm / ‖g‖₂)`, the norm taken over every parameter
/// together. Returns the norm before clipping.
pub fn clip_global_norm<M: Module>(grads: &mut GradientsParams, module: &M, max_norm: f32) -> f32 {
    struct SumSquares<'a> {
        grads: &'a GradientsParams,
        total: f64,
    }
    impl ModuleVisitor for SumSquares<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                self.total += g.square().sum().into_scalar::<f32>() as f64;
            }
        }
    }
    struct Scale<'a> {
        grads: &'a mut GradientsParams,
        factor: f32,
    }
    impl ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.remove::<D>(param.id) {
                self.grads.register::<D>(param.id, g * self.factor);
            }
        }
    }
    let mut s = SumSquares { grads, total: 0.0 };
    module.visit(&mut s);
    let norm = s.total.sqrt() as f32;
    if norm > max_norm && norm.is_finite() {
        let factor = max_norm / (norm + 1e-6);
        module.visit(&mut Scale { grads, factor });
    }
    norm
}

/// Seconds spent in the parts of one [`Trainer::step_timed`].
#[derive(Clone, Copy, Debug, Default)]
pub struct StepTimes {
    /// Forward pass and loss (in training mode, recording the autodiff graph).
    pub forward: f64,
    /// The backward pass.
    pub backward: f64,
    /// Global-norm clipping and the RMSprop update.
    pub update: f64,
}

/// The model and its optimizer.
pub struct Trainer {
    /// The planner being trained.
    pub model: Planner,
    optimizer: ModuleOptimizer,
    settings: OptimizerSettings,
    head: PolicyHead,
}

impl Trainer {
    /// A trainer for `model`. Its parameters are numbered in visiting order (see
    /// `checkpoint::numbered`), so an optimizer state saved with a checkpoint applies to the
    /// planner loaded from it.
    pub fn new(model: Planner, settings: OptimizerSettings, head: PolicyHead) -> Self {
        Self {
            optimizer: settings.optimizer(),
            model: checkpoint::numbered(model),
            settings,
            head,
        }
    }

    /// One step: forward, masked loss (for a visual planner plus `λ ·` the map loss),
    /// backward, global clipping, RMSprop. Returns the loss.
    pub fn step(&mut self, batch: &GraphBatch) -> f32 {
        self.step_timed(batch).0
    }

    /// [`Trainer::step`], with the wall time of its parts (for `e2plan bench --breakdown`).
    pub fn step_timed(&mut self, batch: &GraphBatch) -> (f32, StepTimes) {
        let start = Instant::now();
        let (out, occupancy) = self.model.forward_mapped(batch);
        let mut loss = imitation_loss(&out, batch, self.head);
        if let Some(logits) = occupancy.filter(|_| self.model.map_weight() > 0.0) {
            loss = loss + map_loss(logits, batch) * self.model.map_weight();
        }
        let value = loss.clone().into_scalar::<f32>();
        let forward = start.elapsed().as_secs_f64();
        let mut grads = GradientsParams::from_grads(loss.backward(), &self.model);
        let backward = start.elapsed().as_secs_f64() - forward;
        clip_global_norm(&mut grads, &self.model, self.settings.clip_norm);
        if value.is_finite() {
            let model = self.model.clone();
            self.model = self
                .optimizer
                .step(self.settings.learning_rate, model, grads);
        } // else keep the model as it was; the caller stops the run
        let times = StepTimes {
            forward,
            backward,
            update: start.elapsed().as_secs_f64() - forward - backward,
        };
        (value, times)
    }

    /// One epoch over `samples` in a seeded random order. Returns the mean loss.
    ///
    /// # Panics
    /// On a non-finite loss; [`Trainer::epoch_with`] returns an error instead.
    pub fn epoch(&mut self, samples: &[Sample], seed: u64, epoch: u64, device: &Device) -> f32 {
        self.epoch_with(samples, seed, epoch, device, &|_, _, _| {})
            .expect("finite loss")
    }

    /// One epoch, calling `on_step(batch, batches, loss)` after each batch.
    ///
    /// # Errors
    /// [`Error::Diverged`] as soon as a batch's loss is NaN or infinite (the model is then
    /// left as it was before that batch).
    pub fn epoch_with(
        &mut self,
        samples: &[Sample],
        seed: u64,
        epoch: u64,
        device: &Device,
        on_step: &dyn Fn(usize, usize, f32),
    ) -> Result<f32> {
        let mut order: Vec<usize> = (0..samples.len()).collect();
        order.shuffle(&mut stream(seed, Purpose::Batching, epoch, 0));
        let batches = order.len().div_ceil(self.settings.batch_size.max(1));
        let mut total = 0.0;
        for (b, chunk) in order.chunks(self.settings.batch_size.max(1)).enumerate() {
            let refs: Vec<&Sample> = chunk.iter().map(|&i| &samples[i]).collect();
            let loss = self.step(&GraphBatch::new(&refs, device));
            if !loss.is_finite() {
                return Err(Error::Diverged {
                    epoch,
                    batch: b,
                    loss,
                });
            }
            total += loss;
            on_step(b, batches, loss);
        }
        Ok(total / batches.max(1) as f32)
    }

    /// The optimizer's state as bytes (burn's record format), for a checkpoint: the same
    /// bytes for the same state (burn lists the parameters' tensors in a hash map's order;
    /// they are written here sorted by name).
    ///
    /// # Errors
    /// [`Error::Checkpoint`] naming `path` when burn cannot serialise it.
    pub fn optimizer_bytes(&self, path: &std::path::Path) -> Result<Vec<u8>> {
        let fail =
            |e: String| Error::checkpoint(path, format!("cannot save the optimizer state: {e}"));
        let bytes = self
            .optimizer
            .into_bytes()
            .map_err(|e| fail(e.to_string()))?;
        let reader = burn_pack::Reader::from_bytes(bytes).map_err(|e| fail(e.to_string()))?;
        let (scalars, metadata) = (reader.scalars().clone(), reader.metadata().clone());
        let mut tensors = reader.into_tensors().map_err(|e| fail(e.to_string()))?;
        tensors.sort_by(|a, b| a.name.cmp(&b.name));
        let mut writer = burn_pack::Writer::new(tensors);
        for (key, value) in &scalars {
            writer = writer.with_scalar(key, *value);
        }
        for (key, value) in &metadata {
            writer = writer.with_metadata(key, value);
        }
        let bytes = writer.into_bytes().map_err(|e| fail(e.to_string()))?;
        Ok(bytes.to_vec())
    }

    /// Restores the optimizer's state from bytes written by [`Trainer::optimizer_bytes`] for
    /// the same planner.
    ///
    /// # Errors
    /// [`Error::Checkpoint`] naming `path` when the bytes are not an optimizer record.
    pub fn load_optimizer_bytes(&mut self, path: &std::path::Path, bytes: Vec<u8>) -> Result<()> {
        let optim = self.settings.optimizer();
        self.optimizer = optim
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
            .map_err(|e| {
                Error::checkpoint(path, format!("cannot load the optimizer state: {e}"))
            })?;
        Ok(())
    }
}
