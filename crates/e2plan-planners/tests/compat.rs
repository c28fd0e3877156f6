//! Run directories written by an earlier e2plan keep loading and planning as they did.
//!
//! The fixtures under `tests/fixtures/` were written by e2plan at commit 68f8511, before the
//! planners crate was laid out by concern: its `config.json` repeated the model and variant
//! as strings beside the tagged planner, and Sym-MP-VIN's checkpoints named the policy layer
//! `policy.…` (equivariant) or `plain_policy.…` (plain). Each fixture is a small planner
//! trained for two epochs, with the actions and values it gave on one generated graph
//! (`expected.json`, written by that code). The loaded planners must give the same answers,
//! and must survive a save and reload with the current names.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use e2plan_planners::{Planner, Run, load_weights, plan, save_weights};
use e2plan_worlds::{GraphWorldConfig, Sample, SplitName, generate};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// The graph the fixtures were probed on, as `expected.json` records it.
fn probe(expected: &serde_json::Value) -> Sample {
    let p = &expected["probe"];
    let world = GraphWorldConfig {
        nodes: p["nodes"].as_u64().unwrap() as usize,
        k: p["k"].as_u64().unwrap() as usize,
        extent: p["extent"].as_f64().unwrap() as f32,
        ..Default::default()
    };
    assert_eq!(p["split"], "test");
    let index = p["index"].as_u64().unwrap() as usize;
    generate::graph_world_sample(&world, p["seed"].as_u64().unwrap(), SplitName::Test, index)
        .unwrap()
}

/// `(actions, values)` flattened, NaN where a node has no action.
fn answer(run: &Run, model: &Planner, sample: &Sample) -> (Vec<f32>, Vec<f32>) {
    let answer = plan(&run.config.planner, model, sample, &Device::flex()).unwrap();
    let actions = (0..sample.graph().num_nodes())
        .flat_map(|i| answer.actions.vector(i).unwrap_or([f32::NAN; 2]))
        .collect();
    (actions, answer.values)
}

fn floats(v: &serde_json::Value) -> Vec<f32> {
    let flat = |x: &serde_json::Value| x.as_f64().map_or(f32::NAN, |f| f as f32);
    v.as_array()
        .unwrap()
        .iter()
        .flat_map(|x| match x.as_array() {
            Some(pair) => pair.iter().map(flat).collect(),
            None => vec![flat(x)],
        })
        .collect()
}

fn assert_close(found: &[f32], expected: &[f32], what: &str) {
    assert_eq!(found.len(), expected.len(), "{what}");
    let scale = expected
        .iter()
        .filter(|x| x.is_finite())
        .fold(1e-6f32, |m, x| m.max(x.abs()));
    for (i, (a, b)) in found.iter().zip(expected).enumerate() {
        let same = (a.is_nan() && b.is_nan()) || (a - b).abs() <= 1e-5 * scale;
        assert!(same, "{what}: entry {i} is {a}, was {b}");
    }
}

#[test]
fn runs_written_before_the_layout_change_load_and_plan_as_they_did() {
    for (name, plain_policy) in [
        ("sym-mp-vin-c4", Some(false)),
        ("sym-mp-vin-c4-plain-policy", Some(true)),
        ("mp-vin-r2", None),
    ] {
        let dir = fixture(name);
        let config: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap())
                .unwrap();
        assert!(
            config["variant"].is_string(),
            "{name}: an old config.json carries a variant string"
        );
        let expected: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap())
                .unwrap();
        let sample = probe(&expected);
        let run = Run::open(&dir).unwrap();
        let model = run.best_model(&Device::flex()).unwrap();
        if let Some(plain) = plain_policy {
            let Planner::SymMpVin(sym) = &model else {
                panic!("{name}: a Sym-MP-VIN")
            };
            assert_eq!(sym.plain_policy(), plain, "{name}: policy layer");
        }
        let (actions, values) = answer(&run, &model, &sample);
        assert_close(&actions, &floats(&expected["actions"]), name);
        assert_close(&values, &floats(&expected["values"]), name);

        // Saved with the current names and loaded again: the same planner.
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("again.safetensors");
        save_weights(&model, &path).unwrap();
        let again = load_weights(&run.config.planner, &path, &Device::flex()).unwrap();
        let (actions2, values2) = answer(&run, &again, &sample);
        assert_eq!(actions2, actions, "{name}: actions after a save and reload");
        assert_eq!(values2, values, "{name}: values after a save and reload");
    }
}

/// A checkpoint that lacks the tensors of the configured policy layer is refused in one line
/// naming a missing tensor, not loaded half-initialised.
#[test]
fn a_checkpoint_of_the_other_policy_layer_is_refused() {
    let equivariant = Run::open(&fixture("sym-mp-vin-c4")).unwrap();
    let plain = fixture("sym-mp-vin-c4-plain-policy").join("best.safetensors");
    let err = load_weights(&equivariant.config.planner, &plain, &Device::flex())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("cannot load weights") && err.contains("policy") && !err.contains('\n'),
        "{err}"
    );
}
