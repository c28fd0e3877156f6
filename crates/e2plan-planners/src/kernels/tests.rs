//! The fused normalise-and-activate kernel against the same function composed from burn
//! operations: outputs, batch statistics and the gradient of every input, for dense and
//! gathered rows, per-row and summed outputs, batch and running statistics, ReLU and ELU,
//! plain (one channel per field) and field-wise statistics; with and without autodiff.

use burn::tensor::{Device, Distribution, Tensor};

use super::norm_act::{Activation, NormInput, NormParams, composed, norm_act};
use crate::batch::GraphBatch;
use crate::serial;
use e2plan_worlds::{GraphWorldConfig, ObstacleRule, Sample, SplitName, generate};

fn samples() -> Vec<Sample> {
    let cfg = GraphWorldConfig {
        nodes: 30,
        obstacle_rule: ObstacleRule::Symmetric,
        ..Default::default()
    };
    (0..2)
        .map(|i| generate::graph_world_sample(&cfg, 5, SplitName::Train, i).unwrap())
        .collect()
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// `max |a − b| / max |b|`.
fn rel(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

#[derive(Clone, Copy, Debug)]
enum Rows {
    Dense,
    DenseBias,
    Edges,
}

/// Random rows `N(mean, 1.5)` that gradients are taken of.
fn tracked(shape: [usize; 2], mean: f64, device: &Device) -> Tensor<2> {
    Tensor::<2>::random(shape, Distribution::Normal(mean, 1.5), device).require_grad()
}

/// The batch of [`samples`] on `device`, seeded first.
fn seeded_batch(device: &Device, seed: u64) -> GraphBatch {
    device.seed(seed);
    let data = samples();
    let refs: Vec<&Sample> = data.iter().collect();
    GraphBatch::new(&refs, device)
}

/// Random running statistics (mean, variance) of `fields` fields.
fn running_stats(fields: usize, device: &Device) -> (Tensor<1>, Tensor<1>) {
    let mean = Tensor::<1>::random([fields], Distribution::Normal(0.5, 1.0), device);
    let var = Tensor::<1>::random([fields], Distribution::Uniform(0.5, 2.0), device);
    (mean, var)
}

/// The normalisation's parameters from `[1, fields]` γ and β.
fn norm_params(
    gamma: &Tensor<2>,
    beta: &Tensor<2>,
    field_dim: usize,
    running: &Option<(Tensor<1>, Tensor<1>)>,
) -> NormParams {
    let fields = gamma.dims()[1];
    NormParams {
        gamma: gamma.clone().reshape([fields]),
        beta: beta.clone().reshape([fields]),
        field_dim,
        epsilon: 1e-5,
        running: running.clone(),
    }
}

/// The kernel's input of kind `rows` from `a` (x or u) and `b` (the `[1, C]` bias or v).
fn norm_input<'a>(
    rows: Rows,
    a: &Tensor<2>,
    b: &Option<Tensor<2>>,
    batch: &'a GraphBatch,
) -> NormInput<'a> {
    match rows {
        Rows::Edges => NormInput::Edges {
            u: a.clone(),
            v: b.clone().unwrap(),
            batch,
        },
        Rows::Dense => NormInput::Dense {
            x: a.clone(),
            bias: None,
        },
        Rows::DenseBias => NormInput::Dense {
            x: a.clone(),
            bias: Some(b.clone().unwrap().reshape([a.dims()[1]])),
        },
    }
}

