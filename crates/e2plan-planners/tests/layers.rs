//! The aggregations and baseline graph layers against direct per-node loops.

mod common;

use burn::tensor::{Device, Distribution, Tensor};
use e2plan_planners::{Aggregation, GraphBatch, Model};
use e2plan_worlds::{Graph, GraphWorldConfig, Sample, SplitName, generate};

fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn sample(nodes: usize, index: usize) -> Sample {
    let cfg = GraphWorldConfig {
        nodes,
        k: 4,
        extent: 6.0,
        ..Default::default()
    };
    generate::graph_world_sample(&cfg, 9, SplitName::Val, index).unwrap()
}

/// Incoming message sources per node, as the batch lays them out.
fn incoming(batch: &GraphBatch) -> Vec<Vec<(usize, usize)>> {
    let src = batch
        .src
        .clone()
        .into_data()
        .convert::<i64>()
        .try_to_vec::<i64>()
        .unwrap();
    let dst = batch
        .dst
        .clone()
        .into_data()
        .convert::<i64>()
        .try_to_vec::<i64>()
        .unwrap();
    let mut inc = vec![Vec::new(); batch.num_nodes()];
    for (e, (s, d)) in src.iter().zip(&dst).enumerate() {
        inc[*d as usize].push((e, *s as usize));
    }
    inc
}

#[test]
fn aggregations_match_loops_and_max_sends_its_gradient_to_the_winner() {
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(3);
    let data = [sample(20, 0), sample(25, 1)];
    let batch = GraphBatch::new(&[&data[0], &data[1]], &device);
    let inc = incoming(&batch);
    let e = batch.num_edges();
    let x: Tensor<2> =
        Tensor::random([e, 3], Distribution::Normal(0.0, 1.0), &device).require_grad();
    let xv = to_vec(x.clone());
    for how in [Aggregation::Sum, Aggregation::Mean, Aggregation::Max] {
        let out = batch.aggregate(x.clone(), how);
        let got = to_vec(out.clone());
        let grads = out.sum().backward();
        let g = to_vec(x.grad(&grads).unwrap());
        for (i, edges) in inc.iter().enumerate() {
            for c in 0..3 {
                let vals: Vec<f32> = edges.iter().map(|&(k, _)| xv[k * 3 + c]).collect();
                let want = match how {
                    Aggregation::Sum => vals.iter().sum::<f32>(),
                    Aggregation::Mean => vals.iter().sum::<f32>() / vals.len() as f32,
                    Aggregation::Max => vals.iter().cloned().fold(f32::MIN, f32::max),
                };
                assert!((got[i * 3 + c] - want).abs() < 1e-5, "{how:?} node {i}");
                if how == Aggregation::Max {
                    for &(k, _) in edges {
                        let expect = if xv[k * 3 + c] == want { 1.0 } else { 0.0 };
                        assert_eq!(g[k * 3 + c], expect, "max gradient, edge {k}");
                    }
                }
            }
        }
    }
}

#[test]
fn a_node_without_a_self_loop_gets_one_for_the_messages() {
    let device = Device::flex();
    let g = Graph::new(
        vec![[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]],
        vec![[0, 1], [1, 0], [1, 1], [2, 0], [2, 2]],
        2,
        vec![false; 3],
    )
    .unwrap();
    let s = Sample::new(g, vec![0.0; 3], vec![None; 3]).unwrap();
    let batch = GraphBatch::new(&[&s], &device);
    let inc = incoming(&batch);
    let sources: Vec<Vec<usize>> = inc
        .iter()
        .map(|v| v.iter().map(|p| p.1).collect())
        .collect();
    // Node 0 moves to 1 only: it hears 1 and (added) itself.
    assert_eq!(sources, vec![vec![0, 1], vec![0, 1], vec![0, 2]]);
    assert_eq!(to_vec(batch.degree.clone()), vec![2.0, 2.0, 2.0]);
}

fn rows(t: &[f32], cols: usize) -> Vec<Vec<f32>> {
    t.chunks(cols).map(|r| r.to_vec()).collect()
}

fn dot_rows(x: &[f32], w: &[Vec<f32>], col: usize) -> f32 {
    x.iter().zip(w).map(|(a, row)| a * row[col]).sum()
}

