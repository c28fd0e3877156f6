//! The GPU code path: the planners on burn's wgpu backend compute what they compute on
//! burn-flex. Built only with the `wgpu` feature; CI runs it on Mesa's lavapipe, a software
//! Vulkan driver, so it checks the correctness of the code path, not its speed.
//!
//! For a tiny MP-VIN R², Sym-MP-VIN R²⋊D4 and GCN-VIN, the same weights are loaded on both
//! devices (through a checkpoint file) and given the same batch: the forward outputs and the
//! loss must agree within [`OUTPUTS`] of their largest magnitude (floored at 1), every
//! parameter's gradient within [`LEARNING`] of the model's largest gradient (a parameter whose
//! true gradient is zero has only round-off on either device), and every parameter after one
//! training step within [`LEARNING`] of its largest magnitude (floored at 1).
#![cfg(feature = "wgpu")]

mod common;

use burn::backend::{Autodiff, Flex};
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Gradients, Tensor};
use e2plan_planners::{
    GraphBatch, Model, ModelChoice, OptimizerSettings, Planner, PlannerConfig, PolicyHead, Preset,
    Trainer, imitation_loss, load_weights, save_weights,
};
use e2plan_symmetry::Group;
use e2plan_worlds::{GraphWorldConfig, Sample, SplitSizes, generate};

/// The largest difference allowed between the two devices' outputs and losses, relative to
/// their largest magnitude: float32 sums taken in another order through K = 3 applications.
const OUTPUTS: f32 = 1e-4;

/// The largest difference allowed between the devices' gradients and stepped parameters. On
/// burn-flex the fused kernels sum the batch norms' statistics in f64; on wgpu the same
/// functions are composed from burn operations, which sum in f32. On the untrained MP-VIN
/// below that moves a gradient by up to 5.8 · 10⁻⁴ of the largest, and a stepped parameter
/// by up to 6.8 · 10⁻⁴ (measured 2026-12-24; the composed operations run on burn-flex
/// instead matched wgpu's gradients within 2.1 · 10⁻⁵). One step moves a parameter by up to
/// lr/√(1 − α) = 10⁻², five times this.
const LEARNING: f32 = 2e-3;

/// Four 16-node Graph World graphs.
fn graphs() -> Vec<Sample> {
    let world = GraphWorldConfig {
        nodes: 16,
        k: 5,
        extent: 5.0,
        ..Default::default()
    };
    let sizes = SplitSizes {
        train: 4,
        val: 0,
        test: 0,
    };
    generate::graph_world(&world, sizes, 3, &|_| {})
        .unwrap()
        .train
}

/// The cpu preset's planner of `model`, with K = 3.
fn config(model: Model) -> PlannerConfig {
    let mut choice = ModelChoice::new(model, PolicyHead::Continuous);
    if model == Model::SymMpVin {
        choice.group = Some(Group::dihedral(4).unwrap());
    }
    let mut config = Preset::Cpu.planner(&choice).unwrap();
    config.set_k(3);
    config
}

/// Every float parameter (or, given gradients, its gradient), in visiting order.
struct Collect<'a>(Option<&'a Gradients>, Vec<Vec<f32>>);

impl ModuleVisitor for Collect<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let tensor = match self.0 {
            Some(grads) => param.val().grad(grads),
            None => Some(param.val()),
        };
        if let Some(t) = tensor {
            self.1.push(t.into_data().try_to_vec::<f32>().unwrap());
        }
    }
}

fn collect(model: &Planner, grads: Option<&Gradients>) -> Vec<Vec<f32>> {
    let mut c = Collect(grads, Vec::new());
    model.visit(&mut c);
    c.1
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// The largest magnitude in `x`, floored at `floor`.
fn largest<'a>(x: impl IntoIterator<Item = &'a f32>, floor: f32) -> f32 {
    x.into_iter().fold(floor, |m, v| m.max(v.abs()))
}

/// Panics unless `wgpu` is within `tolerance · scale` of `flex`, element by element.
fn assert_close(what: &str, flex: &[f32], wgpu: &[f32], tolerance: f32, scale: f32) {
    assert_eq!(flex.len(), wgpu.len(), "{what}: lengths differ");
    let (worst, at) = flex
        .iter()
        .zip(wgpu)
        .map(|(a, b)| (a - b).abs())
        .enumerate()
        .fold(
            (0f32, 0),
            |(m, i), (j, d)| if d > m { (d, j) } else { (m, i) },
        );
    assert!(
        flex.iter().chain(wgpu).all(|x| x.is_finite()) && worst <= tolerance * scale,
        "{what}: element {at}: flex {} against wgpu {} (scale {scale})",
        flex[at],
        wgpu[at],
    );
}

