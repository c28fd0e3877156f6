//! Exact equivariance, proven by tests that can fail: every layer type and the whole
//! Sym-MP-VIN planner under every element of C4, D4, C8 and D8, in training and evaluation
//! mode, with random and trained weights; plain MP-VIN R² translation invariant and not
//! rotation equivariant (so the checker can fail).

mod common;

use burn::module::Module;
use burn::tensor::activation::elu;
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use e2plan_planners::{
    Aggregation, CheckOptions, EquivariantLinear, FieldBatchNorm, GraphBatch, Mode, MpVinConfig,
    OptimizerSettings, Planner, PlannerConfig, PolicyHead, PositionMode, SymMpVinConfig, Trainer,
    Transform, check_equivariance, max_over_copies, regular_fields, sym_message_passing,
};
use e2plan_symmetry::{Element, Embedding, FieldType, Group, Representation};
use e2plan_worlds::{GraphWorldConfig, Sample, SplitSizes, generate};

const GROUPS: [&str; 4] = ["c4", "d4", "c8", "d8"];

fn group(name: &str) -> Group {
    name.parse().unwrap()
}

fn host(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// `x ρ(g)ᵀ`: `ρ(g)` applied to every row.
fn act(t: &FieldType, g: Element, x: &[f32]) -> Vec<f32> {
    let m = t.matrix(g);
    let d = t.dim();
    x.chunks(d)
        .flat_map(|row| {
            (0..d)
                .map(|a| (0..d).map(|c| m[(a, c)] * f64::from(row[c])).sum::<f64>() as f32)
                .collect::<Vec<_>>()
        })
        .collect()
}

fn tensor(x: Vec<f32>, cols: usize, device: &Device) -> Tensor<2> {
    let rows = x.len() / cols;
    Tensor::from_data(TensorData::new(x, [rows, cols]), device)
}

/// `max |a − b| / max |b|`.
fn rel(a: &[f32], b: &[f32]) -> f32 {
    let d = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
    let s = b.iter().fold(0f32, |m, y| m.max(y.abs()));
    d / s.max(1e-12)
}

fn random(rows: usize, cols: usize, device: &Device) -> Vec<f32> {
    host(Tensor::random(
        [rows, cols],
        Distribution::Normal(0.5, 1.0),
        device,
    ))
}

/// `f(ρ_in(g) x) = ρ_out(g) f(x)` for every element, to relative `tol`.
fn assert_commutes(
    name: &str,
    grp: Group,
    t_in: &FieldType,
    t_out: &FieldType,
    x: &[f32],
    tol: f32,
    f: impl Fn(Vec<f32>) -> Vec<f32>,
) {
    let base = f(x.to_vec());
    for g in grp.elements() {
        let moved = f(act(t_in, g, x));
        let want = act(t_out, g, &base);
        let e = rel(&moved, &want);
        assert!(
            e <= tol,
            "{name} under {grp} element {g}: relative error {e:e}"
        );
    }
}

fn mixed_types(grp: Group) -> (FieldType, FieldType) {
    let (tri, std, reg) = (
        Representation::trivial(grp),
        Representation::standard(grp),
        Representation::regular(grp),
    );
    let act = Representation::grid_actions(grp).unwrap();
    let t_in = FieldType::new(
        grp,
        vec![
            std.clone(),
            tri.clone(),
            tri.clone(),
            reg.clone(),
            reg.clone(),
            reg.clone(),
            act.clone(),
        ],
    )
    .unwrap();
    let t_out = FieldType::new(grp, vec![reg.clone(), reg, std, tri, act]).unwrap();
    (t_in, t_out)
}

#[test]
fn equivariant_linear_commutes_with_every_element_and_exports_to_a_dense_layer() {
    let device = Device::flex();
    let _serial = common::serial();
    device.seed(1);
    for name in GROUPS {
        let grp = group(name);
        let (t_in, t_out) = mixed_types(grp);
        let layer = EquivariantLinear::new(&t_in, &t_out, &device).unwrap();
        let x = random(7, t_in.dim(), &device);
        assert_commutes("EquivariantLinear", grp, &t_in, &t_out, &x, 1e-5, |x| {
            host(layer.forward(tensor(x, t_in.dim(), &device)))
        });
        // The free parameters are exactly the Hom basis plus one bias per invariant
        // direction of each output field.
        let basis = e2plan_symmetry::FieldBasis::new(&t_in, &t_out)
            .unwrap()
            .dim();
        let invariant: usize = t_out
            .fields()
            .iter()
            .map(Representation::trivial_multiplicity)
            .sum();
        assert_eq!(
            burn::module::Module::num_params(&layer),
            basis + invariant,
            "{name}"
        );
        // Export: the same outputs from a plain dense Linear.
        let dense = layer.export();
        let xt = tensor(x.clone(), t_in.dim(), &device);
        let e = rel(&host(dense.forward(xt.clone())), &host(layer.forward(xt)));
        assert!(e < 1e-6, "{name}: exported layer differs by {e:e}");
    }
}

#[test]
fn a_map_between_types_without_equivariant_maps_is_refused() {
    let grp = group("d8");
    let tri = FieldType::repeated(&Representation::trivial(grp), 2);
    let std = FieldType::repeated(&Representation::standard(grp), 1);
    let err = EquivariantLinear::new(&tri, &std, &Device::flex()).unwrap_err();
    assert!(err.to_string().contains("no non-zero equivariant"), "{err}");
    let err = FieldBatchNorm::new(&std, 1, &Device::flex()).unwrap_err();
    assert!(err.to_string().contains("permutation"), "{err}");
}

#[test]
fn fan_in_initialisation_keeps_unit_scale_through_depth() {
    let device = Device::flex();
    let _serial = common::serial();
    device.seed(3);
    let grp = group("d8");
    let reg = Representation::regular(grp);
    let types = [
        FieldType::new(
            grp,
            vec![Representation::standard(grp), Representation::trivial(grp)],
        )
        .unwrap(),
        FieldType::repeated(&reg, 20),
        FieldType::repeated(&reg, 30),
        FieldType::repeated(&reg, 12),
        FieldType::repeated(&reg, 25),
    ];
    let moment = |x: &Tensor<2>| -> f32 {
        x.clone()
            .square()
            .mean()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()[0]
    };
    let mut x = Tensor::random(
        [4000, types[0].dim()],
        Distribution::Normal(0.0, 1.0),
        &device,
    );
    let first = moment(&x);
    for w in types.windows(2) {
        let before = moment(&x);
        x = EquivariantLinear::new(&w[0], &w[1], &device)
            .unwrap()
            .forward(x);
        // One layer's gain is a sum of ~200 squared random coefficients: ±10 % (1σ).
        let gain = moment(&x) / before;
        assert!(
            (0.6..1.6).contains(&gain),
            "gain {gain} into {}",
            w[1].dim()
        );
    }
    let total = moment(&x) / first;
    assert!((0.4..2.5).contains(&total), "gain {total} through 4 layers");
}

#[test]
fn field_batch_norm_elu_and_pooling_commute_in_both_modes_and_export() {
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(4);
    for name in GROUPS {
        let grp = group(name);
        let reg = Representation::regular(grp);
        let t = FieldType::repeated(&reg, 5);
        // Two applications per pass: the second one's running statistics are tested.
        let bn = FieldBatchNorm::new(&t, 2, &device).unwrap();
        let x = random(64, t.dim(), &device);
        // Training mode: batch statistics.
        assert_commutes("FieldBatchNorm+ELU (train)", grp, &t, &t, &x, 1e-5, |x| {
            host(elu(bn.forward(tensor(x, t.dim(), &device), 1), 1.0))
        });
        let eval = burn::module::Module::valid(&bn);
        let plain = Device::flex();
        assert_commutes("FieldBatchNorm (eval)", grp, &t, &t, &x, 1e-5, |x| {
            host(eval.forward(tensor(x, t.dim(), &plain), 1))
        });
        let dense = eval.export();
        let xt = tensor(x.clone(), t.dim(), &plain);
        let e = rel(
            &host(dense.forward(xt.clone(), 1)),
            &host(eval.forward(xt, 1)),
        );
        assert!(e < 1e-6, "{name}: exported batch norm differs by {e:e}");
        let one = FieldType::repeated(&reg, 1);
        assert_commutes("max over copies", grp, &t, &one, &x, 0.0, |x| {
            host(max_over_copies(tensor(x, t.dim(), &plain), grp.order()))
        });
    }
}

fn graphs(nodes: usize, count: usize, seed: u64) -> Vec<Sample> {
    let cfg = GraphWorldConfig {
        nodes,
        k: 6,
        extent: 8.0,
        ..Default::default()
    };
    let sizes = SplitSizes {
        train: count,
        val: 0,
        test: 0,
    };
    generate::graph_world(&cfg, sizes, seed, &|_| {})
        .unwrap()
        .train
}

fn moved_batch(samples: &[Sample], grp: Group, g: Element, device: &Device) -> GraphBatch {
    let refs: Vec<&Sample> = samples.iter().collect();
    let mut batch = GraphBatch::new(&refs, device);
    let centre = [3.5, -1.25];
    let p: Vec<f32> = samples
        .iter()
        .flat_map(|s| s.graph().positions().iter())
        .flat_map(|p| {
            let d = [f64::from(p[0]) - centre[0], f64::from(p[1]) - centre[1]];
            let q = grp.act(g, d);
            [(q[0] + centre[0]) as f32, (q[1] + centre[1]) as f32]
        })
        .collect();
    batch.positions = tensor(p, 2, device);
    batch
}

#[test]
fn message_passing_layer_is_equivariant_and_fast_equals_reference() {
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(5);
    let samples = graphs(20, 2, 1);
    for name in GROUPS {
        let grp = group(name);
        let reg = Representation::regular(grp);
        let t_in = FieldType::repeated(&reg, 2);
        let t_out = FieldType::new(grp, vec![reg.clone(), Representation::standard(grp)]).unwrap();
        // Rotations about the origin for absolute positions; about any point for relative.
        for (positions, aggregation) in [
            (PositionMode::Relative, Aggregation::Sum),
            (PositionMode::Relative, Aggregation::Max),
            (PositionMode::Absolute, Aggregation::Mean),
        ] {
            let layer =
                sym_message_passing(&t_in, &t_out, 3, positions, aggregation, 1, &device).unwrap();
            let n: usize = samples.iter().map(|s| s.graph().num_nodes()).sum();
            let x = random(n, t_in.dim(), &device);
            let run = |g: Element, x: Vec<f32>, reference: bool| {
                let batch = if positions == PositionMode::Relative {
                    moved_batch(&samples, grp, g, &device)
                } else {
                    // About the origin.
                    let refs: Vec<&Sample> = samples.iter().collect();
                    let mut b = GraphBatch::new(&refs, &device);
                    let p: Vec<f32> = samples
                        .iter()
                        .flat_map(|s| s.graph().positions().iter())
                        .flat_map(|p| {
                            let q = grp.act(g, [f64::from(p[0]), f64::from(p[1])]);
                            [q[0] as f32, q[1] as f32]
                        })
                        .collect();
                    b.positions = tensor(p, 2, &device);
                    b
                };
                let f = tensor(x, t_in.dim(), &device);
                host(if reference {
                    layer.forward_reference(&batch, f, 0)
                } else {
                    layer.forward(&batch, f, 0)
                })
            };
            let base = run(grp.identity(), x.clone(), false);
            for g in grp.elements() {
                let moved = run(g, act(&t_in, g, &x), false);
                let e = rel(&moved, &act(&t_out, g, &base));
                assert!(e < 1e-5, "{name} {positions:?} {aggregation:?} {g}: {e:e}");
            }
            let e = rel(&run(grp.identity(), x.clone(), true), &base);
            assert!(
                e < 1e-5,
                "{name} {positions:?} {aggregation:?}: fast vs reference {e:e}"
            );
        }
    }
}

#[test]
fn fast_sym_message_passing_has_the_reference_gradients() {
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(6);
    let samples = graphs(20, 2, 2);
    let refs: Vec<&Sample> = samples.iter().collect();
    let batch = GraphBatch::new(&refs, &device);
    let grp = group("d4");
    let t = FieldType::repeated(&Representation::regular(grp), 2);
    let layer = sym_message_passing(
        &t,
        &t,
        3,
        PositionMode::Relative,
        Aggregation::Sum,
        1,
        &device,
    )
    .unwrap();
    let n = batch.num_nodes();
    let x = random(n, t.dim(), &device);
    let grads = |reference: bool| {
        let f = tensor(x.clone(), t.dim(), &device).require_grad();
        let out = if reference {
            layer.forward_reference(&batch, f.clone(), 0)
        } else {
            layer.forward(&batch, f.clone(), 0)
        };
        let g = out.square().sum().backward();
        host(f.grad(&g).unwrap())
    };
    let (fast, slow) = (grads(false), grads(true));
    let e = rel(&fast, &slow);
    assert!(e < 1e-4, "input gradients differ by {e:e}");
}

fn small_sym(grp: Group, positions: PositionMode, head: PolicyHead) -> PlannerConfig {
    PlannerConfig::SymMpVin(
        SymMpVinConfig::new(grp, positions, head)
            .with_l_h(12)
            .with_l_q(8)
            .with_mp_h(24)
            .with_mp_q(24)
            .with_k(3),
    )
}

fn assert_exact(
    config: &PlannerConfig,
    model: &e2plan_planners::Planner,
    samples: &[Sample],
    grp: Group,
    what: &str,
) {
    for mode in [Mode::Train, Mode::Eval] {
        let report =
            check_equivariance(config, model, samples, grp, mode, &CheckOptions::default())
                .unwrap();
        let worst = report.worst().unwrap();
        assert!(
            report.passes(1e-4),
            "{what} {grp} {mode:?}: worst {:?} relative {:e} ({})",
            worst.transform,
            worst.max_rel,
            worst.worst_quantity
        );
        // Every element was checked (and translations for R²).
        let elements = report
            .checks
            .iter()
            .filter(|c| matches!(c.transform, Transform::Element { .. }))
            .count();
        assert_eq!(elements, grp.order());
    }
}

#[test]
fn whole_sym_mp_vin_is_equivariant_with_random_and_trained_weights() {
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(7);
    let train = graphs(24, 8, 3);
    let check = graphs(24, 2, 4);
    for name in GROUPS {
        let grp = group(name);
        for (positions, head) in [
            (PositionMode::Relative, PolicyHead::Continuous),
            (PositionMode::Absolute, PolicyHead::Continuous),
            (PositionMode::Relative, PolicyHead::Discrete),
        ] {
            let config = small_sym(grp, positions, head);
            let model = config.init(&device).unwrap();
            let what = format!("random {positions:?} {head:?}");
            assert_exact(&config, &model, &check, grp, &what);
            if head == PolicyHead::Discrete {
                continue; // the discrete head is trained on grids elsewhere
            }
            let settings = OptimizerSettings {
                learning_rate: 1e-2,
                batch_size: 4,
                ..OptimizerSettings::paper()
            };
            let mut trainer = Trainer::new(model, settings, head);
            // 20 steps: enough for the running statistics to leave their initial values.
            for epoch in 0..10 {
                trainer.epoch(&train, 0, epoch, &device);
            }
            let what = format!("trained {positions:?} {head:?}");
            assert_exact(&config, &trainer.model, &check, grp, &what);
        }
    }
}

#[test]
fn plain_mp_vin_r2_is_translation_invariant_but_not_rotation_equivariant() {
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(8);
    let check = graphs(24, 2, 5);
    let config = PlannerConfig::MpVin(
        MpVinConfig::new(PositionMode::Relative, PolicyHead::Continuous)
            .with_l_h(12)
            .with_l_q(8)
            .with_mp_h(24)
            .with_mp_q(24)
            .with_k(3),
    );
    let model = config.init(&device).unwrap();
    for mode in [Mode::Train, Mode::Eval] {
        let report = check_equivariance(
            &config,
            &model,
            &check,
            group("d8"),
            mode,
            &CheckOptions::default(),
        )
        .unwrap();
        for c in &report.checks {
            match c.transform {
                Transform::Translation { .. } => {
                    assert!(
                        c.max_rel < 1e-4,
                        "{mode:?}: translation error {:e}",
                        c.max_rel
                    )
                }
                Transform::Element { ref element } if element != "e" => {
                    assert!(c.max_rel > 1e-2, "{mode:?}: {element} looks equivariant")
                }
                _ => {}
            }
        }
        assert!(!report.passes(1e-4));
    }
}

#[test]
fn paper_widths_follow_the_square_root_rule() {
    let d8 = group("d8");
    assert_eq!(
        [256, 150, 40].map(|w| regular_fields(w, d8)),
        [65, 38, 11],
        "int(w / √|G|) + 1 regular fields"
    );
    let config = SymMpVinConfig::new(d8, PositionMode::Relative, PolicyHead::Continuous);
    let t = config.types().unwrap();
    assert_eq!(
        (t.latent.dim(), t.q.dim(), t.value.dim()),
        (38 * 16, 11 * 16, 16)
    );
    let err = SymMpVinConfig::new(group("c6"), PositionMode::Relative, PolicyHead::Discrete)
        .types()
        .unwrap_err();
    assert!(err.to_string().contains("multiple of 4"), "{err}");
}

#[test]
fn the_lift_is_exact_for_the_camera_rotations_only_and_needs_a_subgroup() {
    use e2plan_planners::Lift;
    use e2plan_symmetry::Embedding;
    let device = Device::flex();
    let _serial = common::serial();
    device.seed(9);
    let (views, features, fields) = (4, 3, 2);
    for name in ["c4", "d4", "c8", "d8"] {
        let grp = group(name);
        let lift = Lift::new(views, features, grp, fields, &device).unwrap();
        let cameras = Group::cyclic(views).unwrap();
        let embedding = Embedding::new(cameras, grp).unwrap();
        let out = FieldType::repeated(&Representation::regular(grp), fields);
        let nodes = 5;
        // Per-view features [nodes, views, features].
        let x = host(
            Tensor::<2>::random(
                [nodes, views * features],
                Distribution::Normal(0.0, 1.0),
                &device,
            )
            .clone(),
        );
        let run = |x: &[f32]| {
            let t: Tensor<3> = Tensor::from_data(
                TensorData::new(x.to_vec(), [nodes, views, features]),
                &device,
            );
            host(lift.forward(t))
        };
        let base = run(&x);
        // Turning the robot by one camera step moves view v to v + 1.
        for k in 0..views {
            let mut turned = vec![0.0; x.len()];
            for n in 0..nodes {
                for v in 0..views {
                    for c in 0..features {
                        turned[(n * views + (v + k) % views) * features + c] =
                            x[(n * views + v) * features + c];
                    }
                }
            }
            let g = embedding.map(cameras.rotation(k));
            let e = rel(&run(&turned), &act(&out, g, &base));
            assert!(e < 1e-5, "{name}: camera step {k} ({g}): {e:e}");
        }
        // Nothing ties the lift to the rest of G: the output of a robot that sees the same in
        // every direction is invariant under the camera rotations, and measurably not under
        // the elements of G outside C_4.
        let same: Vec<f32> = (0..nodes * views * features)
            .map(|i| x[(i / (views * features)) * views * features + i % features])
            .collect();
        let still = run(&same);
        for g in grp.elements() {
            let e = rel(&act(&out, g, &still), &still);
            if embedding.subgroup().contains(g) {
                assert!(e < 1e-5, "{name}: {g} ∈ C4 moved the output by {e:e}");
            } else {
                assert!(
                    e > 1e-2,
                    "{name}: {g} ∉ C4 left the output unchanged ({e:e})"
                );
            }
        }
    }
    let err = Lift::new(4, 3, group("c6"), 2, &device).unwrap_err();
    assert!(err.to_string().contains("not a subgroup"), "{err}");
}

/// The worst relative error, over the elements `h` of `exact` (a subgroup of the planner's
/// group `G` that maps the grid onto itself), of `forward` on mazes turned by `h` against its
/// outputs `R, V, Q` transformed by `types` (fields of `G`, acted on by `h`'s image) and the
/// actions by `actions` (a field of the subgroup), moved to the turned cells.
fn grid_equivariance_error(
    mazes: &[Sample],
    m: usize,
    exact: &Embedding,
    types: &[FieldType; 3],
    actions: &FieldType,
    forward: impl Fn(&GraphBatch) -> e2plan_planners::PlannerOutput,
    device: &Device,
) -> f32 {
    use burn::tensor::Int;
    let refs: Vec<&Sample> = mazes.iter().collect();
    let outputs = |batch: &GraphBatch| {
        let out = forward(batch);
        [out.reward, out.values, out.q, out.actions].map(host)
    };
    let base = outputs(&GraphBatch::new(&refs, device));
    let h = (m as f64 - 1.0) / 2.0;
    let grp = exact.parent();
    let mut worst = 0f32;
    for sub in exact.sub().elements() {
        let g = exact.map(sub);
        // Node (r, c) moves to the cell g·(r − h, c − h) + h, in every maze of the batch.
        let mut target = vec![0usize; mazes.len() * m * m];
        for b in 0..mazes.len() {
            for r in 0..m {
                for c in 0..m {
                    let q = grp.act(g, [r as f64 - h, c as f64 - h]);
                    let (r2, c2) = ((q[0] + h).round() as usize, (q[1] + h).round() as usize);
                    target[b * m * m + r * m + c] = b * m * m + r2 * m + c2;
                }
            }
        }
        let mut source = vec![0i64; target.len()];
        for (from, &to) in target.iter().enumerate() {
            source[to] = from as i64;
        }
        let idx: Tensor<1, Int> =
            Tensor::from_data(TensorData::new(source, [target.len()]), device);
        let mut batch = GraphBatch::new(&refs, device);
        batch.features = batch.features.select(0, idx);
        let moved = outputs(&batch);
        for (k, (t, e)) in types
            .iter()
            .map(|t| (t, g))
            .chain([(actions, sub)])
            .enumerate()
        {
            let d = t.dim();
            let turned = act(t, e, &base[k]);
            let mut want = vec![0.0; turned.len()];
            for (from, &to) in target.iter().enumerate() {
                want[to * d..(to + 1) * d].copy_from_slice(&turned[from * d..(from + 1) * d]);
            }
            worst = worst.max(rel(&moved[k], &want));
        }
    }
    worst
}

#[test]
fn sym_vin_is_exactly_equivariant_on_the_grid_under_its_90_degree_subgroup_and_vin_is_not() {
    use e2plan_planners::{SymVinConfig, VinConfig};
    use e2plan_worlds::GridWorldConfig;
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(10);
    let m = 9;
    let sizes = SplitSizes {
        train: 3,
        val: 0,
        test: 0,
    };
    let mazes = generate::grid_world(&GridWorldConfig { size: m }, sizes, 6, &|_| {})
        .unwrap()
        .train;
    for name in ["c4", "d4", "c8", "d8"] {
        let grp = group(name);
        let planner = SymVinConfig::new(grp, m)
            .with_l_h(6)
            .with_l_q(10)
            .with_k(6)
            .init(&device)
            .unwrap();
        // C4 and D4 are their own 90° subgroup; C8 and D8 are exact on C4 and D4.
        let exact = grp.grid_subgroup();
        assert_eq!(exact.sub().rotation_order(), 4, "{name}");
        assert_eq!(exact.sub().is_dihedral(), grp.is_dihedral(), "{name}");
        let reg = Representation::regular(grp);
        let types = [
            FieldType::repeated(&reg, 1),
            FieldType::repeated(&reg, 1),
            FieldType::repeated(&reg, regular_fields(10, grp)),
        ];
        let actions = FieldType::repeated(&Representation::grid_actions(exact.sub()).unwrap(), 1);
        let e = grid_equivariance_error(
            &mazes,
            m,
            &exact,
            &types,
            &actions,
            |b| planner.forward(b),
            &device,
        );
        assert!(e < 1e-5, "SymVIN {name}: relative error {e:e}");
        // The same check on plain VIN (R, V, Q claimed invariant) fails.
        let vin = VinConfig::new(m)
            .with_l_h(6)
            .with_l_q(6)
            .with_k(6)
            .init(&device);
        let tri = Representation::trivial(grp);
        let types = [
            FieldType::repeated(&tri, 1),
            FieldType::repeated(&tri, 1),
            FieldType::repeated(&tri, 6),
        ];
        let e = grid_equivariance_error(
            &mazes,
            m,
            &exact,
            &types,
            &actions,
            |b| vin.forward(b),
            &device,
        );
        assert!(e > 1e-2, "plain VIN looks {name}-equivariant: {e:e}");
    }
    let err = SymVinConfig::new(group("c6"), m).init(&device).unwrap_err();
    assert!(err.to_string().contains("C6"), "{err}");
    let err = SymVinConfig::new(group("c2"), m).init(&device).unwrap_err();
    assert!(err.to_string().contains("C2"), "{err}");
}

#[test]
fn an_exported_sym_mp_vin_plans_exactly_like_the_equivariant_one() {
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(9);
    let train = graphs(24, 4, 6);
    let check = graphs(24, 3, 7);
    let refs: Vec<&Sample> = check.iter().collect();
    for (name, head) in [("d8", PolicyHead::Continuous), ("d4", PolicyHead::Discrete)] {
        let PlannerConfig::SymMpVin(config) = small_sym(group(name), PositionMode::Relative, head)
        else {
            unreachable!("a Sym-MP-VIN config")
        };
        let model = config.init(&device).unwrap();
        // Training-mode passes move the running statistics away from their initial values.
        let train_batch = GraphBatch::new(&train.iter().collect::<Vec<_>>(), &device);
        for _ in 0..5 {
            let _ = model.forward(&train_batch).values.into_data();
        }
        let model = model.valid();
        let dense = model.export();
        let batch = GraphBatch::new(&refs, &Device::flex());
        let (a, b) = (model.forward(&batch), dense.forward(&batch));
        for (what, x, y) in [
            ("R", a.reward, b.reward),
            ("V", a.values, b.values),
            ("Q", a.q, b.q),
            ("actions", a.actions, b.actions),
        ] {
            let (x, y) = (
                x.into_data().try_to_vec::<f32>().unwrap(),
                y.into_data().try_to_vec::<f32>().unwrap(),
            );
            let scale = x.iter().fold(0f32, |m, v| m.max(v.abs()));
            let diff = x
                .iter()
                .zip(&y)
                .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
            assert!(
                diff <= 1e-5 * scale,
                "{name} {head:?} {what}: {diff} (scale {scale})"
            );
        }
    }
}

/// The authors' "non-equivariant policy" option: Π is a plain message passing on `Q`'s
/// channels. `R`, `V` and `Q` stay exact under every element; the actions do not, and the
/// checker says so (per quantity). Fast and reference forms agree, and so does the export.
#[test]
fn a_plain_policy_keeps_r_v_and_q_exact_and_only_the_actions_break() {
    use e2plan_planners::PolicyKind;
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(10);
    let check = graphs(24, 2, 8);
    let refs: Vec<&Sample> = check.iter().collect();
    for name in ["c4", "d8"] {
        let grp = group(name);
        for head in [PolicyHead::Continuous, PolicyHead::Discrete] {
            let mut config = small_sym(grp, PositionMode::Relative, head);
            config.set_policy(PolicyKind::Plain).unwrap();
            let model = config.init(&device).unwrap();
            let batch = GraphBatch::new(&refs, &device);
            let fast = host(model.forward(&batch).actions);
            let slow = host(model.forward_reference(&batch).actions);
            assert!(
                rel(&fast, &slow) < 1e-4,
                "{name} {head:?}: fast vs reference"
            );
            for mode in [Mode::Train, Mode::Eval] {
                let report = check_equivariance(
                    &config,
                    &model,
                    &check,
                    grp,
                    mode,
                    &CheckOptions::default(),
                )
                .unwrap();
                for c in report.exact() {
                    for q in ["R", "V", "Q"] {
                        let e = c.quantity(q).unwrap();
                        assert!(
                            e < 1e-4,
                            "{name} {head:?} {mode:?} {:?}: {q} {e:e}",
                            c.transform
                        );
                    }
                }
                let actions = report
                    .exact()
                    .filter_map(|c| c.quantity("action"))
                    .fold(0.0, f64::max);
                assert!(
                    actions > 1e-2,
                    "{name} {head:?} {mode:?}: actions look equivariant"
                );
                assert!(!report.passes(1e-4));
            }
            let valid = model.valid();
            let batch = GraphBatch::new(&refs, &Device::flex());
            let Planner::SymMpVin(sym) = &valid else {
                unreachable!("a Sym-MP-VIN")
            };
            assert!(sym.plain_policy());
            let (a, b) = (sym.forward(&batch), sym.export().forward(&batch));
            let (a, b) = (host(a.actions), host(b.actions));
            assert!(rel(&a, &b) < 1e-5, "{name} {head:?}: export");
        }
    }
}

/// Configurations written before the policy option (no `policy` key) load as equivariant.
#[test]
fn a_config_without_a_policy_key_is_the_equivariant_planner() {
    let config = small_sym(group("d4"), PositionMode::Relative, PolicyHead::Continuous);
    let mut json = serde_json::to_value(&config).unwrap();
    let removed = json.as_object_mut().unwrap().remove("policy");
    assert_eq!(removed, Some(serde_json::Value::Null));
    let back: PlannerConfig = serde_json::from_value(json).unwrap();
    let PlannerConfig::SymMpVin(c) = &back else {
        unreachable!("a Sym-MP-VIN config")
    };
    assert_eq!(c.policy, None);
    let model = back.init(&Device::flex()).unwrap();
    let Planner::SymMpVin(sym) = &model else {
        unreachable!("a Sym-MP-VIN")
    };
    assert!(!sym.plain_policy());
}