#[test]
fn gcn_and_gat_layers_match_their_formulas() {
    use e2plan_planners::{GatConv, GcnConv};
    let device = Device::flex();
    let _serial = common::serial();
    device.seed(4);
    let data = sample(18, 2);
    let batch = GraphBatch::new(&[&data], &device);
    let inc = incoming(&batch);
    let n = batch.num_nodes();
    let deg: Vec<f32> = inc.iter().map(|v| v.len() as f32).collect();
    for (d_in, d_out) in [(3, 5), (5, 2)] {
        let x: Tensor<2> = Tensor::random([n, d_in], Distribution::Normal(0.0, 1.0), &device);
        let xv = rows(&to_vec(x.clone()), d_in);
        // GCN: x'_i = Σ_j (x_j W) / sqrt(d_i d_j) + b.
        let gcn = GcnConv::new(d_in, d_out, &device);
        let w = rows(&to_vec(gcn.weight.val()), d_out);
        let b = to_vec(gcn.bias.val());
        let got = rows(&to_vec(gcn.forward(&batch, x.clone())), d_out);
        for i in 0..n {
            for c in 0..d_out {
                let want: f32 = inc[i]
                    .iter()
                    .map(|&(_, j)| dot_rows(&xv[j], &w, c) / (deg[i] * deg[j]).sqrt())
                    .sum::<f32>()
                    + b[c];
                assert!(
                    (got[i][c] - want).abs() < 1e-4,
                    "GCN node {i}: {} vs {want}",
                    got[i][c]
                );
            }
        }
        // GAT: softmax over incoming edges of LeakyReLU(a_s·h_j + a_d·h_i).
        let gat = GatConv::new(d_in, d_out, &device);
        let w = rows(&to_vec(gat.weight.val()), d_out);
        let a_s = to_vec(gat.att_src.val());
        let a_d = to_vec(gat.att_dst.val());
        let b = to_vec(gat.bias.val());
        let h: Vec<Vec<f32>> = xv
            .iter()
            .map(|x| (0..d_out).map(|c| dot_rows(x, &w, c)).collect())
            .collect();
        let score = |v: &[f32], a: &[f32]| v.iter().zip(a).map(|(x, y)| x * y).sum::<f32>();
        let got = rows(&to_vec(gat.forward(&batch, x)), d_out);
        for i in 0..n {
            let logits: Vec<f32> = inc[i]
                .iter()
                .map(|&(_, j)| {
                    let e = score(&h[j], &a_s) + score(&h[i], &a_d);
                    if e > 0.0 { e } else { 0.2 * e }
                })
                .collect();
            let z: f32 = logits.iter().map(|e| e.exp()).sum();
            for c in 0..d_out {
                let want: f32 = inc[i]
                    .iter()
                    .zip(&logits)
                    .map(|(&(_, j), e)| e.exp() / z * h[j][c])
                    .sum::<f32>()
                    + b[c];
                assert!(
                    (got[i][c] - want).abs() < 1e-4,
                    "GAT node {i}: {} vs {want}",
                    got[i][c]
                );
            }
        }
    }
}

/// The paper preset's configuration of a graph planner (R² variant, continuous actions).
fn paper_config(model: Model) -> e2plan_planners::PlannerConfig {
    use e2plan_planners::{ModelChoice, PolicyHead, Preset};
    let choice = ModelChoice::new(model, PolicyHead::Continuous);
    Preset::Paper.planner(&choice).unwrap()
}

#[test]
fn baselines_have_the_authors_parameter_counts_at_the_paper_preset() {
    let device = Device::flex();
    for (model, want) in [(Model::GcnVin, 1189), (Model::GatVin, 1571)] {
        let cfg = paper_config(model);
        assert_eq!(cfg.init(&device).unwrap().num_parameters(), want, "{model}");
    }
}

/// The authors count PyTorch parameters, which leave batch-norm buffers out; burn's
/// `num_params` counts running statistics too, and MP-VIN keeps one set per application of its
/// value-iteration layer.
#[test]
fn parameter_counts_leave_running_statistics_out_and_do_not_grow_with_k() {
    use e2plan_planners::PlannerConfig;
    let device = Device::flex();
    let PlannerConfig::MpVin(mp) = paper_config(Model::MpVin) else {
        panic!("mp-vin preset")
    };
    let counts: Vec<usize> = [1, 5, 20]
        .iter()
        .map(|&k| {
            PlannerConfig::MpVin(mp.clone().with_k(k))
                .init(&device)
                .unwrap()
                .num_parameters()
        })
        .collect();
    // Counted by hand: a message-passing layer from d to o channels with hidden width h has
    // ψ = Linear(2 + 2d, h), BN(h), Linear(h, h), BN(h), Linear(h, d) and φ = Linear(2d, h),
    // BN(h), Linear(h, h), BN(h), Linear(h, o), each BN with a scale and a shift per channel.
    let linear = |a: usize, b: usize| a * b + b;
    let mlp = |a, h, b| linear(a, h) + 2 * h + linear(h, h) + 2 * h + linear(h, b);
    let layer = |d: usize, o, h| mlp(2 + 2 * d, h, d) + mlp(2 * d, h, o);
    // H: 2 → l_h 150, R: 150 → 1, Q: 2 → l_q 40, Π: 40 → 2, hidden 256 (the authors': 842 891).
    let want = layer(2, 150, 256) + layer(150, 1, 256) + layer(2, 40, 256) + layer(40, 2, 256);
    assert_eq!(want, 836_739);
    assert_eq!(counts, vec![want; 3]);
    let planner = PlannerConfig::MpVin(mp).init(&device).unwrap();
    let burn_count = burn::module::Module::num_params(&planner);
    assert!(
        burn_count > want,
        "burn counts the running statistics: {burn_count}"
    );
}

#[test]
fn the_cpu_preset_averages_messages_the_paper_preset_sums_and_a_choice_wins() {
    use e2plan_planners::{ModelChoice, PlannerConfig, PolicyHead, Preset};
    for model in [Model::MpVin, Model::SymMpVin] {
        let choice = |aggregation| ModelChoice {
            aggregation,
            group: (model == Model::SymMpVin).then(|| "d4".parse().unwrap()),
            ..ModelChoice::new(model, PolicyHead::Continuous)
        };
        let aggregation = |preset: Preset, a| match preset.planner(&choice(a)).unwrap() {
            PlannerConfig::MpVin(c) => c.aggregation,
            PlannerConfig::SymMpVin(c) => c.aggregation,
            other => panic!("{model}: unexpected {other:?}"),
        };
        assert_eq!(
            aggregation(Preset::Paper, None),
            Aggregation::Sum,
            "{model}"
        );
        assert_eq!(aggregation(Preset::Cpu, None), Aggregation::Mean, "{model}");
        assert_eq!(
            aggregation(Preset::Cpu, Some(Aggregation::Sum)),
            Aggregation::Sum,
            "{model}"
        );
        assert_eq!(
            aggregation(Preset::Paper, Some(Aggregation::Max)),
            Aggregation::Max,
            "{model}"
        );
    }
}
