//! Group pooling over field copies.

use burn::tensor::Tensor;

/// Group pooling over field copies: `[rows, n·d] → [rows, d]`, the channel-wise max over the
/// `n` fields. Equivariant when all copies carry one permutation representation (they
/// permute alike), e.g. `V = max over Q's regular fields` keeping the `|G|` group channels.
///
/// # Shapes
/// - x: `[rows, n · field_dim]`
/// - returns: `[rows, field_dim]`
pub fn max_over_copies(x: Tensor<2>, field_dim: usize) -> Tensor<2> {
    let [rows, c] = x.dims();
    x.reshape([rows, c / field_dim, field_dim])
        .max_dim(1)
        .reshape([rows, field_dim])
}
