//! The planners crate's readers — checkpoints and a run's files — on thousands of damaged
//! inputs: an error or a valid result, never a panic or an abort, within a fixed memory cap
//! (the process's address space is limited, so an allocation sized by a damaged header
//! would abort the test).

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use burn::tensor::Device;
use e2plan_planners::{
    Aggregation, Backend, MpVinConfig, OptimizerSettings, PlannerConfig, PolicyHead, PositionMode,
    Preset, Run, RunConfig, load_weights, save_weights,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const MEMORY_CAP: u64 = 8 << 30;

fn cap_memory() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let limit = libc::rlimit {
            rlim_cur: MEMORY_CAP,
            rlim_max: MEMORY_CAP,
        };
        // SAFETY: setrlimit reads the struct; lowering our own limit is always allowed.
        let status = unsafe { libc::setrlimit(libc::RLIMIT_AS, &limit) };
        assert_eq!(status, 0, "the memory cap is set");
    });
}

fn survives(what: &str, read: impl FnOnce()) {
    if catch_unwind(AssertUnwindSafe(read)).is_err() {
        panic!("{what}: the reader panicked");
    }
}

/// `bytes` damaged once, mostly within the first `focus` bytes (a file's header).
fn mutate(bytes: &[u8], focus: usize, rng: &mut StdRng) -> Vec<u8> {
    let mut b = bytes.to_vec();
    let span = if rng.random_bool(0.8) {
        focus.min(b.len())
    } else {
        b.len()
    };
    let at = rng
        .random_range(0..span.max(1))
        .min(b.len().saturating_sub(1));
    match rng.random_range(0..5) {
        0 => b[at] ^= 1 << rng.random_range(0..8),
        1 => {
            let end = (at + rng.random_range(1..12)).min(b.len());
            let v = [b'0', b'9', b'"', 0xff][rng.random_range(0..4)];
            b[at..end].fill(v);
        }
        2 => b.truncate(at),
        3 => {
            let end = (at + rng.random_range(1..40)).min(b.len());
            let chunk = b[at..end].to_vec();
            b.splice(at..at, chunk);
        }
        _ => {
            b.remove(at);
        }
    }
    b
}

fn tiny_config() -> PlannerConfig {
    PlannerConfig::MpVin(
        MpVinConfig::new(PositionMode::Relative, PolicyHead::Continuous)
            .with_l_h(4)
            .with_l_q(3)
            .with_mp_h(5)
            .with_mp_q(5)
            .with_k(2)
            .with_aggregation(Aggregation::Mean),
    )
}

#[test]
fn checkpoint_loading_survives_damaged_files() {
    cap_memory();
    let dir = tempfile::tempdir().unwrap();
    let config = tiny_config();
    let device = Device::flex();
    let path = dir.path().join("model.safetensors");
    save_weights(&config.init(&device).unwrap(), &path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let header = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut rng = StdRng::seed_from_u64(23);
    let damaged = dir.path().join("damaged.safetensors");
    let mut loaded = 0;
    for round in 0..1500 {
        std::fs::write(&damaged, mutate(&bytes, header, &mut rng)).unwrap();
        survives(&format!("checkpoint round {round}"), || {
            loaded += usize::from(load_weights(&config, &damaged, &device).is_ok());
        });
    }
    assert!(loaded < 1500, "damage is noticed");
}

#[test]
fn run_files_survive_damage() {
    cap_memory();
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let config = RunConfig {
        preset: Preset::Cpu,
        planner: tiny_config(),
        optimizer: OptimizerSettings::paper(),
        epochs: 3,
        seed: 0,
        data: "tiny.npz".into(),
        data_fingerprint: Some("ab".repeat(32)),
        backend: Backend::Cpu,
        precise_bn: 0,
        views: None,
    };
    let run = Run::create(&run_dir, config.clone()).unwrap();
    drop(run);
    // A committed epoch: its weights and the state that names them with their checksum.
    let epoch = run_dir.join("epochs/0002");
    std::fs::create_dir_all(&epoch).unwrap();
    let model = epoch.join("model.safetensors");
    save_weights(&config.planner.init(&Device::flex()).unwrap(), &model).unwrap();
    let sha: String = {
        use sha2::Digest;
        sha2::Sha256::digest(std::fs::read(&model).unwrap())
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect()
    };
    let state = serde_json::json!({
        "epochs_done": 2, "best_val_success": 0.5, "best_epoch": 2,
        "last": {"epoch": 2, "model_sha256": sha, "optimizer_sha256": "11"},
        "best": {"epoch": 2, "model_sha256": sha, "optimizer_sha256": "11"},
    })
    .to_string();

    std::fs::write(run_dir.join("state.json"), &state).unwrap();
    assert!(
        Run::open(&run_dir)
            .unwrap()
            .best_model(&Device::flex())
            .is_ok()
    );
    let files = [
        (
            "config.json",
            std::fs::read(run_dir.join("config.json")).unwrap(),
        ),
        ("state.json", state.into_bytes()),
    ];
    let mut rng = StdRng::seed_from_u64(29);
    let device = Device::flex();
    for (name, good) in &files {
        for round in 0..1500 {
            let target: &Path = &run_dir.join(name);
            std::fs::write(target, mutate(good, good.len(), &mut rng)).unwrap();
            survives(&format!("{name} round {round}"), || {
                if let Ok(run) = Run::open(&run_dir) {
                    let _ = run.state();
                    let _ = run.best_model(&device);
                    let _ = run.metrics();
                }
            });
        }
        std::fs::write(run_dir.join(name), good).unwrap();
    }
}