#[test]
fn fused_kernel_equals_composed_operations_with_gradients() {
    let device = Device::flex().autodiff();
    let _serial = serial();
    let batch = seeded_batch(&device, 11);
    let (n, e) = (batch.num_nodes(), batch.num_edges());
    let random = |shape, mean| tracked(shape, mean, &device);
    let mut cases = 0;
    for act in [Activation::Relu, Activation::Elu] {
        for field_dim in [1, 4] {
            let c = 3 * field_dim;
            let fields = c / field_dim;
            for running in [false, true] {
                for rows in [Rows::Dense, Rows::DenseBias, Rows::Edges] {
                    for summed in [false, true] {
                        let what = format!(
                            "{act:?} d={field_dim} running={running} {rows:?} summed={summed}"
                        );
                        let r = if matches!(rows, Rows::Edges) || summed {
                            e
                        } else {
                            n
                        };
                        let (a, b) = match rows {
                            Rows::Edges => (random([n, c], 0.5), Some(random([n, c], -0.3))),
                            Rows::Dense => (random([r, c], 2.0), None),
                            Rows::DenseBias => (random([r, c], 2.0), Some(random([1, c], 1.0))),
                        };
                        let gamma = random([1, fields], 1.0);
                        let beta = random([1, fields], 0.0);
                        let stats = running.then(|| running_stats(fields, &device));
                        // Fresh reshapes per call: burn consumes a graph in one backward pass.
                        let params = || norm_params(&gamma, &beta, field_dim, &stats);
                        let input = || norm_input(rows, &a, &b, &batch);
                        let sum_into = summed.then_some(&batch);
                        let (fast, fast_stats) = norm_act(input(), &params(), act, sum_into);
                        let (slow, slow_stats) = composed(input(), &params(), act, sum_into);
                        assert_eq!(fast.dims(), slow.dims(), "{what}");
                        let err = rel(&values(fast.clone()), &values(slow.clone()));
                        assert!(err < 1e-5, "{what}: outputs differ by {err}");
                        assert_eq!(fast_stats.is_some(), !running, "{what}");
                        if let (Some((m1, v1)), Some((m2, v2))) = (fast_stats, slow_stats) {
                            assert!(rel(&values(m1), &values(m2)) < 1e-5, "{what}: mean");
                            assert!(rel(&values(v1), &values(v2)) < 1e-5, "{what}: variance");
                        }
                        let probe = Tensor::<2>::random(
                            fast.dims(),
                            Distribution::Normal(0.0, 1.0),
                            &device,
                        );
                        let g_fast = (fast * probe.clone()).sum().backward();
                        let g_slow = (slow * probe).sum().backward();
                        let mut inputs = vec![("a", &a), ("gamma", &gamma), ("beta", &beta)];
                        if let Some(b) = &b {
                            inputs.push(("b", b));
                        }
                        let largest = |t: &Tensor<2>, g: &burn::tensor::Gradients| {
                            values(t.grad(g).expect("a gradient"))
                                .iter()
                                .fold(0f32, |m, x| m.max(x.abs()))
                        };
                        for (name, t) in inputs {
                            let gf = values(t.grad(&g_fast).expect("a gradient"));
                            let gs = values(t.grad(&g_slow).expect("a gradient"));
                            if name == "b"
                                && !running
                                && field_dim == 1
                                && !matches!(rows, Rows::Edges)
                            {
                                // A per-channel bias before per-channel batch statistics has an analytic
                                // gradient of zero: both sides must be round-off, small
                                // against the gradients of the norm's own parameters.
                                let tiny =
                                    1e-4 * (largest(&gamma, &g_slow) + largest(&beta, &g_slow));
                                let worst = gf.iter().chain(&gs).fold(0f32, |m, x| m.max(x.abs()));
                                assert!(
                                    worst <= tiny,
                                    "{what}: bias gradient {worst} is not round-off"
                                );
                                continue;
                            }
                            let diff = gf
                                .iter()
                                .zip(&gs)
                                .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
                            let scale = gs.iter().fold(0f32, |m, x| m.max(x.abs()));
                            assert!(
                                diff <= 1e-4 * scale,
                                "{what}: gradient of {name} differs by {diff} (scale {scale})"
                            );
                        }
                        cases += 1;
                    }
                }
            }
        }
    }
    assert_eq!(cases, 48);
}

