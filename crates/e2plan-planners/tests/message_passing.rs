//! The fast message passing computes the same function as the per-edge reference, with the
//! same gradients, on random graphs, batched and unbatched, in training and inference mode.

mod common;

use burn::module::Module;
use burn::tensor::{Device, Distribution, Tensor};
use e2plan_planners::{
    Aggregation, GraphBatch, MessagePassing, MessagePassingConfig, MpVinConfig, PlannerConfig,
    PolicyHead, PositionMode, SymMpVinConfig,
};
use e2plan_worlds::{GraphWorldConfig, ObstacleRule, Sample, SplitName, generate};

fn samples(n: usize, nodes: usize) -> Vec<Sample> {
    let cfg = GraphWorldConfig {
        nodes,
        obstacle_rule: ObstacleRule::Symmetric,
        ..Default::default()
    };
    (0..n)
        .map(|i| generate::graph_world_sample(&cfg, 3, SplitName::Train, i).unwrap())
        .collect()
}

fn to_vec(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn max_rel_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = a.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

fn layer(mode: PositionMode, d_in: usize, d_out: usize, device: &Device) -> MessagePassing {
    MessagePassingConfig::new(d_in, d_out, 64, mode).init(device)
}

const AGGREGATIONS: [Aggregation; 3] = [Aggregation::Sum, Aggregation::Mean, Aggregation::Max];

#[test]
fn fast_equals_reference_outputs_and_gradients() {
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(7);
    let data = samples(3, 40);
    let refs: Vec<&Sample> = data.iter().collect();
    let cases = [PositionMode::Relative, PositionMode::Absolute]
        .into_iter()
        .flat_map(|m| AGGREGATIONS.map(|a| (m, a)));
    for (mode, aggregation) in cases {
        for batch_graphs in [&refs[..1], &refs[..]] {
            let batch = GraphBatch::new(batch_graphs, &device);
            let n = batch.num_nodes();
            let mp = MessagePassingConfig::new(5, 3, 64, mode)
                .with_aggregation(aggregation)
                .init(&device);
            let mode = (mode, aggregation);
            let x: Tensor<2> =
                Tensor::random([n, 5], Distribution::Normal(0.0, 1.0), &device).require_grad();
            let probe: Tensor<2> = Tensor::random([n, 3], Distribution::Normal(0.0, 1.0), &device);
            let fast = mp.forward(&batch, x.clone(), 0);
            let slow = mp.forward_reference(&batch, x.clone(), 0);
            let err = max_rel_diff(&to_vec(fast.clone()), &to_vec(slow.clone()));
            assert!(err < 1e-4, "{mode:?}: outputs differ by {err}");
            let g_fast = (fast * probe.clone()).sum().backward();
            let g_slow = (slow * probe).sum().backward();
            let gx = (
                to_vec(x.grad(&g_fast).unwrap()),
                to_vec(x.grad(&g_slow).unwrap()),
            );
            let err = max_rel_diff(&gx.0, &gx.1);
            assert!(err < 1e-4, "{mode:?}: input gradients differ by {err}");
            // Every parameter's gradient.
            let params_fast = collect_grads(&mp, &g_fast);
            let params_slow = collect_grads(&mp, &g_slow);
            assert_eq!(params_fast.len(), params_slow.len());
            assert!(params_fast.len() >= 10);
            let global = params_slow
                .iter()
                .flatten()
                .fold(0f32, |m, x| m.max(x.abs()));
            for (k, (a, b)) in params_fast.iter().zip(&params_slow).enumerate() {
                // A floor relative to the largest gradient: the bias of a linear layer followed
                // by a training-mode batch norm has an analytic gradient of exactly zero, so
                // both sides hold only round-off there.
                let diff = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
                let scale = a.iter().chain(b).fold(0f32, |m, x| m.max(x.abs()));
                assert!(
                    diff <= 1e-3 * scale + 1e-5 * global,
                    "{mode:?}: parameter {k} gradients differ by {diff} (scale {scale}, largest {global})"
                );
            }
        }
    }
}

/// Gradients of every float parameter of a module, flattened, in visiting order.
fn collect_grads(m: &MessagePassing, grads: &burn::tensor::Gradients) -> Vec<Vec<f32>> {
    struct Collect<'a> {
        grads: &'a burn::tensor::Gradients,
        out: Vec<Vec<f32>>,
    }
    impl burn::module::ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            if let Some(g) = param.val().grad(self.grads) {
                self.out.push(g.into_data().try_to_vec::<f32>().unwrap());
            }
        }
    }
    let mut c = Collect {
        grads,
        out: Vec::new(),
    };
    m.visit(&mut c);
    c.out
}

