//! The layers the planners are built from: message passing (plain and equivariant), graph
//! convolutions, equivariant linear maps, convolutions and the lift, batch normalisation, the
//! image encoder and the mappers of the visual tasks, and the initialisation they share. Each layer is a burn
//! [`burn::module::Module`]; the heavy per-edge work runs on the kernels of `kernels`.

pub(crate) mod batch_norm;
pub(crate) mod boxed;
pub(crate) mod equivariant;
pub(crate) mod graph_conv;
pub(crate) mod init;
pub(crate) mod mappers;
pub(crate) mod message_passing;
pub(crate) mod vision;

pub use batch_norm::{
    BatchNormed, FieldBatchNorm, calibration_batches, copy_batch_norm_statistics,
    recalibrate_batch_norm,
};
pub use equivariant::{
    DenseMlp, EluMlp, EquivariantBias, EquivariantConv2d, EquivariantLinear, Lift, SymMlp,
    max_over_copies, regular_fields, sym_message_passing,
};
pub use graph_conv::{GatConv, GcnConv, GraphConv};
pub use mappers::{GraphMapper, GridMapper, LiftMapper, MAPPER_HIDDEN};
pub use message_passing::{
    Affine, AffineLayer, EdgeMlp, LayerWeights, MessagePassing, MessagePassingConfig, Mlp,
    PositionMode, apply_affine,
};
pub use vision::{IMAGE_SIDE, ImageEncoder, VIEW_FEATURES, pixels};