/// The kernel followed by a product, with the kernel's output recomputed in the backward
/// (`norm_act_matmul`), against the kernel and the product kept apart: the same output, batch
/// statistics and gradients of every input to the bit, since the recomputation runs the same
/// chunks in the same order and the products are the same calls.
#[test]
fn recomputing_the_kernel_in_the_backward_changes_no_bit() {
    use super::matmul::matmul;
    use super::norm_act::norm_act_matmul;
    let device = Device::flex().autodiff();
    let _serial = serial();
    let batch = seeded_batch(&device, 17);
    let n = batch.num_nodes();
    let random = |shape, mean| tracked(shape, mean, &device);
    let mut cases = 0;
    for act in [Activation::Relu, Activation::Elu] {
        for field_dim in [1, 4] {
            let c = 3 * field_dim;
            let fields = c / field_dim;
            for running in [false, true] {
                for rows in [Rows::Dense, Rows::DenseBias, Rows::Edges] {
                    let what = format!("{act:?} d={field_dim} running={running} {rows:?}");
                    let (a, b) = match rows {
                        Rows::Edges => (random([n, c], 0.5), Some(random([n, c], -0.3))),
                        Rows::Dense => (random([n, c], 2.0), None),
                        Rows::DenseBias => (random([n, c], 2.0), Some(random([1, c], 1.0))),
                    };
                    let (gamma, beta) = (random([1, fields], 1.0), random([1, fields], 0.0));
                    let w = random([c, 5], 0.0);
                    let stats = running.then(|| running_stats(fields, &device));
                    let params = || norm_params(&gamma, &beta, field_dim, &stats);
                    let input = || norm_input(rows, &a, &b, &batch);
                    let (fused, fused_stats) = norm_act_matmul(input(), &params(), act, w.clone());
                    let (h, kept_stats) = norm_act(input(), &params(), act, None);
                    let kept = matmul(h, w.clone());
                    assert_eq!(
                        values(fused.clone()),
                        values(kept.clone()),
                        "{what}: output"
                    );
                    assert_eq!(fused_stats.is_some(), !running, "{what}");
                    if let (Some((m1, v1)), Some((m2, v2))) = (fused_stats, kept_stats) {
                        assert_eq!(values(m1), values(m2), "{what}: mean");
                        assert_eq!(values(v1), values(v2), "{what}: variance");
                    }
                    let probe =
                        Tensor::<2>::random(fused.dims(), Distribution::Normal(0.0, 1.0), &device);
                    let g_fused = (fused * probe.clone()).sum().backward();
                    let g_kept = (kept * probe).sum().backward();
                    let mut inputs = vec![("a", &a), ("gamma", &gamma), ("beta", &beta), ("w", &w)];
                    if let Some(b) = &b {
                        inputs.push(("b", b));
                    }
                    for (name, t) in inputs {
                        let grad = |g| values(t.grad(g).expect("a gradient"));
                        assert_eq!(grad(&g_fused), grad(&g_kept), "{what}: gradient of {name}");
                    }
                    cases += 1;
                }
            }
        }
    }
    assert_eq!(cases, 24);
}

/// ψ's per-edge work with nothing per edge kept (`edge_mlp_summed`) against its two kernels
/// and the product kept apart: the same output, both normalisations' batch statistics and
/// every gradient to the bit, with and without the hidden layer's bias, for both activations.
#[test]
fn recomputing_the_edge_rows_and_product_changes_no_bit() {
    use super::norm_act::{EdgeRows, edge_mlp_summed, norm_act_matmul};
    let device = Device::flex().autodiff();
    let _serial = serial();
    let batch = seeded_batch(&device, 23);
    let n = batch.num_nodes();
    let random = |shape, mean| tracked(shape, mean, &device);
    for act in [Activation::Relu, Activation::Elu] {
        for with_bias in [false, true] {
            let what = format!("{act:?} bias={with_bias}");
            let (c, m) = (6, 5);
            let (u, v) = (random([n, c], 0.5), random([n, c], -0.3));
            let w = random([c, m], 0.0);
            let bias = random([1, m], 1.0);
            let norms = [c, m].map(|k| (random([1, k], 1.0), random([1, k], 0.0)));
            let params = |i: usize| norm_params(&norms[i].0, &norms[i].1, 1, &None);
            let b = || with_bias.then(|| bias.clone().reshape([m]));
            let edges = || EdgeRows {
                u: u.clone(),
                v: v.clone(),
                batch: &batch,
            };
            let (fused, fused_stats) =
                edge_mlp_summed(edges(), &params(0), w.clone(), b(), &params(1), act);
            let e = edges();
            let input = NormInput::Edges {
                u: e.u,
                v: e.v,
                batch: e.batch,
            };
            let (x, s1) = norm_act_matmul(input, &params(0), act, w.clone());
            let dense = NormInput::Dense { x, bias: b() };
            let (kept, s2) = norm_act(dense, &params(1), act, Some(&batch));
            assert_eq!(
                values(fused.clone()),
                values(kept.clone()),
                "{what}: output"
            );
            for (fs, ks) in fused_stats.into_iter().zip([s1, s2]) {
                let ((m1, v1), (m2, v2)) = (fs.expect("batch stats"), ks.expect("batch stats"));
                assert_eq!(values(m1), values(m2), "{what}: mean");
                assert_eq!(values(v1), values(v2), "{what}: variance");
            }
            let probe = Tensor::<2>::random(fused.dims(), Distribution::Normal(0.0, 1.0), &device);
            let g_fused = (fused * probe.clone()).sum().backward();
            let g_kept = (kept * probe).sum().backward();
            let mut inputs = vec![("u", &u), ("v", &v), ("w", &w)];
            for (i, (gamma, beta)) in norms.iter().enumerate() {
                inputs.push((["gamma 1", "gamma 2"][i], gamma));
                inputs.push((["beta 1", "beta 2"][i], beta));
            }
            if with_bias {
                inputs.push(("bias", &bias));
            }
            for (name, t) in inputs {
                let grad = |g| values(t.grad(g).expect("a gradient"));
                assert_eq!(grad(&g_fused), grad(&g_kept), "{what}: gradient of {name}");
            }
        }
    }
}

