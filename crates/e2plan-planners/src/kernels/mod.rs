//! The compute kernels of the planners on burn-flex, each with a hand-written backward
//! registered on burn's autodiff graph, and each falling back to the same function composed
//! from burn operations on any other backend (that composition is also its test oracle):
//!
//! - [`norm_act`]: batch normalisation and activation of the per-edge rows of message passing,
//!   gathered on the fly and optionally summed into the nodes (the per-edge tensor is never
//!   built);
//! - [`matmul`]: `x · w` by gemm straight into the output tensor's buffer;
//! - [`conv`]: the image encoder's convolutions, a block of views unfolded at a time;
//! - [`propagate`]: the weighted neighbour sum of GCN and GAT and GAT's attention softmax.
//!
//! The shared machinery is in [`dispatch`] (backend dispatch, autodiff recording, host
//! buffers) and [`parallel`] (fixed chunks, so that every sum is taken in the same order on
//! every machine and thread count). The crate's design notes (`docs/architecture.md`) explain
//! why each kernel exists. Everything here is crate-private: the layers of [`crate::nn`] are
//! the public face.

pub(crate) mod conv;
pub(crate) mod dispatch;
pub(crate) mod matmul;
pub(crate) mod norm_act;
pub(crate) mod parallel;
pub(crate) mod propagate;

#[cfg(test)]
mod tests;
