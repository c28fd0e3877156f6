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
use super::init::{KAIMING_NORMAL, conv2d, linear};
use super::vision::{batch_norm, convolve, convolve_norm_relu, geometry};
use crate::kernels::conv::Layout;

/// Hidden width of the mappers (the paper's 32).
pub const MAPPER_HIDDEN: usize = 32;

/// The plain graph mapper: `[nodes, K, 256]` → `[nodes]` occupancy logits.
#[derive(Module, Debug)]
pub struct GraphMapper {
    hidden: Linear,
    norm: BatchNorm,
    out: Linear,
    views: usize,
    targets: usize,
}

impl GraphMapper {
    /// A mapper for `views` cameras of `width` features each ([`super::VIEW_FEATURES`] from
    /// the image encoder), and a one-hot of `targets` categories beside them (0: none).
    pub fn new(views: usize, width: usize, targets: usize, device: &Device) -> Self {
        Self {
            hidden: linear(views * width + targets, MAPPER_HIDDEN, device),
            norm: batch_norm(MAPPER_HIDDEN, device),
            out: linear(MAPPER_HIDDEN, 1, device),
            views,
            targets,
        }
    }

    /// `[nodes, K, 256]` (views counter-clockwise), and the target one-hot `[nodes, T]` of a
    /// mapper built with targets → `[nodes]`.
    ///
    /// # Panics
    /// If the mapper was built with targets and none are given.
    pub fn forward(&self, features: Tensor<3>, targets: Option<Tensor<2>>) -> Tensor<1> {
        let [n, k, c] = features.dims();
        let mut x = features.reshape([n, k * c]);
        if self.targets > 0 {
            let t = targets.expect("a mapper built with targets is given them");
            x = Tensor::cat(vec![x, t], 1);
        }
        let x = relu(self.norm.forward(self.hidden.forward(x)));
        self.out.forward(x).reshape([n])
    }
}

/// The equivariant graph mapper through the lift: `[nodes, K, 256]` → `[nodes]`, invariant
/// to cyclic shifts of the views.
#[derive(Module, Debug)]
pub struct LiftMapper {
    lift: Lift,
    /// With targets: `[regular fields ⊕ T trivial fields]` → regular fields, before the head
    /// (the one-hot is invariant, so the mapper stays so).
    mix: Option<EquivariantLinear>,
    head: EquivariantLinear,
}

impl LiftMapper {
    /// A mapper for `views` cameras of `width` features each lifting to `fields` regular
    /// fields of `group`, with a one-hot of `targets` categories (trivial fields) mixed in
    /// after the lift (0: none).
    ///
    /// # Errors
    /// [`SymmetryError::NotASubgroup`] unless `C_K ≤ G`.
    pub fn new(
        views: usize,
        width: usize,
        group: Group,
        fields: usize,
        targets: usize,
        device: &Device,
    ) -> Result<Self, SymmetryError> {
        let lift = Lift::new(views, width, group, fields, device)?;
        let hidden = FieldType::repeated(&Representation::regular(group), fields);
        let out = FieldType::repeated(&Representation::trivial(group), 1);
        let mix = if targets > 0 {
            let given = FieldType::repeated(&Representation::trivial(group), targets);
            Some(EquivariantLinear::new(
                &hidden.concat(&given)?,
                &hidden,
                device,
            )?)
        } else {
            None
        };
        Ok(Self {
            lift,
            mix,
            head: EquivariantLinear::new(&hidden, &out, device)?,
        })
    }