/// In evaluation on burn-flex `edge_mlp_summed` forms, multiplies and sums the edges tile by
/// tile: the same output to the bit as its two kernels and the product run over all edges
/// (at the planners' widths too, where a difference in gemm's order of summation would
/// show), on a batch whose chunks each hold several tiles, the last one partial; and the
/// products it records are the tiles, which cover every edge once.
#[test]
fn tiling_the_edges_in_evaluation_changes_no_bit() {
    use super::matmul::record_products;
    use super::norm_act::{EdgeRows, edge_mlp_summed, norm_act_matmul};
    let device = Device::flex();
    let _serial = serial();
    device.seed(29);
    let cfg = GraphWorldConfig {
        nodes: 128,
        obstacle_rule: ObstacleRule::Symmetric,
        ..Default::default()
    };
    let data: Vec<Sample> = (0..3)
        .map(|i| generate::graph_world_sample(&cfg, 7, SplitName::Train, i).unwrap())
        .collect();
    let batch = GraphBatch::new(&data.iter().collect::<Vec<_>>(), &device);
    let (n, edges) = (batch.num_nodes(), batch.edges.num_edges());
    assert!(
        edges > 8 * 2 * 256,
        "several tiles per chunk: {edges} edges"
    );
    let random = |shape: [usize; 2], mean| {
        Tensor::<2>::random(shape, Distribution::Normal(mean, 1.5), &device)
    };
    for (c, m) in [(6, 5), (64, 64), (256, 256)] {
        for act in [Activation::Relu, Activation::Elu] {
            for with_bias in [false, true] {
                let what = format!("{c}x{m} {act:?} bias={with_bias}");
                let (u, v) = (random([n, c], 0.5), random([n, c], -0.3));
                let w = random([c, m], 0.0) / (c as f32).sqrt();
                let bias = with_bias.then(|| random([1, m], 1.0).reshape([m]));
                let params = |k: usize| {
                    let (gamma, beta) = (random([1, k], 1.0), random([1, k], 0.0));
                    norm_params(&gamma, &beta, 1, &Some(running_stats(k, &device)))
                };
                let (first, second) = (params(c), params(m));
                let rows = || EdgeRows {
                    u: u.clone(),
                    v: v.clone(),
                    batch: &batch,
                };
                let ((tiled, stats), products) = record_products(|| {
                    edge_mlp_summed(rows(), &first, w.clone(), bias.clone(), &second, act)
                });
                assert!(
                    stats.iter().all(Option::is_none),
                    "{what}: running statistics"
                );
                let input = NormInput::Edges {
                    u: u.clone(),
                    v: v.clone(),
                    batch: &batch,
                };
                let (x, _) = norm_act_matmul(input, &first, act, w.clone());
                let dense = NormInput::Dense {
                    x,
                    bias: bias.clone(),
                };
                let (whole, _) = norm_act(dense, &second, act, Some(&batch));
                assert_eq!(values(tiled), values(whole), "{what}: output");
                assert!(products.len() > 8, "{what}: tiles");
                assert!(
                    products.iter().all(|p| p.dims[1..] == [c, m] && p.spread),
                    "{what}: tiles recorded as run one per thread"
                );
                let rows: usize = products.iter().map(|p| p.dims[0]).sum();
                assert_eq!(rows, edges, "{what}: every edge once");
            }
        }
    }
}

