//! The mappers of the visual tasks (`docs/visual.md`; the paper's §V-C): per node (or grid
//! cell), the image encoder's features of its `K` views → one occupancy logit.
//!
//! - [`GraphMapper`] (the plain one): the `K` feature vectors concatenated view after view →
//!   `Linear(K·256 → 32) → BN → ReLU → Linear(32 → 1)`. Not invariant to turning the robot.
//! - [`LiftMapper`] (the equivariant one): the views' features as `C_K`-regular fields,
//!   lifted to regular fields of `G` ([`Lift`]) → ReLU → a `G`-invariant linear map to one
//!   trivial field. Turning the robot by one camera step (a cyclic shift of its views) leaves
//!   the logit unchanged, so a `G`-equivariant planner that reads it stays equivariant.
//! - [`GridMapper`] (VIN, SymVIN): per cell the `K·256` features as channels →
//!   `conv3×3 (→ 32) → BN → ReLU → conv3×3 (→ 1)`.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::nn::{BatchNorm, Linear};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use e2plan_symmetry::{FieldType, Group, Representation, SymmetryError};

use super::equivariant::{EquivariantLinear, Lift};
use super::init::{conv2d, linear};
use super::vision::{VIEW_FEATURES, batch_norm};

/// Hidden width of the mappers (the paper's 32).
pub const MAPPER_HIDDEN: usize = 32;

/// The plain graph mapper: `[nodes, K, 256]` → `[nodes]` occupancy logits.
#[derive(Module, Debug)]
pub struct GraphMapper {
    hidden: Linear,
    norm: BatchNorm,
    out: Linear,
    views: usize,
}

impl GraphMapper {
    /// A mapper for `views` cameras.
    pub fn new(views: usize, device: &Device) -> Self {
        Self {
            hidden: linear(views * VIEW_FEATURES, MAPPER_HIDDEN, device),
            norm: batch_norm(MAPPER_HIDDEN, device),
            out: linear(MAPPER_HIDDEN, 1, device),
            views,
        }
    }

    /// `[nodes, K, 256]` (views counter-clockwise) → `[nodes]`.
    pub fn forward(&self, features: Tensor<3>) -> Tensor<1> {
        let [n, k, c] = features.dims();
        let x = self.hidden.forward(features.reshape([n, k * c]));
        let x = relu(self.norm.forward(x));
        self.out.forward(x).reshape([n])
    }
}

/// The equivariant graph mapper through the lift: `[nodes, K, 256]` → `[nodes]`, invariant
/// to cyclic shifts of the views.
#[derive(Module, Debug)]
pub struct LiftMapper {
    lift: Lift,
    head: EquivariantLinear,
}

impl LiftMapper {
    /// A mapper for `views` cameras lifting to `fields` regular fields of `group`.
    ///
    /// # Errors
    /// [`SymmetryError::NotASubgroup`] unless `C_K ≤ G`.
    pub fn new(
        views: usize,
        group: Group,
        fields: usize,
        device: &Device,
    ) -> Result<Self, SymmetryError> {
        let lift = Lift::new(views, VIEW_FEATURES, group, fields, device)?;
        let hidden = FieldType::repeated(&Representation::regular(group), fields);
        let out = FieldType::repeated(&Representation::trivial(group), 1);
        Ok(Self {
            lift,
            head: EquivariantLinear::new(&hidden, &out, device)?,
        })
    }

    /// `[nodes, K, 256]` (views counter-clockwise) → `[nodes]`.
    pub fn forward(&self, features: Tensor<3>) -> Tensor<1> {
        let [n, _, _] = features.dims();
        // ReLU acts channel by channel, so it commutes with the permutations of regular fields.
        let x = relu(self.lift.forward(features));
        self.head.forward(x).reshape([n])
    }
}