    /// `[nodes, K, 256]` (views counter-clockwise), and the target one-hot `[nodes, T]` of a
    /// mapper built with targets → `[nodes]`.
    ///
    /// # Panics
    /// If the mapper was built with targets and none are given.
    pub fn forward(&self, features: Tensor<3>, targets: Option<Tensor<2>>) -> Tensor<1> {
        let [n, _, _] = features.dims();
        // ReLU acts channel by channel, so it commutes with the permutations of regular fields.
        let mut x = relu(self.lift.forward(features));
        if let Some(mix) = &self.mix {
            let t = targets.expect("a mapper built with targets is given them");
            x = relu(mix.forward(Tensor::cat(vec![x, t], 1)));
        }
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
    /// A mapper for `views` cameras of `width` features each.
    pub fn new(views: usize, width: usize, device: &Device) -> Self {
        Self {
            hidden: conv2d(
                views * width,
                MAPPER_HIDDEN,
                3,
                true,
                KAIMING_NORMAL,
                device,
            ),
            norm: batch_norm(MAPPER_HIDDEN, device),
            out: conv2d(MAPPER_HIDDEN, 1, 3, true, KAIMING_NORMAL, device),
        }
    }

    /// `[mazes, K·256, m, m]` → `[mazes, m, m]`.
    pub fn forward(&self, features: Tensor<4>) -> Tensor<3> {
        let [b, c, h, w] = features.dims();
        let rows = features.permute([0, 2, 3, 1]).reshape([b * h * w, c]);
        self.forward_rows(rows, b, h, w).reshape([b, h, w])
    }

    /// The same map from the cells' features as rows, `[mazes · h · w, K·256]` (maze, then
    /// row, then column: how a batch of grid graphs holds its nodes) → `[mazes · h · w]`. The
    /// convolutions run as unfolded products on channels-last rows (`kernels::conv`), the
    /// hidden layer's bias, batch norm and ReLU as one fused kernel.
    pub fn forward_rows(&self, rows: Tensor<2>, mazes: usize, h: usize, w: usize) -> Tensor<1> {
        let [cells, _] = rows.dims();
        let g = |conv| geometry(conv, mazes, h, w, Layout::ChannelsLast);
        let x = convolve_norm_relu(&self.hidden, &self.norm, rows, g(&self.hidden));
        convolve(&self.out, x, g(&self.out)).reshape([cells])
    }
}

#[cfg(test)]
mod tests {
    use super::super::vision::VIEW_FEATURES;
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
        let lifted =
            LiftMapper::new(4, VIEW_FEATURES, Group::dihedral(8).unwrap(), 3, 0, &device).unwrap();
        let (a, b) = (
            values(lifted.forward(x.clone(), None)),
            values(lifted.forward(shift(x.clone()), None)),
        );
        assert_eq!(a.len(), 6);
        let worst = largest_gap(&a, &b);
        assert!(
            worst <= 1e-5,
            "lift mapper moved by {worst} under a view shift"
        );
        let twice = values(lifted.forward(shift(shift(x.clone())), None));
        assert!(a.iter().zip(&twice).all(|(p, q)| (p - q).abs() <= 1e-5));

        let plain = GraphMapper::new(4, VIEW_FEATURES, 0, &device);
        let (a, b) = (
            values(plain.forward(x.clone(), None)),
            values(plain.forward(shift(x), None)),
        );
        let moved = largest_gap(&a, &b);
        assert!(
            moved > 1e-3,
            "the plain mapper is not expected to be invariant"
        );
    }