/// Edge rows from narrow projections recomputed in the backward (`projected_summed`) against
/// the products, the bias and the kernel kept apart: the same output, batch statistics and
/// gradients to the bit, except the bias's (summed over the rows in f64 here, by burn in f32).
#[test]
fn recomputing_projected_rows_changes_no_bit() {
    use super::matmul::matmul;
    use super::norm_act::{ProjectedRows, projected_summed};
    let device = Device::flex().autodiff();
    let _serial = serial();
    let batch = seeded_batch(&device, 29);
    let n = batch.num_nodes();
    let random = |shape, mean| tracked(shape, mean, &device);
    for field_dim in [1, 4] {
        let (d, c) = (5, 8);
        let fields = c / field_dim;
        let (xu, xv, w) = (
            random([n, d], 0.3),
            random([n, d], -0.2),
            random([d, c], 0.0),
        );
        let bias = random([1, c], 0.5);
        let (gamma, beta) = (random([1, fields], 1.0), random([1, fields], 0.0));
        let params = || norm_params(&gamma, &beta, field_dim, &None);
        let rows = ProjectedRows {
            xu: xu.clone(),
            xv: xv.clone(),
            w: w.clone(),
            bias: Some(bias.clone().reshape([c])),
            batch: &batch,
        };
        let (fused, fused_stats) = projected_summed(rows, &params(), Activation::Elu);
        let u = matmul(xu.clone(), w.clone()) + bias.clone();
        let v = matmul(xv.clone(), w.clone());
        let input = NormInput::Edges {
            u,
            v,
            batch: &batch,
        };
        let (kept, kept_stats) = norm_act(input, &params(), Activation::Elu, Some(&batch));
        assert_eq!(
            values(fused.clone()),
            values(kept.clone()),
            "d={field_dim}: output"
        );
        let ((m1, v1), (m2, v2)) = (fused_stats.unwrap(), kept_stats.unwrap());
        assert_eq!(values(m1), values(m2), "d={field_dim}: mean");
        assert_eq!(values(v1), values(v2), "d={field_dim}: variance");
        let probe = Tensor::<2>::random(fused.dims(), Distribution::Normal(0.0, 1.0), &device);
        let g_fused = (fused * probe.clone()).sum().backward();
        let g_kept = (kept * probe).sum().backward();
        let grad = |t: &Tensor<2>, g| values(t.grad(g).expect("a gradient"));
        for (name, t) in [
            ("xu", &xu),
            ("xv", &xv),
            ("w", &w),
            ("gamma", &gamma),
            ("beta", &beta),
        ] {
            assert_eq!(
                grad(t, &g_fused),
                grad(t, &g_kept),
                "d={field_dim}: gradient of {name}"
            );
        }
        let (fast, slow) = (grad(&bias, &g_fused), grad(&bias, &g_kept));
        if field_dim == 1 {
            // A per-channel shift before per-channel batch statistics: the analytic gradient is
            // zero, so both sides must be round-off against the norm's own gradients.
            let largest = |v: Vec<f32>| v.iter().fold(0f32, |m, x| m.max(x.abs()));
            let tiny = 1e-4 * (largest(grad(&gamma, &g_kept)) + largest(grad(&beta, &g_kept)));
            let worst = largest(fast).max(largest(slow));
            assert!(worst <= tiny, "bias gradient {worst} is not round-off");
        } else {
            let err = rel(&fast, &slow);
            assert!(err < 1e-5, "d={field_dim}: bias gradient differs by {err}");
        }
    }
}

#[test]
fn fused_kernel_without_autodiff_equals_composed_operations() {
    let device = Device::flex();
    let _serial = serial();
    let batch = seeded_batch(&device, 3);
    let n = batch.num_nodes();
    let u = Tensor::<2>::random([n, 8], Distribution::Normal(0.0, 1.0), &device);
    let v = Tensor::<2>::random([n, 8], Distribution::Normal(1.0, 1.0), &device);
    let params = NormParams {
        gamma: Tensor::random([2], Distribution::Normal(1.0, 0.3), &device),
        beta: Tensor::random([2], Distribution::Normal(0.0, 0.3), &device),
        field_dim: 4,
        epsilon: 1e-5,
        running: None,
    };
    for summed in [false, true] {
        let input = || NormInput::Edges {
            u: u.clone(),
            v: v.clone(),
            batch: &batch,
        };
        let sum_into = summed.then_some(&batch);
        let (fast, _) = norm_act(input(), &params, Activation::Elu, sum_into);
        let (slow, _) = composed(input(), &params, Activation::Elu, sum_into);
        let err = rel(&values(fast), &values(slow));
        assert!(err < 1e-5, "summed={summed}: {err}");
    }
}