/// The grid mapper of VIN and SymVIN: `[mazes, K·256, m, m]` → `[mazes, m, m]` logits.
#[derive(Module, Debug)]
pub struct GridMapper {
    hidden: Conv2d,
    norm: BatchNorm,
    out: Conv2d,
}

impl GridMapper {
    /// A mapper for `views` cameras.
    pub fn new(views: usize, device: &Device) -> Self {
        Self {
            hidden: conv2d(views * VIEW_FEATURES, MAPPER_HIDDEN, 3, true, device),
            norm: batch_norm(MAPPER_HIDDEN, device),
            out: conv2d(MAPPER_HIDDEN, 1, 3, true, device),
        }
    }

    /// `[mazes, K·256, m, m]` → `[mazes, m, m]`.
    pub fn forward(&self, features: Tensor<4>) -> Tensor<3> {
        let [b, _, h, w] = features.dims();
        let x = relu(self.norm.forward(self.hidden.forward(features)));
        self.out.forward(x).reshape([b, h, w])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// The views of every node turned by one camera step: view `v` moves to `v + 1`.
    fn shift(x: Tensor<3>) -> Tensor<3> {
        let [_, k, _] = x.dims();
        Tensor::cat(
            vec![x.clone().narrow(1, k - 1, 1), x.narrow(1, 0, k - 1)],
            1,
        )
    }

    #[test]
    fn the_lift_mapper_ignores_turns_of_the_robot_and_the_plain_one_does_not() {
        let device = Device::flex();
        let x: Tensor<3> = Tensor::random(
            [6, 4, VIEW_FEATURES],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let lifted = LiftMapper::new(4, Group::dihedral(8).unwrap(), 3, &device).unwrap();
        let (a, b) = (
            values(lifted.forward(x.clone())),
            values(lifted.forward(shift(x.clone()))),
        );
        assert_eq!(a.len(), 6);
        let worst = a
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst <= 1e-5,
            "lift mapper moved by {worst} under a view shift"
        );
        let twice = values(lifted.forward(shift(shift(x.clone()))));
        assert!(a.iter().zip(&twice).all(|(p, q)| (p - q).abs() <= 1e-5));

        let plain = GraphMapper::new(4, &device);
        let (a, b) = (
            values(plain.forward(x.clone())),
            values(plain.forward(shift(x))),
        );
        let moved = a
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0f32, f32::max);
        assert!(
            moved > 1e-3,
            "the plain mapper is not expected to be invariant"
        );
    }

    #[test]
    fn the_lift_needs_the_cameras_group_inside_the_planners() {
        let device = Device::flex();
        assert!(LiftMapper::new(4, Group::dihedral(8).unwrap(), 2, &device).is_ok());
        assert!(LiftMapper::new(4, Group::cyclic(4).unwrap(), 2, &device).is_ok());
        assert!(
            LiftMapper::new(4, Group::cyclic(6).unwrap(), 2, &device).is_err(),
            "C4 ≰ C6"
        );
    }

    #[test]
    fn the_grid_mapper_keeps_the_maze_shape() {
        let device = Device::flex();
        let x: Tensor<4> = Tensor::random(
            [2, 4 * VIEW_FEATURES, 7, 7],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        assert_eq!(GridMapper::new(4, &device).forward(x).dims(), [2, 7, 7]);
    }

    #[test]
    fn gradients_reach_every_mapper() {
        let device = Device::flex().autodiff();
        let x: Tensor<3> = Tensor::random(
            [5, 4, VIEW_FEATURES],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let lifted = LiftMapper::new(4, Group::dihedral(4).unwrap(), 2, &device).unwrap();
        let plain = GraphMapper::new(4, &device);
        let x = x.require_grad();
        let loss = lifted.forward(x.clone()).sum() + plain.forward(x.clone()).sum();
        let grads = loss.backward();
        let g = values(x.grad(&grads).expect("a gradient"));
        assert!(g.iter().any(|v| *v != 0.0));
    }
}