/// What one device computes from the weights in `weights`.
struct Computed {
    actions: Vec<f32>,
    q: Vec<f32>,
    loss: f32,
    gradients: Vec<Vec<f32>>,
    stepped: Vec<Vec<f32>>,
}

fn compute(
    config: &PlannerConfig,
    weights: &std::path::Path,
    samples: &[Sample],
    device: &Device,
) -> Computed {
    let refs: Vec<&Sample> = samples.iter().collect();
    let batch = GraphBatch::new(&refs, device);
    let model = load_weights(config, weights, device).unwrap();
    let out = model.forward(&batch);
    let (actions, q) = (values(out.actions.clone()), values(out.q.clone()));
    let loss = imitation_loss(&out, &batch, config.head());
    let gradients = collect(&model, Some(&loss.backward()));
    // RMSprop's first step moves a parameter by ≈ lr/√(1 − α) whatever its gradient's size,
    // so a parameter whose true gradient is zero (a bias before a batch norm) would move a
    // whole step in the direction of its round-off, differently on each device. A larger ε
    // (10⁻⁴ instead of the paper's 10⁻⁸) keeps such round-off from moving it.
    let settings = OptimizerSettings {
        epsilon: 1e-4,
        batch_size: samples.len(),
        ..OptimizerSettings::paper()
    };
    let mut trainer = Trainer::new(model, settings, config.head());
    let loss = trainer.step(&batch);
    Computed {
        actions,
        q,
        loss,
        gradients,
        stepped: collect(&trainer.model, None),
    }
}

fn flex_and_wgpu_agree(model: Model) {
    let _serial = common::serial();
    let config = config(model);
    let flex = Device::flex().autodiff();
    flex.seed(0);
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("model.safetensors");
    let initial = config.init(&flex).unwrap();
    save_weights(&initial, &weights).unwrap();
    let initial = collect(&initial, None);
    let samples = graphs();

    let wgpu = e2plan_planners::Backend::Wgpu.training_device().unwrap();
    let probe = Tensor::<1>::zeros([1], &wgpu);
    let on_flex = probe.try_into_primitive::<Autodiff<Flex>>().is_ok();
    assert!(!on_flex, "the wgpu training device is burn-flex");
    let (a, b) = (
        compute(&config, &weights, &samples, &flex),
        compute(&config, &weights, &samples, &wgpu),
    );
    let name = model.name();
    let own = |x: &[f32]| largest(x, 1.0);
    assert_close(
        &format!("{name} actions"),
        &a.actions,
        &b.actions,
        OUTPUTS,
        own(&a.actions),
    );
    assert_close(&format!("{name} q"), &a.q, &b.q, OUTPUTS, own(&a.q));
    assert_close(
        &format!("{name} loss"),
        &[a.loss],
        &[b.loss],
        OUTPUTS,
        own(&[a.loss]),
    );
    assert_eq!(a.gradients.len(), b.gradients.len());
    let gradient_scale = largest(a.gradients.iter().flatten(), 0.0);
    assert!(
        gradient_scale > 0.0,
        "{name}: no gradient reached the parameters"
    );
    for (i, (ga, gb)) in a.gradients.iter().zip(&b.gradients).enumerate() {
        let what = format!("{name} gradient of parameter {i}");
        assert_close(&what, ga, gb, LEARNING, gradient_scale);
    }
    // The step is larger than the tolerance, so a device that did not take it would fail.
    let moved = initial.iter().flatten().zip(a.stepped.iter().flatten());
    let moved = moved.fold(0f32, |m, (p, q)| m.max((p - q).abs()));
    assert!(
        moved > 2.0 * LEARNING,
        "{name}: the step moved no parameter by more than {moved}"
    );
    assert_eq!(a.stepped.len(), b.stepped.len());
    for (i, (pa, pb)) in a.stepped.iter().zip(&b.stepped).enumerate() {
        let what = format!("{name} parameter {i} after a step");
        assert_close(&what, pa, pb, LEARNING, own(pa));
    }
}

#[test]
fn mp_vin_on_wgpu_matches_flex() {
    flex_and_wgpu_agree(Model::MpVin);
}

#[test]
fn sym_mp_vin_on_wgpu_matches_flex() {
    flex_and_wgpu_agree(Model::SymMpVin);
}

#[test]
fn gcn_vin_on_wgpu_matches_flex() {
    flex_and_wgpu_agree(Model::GcnVin);
}
