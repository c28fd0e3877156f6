//! [`Lift`]: camera-array features to regular fields of a larger group.

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use e2plan_symmetry::{Embedding, FieldType, Group, Representation, SymmetryError};

use super::linear::EquivariantLinear;

/// The lifting layer (the paper's Sec. IV-C): per-view camera features of a `K`-camera robot to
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

    /// The lift of every node's camera features.
    ///
    /// # Shapes
    /// - x: `[nodes, views, features]` (views counter-clockwise)
    /// - returns: `[nodes, fields · |G|]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<2> {
        let [n, k, c] = x.dims();
        // [views, features] → field-major [features, views]: one C_K-regular field per feature.
        self.linear.forward(x.swap_dims(1, 2).reshape([n, c * k]))
    }
}
