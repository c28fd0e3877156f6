//! The run directory's promises (`docs/file-formats.md`, *What a run directory guarantees*)
//! and the refusals of input that cannot work, as a careless or hostile user would meet them:
//! resuming trains exactly as an uninterrupted run would, a kill at any point loses nothing
//! and duplicates nothing, one process writes a run at a time, a run resumes only on its own
//! data, and sizes, files and flags that cannot work are refused in one line.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};

use common::{Fixture, e2plan_with_env, fails, ok, ok_with_env, tiny_training_data};

/// Training uses one thread, so that every sum is taken in the same order in every process.
const ONE_THREAD: [(&str, &str); 1] = [("RAYON_NUM_THREADS", "1")];

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// `metrics.csv` without its wall-time column, which no two runs share.
fn metrics_without_times(run: &Path) -> Vec<String> {
    read(&run.join("metrics.csv"))
        .lines()
        .map(|l| l.rsplit_once(',').map_or(l, |(rest, _)| rest).to_owned())
        .collect()
}

/// The run's committed state.
fn state(run: &Path) -> serde_json::Value {
    serde_json::from_str(&read(&run.join("state.json"))).unwrap()
}

/// The weights file of the run's last committed epoch.
fn last_model(run: &Path) -> std::path::PathBuf {
    let epoch = state(run)["last"]["epoch"].as_u64().unwrap();
    run.join(format!("epochs/{epoch:04}/model.safetensors"))
}

fn train_args<'a>(out: &'a str, epochs: &'a str) -> Vec<&'a str> {
    vec![
        "train", "--data", "tiny.npz", "--out", out, "--epochs", epochs, "--seed", "3",
    ]
}

/// Train 2 epochs, stop, resume to 4: the same losses, validation figures, test figures and
/// weights (byte for byte) as 4 epochs in one go. The optimizer's state is restored, not
/// restarted, and does not grow with every resume.
#[test]
fn a_resumed_run_trains_exactly_as_an_uninterrupted_one() {
    let f = Fixture::new();
    tiny_training_data(&f);
    ok_with_env(&train_args("whole", "4"), f.path(), &ONE_THREAD);
    ok_with_env(&train_args("parts", "2"), f.path(), &ONE_THREAD);
    // The number of tensors in the last epoch's optimizer state (its byte size also depends
    // on the order burn writes them in, through their alignment padding).
    let optimizer_size = |run: &str| {
        use e2plan_planners::burn::optim::OptimizerRecord;
        use e2plan_planners::burn::tensor::Bytes;
        let epoch = state(&f.file(run))["last"]["epoch"].as_u64().unwrap();
        let path = f.file(run).join(format!("epochs/{epoch:04}/optimizer.bpk"));
        let bytes = Bytes::from_bytes_vec(std::fs::read(path).unwrap());
        OptimizerRecord::from_bytes(bytes).unwrap().len()
    };
    let after_two = optimizer_size("parts");
    ok_with_env(
        &["train", "--resume", "parts", "--epochs", "3"],
        f.path(),
        &ONE_THREAD,
    );
    ok_with_env(
        &["train", "--resume", "parts", "--epochs", "4"],
        f.path(),
        &ONE_THREAD,
    );
    let (whole, parts) = (f.file("whole"), f.file("parts"));
    assert_eq!(metrics_without_times(&parts), metrics_without_times(&whole));
    assert_eq!(
        read(&parts.join("test.json")),
        read(&whole.join("test.json"))
    );
    assert_eq!(
        std::fs::read(last_model(&parts)).unwrap(),
        std::fs::read(last_model(&whole)).unwrap(),
        "the same weights, and the same checkpoint bytes"
    );
    assert_eq!(
        optimizer_size("parts"),
        after_two,
        "the optimizer state does not grow (tensors)"
    );
    assert_eq!(
        std::fs::read(last_model(&parts).with_file_name("optimizer.bpk")).unwrap(),
        std::fs::read(last_model(&whole).with_file_name("optimizer.bpk")).unwrap(),
        "the same optimizer state, and the same bytes"
    );
    assert_eq!(
        read(&parts.join("state.json")),
        read(&whole.join("state.json")),
        "the same checkpoints' checksums"
    );
}

