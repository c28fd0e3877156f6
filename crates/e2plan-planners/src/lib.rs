//! Differentiable value-iteration planners on graphs, on burn 0.22: MP-VIN and its
//! equivariant form Sym-MP-VIN (the paper's method), the baselines GCN-VIN, GAT-VIN, VIN and
//! SymVIN, imitation training with the paper's recipe, run directories, inference, and the
//! equivariance checker.
//!
//! The crate is layered; each layer uses only the ones below it:
//!
//! | layer | what it holds |
//! |---|---|
//! | [`check_equivariance`] | the checker: every group element applied to a graph, compared with the transformed output |
//! | training | [`Trainer`], [`Preset`]s, [`Run`] directories (checkpoints, metrics, resumption) |
//! | inference | [`plan`] one graph, [`predict`] action fields, [`score`] with the paper's metric |
//! | planners | [`PlannerConfig`] → [`Planner`]: [`MpVin`], [`SymMpVin`], [`GnnVin`], [`Vin`], [`SymVin`] on [`value_iteration`] |
//! | layers | [`MessagePassing`], [`GcnConv`] / [`GatConv`], [`EquivariantLinear`], [`EquivariantConv2d`], [`Lift`], [`FieldBatchNorm`] |
//! | kernels (private) | fused normalise-and-activate, copy-free products, GCN/GAT propagation on burn-flex |
//! | batch | [`GraphBatch`]: graphs stacked into one, with the edge index the kernels read |
//!
//! Train a small MP-VIN R² on generated graphs and plan on one of them:
//!
//! ```
//! use e2plan_planners::burn::tensor::Device;
//! use e2plan_planners::{
//!     Model, ModelChoice, OptimizerSettings, PolicyHead, Preset, Trainer, plan, score,
//! };
//! use e2plan_worlds::{GraphWorldConfig, SplitSizes, generate};
//!
//! let world = GraphWorldConfig { nodes: 24, k: 5, extent: 6.0, ..Default::default() };
//! let sizes = SplitSizes { train: 16, val: 0, test: 4 };
//! let data = generate::graph_world(&world, sizes, 0, &|_| {})?;
//!
//! let mut config = Preset::Cpu.planner(&ModelChoice::new(Model::MpVin, PolicyHead::Continuous))?;
//! config.set_k(4);
//! let device = Device::flex().autodiff();
//! device.seed(0);
//! let settings = OptimizerSettings { batch_size: 8, ..Preset::Cpu.optimizer() };
//! let mut trainer = Trainer::new(config.init(&device)?, settings, config.head());
//! let loss = trainer.epoch(&data.train, 0, 1, &device);
//! assert!(loss.is_finite());
//!
//! let report = score(&config, &trainer.model, &data.test, 0, &Device::flex())?;
//! assert_eq!(report.graphs, 4);
//! let answer = plan(&config, &trainer.model, &data.test[0], &Device::flex())?;
//! assert_eq!(answer.values.len(), 24);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! The kernels and the matrix products split their work with rayon's global pool, in chunks
//! cut by size (so the bits do not depend on the threads). Called from a thread outside the
//! pool, every split is handed to a worker and waited for, which one graph's many small
//! passes pay for: call [`use_this_thread_in_pool`] at the start of the program, as the
//! `e2plan` program does (at the cpu preset MP-VIN's training steps ran 1.1–1.9× faster so on
//! a 2-core machine; docs/performance.md).
#![warn(missing_docs)]

/// Makes the calling thread worker 0 of rayon's global pool (`RAYON_NUM_THREADS` threads in
/// all, this one included), so that the kernels' and gemm's splits run on it and the other
/// workers steal from it, instead of each split being handed to a worker and waited for. Call
/// it once, first thing in `main`, before anything uses rayon; if the global pool already
/// exists it does nothing (the work then runs on that pool, with the handoffs). The chunks,
/// and so the results, do not depend on which thread runs them.
///
/// ```
/// e2plan_planners::use_this_thread_in_pool();
/// ```
pub fn use_this_thread_in_pool() {
    // It fails only if the global pool already exists.
    let _ = rayon::ThreadPoolBuilder::new()
        .use_current_thread()
        .build_global();
}

/// The pinned deep-learning framework (burn 0.22.1), re-exported for the CLI and for
/// programs that embed a planner.
pub use burn;

mod backend;
mod batch;
mod check;
mod error;
mod inference;
mod kernels;
mod nn;
mod planners;
mod train;

pub use backend::Backend;
pub use batch::{Aggregation, BatchViews, EdgeIndex, GraphBatch, Pool, ViewInput};
pub use check::{
    Check, CheckOptions, EquivarianceReport, Mode, Transform, calibrate_batch_norm,
    check_equivariance,
};
pub use error::{Error, Result};
pub use inference::{
    LOCALITY_ORDER_FROM, MapReport, Plan, Walls, action_fields, choose_actions,
    locality_renumbering, map_scores, plan, predict, score, score_actions, score_with,
};
/// The products the planners' kernels compute, recorded for `e2plan bench`'s floor.
pub use kernels::matmul::{Product, record_products};
pub use nn::boxed::Boxed;
pub use nn::{
    Affine, AffineLayer, BatchNormed, DenseMlp, EdgeMlp, EluMlp, EquivariantBias,
    EquivariantConv2d, EquivariantLinear, FieldBatchNorm, GatConv, GcnConv, GraphConv, GraphMapper,
    GridMapper, IMAGE_SIDE, ImageEncoder, LayerWeights, Lift, LiftMapper, MAPPER_HIDDEN,
    MessagePassing, MessagePassingConfig, Mlp, PositionMode, SymMlp, VIEW_FEATURES, apply_affine,
    calibration_batches, copy_batch_norm_statistics, max_over_copies, pixels,
    recalibrate_batch_norm, regular_fields, sym_message_passing,
};
pub use planners::gnn_vin::{GnnKind, GnnVin, GnnVinConfig};
pub use planners::mp_vin::{MpVin, MpVinConfig};
pub use planners::sym_mp_vin::{
    DenseSymMpVin, PolicyKind, PolicyLayer, SymMpVin, SymMpVinConfig, SymTypes,
};
pub use planners::sym_vin::{SymVin, SymVinConfig};
pub use planners::value_iteration::{
    PlannerOutput, Stage, value_iteration, value_iteration_pooled,
};
pub use planners::vin::{Vin, VinConfig};
pub use planners::visual::{
    MapperKind, OccupancyMapper, VisualConfig, VisualPlanner, VisualTask, map_loss,
};
pub use planners::{
    Inference, MAX_GROUP_ORDER, MAX_K, Model, Planner, PlannerConfig, PolicyHead,
    check_group_order, check_k,
};
pub use train::checkpoint::{load_weights, save_weights};
pub use train::preset::{ModelChoice, Preset, Variant};
pub use train::run::{
    Checkpoint, EpochMetrics, MetricsRow, Run, RunConfig, RunState, burn_version,
};
pub use train::{OptimizerSettings, StepTimes, Trainer, clip_global_norm, imitation_loss};

/// burn's random numbers come from one generator per device, shared by the unit tests of this
/// crate, which run in parallel: each test that seeds it holds this lock from seeding to its
/// end, so its random draws do not depend on how the others interleave.
#[cfg(test)]
pub(crate) fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}