/// GCN's and GAT's propagation kernel against its composition from burn operations: the
/// output and the gradients of both inputs, with autodiff, and the output without.
#[test]
fn weighted_neighbour_sum_equals_composed_operations_with_gradients() {
    use super::propagate::{composed, weighted_sum};
    let device = Device::flex().autodiff();
    let _serial = serial();
    let batch = seeded_batch(&device, 5);
    let (n, e) = (batch.num_nodes(), batch.num_edges());
    for c in [1, 4, 9] {
        let x = Tensor::<2>::random([n, c], Distribution::Normal(0.3, 1.0), &device).require_grad();
        let w = Tensor::<2>::random([e, 1], Distribution::Normal(0.0, 1.0), &device).require_grad();
        let g = Tensor::<2>::random([n, c], Distribution::Normal(0.0, 1.0), &device);
        let run = |f: &dyn Fn() -> Tensor<2>| {
            let y = f();
            let grads = (y.clone() * g.clone()).sum().backward();
            let gx = values(x.grad(&grads).expect("dx"));
            let gw = values(w.grad(&grads).expect("dw"));
            (values(y), gx, gw)
        };
        let fast = run(&|| weighted_sum(&batch, x.clone(), w.clone()));
        let slow = run(&|| composed(&batch, x.clone(), w.clone()));
        assert!(rel(&fast.0, &slow.0) < 1e-6, "output, {c} channels");
        assert!(rel(&fast.1, &slow.1) < 1e-6, "dx, {c} channels");
        assert!(rel(&fast.2, &slow.2) < 1e-6, "dw, {c} channels");
    }
    let plain = Device::flex();
    let data = samples(); // the same graphs, on the plain device
    let batch = GraphBatch::new(&data.iter().collect::<Vec<_>>(), &plain);
    let x = Tensor::<2>::random([n, 3], Distribution::Normal(0.0, 1.0), &plain);
    let w = Tensor::<2>::random([e, 1], Distribution::Normal(0.0, 1.0), &plain);
    let (fast, slow) = (
        values(weighted_sum(&batch, x.clone(), w.clone())),
        values(composed(&batch, x, w)),
    );
    assert!(rel(&fast, &slow) < 1e-6, "without autodiff");
}

/// GAT's attention weights against their composition from burn operations: the weights and
/// the gradients of both logits, with autodiff, and the weights without.
#[test]
fn attention_weights_equal_composed_operations_with_gradients() {
    use super::propagate::{attention, attention_composed};
    let device = Device::flex().autodiff();
    let _serial = serial();
    let batch = seeded_batch(&device, 6);
    let (n, e) = (batch.num_nodes(), batch.num_edges());
    // (Not slope 1: a_dst is then a constant shift of each node's softmax, and its exact
    // gradient 0 leaves only round-off to compare.)
    for slope in [0.2, 0.5] {
        let s = Tensor::<2>::random([n, 1], Distribution::Normal(0.0, 2.0), &device).require_grad();
        let d = Tensor::<2>::random([n, 1], Distribution::Normal(0.5, 2.0), &device).require_grad();
        let g = Tensor::<2>::random([e, 1], Distribution::Normal(0.0, 1.0), &device);
        let run = |f: &dyn Fn() -> Tensor<2>| {
            let y = f();
            let grads = (y.clone() * g.clone()).sum().backward();
            let gs = values(s.grad(&grads).expect("d a_src"));
            let gd = values(d.grad(&grads).expect("d a_dst"));
            (values(y), gs, gd)
        };
        let fast = run(&|| attention(&batch, s.clone(), d.clone(), slope));
        let slow = run(&|| attention_composed(&batch, s.clone(), d.clone(), slope));
        assert!(rel(&fast.0, &slow.0) < 1e-5, "weights, slope {slope}");
        assert!(rel(&fast.1, &slow.1) < 1e-4, "d a_src, slope {slope}");
        assert!(rel(&fast.2, &slow.2) < 1e-4, "d a_dst, slope {slope}");
    }
    let plain = Device::flex();
    let data = samples(); // the same graphs, on the plain device
    let batch = GraphBatch::new(&data.iter().collect::<Vec<_>>(), &plain);
    let s = Tensor::<2>::random([n, 1], Distribution::Normal(0.0, 2.0), &plain);
    let d = Tensor::<2>::random([n, 1], Distribution::Normal(0.0, 2.0), &plain);
    let (fast, slow) = (
        values(attention(&batch, s.clone(), d.clone(), 0.2)),
        values(attention_composed(&batch, s, d, 0.2)),
    );
    assert!(rel(&fast, &slow) < 1e-5, "without autodiff");
}