/// The program's main thread is one of the pool's workers (`RAYON_NUM_THREADS` in all), and
/// the kernels cut their work by size, never by thread count: one, two and three compute
/// threads train the same weights and the same metrics, byte for byte.
#[test]
fn any_number_of_compute_threads_trains_the_same_bits() {
    let f = Fixture::new();
    tiny_training_data(&f);
    for threads in ["1", "2", "3"] {
        let out = format!("threads-{threads}");
        ok_with_env(
            &train_args(&out, "2"),
            f.path(),
            &[("RAYON_NUM_THREADS", threads)],
        );
    }
    let one = f.file("threads-1");
    for threads in ["2", "3"] {
        let run = f.file(&format!("threads-{threads}"));
        assert_eq!(
            std::fs::read(last_model(&run)).unwrap(),
            std::fs::read(last_model(&one)).unwrap(),
            "{threads} threads: the weights of one thread"
        );
        assert_eq!(
            metrics_without_times(&run),
            metrics_without_times(&one),
            "{threads} threads"
        );
    }
}

/// Every file change of a training run is a rename of a finished temporary file. The run is
/// stopped (aborted, as a kill would) at each of them in turn, then resumed — or started
/// again, when it was stopped before its `config.json` existed — and must end exactly as
/// the run that was never stopped, with no temporary file and no uncommitted epoch left.
#[test]
fn a_run_stopped_at_any_rename_ends_as_if_never_stopped() {
    let f = Fixture::new();
    tiny_training_data(&f);
    ok_with_env(&train_args("reference", "2"), f.path(), &ONE_THREAD);
    let reference = f.file("reference");
    let mut stops = 0;
    for at in 1.. {
        let out = format!("run-{at}");
        let run = f.file(&out);
        let n = at.to_string();
        let env = [
            ("RAYON_NUM_THREADS", "1"),
            ("E2PLAN_ABORT_AT_RENAME", n.as_str()),
        ];
        let first = e2plan_with_env(&train_args(&out, "2"), f.path(), &env);
        if first.status.success() {
            break; // past the last rename: the run finished undisturbed
        }
        assert!(
            first.status.code().is_none(),
            "stopped by the abort at rename {at}"
        );
        stops += 1;
        if run.join("config.json").exists() {
            ok_with_env(&["train", "--resume", &out], f.path(), &ONE_THREAD);
        } else {
            ok_with_env(&train_args(&out, "2"), f.path(), &ONE_THREAD);
        }
        assert_eq!(
            metrics_without_times(&run),
            metrics_without_times(&reference),
            "stopped at rename {at}"
        );
        assert_eq!(
            read(&run.join("test.json")),
            read(&reference.join("test.json")),
            "stopped at rename {at}"
        );
        let leftovers: Vec<String> = std::fs::read_dir(&run)
            .unwrap()
            .chain(std::fs::read_dir(run.join("epochs")).unwrap())
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains(".tmp") || n.parse::<usize>().is_ok_and(|e| e > 2))
            .collect();
        assert!(
            leftovers.is_empty(),
            "stopped at rename {at}: {leftovers:?}"
        );
    }
    assert!(
        stops >= 12,
        "every rename of a 2-epoch run was a stop ({stops})"
    );
}

/// One process trains a run at a time: a second writer is refused with one line while the
/// first runs, and the lock goes with the process (a killed run can be resumed).
#[test]
fn a_run_has_one_writer_at_a_time() {
    let f = Fixture::new();
    tiny_training_data(&f);
    let mut first = Command::new(env!("CARGO_BIN_EXE_e2plan"))
        .args(train_args("run", "500"))
        .current_dir(f.path())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let started = f.file("run/config.json");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while !started.exists() && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    fails(
        &["train", "--resume", "run"],
        f.path(),
        &["another e2plan is training this run", ".lock"],
    );
    fails(&train_args("run", "2"), f.path(), &["existing run"]);
    first.kill().unwrap();
    first.wait().unwrap();
    let out = ok(&["train", "--resume", "run", "--epochs", "1"], f.path());
    assert!(out.contains("test (best checkpoint)"), "{out}");
}