    /// The largest absolute difference between two equally long lists of values.
    fn largest_gap(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0f32, f32::max)
    }

    fn one_hot(index: &[usize], of: usize, device: &Device) -> Tensor<2> {
        let mut rows = vec![0.0f32; index.len() * of];
        for (i, &c) in index.iter().enumerate() {
            rows[i * of + c] = 1.0;
        }
        Tensor::from_data(
            burn::tensor::TensorData::new(rows, [index.len(), of]),
            device,
        )
    }

    /// Semantic level b: the target one-hot reaches both mappers' logits, and the lift
    /// mapper stays invariant to turns of the robot with it (the one-hot is a trivial field).
    #[test]
    fn the_target_category_changes_the_logits_and_the_lift_stays_invariant() {
        let device = Device::flex();
        let x: Tensor<3> = Tensor::random(
            [6, 4, VIEW_FEATURES],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let (red, green) = (one_hot(&[0; 6], 3, &device), one_hot(&[1; 6], 3, &device));
        let lifted =
            LiftMapper::new(4, VIEW_FEATURES, Group::dihedral(8).unwrap(), 3, 3, &device).unwrap();
        let a = values(lifted.forward(x.clone(), Some(red.clone())));
        let b = values(lifted.forward(shift(x.clone()), Some(red.clone())));
        let worst = largest_gap(&a, &b);
        assert!(worst <= 1e-5, "lift mapper with a target moved by {worst}");
        let c = values(lifted.forward(x.clone(), Some(green.clone())));
        assert!(
            a.iter().zip(&c).any(|(p, q)| (p - q).abs() > 1e-4),
            "target ignored"
        );
        let plain = GraphMapper::new(4, VIEW_FEATURES, 3, &device);
        let (p, q) = (
            values(plain.forward(x.clone(), Some(red))),
            values(plain.forward(x, Some(green))),
        );
        assert!(
            p.iter().zip(&q).any(|(u, v)| (u - v).abs() > 1e-4),
            "target ignored"
        );
    }

    #[test]
    fn the_lift_needs_the_cameras_group_inside_the_planners() {
        let device = Device::flex();
        assert!(
            LiftMapper::new(4, VIEW_FEATURES, Group::dihedral(8).unwrap(), 2, 0, &device).is_ok()
        );
        assert!(
            LiftMapper::new(4, VIEW_FEATURES, Group::cyclic(4).unwrap(), 2, 3, &device).is_ok()
        );
        assert!(
            LiftMapper::new(4, VIEW_FEATURES, Group::cyclic(6).unwrap(), 2, 0, &device).is_err(),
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
        assert_eq!(
            GridMapper::new(4, VIEW_FEATURES, &device).forward(x).dims(),
            [2, 7, 7]
        );
    }

    /// The unfolded products and the fused batch norm compute burn's convolutions, batch
    /// norm and ReLU: outputs and the gradients of the features and both kernels, training.
    #[test]
    fn the_grid_mapper_is_its_convolutions() {
        let device = Device::flex().autodiff();
        let m = GridMapper::new(2, VIEW_FEATURES, &device);
        let x: Tensor<4> = Tensor::random(
            [3, 2 * VIEW_FEATURES, 5, 6],
            Distribution::Normal(0.0, 1.0),
            &device,
        )
        .require_grad();
        let ours = m.forward(x.clone());
        let theirs = m
            .out
            .forward(relu(m.norm.forward(m.hidden.forward(x.clone()))))
            .reshape([3, 5, 6]);
        let gap = |a: Vec<f32>, b: Vec<f32>| {
            let scale = b.iter().fold(1f32, |s, v| s.max(v.abs()));
            a.iter()
                .zip(&b)
                .fold(0f32, |g, (p, q)| g.max((p - q).abs()))
                / scale
        };
        assert!(gap(values(ours.clone()), values(theirs.clone())) < 1e-5);
        let (ga, gb) = (ours.sum().backward(), theirs.sum().backward());
        assert!(gap(values(x.grad(&ga).unwrap()), values(x.grad(&gb).unwrap())) < 1e-4);
        for w in [m.hidden.weight.val(), m.out.weight.val()] {
            let (a, b) = (w.grad(&ga).unwrap(), w.grad(&gb).unwrap());
            assert!(gap(values(a), values(b)) < 1e-4);
        }
    }

    #[test]
    fn gradients_reach_every_mapper() {
        let device = Device::flex().autodiff();
        let x: Tensor<3> = Tensor::random(
            [5, 4, VIEW_FEATURES],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let lifted =
            LiftMapper::new(4, VIEW_FEATURES, Group::dihedral(4).unwrap(), 2, 3, &device).unwrap();
        let plain = GraphMapper::new(4, VIEW_FEATURES, 3, &device);
        let x = x.require_grad();
        let t = one_hot(&[0, 1, 2, 0, 1], 3, &device);
        let loss = lifted.forward(x.clone(), Some(t.clone())).sum()
            + plain.forward(x.clone(), Some(t)).sum();
        let grads = loss.backward();
        let g = values(x.grad(&grads).expect("a gradient"));
        assert!(g.iter().any(|v| *v != 0.0));
    }
}