#[test]
fn fast_and_reference_training_steps_update_the_running_statistics_alike() {
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(13);
    let data = samples(2, 40);
    let refs: Vec<&Sample> = data.iter().collect();
    let batch = GraphBatch::new(&refs, &device);
    for aggregation in AGGREGATIONS {
        let fast = MessagePassingConfig::new(2, 2, 32, PositionMode::Relative)
            .with_aggregation(aggregation)
            .init(&device);
        let slow = fast.clone();
        for step in 0..3 {
            let x: Tensor<2> = Tensor::random(
                [batch.num_nodes(), 2],
                Distribution::Normal(step as f64, 1.0),
                &device,
            );
            fast.forward(&batch, x.clone(), 0);
            slow.forward_reference(&batch, x, 0);
        }
        // Evaluation mode normalises with the running statistics only, so equal outputs
        // there mean every batch norm's running mean and variance agree.
        let (fast, slow) = (fast.valid(), slow.valid());
        let inference = GraphBatch::new(&refs, &Device::flex());
        let x = inference.features.clone();
        let a = to_vec(fast.forward_reference(&inference, x.clone(), 0));
        let b = to_vec(slow.forward_reference(&inference, x, 0));
        let err = max_rel_diff(&a, &b);
        assert!(
            err < 1e-5,
            "{aggregation:?}: running statistics differ ({err})"
        );
    }
}

#[test]
fn batched_equals_unbatched_in_inference_mode() {
    let device = Device::flex();
    let _serial = common::serial();
    device.seed(11);
    let data = samples(3, 30);
    let refs: Vec<&Sample> = data.iter().collect();
    let mp = layer(PositionMode::Relative, 2, 4, &device);
    let all = GraphBatch::new(&refs, &device);
    let out = to_vec(mp.forward(&all, all.features.clone(), 0));
    for (g, s) in refs.iter().enumerate() {
        let one = GraphBatch::new(&[*s], &device);
        let single = to_vec(mp.forward(&one, one.features.clone(), 0));
        let (a, b) = (all.node_offsets[g] * 4, all.node_offsets[g + 1] * 4);
        assert!(max_rel_diff(&out[a..b], &single) < 1e-5, "graph {g}");
    }
}

#[test]
fn relative_layer_is_translation_invariant_and_absolute_is_not() {
    let device = Device::flex();
    let _serial = common::serial();
    device.seed(5);
    let data = samples(1, 50);
    let batch = GraphBatch::new(&[&data[0]], &device);
    let mut shifted = GraphBatch::new(&[&data[0]], &device);
    shifted.positions =
        shifted.positions.clone() + Tensor::<2>::from_floats([[3.25f32, -7.5]], &device);
    for (mode, invariant) in [
        (PositionMode::Relative, true),
        (PositionMode::Absolute, false),
    ] {
        let mp = layer(mode, 2, 4, &device);
        let a = to_vec(mp.forward(&batch, batch.features.clone(), 0));
        let b = to_vec(mp.forward(&shifted, shifted.features.clone(), 0));
        let err = max_rel_diff(&a, &b);
        if invariant {
            assert!(err < 1e-5, "{mode:?}: {err}");
        } else {
            assert!(err > 1e-2, "{mode:?} should see the shift: {err}");
        }
    }
}

/// Batch norm inside value iteration: the Q layer runs K times per pass and each application
/// sees other activations (`V` starts at zero and grows). Running statistics gathered on one
/// batch (many training-mode passes) make evaluation mode reproduce training mode on that
/// batch — only because every application keeps its own statistics; with one shared
/// average the early iterations are normalised by the late ones' statistics.
#[test]
fn evaluation_reproduces_training_on_the_batch_its_statistics_came_from() {
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(17);
    let data = samples(2, 30);
    let refs: Vec<&Sample> = data.iter().collect();
    let batch = GraphBatch::new(&refs, &device);
    let inference = GraphBatch::new(&refs, &Device::flex());
    let head = PolicyHead::Continuous;
    let configs = [
        PlannerConfig::MpVin(
            MpVinConfig::new(PositionMode::Relative, head)
                .with_l_h(12)
                .with_l_q(8)
                .with_mp_h(24)
                .with_mp_q(24)
                .with_k(6)
                .with_aggregation(Aggregation::Mean),
        ),
        PlannerConfig::SymMpVin(
            SymMpVinConfig::new("d4".parse().unwrap(), PositionMode::Relative, head)
                .with_l_h(12)
                .with_l_q(8)
                .with_mp_h(16)
                .with_mp_q(16)
                .with_k(6),
        ),
    ];
    for config in configs {
        let model = config.init(&device).unwrap();
        let training = to_vec(model.forward(&batch).values);
        // Momentum 0.1: after 150 passes the initial statistics weigh 0.9¹⁵⁰ ≈ 1.4e-7.
        for _ in 0..150 {
            let _ = model.forward(&batch).values;
        }
        let evaluation = to_vec(model.valid().forward(&inference).values);
        let e = max_rel_diff(&training, &evaluation);
        assert!(
            e < 1e-3,
            "{config:?}: evaluation differs from training by {e:e}"
        );
    }
}