/// Two `train --out X` started at once: one trains, the other is refused, and the run holds
/// one row per epoch.
#[test]
fn two_new_runs_into_one_directory_do_not_interleave() {
    let f = Fixture::new();
    tiny_training_data(&f);
    let spawn = |seed: &str| {
        Command::new(env!("CARGO_BIN_EXE_e2plan"))
            .args([
                "train", "--data", "tiny.npz", "--out", "run", "--epochs", "3", "--seed", seed,
            ])
            .current_dir(f.path())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (spawn("1"), spawn("2"));
    let (a, b) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
    assert!(
        a.status.success() != b.status.success(),
        "exactly one of two writers trains: {a:?} {b:?}"
    );
    let loser = if a.status.success() { &b } else { &a };
    let err = String::from_utf8_lossy(&loser.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    let epochs: Vec<String> = metrics_without_times(&f.file("run"))
        .iter()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().to_owned())
        .collect();
    assert_eq!(epochs, ["1", "2", "3"]);
}

/// A run resumes only on the data it was trained on, and a directory holding a run's files
/// without its `config.json` is not taken for a new one.
#[test]
fn a_run_resumes_only_on_its_own_data() {
    let f = Fixture::new();
    tiny_training_data(&f);
    ok(&train_args("run", "1"), f.path());
    fails(
        &[
            "train", "--resume", "run", "--data", "g.npz", "--epochs", "2",
        ],
        f.path(),
        &["run", "expected the dataset this run was trained on"],
    );
    // The same data under another name is the same data.
    std::fs::copy(f.file("tiny.npz"), f.file("tiny-copy.npz")).unwrap();
    ok(
        &[
            "train",
            "--resume",
            "run",
            "--data",
            "tiny-copy.npz",
            "--epochs",
            "2",
        ],
        f.path(),
    );
    std::fs::remove_file(f.file("run/config.json")).unwrap();
    fails(
        &train_args("run", "1"),
        f.path(),
        &["run files", "no config.json"],
    );
}

/// A fixture with the tiny dataset, a run of one epoch on it (`run`) and the dataset's first
/// graph as `g.json`.
fn trained_run_and_graph() -> Fixture {
    let f = Fixture::new();
    tiny_training_data(&f);
    ok(&train_args("run", "1"), f.path());
    std::fs::write(
        f.file("g.json"),
        ok(&["export-graph", "tiny.npz", "--index", "0"], f.path()),
    )
    .unwrap();
    f
}

/// A checkpoint whose bytes changed after the run committed it is refused, not planned with;
/// so is a checkpoint of a run without checksums whose weights are not finite numbers.
#[test]
fn damaged_checkpoints_are_refused() {
    let f = trained_run_and_graph();
    let model = last_model(&f.file("run"));
    let mut bytes = std::fs::read(&model).unwrap();
    let at = bytes.len() - 64;
    bytes[at..at + 16].fill(0xff);
    std::fs::write(&model, &bytes).unwrap();
    fails(
        &["plan", "--run", "run", "--graph", "g.json"],
        f.path(),
        &["model.safetensors", "changed or damaged"],
    );
    fails(
        &["eval", "--run", "run", "--data", "tiny.npz"],
        f.path(),
        &["changed or damaged"],
    );
    // A run written before checksums: a weight overwritten with NaN (0xffffffff as f32).
    let legacy = f.file("legacy");
    std::fs::create_dir(&legacy).unwrap();
    std::fs::copy(f.file("run/config.json"), legacy.join("config.json")).unwrap();
    std::fs::write(legacy.join("best.safetensors"), &bytes).unwrap();
    fails(
        &["plan", "--run", "legacy", "--graph", "g.json"],
        f.path(),
        &["best.safetensors", "NaN or infinity"],
    );
}

/// A graph the planner could not plan on within this machine's memory is refused in one
/// line, before the model is loaded (here made too large by the run's hidden width).
#[test]
fn plan_refuses_work_that_cannot_fit() {
    let f = trained_run_and_graph();
    ok(&["plan", "--run", "run", "--graph", "g.json"], f.path());
    let config = f.file("run/config.json");
    let mut json: serde_json::Value = serde_json::from_str(&read(&config)).unwrap();
    let planner = &mut json["planner"];
    assert!(planner["mp_q"].is_u64(), "an MP-VIN config: {json}");
    planner["mp_q"] = serde_json::json!(1_000_000_000u64);
    std::fs::write(&config, json.to_string()).unwrap();
    fails(
        &["plan", "--run", "run", "--graph", "g.json"],
        f.path(),
        &["planning on g.json", "fits in memory"],
    );
}

/// A run whose `config.json` asks for an absurd number of value-iteration steps is refused
/// in one line when the planner is built, instead of planning for ever.
#[test]
fn an_absurd_k_is_refused() {
    let f = trained_run_and_graph();
    let config = f.file("run/config.json");
    let mut json: serde_json::Value = serde_json::from_str(&read(&config)).unwrap();
    assert!(json["planner"]["k"].is_u64(), "a k in the config: {json}");
    json["planner"]["k"] = serde_json::json!(1_000_000_000_000u64);
    std::fs::write(&config, json.to_string()).unwrap();
    for args in [
        &["plan", "--run", "run", "--graph", "g.json"][..],
        &["eval", "--run", "run", "--data", "tiny.npz"][..],
    ] {
        fails(args, f.path(), &["between 1 and 10000", "1000000000000"]);
    }
}

/// What cannot fit or cannot work is refused up front, in one line, before anything is
/// allocated or written.
#[test]
fn impossible_sizes_and_useless_flags_are_refused_up_front() {
    let f = Fixture::new();
    tiny_training_data(&f);
    fails(
        &[
            "generate",
            "graph-world",
            "--train",
            "1000000000000",
            "--out",
            "big.npz",
        ],
        f.path(),
        &["fits in memory", "--train"],
    );
    fails(
        &[
            "generate",
            "graph-world",
            "--extent",
            "1e-30",
            "--out",
            "tiny-extent.npz",
        ],
        f.path(),
        &["--extent", "0.001"],
    );
    assert!(!f.file("big.npz").exists() && !f.file("tiny-extent.npz").exists());
    fails(
        &[
            "train",
            "--model",
            "sym-mp-vin",
            "--group",
            "c1000",
            "--data",
            "tiny.npz",
            "--out",
            "c1000",
        ],
        f.path(),
        &["group", "order at most 32", "C1000"],
    );
    fails(
        &["check-equivariance", "--group", "c1000"],
        f.path(),
        &["order at most 32"],
    );
    fails(
        &[
            "check-equivariance",
            "--model",
            "mp-vin",
            "--group",
            "c4",
            "--k",
            "100000000",
        ],
        f.path(),
        &["fits in memory", "K = 100000000"],
    );
    fails(
        &[
            "train", "--data", "tiny.npz", "--out", "zero", "--epochs", "0",
        ],
        f.path(),
        &["--epochs", "found 0"],
    );
    fails(
        &[
            "train",
            "--data",
            "tiny.npz",
            "--out",
            "zero-batch",
            "--batch-size",
            "0",
        ],
        f.path(),
        &["--batch-size", "found 0"],
    );
    fails(
        &[
            "train", "--data", "tiny.npz", "--out", "huge-k", "--k", "20000",
        ],
        f.path(),
        &["--k", "between 1 and 10000", "found 20000"],
    );
    fails(
        &[
            "train",
            "--model",
            "gcn-vin",
            "--aggregation",
            "max",
            "--data",
            "tiny.npz",
            "--out",
            "agg",
        ],
        f.path(),
        &["--aggregation", "mp-vin", "gcn-vin"],
    );
    for dir in ["c1000", "zero", "huge-k", "agg"] {
        assert!(!f.file(dir).exists(), "{dir}: nothing written");
    }
    fails(
        &[
            "bench", "--models", "gcn-vin", "--nodes", "0", "--large", "0",
        ],
        f.path(),
        &["--nodes", "found 0"],
    );
    fails(
        &["bench", "--models", "gcn-vin", "--reps", "0"],
        f.path(),
        &["--reps", "found 0"],
    );
    fails(&["train", "--data", "tiny.npz"], f.path(), &["--out"]);
}

/// VIN reads a Graph World dataset through its extent: one that cannot be discretised is a
/// one-line error, not a panic.
#[test]
fn vin_on_a_dataset_with_an_impossible_extent_is_refused() {
    let f = Fixture::new();
    tiny_training_data(&f);
    let data = e2plan_worlds::Dataset::read(&f.file("tiny.npz")).unwrap();
    for extent in [0.0f32, -3.0, 1e30] {
        let mut d = data.clone();
        let e2plan_worlds::dataset::Generator::GraphWorld(c) = &mut d.meta.generator else {
            panic!("a generated Graph World")
        };
        c.extent = extent;
        d.write(&f.file("odd.npz")).unwrap();
        fails(
            &[
                "train", "--model", "vin", "--data", "odd.npz", "--out", "vin",
            ],
            f.path(),
            &["odd.npz", "extent"],
        );
        assert!(!f.file("vin").exists());
    }
}

/// Files a command cannot use are refused in one line: an import over its own input (also
/// through a link), a picture without the `.png` extension, scoring an empty split.
#[test]
fn inputs_that_cannot_work_are_refused() {
    let f = Fixture::new();
    tiny_training_data(&f);
    ok(
        &[
            "generate",
            "grid-world",
            "--size",
            "9",
            "--train",
            "4",
            "--val",
            "2",
            "--test",
            "2",
            "--out",
            "mazes.npz",
        ],
        f.path(),
    );
    // A GPPN file is read by the import; writing the output over it would destroy it.
    std::fs::copy(f.file("mazes.npz"), f.file("gppn.npz")).unwrap();
    fails(
        &["import", "gppn", "gppn.npz", "--out", "gppn.npz"],
        f.path(),
        &["gppn.npz", "the input itself"],
    );
    #[cfg(unix)]
    {
        std::os::unix::fs::symlink(f.file("gppn.npz"), f.file("link.npz")).unwrap();
        fails(
            &["import", "gppn", "gppn.npz", "--out", "link.npz"],
            f.path(),
            &["the input itself"],
        );
    }
    ok(&train_args("run", "1"), f.path());
    std::fs::write(
        f.file("g.json"),
        ok(&["export-graph", "tiny.npz", "--index", "0"], f.path()),
    )
    .unwrap();
    fails(
        &["plan", "--run", "run", "--graph", "g.json", "--png", "p21"],
        f.path(),
        &["p21", ".png"],
    );
    // Positions so large that the planners' float32 arithmetic would overflow.
    let mut graph: serde_json::Value = serde_json::from_str(&read(&f.file("g.json"))).unwrap();
    graph["positions"][3] = serde_json::json!([3e38, -3e38]);
    f.write("huge.json", &graph.to_string());
    fails(
        &["plan", "--run", "run", "--graph", "huge.json"],
        f.path(),
        &["huge.json", "positions[3]", "1e6"],
    );
    ok(
        &[
            "generate",
            "graph-world",
            "--nodes",
            "24",
            "--k",
            "6",
            "--extent",
            "6",
            "--train",
            "2",
            "--val",
            "2",
            "--test",
            "0",
            "--out",
            "no-test.npz",
        ],
        f.path(),
    );
    fails(
        &["eval", "--run", "run", "--data", "no-test.npz"],
        f.path(),
        &["no-test.npz", "test split", "none"],
    );
}

/// A dataset write that fails part-way (here the file-size limit of the shell, as a full disk
/// would) is one line, with nothing left of the temporary file and the old file kept.
#[test]
fn a_failing_write_is_one_line_and_keeps_the_old_file() {
    let f = Fixture::new();
    let before = std::fs::read(f.file("g.npz")).unwrap();
    let script = format!(
        "trap '' XFSZ; ulimit -f 8; exec '{}' generate graph-world --nodes 64 --train 200 --val 10 --test 10 --out g.npz",
        env!("CARGO_BIN_EXE_e2plan")
    );
    let out = Command::new("sh")
        .args(["-c", &script])
        .current_dir(f.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("g.npz") && !err.contains("ZipWriter"), "{err}");
    assert_eq!(std::fs::read(f.file("g.npz")).unwrap(), before);
    let leftovers: Vec<_> = std::fs::read_dir(f.path())
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

/// A run written before epoch directories (`last.safetensors`, `best.safetensors`, and a
/// `state.json` without checksums) resumes: from its last checkpoint, with a fresh optimizer
/// state (the old one is keyed by the parameter ids of the process that wrote it), and
/// afterwards in the current layout.
#[test]
fn a_run_in_the_earlier_layout_resumes() {
    let f = Fixture::new();
    tiny_training_data(&f);
    let fixture =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../e2plan-planners/tests/fixtures/mp-vin-r2");
    let run = f.file("old");
    std::fs::create_dir(&run).unwrap();
    std::fs::copy(fixture.join("config.json"), run.join("config.json")).unwrap();
    for name in ["best.safetensors", "last.safetensors"] {
        std::fs::copy(fixture.join("best.safetensors"), run.join(name)).unwrap();
    }
    f.write(
        "old/state.json",
        r#"{"epochs_done": 1, "best_val_success": 0.0, "best_epoch": 1}"#,
    );
    f.write("old/metrics.csv", "epoch,train_loss,val_success,val_success_all_starts,val_spl,val_action_agreement,seconds\n1,2.0,0,0,0,0,1.0\n");
    let out = ok(
        &[
            "train", "--resume", "old", "--data", "tiny.npz", "--epochs", "2",
        ],
        f.path(),
    );
    assert!(
        out.contains("epoch 2/2") && out.contains("test (best checkpoint)"),
        "{out}"
    );
    assert!(
        !run.join("last.safetensors").exists(),
        "the earlier last checkpoint is replaced"
    );
    assert!(last_model(&run).is_file());
}
