//! Training behaves like the paper's recipe: RMSprop with PyTorch semantics, global clipping,
//! and a loss that falls on a small Graph World.

mod common;

use burn::module::{Module, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use e2plan_planners::GraphBatch;
use e2plan_planners::{MpVinConfig, Planner, PolicyHead, PositionMode};
use e2plan_planners::{OptimizerSettings, Trainer, clip_global_norm, predict};
use e2plan_worlds::metric::{Budget, evaluate};
use e2plan_worlds::{GraphWorldConfig, SplitSizes, generate};

#[derive(Module, Debug)]
struct Toy {
    w: Param<Tensor<1>>,
}

#[test]
fn rmsprop_step_matches_pytorch_semantics() {
    // PyTorch RMSprop(lr, alpha=0.99, eps=1e-8, momentum=0): v = (1-α) g², p -= lr g / (√v + ε).
    // burn's defaults (momentum 0.9, ε 1e-5) would give a different second step.
    let device = Device::flex().autodiff();
    let settings = OptimizerSettings::paper();
    let mut optim = settings.optimizer();
    let mut toy = Toy {
        w: Param::from_tensor(Tensor::from_data(
            TensorData::new(vec![1.0f32, -2.0], [2]),
            &device,
        )),
    };
    let (mut p, mut v) = ([1.0f64, -2.0], [0.0f64; 2]);
    for _ in 0..3 {
        // loss = Σ w³ → g = 3 w²
        let loss = toy.w.val().powf_scalar(3.0).sum();
        let grads = GradientsParams::from_grads(loss.backward(), &toy);
        toy = optim.step(settings.learning_rate, toy, grads);
        for k in 0..2 {
            let g = 3.0 * p[k] * p[k];
            v[k] = 0.99 * v[k] + 0.01 * g * g;
            p[k] -= 1e-3 * g / (v[k].sqrt() + 1e-8);
        }
    }
    let got = toy.w.val().into_data().try_to_vec::<f32>().unwrap();
    for k in 0..2 {
        assert!((got[k] as f64 - p[k]).abs() < 1e-6, "{got:?} vs {p:?}");
    }
}

#[test]
fn global_norm_clipping_scales_all_gradients_together() {
    let device = Device::flex().autodiff();
    let toy = Toy {
        w: Param::from_tensor(Tensor::from_data(
            TensorData::new(vec![3.0f32, 4.0], [2]),
            &device,
        )),
    };
    let loss = (toy.w.val() * toy.w.val()).sum() / 2.0; // g = w = (3, 4), ‖g‖ = 5
    let mut grads = GradientsParams::from_grads(loss.backward(), &toy);
    let norm = clip_global_norm(&mut grads, &toy, 0.5);
    assert!((norm - 5.0).abs() < 1e-5);
    let g = grads
        .get::<1>(toy.w.id)
        .unwrap()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    assert!(
        (g[0] - 0.3).abs() < 1e-5 && (g[1] - 0.4).abs() < 1e-5,
        "{g:?}"
    );
}

/// 24-node Graph World graphs (`train` / no validation / `test`).
fn small_world(train: usize, test: usize, seed: u64) -> e2plan_worlds::Dataset {
    let cfg = GraphWorldConfig {
        nodes: 24,
        k: 6,
        extent: 6.0,
        ..Default::default()
    };
    let sizes = SplitSizes {
        train,
        val: 0,
        test,
    };
    generate::graph_world(&cfg, sizes, seed, &|_| {}).unwrap()
}

/// A narrow R² MP-VIN (K = 6) with batch norms.
fn small_mp_vin(device: &Device) -> Planner {
    Planner::MpVin(
        MpVinConfig::new(PositionMode::Relative, PolicyHead::Continuous)
            .with_l_h(16)
            .with_l_q(8)
            .with_mp_h(32)
            .with_mp_q(32)
            .with_k(6)
            .init(device),
    )
}

#[test]
fn a_small_planner_learns_graph_world() {
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(0);
    let data = small_world(64, 32, 1);
    let model = small_mp_vin(&device);
    let settings = OptimizerSettings {
        learning_rate: 3e-3,
        batch_size: 16,
        ..OptimizerSettings::paper()
    };
    let mut trainer = Trainer::new(model, settings, PolicyHead::Continuous);
    let first = trainer.epoch(&data.train, 0, 0, &device);
    let mut last = first;
    for e in 1..15 {
        last = trainer.epoch(&data.train, 0, e, &device);
    }
    assert!(
        last.is_finite() && last < 0.8 * first,
        "loss {first} → {last}"
    );
    let fields = predict(
        &trainer.model,
        PolicyHead::Continuous,
        &data.test,
        8,
        &device,
    );
    let report = evaluate(&data.test, &fields, 0, Budget::TwiceNodes).unwrap();
    assert!(report.action_agreement > 0.0, "{report:?}");
}

#[test]
fn a_diverging_run_stops_with_a_clear_error_and_keeps_the_model() {
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(0);
    let cfg = GraphWorldConfig {
        nodes: 16,
        k: 4,
        extent: 4.0,
        ..Default::default()
    };
    let data = generate::graph_world(
        &cfg,
        SplitSizes {
            train: 8,
            val: 0,
            test: 0,
        },
        1,
        &|_| {},
    )
    .unwrap();
    let model = Planner::MpVin(
        MpVinConfig::new(PositionMode::Relative, PolicyHead::Continuous)
            .with_l_h(4)
            .with_l_q(4)
            .with_mp_h(8)
            .with_mp_q(8)
            .with_k(3)
            .init(&device),
    );
    // A learning rate so large that the weights overflow to infinity within a few steps.
    let settings = OptimizerSettings {
        learning_rate: 1e38,
        clip_norm: f32::INFINITY,
        batch_size: 2,
        ..OptimizerSettings::paper()
    };
    let mut trainer = Trainer::new(model, settings, PolicyHead::Continuous);
    let mut err = None;
    for e in 0..20 {
        if let Err(x) = trainer.epoch_with(&data.train, 0, e, &device, &|_, _, _| {}) {
            err = Some(x);
            break;
        }
    }
    let err = err.expect("the loss must become non-finite").to_string();
    assert!(
        err.contains("diverged") && err.contains("last good checkpoint"),
        "{err}"
    );
}

#[test]
fn every_baseline_and_sym_mp_vin_learn_on_small_graphs() {
    use e2plan_planners::{GnnKind, GnnVinConfig, PlannerConfig, VinConfig};
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(2);
    let cfg = GraphWorldConfig {
        nodes: 36,
        k: 5,
        extent: 6.0,
        ..Default::default()
    };
    let data = generate::graph_world(
        &cfg,
        SplitSizes {
            train: 32,
            val: 0,
            test: 16,
        },
        4,
        &|_| {},
    )
    .unwrap();
    let planners = [
        PlannerConfig::SymMpVin(
            e2plan_planners::SymMpVinConfig::new(
                "d4".parse().unwrap(),
                PositionMode::Relative,
                PolicyHead::Continuous,
            )
            .with_l_h(8)
            .with_l_q(6)
            .with_mp_h(16)
            .with_mp_q(16)
            .with_k(6),
        ),
        PlannerConfig::GnnVin(
            GnnVinConfig::new(GnnKind::Gcn, PolicyHead::Continuous)
                .with_l_h(16)
                .with_l_q(8)
                .with_k(6),
        ),
        PlannerConfig::GnnVin(
            GnnVinConfig::new(GnnKind::Gat, PolicyHead::Continuous)
                .with_l_h(16)
                .with_l_q(8)
                .with_k(6),
        ),
        PlannerConfig::Vin(
            VinConfig::new(6)
                .with_discretise(true)
                .with_l_h(16)
                .with_l_q(8)
                .with_k(8),
        ),
    ];
    for config in planners {
        let train = config.prepare(&data.train, 0).unwrap();
        let settings = OptimizerSettings {
            learning_rate: 1e-2,
            batch_size: 8,
            ..OptimizerSettings::paper()
        };
        let mut trainer = Trainer::new(config.init(&device).unwrap(), settings, config.head());
        let first = trainer.epoch(&train, 0, 0, &device);
        let mut last = first;
        for e in 1..12 {
            last = trainer.epoch(&train, 0, e, &device);
        }
        assert!(
            last.is_finite() && last < 0.9 * first,
            "{}: loss {first} → {last}",
            config.name()
        );
        let report =
            e2plan_planners::score(&config, &trainer.model, &data.test, 0, &Device::flex())
                .unwrap();
        assert_eq!(report.graphs, 16, "{}", config.name());
    }
}

#[test]
fn precise_batch_norm_fits_the_current_weights_and_changes_nothing_else() {
    use e2plan_planners::{calibration_batches, recalibrate_batch_norm};
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(3);
    let data = small_world(48, 0, 2);
    let model = small_mp_vin(&device);
    let settings = OptimizerSettings {
        learning_rate: 1e-2,
        batch_size: 8,
        ..OptimizerSettings::paper()
    };
    let mut trainer = Trainer::new(model, settings, PolicyHead::Continuous);
    for e in 0..3 {
        trainer.epoch(&data.train, 0, e, &device);
    }
    let values = |m: &Planner, batch: &GraphBatch| -> Vec<f32> {
        m.forward(batch)
            .values
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    };
    let rel = |a: &[f32], b: &[f32]| {
        let d = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        d / b.iter().map(|y| y.abs()).fold(1e-12, f32::max)
    };
    // One batch; its batch statistics are what the running ones should become.
    let batches = calibration_batches(&data.train, 16, 0, 0);
    assert_eq!(batches.len(), 3);
    assert_eq!(
        calibration_batches(&data.train, 16, 0, 0),
        batches,
        "seeded"
    );
    let batch = GraphBatch::new(&batches[0], &device);
    let trained = trainer.model.clone();
    let want = values(&trained, &batch);
    let stale = rel(&values(&trained.valid(), &batch), &want);
    let precise = recalibrate_batch_norm(&trained, &batches[..1], 3, &device);
    let fitted = rel(&values(&precise.valid(), &batch), &want);
    assert!(fitted < 1e-3, "after recalibration: {fitted:e}");
    assert!(
        stale > 10.0 * fitted,
        "stale {stale:e}, recalibrated {fitted:e}"
    );
    // The weights are untouched: training mode (batch statistics) gives the same bits.
    assert_eq!(values(&precise, &batch), want);
    // A planner without batch norm plans the same after recalibration.
    let gcn =
        e2plan_planners::GnnVinConfig::new(e2plan_planners::GnnKind::Gcn, PolicyHead::Continuous)
            .with_k(4)
            .init(&device);
    let gcn = Planner::GnnVin(gcn);
    let before = values(&gcn.valid(), &batch);
    let after = values(
        &recalibrate_batch_norm(&gcn, &batches, 5, &device).valid(),
        &batch,
    );
    assert_eq!(before, after);
}

#[test]
fn precise_batch_norm_between_epochs_leaves_training_unchanged() {
    use e2plan_planners::{
        calibration_batches, copy_batch_norm_statistics, recalibrate_batch_norm,
    };
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    let data = small_world(32, 0, 4);
    let settings = OptimizerSettings {
        learning_rate: 1e-2,
        batch_size: 8,
        ..OptimizerSettings::paper()
    };
    // Per epoch: the training loss, and evaluation-mode values on the first batch.
    let run = |precise: bool| -> Vec<(f32, Vec<f32>)> {
        device.seed(5);
        let model = small_mp_vin(&device);
        let mut trainer = Trainer::new(model, settings.clone(), PolicyHead::Continuous);
        (0..3)
            .map(|e| {
                let loss = trainer.epoch(&data.train, 0, e, &device);
                let batches = calibration_batches(&data.train, 8, 0, e);
                if precise {
                    let mut fitted = recalibrate_batch_norm(&trainer.model, &batches, 3, &device);
                    copy_batch_norm_statistics(&mut trainer.model, &mut fitted);
                }
                let batch = GraphBatch::new(&batches[0], &device);
                let v = trainer.model.valid().forward(&batch).values;
                (loss, v.into_data().try_to_vec::<f32>().unwrap())
            })
            .collect()
    };
    let (plain, precise) = (run(false), run(true));
    for (e, (a, b)) in plain.iter().zip(&precise).enumerate() {
        // Training is untouched to the bit; evaluation sees other statistics.
        assert_eq!(a.0, b.0, "epoch {e}: loss");
        assert_ne!(a.1, b.1, "epoch {e}: the statistics were not replaced");
    }
}

/// Every learned parameter of every planner moves in one training step. (The biases of
/// MP-VIN's linear layers and of VIN's first convolution did not, once: they were built so
/// that they required no gradient, and stayed at their initial 0.01.)
#[test]
fn every_learned_parameter_of_every_planner_trains() {
    use burn::module::ModuleVisitor;
    use e2plan_planners::{Model, ModelChoice, PolicyKind, Preset};
    struct Values {
        path: Vec<String>,
        out: Vec<(String, Vec<f32>)>,
    }
    impl ModuleVisitor for Values {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_owned());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let path = self.path.join(".");
            if !path.ends_with("running_mean") && !path.ends_with("running_var") {
                let values = param.val().into_data().try_to_vec::<f32>().unwrap();
                self.out.push((path, values));
            }
        }
    }
    let values = |m: &Planner| {
        let mut v = Values {
            path: Vec::new(),
            out: Vec::new(),
        };
        m.visit(&mut v);
        v.out
    };
    let device = Device::flex().autodiff();
    let _serial = common::serial();
    device.seed(4);
    let data = small_world(16, 0, 5);
    let planners = [
        (Model::MpVin, None),
        (Model::GcnVin, None),
        (Model::GatVin, None),
        (Model::Vin, None),
        (Model::SymMpVin, None),
        (Model::SymMpVin, Some(PolicyKind::Plain)),
        (Model::SymVin, None),
    ];
    for (model, policy) in planners {
        let choice = ModelChoice {
            grid: Some((6, true)),
            group: Some("d4".parse().unwrap()),
            ..ModelChoice::new(model, PolicyHead::Continuous)
        };
        let mut config = Preset::Cpu.planner(&choice).unwrap();
        config.set_k(3);
        if let Some(p) = policy {
            config.set_policy(p).unwrap();
        }
        let train = config.prepare(&data.train, 0).unwrap();
        let mut trainer = Trainer::new(
            config.init(&device).unwrap(),
            OptimizerSettings::paper(),
            config.head(),
        );
        let before = values(&trainer.model);
        trainer.epoch(&train, 0, 1, &device);
        let after = values(&trainer.model);
        let frozen: Vec<&str> = before
            .iter()
            .zip(&after)
            .filter(|(b, a)| b.1 == a.1)
            .map(|(b, _)| b.0.as_str())
            .collect();
        assert!(
            frozen.is_empty(),
            "{model} {policy:?}: {frozen:?} did not train"
        );
    }
}
