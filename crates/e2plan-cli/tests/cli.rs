//! The command-line program, as a user runs it: every command on good input, and bad input
//! answered by one clear line, a non-zero exit, no panic, and no half-written file.

mod common;

use std::process::Command;

use common::{Fixture, fails, ok, ok_with_env, small_graph_world, tiny_training_data};

#[test]
fn generate_inspect_export_render() {
    let f = Fixture::new();
    let v: serde_json::Value =
        serde_json::from_str(&ok(&["inspect", "g.npz", "--json"], f.path())).unwrap();
    assert_eq!(v["metadata"]["world"], "graph-world");
    assert_eq!(v["metadata"]["generator"]["nodes"], 64);
    assert_eq!(v["metadata"]["obstacle_rule"], "symmetric");
    let test = &v["splits"][2];
    assert_eq!(test["graphs"], 6);
    assert_eq!(test["label_ceiling"]["success_rate"], 1.0);
    assert!(
        v["arrays"]
            .as_array()
            .unwrap()
            .iter()
            .any(|a| a["name"] == "test/positions")
    );
    let text = ok(&["inspect", "m.npz"], f.path());
    assert!(
        text.contains("grid-world 11×11") && text.contains("100.00%"),
        "{text}"
    );

    // A test-only dataset: its empty splits print a dash, not "-0.00%".
    ok(
        &[
            "generate",
            "graph-world",
            "--nodes",
            "16",
            "--train",
            "0",
            "--val",
            "0",
            "--test",
            "2",
            "--out",
            "t.npz",
        ],
        f.path(),
    );
    let text = ok(&["inspect", "t.npz"], f.path());
    assert!(
        !text.contains("-0.00")
            && text
                .lines()
                .any(|l| l.starts_with("train") && l.contains('–')),
        "{text}"
    );

    let json = ok(
        &["export-graph", "g.npz", "--split", "test", "--index", "5"],
        f.path(),
    );
    let g: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(g["positions"].as_array().unwrap().len(), 64);
    assert_eq!(g["labels"].as_array().unwrap().len(), 64);
    f.write("g.json", &json);
    let text = ok(&["inspect", "g.json"], f.path());
    assert!(text.contains("100.00%"), "{text}");

    ok(
        &["render", "g.npz", "--index", "1", "--out", "g.png"],
        f.path(),
    );
    ok(
        &["render", "m.npz", "--split", "train", "--out", "m.png"],
        f.path(),
    );
    ok(&["render", "g.json", "--out", "j.png"], f.path());
    for png in ["g.png", "m.png", "j.png"] {
        let bytes = std::fs::read(f.file(png)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{png} is a PNG");
    }
    let ascii = ok(&["render", "m.npz", "--ascii"], f.path());
    assert_eq!(ascii.lines().count(), 11);
    assert!(ascii.contains('G') && ascii.contains('█'));
    assert!(ascii.lines().all(|l| l.chars().count() == 11));
}

#[test]
fn the_same_seed_writes_the_same_file() {
    let f = Fixture::new();
    ok(&small_graph_world(&["--out", "g2.npz"]), f.path());
    assert_eq!(
        std::fs::read(f.file("g.npz")).unwrap(),
        std::fs::read(f.file("g2.npz")).unwrap()
    );
    ok(
        &small_graph_world(&["--seed", "1", "--out", "g3.npz"]),
        f.path(),
    );
    assert_ne!(
        std::fs::read(f.file("g.npz")).unwrap(),
        std::fs::read(f.file("g3.npz")).unwrap()
    );
}

#[test]
fn paper_asymmetric_datasets_show_their_ceiling() {
    let f = Fixture::new();
    ok(
        &[
            "generate",
            "graph-world",
            "--nodes",
            "128",
            "--train",
            "1",
            "--val",
            "1",
            "--test",
            "100",
            "--obstacle-cost",
            "paper-asymmetric",
            "--out",
            "a.npz",
        ],
        f.path(),
    );
    let v: serde_json::Value =
        serde_json::from_str(&ok(&["inspect", "a.npz", "--json"], f.path())).unwrap();
    assert_eq!(v["metadata"]["obstacle_rule"], "paper-asymmetric");
    let ceiling = v["splits"][2]["label_ceiling"]["success_rate_all_starts"]
        .as_f64()
        .unwrap();
    assert!(ceiling < 0.97 && ceiling > 0.6, "{ceiling}");
}

#[test]
fn nonsense_flags_are_one_line_errors_and_write_nothing() {
    let f = Fixture::new();
    fn graph_world<'a>(extra: &[&'a str]) -> Vec<&'a str> {
        let mut a = vec![
            "generate",
            "graph-world",
            "--train",
            "1",
            "--val",
            "1",
            "--test",
            "1",
            "--out",
            "new.npz",
        ];
        a.extend_from_slice(extra);
        a
    }
    fails(
        &graph_world(&["--nodes", "0"]),
        f.path(),
        &["--nodes", "found 0"],
    );
    fails(&graph_world(&["--k", "0"]), f.path(), &["--k", "found 0"]);
    fails(
        &graph_world(&["--nodes", "20", "--k", "20"]),
        f.path(),
        &["--k", "found 20"],
    );
    fails(&graph_world(&["--extent", "-3"]), f.path(), &["--extent"]);
    fails(
        &graph_world(&["--obstacle-cost", "sometimes"]),
        f.path(),
        &["symmetric or paper-asymmetric", "sometimes"],
    );
    fails(
        &graph_world(&["--nodes", "many"]),
        f.path(),
        &["--nodes", "many"],
    );
    fails(&graph_world(&["--frobnicate"]), f.path(), &["--frobnicate"]);
    fails(
        &["generate", "grid-world", "--size", "14", "--out", "new.npz"],
        f.path(),
        &["--size", "found 14"],
    );
    assert!(!f.file("new.npz").exists());
    fails(
        &["generate", "graph-world", "--out", "no/such/dir/x.npz"],
        f.path(),
        &["no/such/dir"],
    );
    fails(
        &["render", "g.npz", "--ascii"],
        f.path(),
        &["--ascii", "graph-world"],
    );
    fails(
        &["export-graph", "g.npz", "--index", "99"],
        f.path(),
        &["--index", "0..6", "99"],
    );
    fails(
        &["export-graph", "g.npz", "--split", "dev"],
        f.path(),
        &["--split", "dev"],
    );
    fails(
        &[
            "import",
            "gppn",
            "g.npz",
            "--out",
            "x.npz",
            "--action-order",
            "sideways",
        ],
        f.path(),
        &["--action-order", "sideways"],
    );
}

#[test]
fn a_failed_command_keeps_the_existing_output() {
    let f = Fixture::new();
    let before = std::fs::read(f.file("g.npz")).unwrap();
    fails(
        &["generate", "graph-world", "--k", "0", "--out", "g.npz"],
        f.path(),
        &["--k"],
    );
    assert_eq!(std::fs::read(f.file("g.npz")).unwrap(), before);
    let leftovers: Vec<_> = std::fs::read_dir(f.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn bad_files_are_one_line_errors() {
    let f = Fixture::new();
    fails(
        &["inspect", "missing.npz"],
        f.path(),
        &["missing.npz", "cannot open"],
    );
    let bytes = std::fs::read(f.file("g.npz")).unwrap();
    std::fs::write(f.file("cut.npz"), &bytes[..bytes.len() / 2]).unwrap();
    fails(&["inspect", "cut.npz"], f.path(), &["cut.npz"]);
    f.write("text.npz", "hello");
    fails(
        &["inspect", "text.npz"],
        f.path(),
        &["text.npz", "expected an .npz archive"],
    );
    fails(
        &["import", "gppn", "g.npz", "--out", "x.npz"],
        f.path(),
        &["g.npz", "expected a GPPN file", "metadata"],
    );
    fails(
        &["import", "gppn", "missing.npz", "--out", "x.npz"],
        f.path(),
        &["missing.npz"],
    );
    assert!(!f.file("x.npz").exists());
}

#[test]
fn bad_json_graphs_are_one_line_errors() {
    let f = Fixture::new();
    let cases = [
        (
            r#"{"positions": [[NaN, 0]], "edges": [], "goal": 0, "obstacles": []}"#,
            "expected a JSON graph",
        ),
        (
            r#"{"positions": [[0, 0], [1, 0]], "edges": [], "goal": 1, "obstacles": [1]}"#,
            "goal",
        ),
        (
            r#"{"positions": [], "edges": [], "goal": 0, "obstacles": []}"#,
            "empty graph",
        ),
        (
            r#"{"positions": [[0, 0], [1, 0]], "edges": [[0, 1], [0, 1]], "goal": 0, "obstacles": []}"#,
            "twice",
        ),
        (
            r#"{"positions": [[0, 0], [1, 0]], "edges": [[0, 2]], "goal": 0, "obstacles": []}"#,
            "edges[0]",
        ),
        (
            r#"{"positions": [[0, 0], [1, 0]], "edges": [[0, 1]], "goal": 0, "obstacles": [], "labels": [[5, 5], null]}"#,
            "labels[0]",
        ),
        (
            "{\"positions\": [[0, 0]], \"edges\": [",
            "expected a JSON graph",
        ),
    ];
    for (i, (text, needle)) in cases.iter().enumerate() {
        let name = format!("bad{i}.json");
        f.write(&name, text);
        fails(
            &["render", &name, "--out", "bad.png"],
            f.path(),
            &[&name, needle],
        );
        fails(&["inspect", &name], f.path(), &[&name, needle]);
    }
    assert!(!f.file("bad.png").exists());
}

#[test]
fn help_exists_for_every_command() {
    let dir = tempfile::tempdir().unwrap();
    for cmd in [
        vec!["--help"],
        vec!["generate", "grid-world", "--help"],
        vec!["generate", "graph-world", "--help"],
        vec!["import", "gppn", "--help"],
        vec!["inspect", "--help"],
        vec!["export-graph", "--help"],
        vec!["render", "--help"],
        vec!["demo", "--help"],
        vec!["check-equivariance", "--help"],
    ] {
        let text = ok(&cmd, dir.path());
        assert!(text.contains("Usage"), "{cmd:?}");
    }
}

/// A tiny Graph World for training tests.
#[test]
fn train_eval_plan_end_to_end() {
    let f = Fixture::new();
    tiny_training_data(&f);
    // One compute thread, so run.json must record the pool used rather than the machine's cores.
    let out = ok_with_env(
        &[
            "train",
            "--data",
            "tiny.npz",
            "--out",
            "run",
            "--epochs",
            "2",
            "--variant",
            "no-sym",
            "--batch-size",
            "3",
        ],
        f.path(),
        &[("RAYON_NUM_THREADS", "1")],
    );
    assert!(
        out.contains("epoch 2/2") && out.contains("test (best checkpoint)"),
        "{out}"
    );
    for file in [
        "config.json",
        "run.json",
        "metrics.csv",
        "state.json",
        "test.json",
        "curves.png",
    ] {
        assert!(f.file("run").join(file).is_file(), "{file}");
    }
    // The committed epochs: the last and the best, each with its weights and optimizer state.
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("run/state.json")).unwrap()).unwrap();
    for which in ["last", "best"] {
        let epoch = state[which]["epoch"].as_u64().unwrap();
        let dir = f.file("run").join(format!("epochs/{epoch:04}"));
        for file in ["model.safetensors", "optimizer.bpk"] {
            assert!(dir.join(file).is_file(), "{which}: {file}");
        }
    }
    let metrics = std::fs::read_to_string(f.file("run/metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 3, "{metrics}");
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("run/config.json")).unwrap()).unwrap();
    assert_eq!(config["optimizer"]["momentum"], 0.0);
    // --batch-size replaces the preset's 32 and nothing else of the optimizer.
    assert_eq!(config["optimizer"]["batch_size"], 3);
    assert_eq!(
        config["optimizer"]["learning_rate"].as_f64().unwrap() as f32,
        1e-3
    );
    assert_eq!(
        config["optimizer"]["epsilon"].as_f64().unwrap() as f32,
        1e-8
    );
    assert_eq!(config["planner"]["positions"], "absolute");
    let run_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("run/run.json")).unwrap()).unwrap();
    assert_eq!(run_json["threads"], 1, "{run_json}");
    // The burn version comes from the build (burn-store's, pinned with burn), not a literal.
    assert_eq!(run_json["burn_version"], "0.22.1", "{run_json}");

    let v: serde_json::Value = serde_json::from_str(&ok(
        &[
            "eval", "--run", "run", "--run", "run", "--data", "tiny.npz", "--json",
        ],
        f.path(),
    ))
    .unwrap();
    assert_eq!(v["reports"].as_array().unwrap().len(), 2);
    assert_eq!(v["summary"]["success_rate"]["std"], 0.0);

    std::fs::write(
        f.file("g.json"),
        ok(&["export-graph", "tiny.npz", "--index", "1"], f.path()),
    )
    .unwrap();
    let plan: serde_json::Value = serde_json::from_str(&ok(
        &[
            "plan", "--run", "run", "--graph", "g.json", "--json", "--png", "plan.png",
        ],
        f.path(),
    ))
    .unwrap();
    assert_eq!(plan["actions"].as_array().unwrap().len(), 24);
    assert_eq!(plan["values"].as_array().unwrap().len(), 24);
    assert!(f.file("plan.png").is_file());

    fails(
        &["train", "--data", "tiny.npz", "--out", "run"],
        f.path(),
        &["existing run", "--resume"],
    );
    fails(
        &[
            "train", "--data", "tiny.npz", "--out", "r2", "--head", "discrete",
        ],
        f.path(),
        &["--head discrete", "grid-world"],
    );
    fails(
        &["train", "--data", "missing.npz", "--out", "r3"],
        f.path(),
        &["missing.npz"],
    );
    fails(
        &[
            "train",
            "--model",
            "transformer",
            "--data",
            "tiny.npz",
            "--out",
            "r4",
        ],
        f.path(),
        &["transformer"],
    );
    fails(
        &["eval", "--run", "nowhere", "--data", "tiny.npz"],
        f.path(),
        &["nowhere"],
    );
    fails(
        &["plan", "--run", "run", "--graph", "missing.json"],
        f.path(),
        &["missing.json"],
    );
}

#[test]
fn an_interrupted_run_resumes_with_nothing_lost() {
    let f = Fixture::new();
    tiny_training_data(&f);
    let mut child = Command::new(env!("CARGO_BIN_EXE_e2plan"))
        .args([
            "train", "--data", "tiny.npz", "--out", "run", "--epochs", "40",
        ])
        .current_dir(f.path())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once at least one epoch is saved (and, very likely, mid-way through another).
    let state = f.file("run/state.json");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(300);
    while !state.exists() && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    child.kill().unwrap();
    child.wait().unwrap();
    let done: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    let done = done["epochs_done"].as_u64().unwrap();
    assert!((1..40).contains(&done), "killed after {done} epochs");
    let out = ok(
        &[
            "train",
            "--resume",
            "run",
            "--epochs",
            &(done + 2).to_string(),
        ],
        f.path(),
    );
    assert!(out.contains(&format!("epoch {}/", done + 1)), "{out}");
    let metrics = std::fs::read_to_string(f.file("run/metrics.csv")).unwrap();
    let epochs: Vec<u64> = metrics
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(
        epochs,
        (1..=done + 2).collect::<Vec<_>>(),
        "one row per epoch, none lost or repeated"
    );
}

#[test]
fn every_baseline_trains_evaluates_and_plans() {
    let f = Fixture::new();
    tiny_training_data(&f);
    std::fs::write(
        f.file("g.json"),
        ok(&["export-graph", "tiny.npz", "--index", "0"], f.path()),
    )
    .unwrap();
    let runs: [&[&str]; 8] = [
        &["--model", "gcn-vin"],
        &["--model", "gat-vin"],
        &["--model", "vin"],
        &[
            "--model",
            "mp-vin",
            "--aggregation",
            "max",
            "--precise-bn",
            "3",
        ],
        &["--model", "sym-mp-vin", "--variant", "r2", "--group", "c4"],
        &["--model", "sym-vin", "--group", "c4"],
        &["--model", "sym-vin", "--group", "d8"],
        &[
            "--model",
            "sym-mp-vin",
            "--group",
            "c4",
            "--policy",
            "plain",
        ],
    ];
    for (k, extra) in runs.iter().enumerate() {
        let out = format!("run{k}");
        let mut args = vec![
            "train", "--data", "tiny.npz", "--out", &out, "--epochs", "1",
        ];
        args.extend_from_slice(extra);
        let text = ok(&args, f.path());
        assert!(text.contains("test (best checkpoint)"), "{extra:?}: {text}");
        let v: serde_json::Value = serde_json::from_str(&ok(
            &["eval", "--run", &out, "--data", "tiny.npz", "--json"],
            f.path(),
        ))
        .unwrap();
        let success = v["summary"]["success_rate"]["mean"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&success), "{extra:?}: {v}");
        let plan: serde_json::Value = serde_json::from_str(&ok(
            &["plan", "--run", &out, "--graph", "g.json", "--json"],
            f.path(),
        ))
        .unwrap();
        assert_eq!(plan["actions"].as_array().unwrap().len(), 24, "{extra:?}");
        assert_eq!(plan["values"].as_array().unwrap().len(), 24, "{extra:?}");
    }
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("run2/config.json")).unwrap())
            .unwrap();
    assert_eq!(config["planner"]["model"], "vin");
    assert_eq!(config["planner"]["discretise"], true);
    assert_eq!(config["planner"]["grid_size"], 6);
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("run4/config.json")).unwrap())
            .unwrap();
    assert_eq!(config["planner"]["model"], "sym-mp-vin");
    assert_eq!(config["planner"]["group"], "C4");
    assert_eq!(config["planner"]["policy"], serde_json::Value::Null);
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("run7/config.json")).unwrap())
            .unwrap();
    assert_eq!(config["planner"]["policy"], "plain");
    // The variant is the planner's (config.json holds it once, in `planner`); run.json names it.
    let run_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("run7/run.json")).unwrap()).unwrap();
    assert_eq!(run_json["variant"], "r2-C4-plain-policy");
    // Only Sym-MP-VIN has the choice.
    fails(
        &[
            "train", "--data", "tiny.npz", "--out", "bad", "--model", "mp-vin", "--policy", "plain",
        ],
        f.path(),
        &["sym-mp-vin", "mp-vin", "policy"],
    );
    assert!(!f.file("bad").exists(), "nothing written for refused input");
    // Precise batch norm: recorded in the run, and available to `eval` for any checkpoint.
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("run3/config.json")).unwrap())
            .unwrap();
    assert_eq!(config["precise_bn"], 3);
    let v: serde_json::Value = serde_json::from_str(&ok(
        &[
            "eval",
            "--run",
            "run3",
            "--data",
            "tiny.npz",
            "--json",
            "--last",
            "--precise-bn",
            "4",
        ],
        f.path(),
    ))
    .unwrap();
    let success = v["summary"]["success_rate"]["mean"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&success), "{v}");
    // Weights that do not fit the run's config (here K changed by hand, so every per-step
    // batch-norm statistic has the wrong length; the same as a checkpoint from before per-step
    // statistics): one line naming the file and the first tensor, nothing else.
    let path = f.file("run3/config.json");
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let k = config["planner"]["k"].as_u64().unwrap();
    config["planner"]["k"] = (k + 1).into();
    std::fs::write(&path, config.to_string()).unwrap();
    fails(
        &["eval", "--run", "run3", "--data", "tiny.npz"],
        f.path(),
        &[
            "model.safetensors",
            "cannot load weights",
            &format!("running_mean is [{k}, "),
        ],
    );
    // 60° rotations have no grid counterpart, not even a ring shift: one line, nothing written.
    fails(
        &[
            "train",
            "--model",
            "sym-vin",
            "--group",
            "c6",
            "--data",
            "tiny.npz",
            "--out",
            "bad-symvin",
        ],
        f.path(),
        &["sym-vin C6", "rotation order 1, 2, 4 or 8"],
    );
    assert!(!f.file("bad-symvin").exists());
    // A GPU run in a build without the wgpu feature: one line naming the feature, no run;
    // with it (CI, on a software Vulkan driver), a run on wgpu that records its backend.
    if cfg!(feature = "wgpu") {
        ok(
            &[
                "train", "--model", "gcn-vin", "--data", "tiny.npz", "--out", "gpu-run",
                "--device", "wgpu", "--epochs", "1", "--k", "3",
            ],
            f.path(),
        );
        let run_json = std::fs::read_to_string(f.file("gpu-run/run.json")).unwrap();
        let run_json: serde_json::Value = serde_json::from_str(&run_json).unwrap();
        assert_eq!(
            run_json["backend"],
            "burn-wgpu (GPU), autodiff for training"
        );
        assert!(f.file("gpu-run/test.json").exists());
    } else {
        fails(
            &[
                "train", "--model", "gcn-vin", "--data", "tiny.npz", "--out", "gpu-run",
                "--device", "wgpu",
            ],
            f.path(),
            &["--device wgpu", "--features wgpu"],
        );
        assert!(!f.file("gpu-run").exists());
        fails(
            &[
                "eval", "--run", "run2", "--data", "tiny.npz", "--device", "wgpu",
            ],
            f.path(),
            &["--features wgpu"],
        );
    }

    // VIN on its own grids: Grid World mazes, rolled out on the maze.
    ok(
        &[
            "generate",
            "grid-world",
            "--size",
            "15",
            "--train",
            "8",
            "--val",
            "4",
            "--test",
            "4",
            "--out",
            "mazes.npz",
        ],
        f.path(),
    );
    let text = ok(
        &[
            "train",
            "--model",
            "vin",
            "--data",
            "mazes.npz",
            "--out",
            "vin-grid",
            "--epochs",
            "1",
        ],
        f.path(),
    );
    assert!(text.contains("test (best checkpoint)"), "{text}");
    // A grid-trained VIN cannot plan on a graph that is not its grid.
    fails(
        &["plan", "--run", "vin-grid", "--graph", "g.json"],
        f.path(),
        &["g.json", "VIN expects 15×15"],
    );
}

#[test]
fn check_equivariance_passes_for_sym_mp_vin_and_fails_for_plain_mp_vin() {
    let dir = tempfile::tempdir().unwrap();
    let common = ["--k", "3", "--graphs", "1", "--strict"];
    let mut args = vec![
        "check-equivariance",
        "--model",
        "sym-mp-vin",
        "--group",
        "d4",
    ];
    args.extend_from_slice(&common);
    args.push("--json");
    let text = ok(&args, dir.path());
    let reports: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(reports.len(), 2, "train and eval mode: {text}");
    for r in &reports {
        let checks = r["checks"].as_array().unwrap();
        let elements = checks.iter().filter(|c| c["kind"] == "element").count();
        assert_eq!(elements, 8, "every element of D4");
        assert!(checks.iter().any(|c| c["kind"] == "translation"));
        assert!(checks.iter().any(|c| c["kind"] == "round-off"));
        for c in checks
            .iter()
            .filter(|c| c["kind"] == "element" || c["kind"] == "translation")
        {
            assert!(c["max_rel"].as_f64().unwrap() <= 1e-4, "{c}");
        }
    }
    // The plain R² planner is translation invariant but not rotation equivariant: the
    // checker says so, and --strict turns that into a failure.
    let mut args = vec!["check-equivariance", "--model", "mp-vin", "--group", "d4"];
    args.extend_from_slice(&common);
    let text = ok(&args[..args.len() - 1], dir.path());
    assert!(text.contains("NOT equivariant under D4"), "{text}");
    fails(&args, dir.path(), &["mp-vin", "not equivariant under D4"]);
    fails(
        &[
            "check-equivariance",
            "--model",
            "sym-mp-vin",
            "--group",
            "c6",
            "--head",
            "discrete",
        ],
        dir.path(),
        &["multiple of 4", "C6"],
    );
    fails(
        &["check-equivariance", "--group", "q4"],
        dir.path(),
        &["expected a group name"],
    );
}

/// `bench --models mp-vin --preset cpu --large 0 --json --nodes …` with `nodes_and_more`
/// (the sizes first): its output and its JSON lines.
fn bench_json(nodes_and_more: &[&str], dir: &std::path::Path) -> (String, Vec<serde_json::Value>) {
    let mut args = vec![
        "bench", "--models", "mp-vin", "--preset", "cpu", "--large", "0", "--json", "--nodes",
    ];
    args.extend_from_slice(nodes_and_more);
    let out = ok(&args, dir);
    let lines = out
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    (out, lines)
}

/// `bench --breakdown --matmul --json` splits the training step into its parts (a functional
/// check: no timing is compared with a threshold).
#[test]
fn bench_splits_the_training_step_and_rates_the_hidden_layer_products() {
    let dir = tempfile::tempdir().unwrap();
    let (out, lines) = bench_json(&["8", "--reps", "1", "--breakdown", "--matmul"], dir.path());
    let matmuls: Vec<&serde_json::Value> =
        lines.iter().filter(|v| v.get("matmul").is_some()).collect();
    assert_eq!(matmuls.len(), 3, "{out}");
    assert!(matmuls.iter().all(|m| m["gflops"].as_f64().unwrap() > 0.0));
    let step = lines
        .iter()
        .find(|v| v.get("train_step_s").is_some())
        .unwrap();
    assert_eq!(step["params"], 56_359);
    // The floors are timed in pairs with the work: one pair at --reps 1, so the range is
    // that pair's ratio.
    for work in ["train_step", "infer_one_graph"] {
        let floor = step[format!("{work}_floor_s")].as_f64().unwrap();
        let ratio = step[format!("{work}_floor_ratio")].as_f64().unwrap();
        let range = &step[format!("{work}_floor_ratio_range")];
        assert!(floor > 0.0 && ratio > 0.0, "{step}");
        assert_eq!(range[0].as_f64(), Some(ratio), "{step}");
        assert_eq!(range[1].as_f64(), Some(ratio), "{step}");
    }
    let parts = lines.iter().find(|v| v.get("forward_s").is_some()).unwrap();
    let total: f64 = ["forward_s", "backward_s", "clip_update_s"]
        .iter()
        .map(|k| parts[*k].as_f64().unwrap())
        .inspect(|&t| assert!(t >= 0.0, "{parts}"))
        .sum();
    // With one timed step the parts are sub-intervals of the step's own interval.
    let whole = step["train_step_s"].as_f64().unwrap();
    assert!(total > 0.0 && total <= whole, "{parts} vs {whole}");
}

/// `bench --inference-only` times one graph per size, with its floor, and no training step
/// or batch; it refuses the options that need a training step.
#[test]
fn bench_times_one_graph_alone_with_inference_only() {
    let dir = tempfile::tempdir().unwrap();
    let (out, lines) = bench_json(&["8,12", "--reps", "2", "--inference-only"], dir.path());
    let nodes: Vec<u64> = lines.iter().map(|v| v["nodes"].as_u64().unwrap()).collect();
    assert_eq!(nodes, [8, 12], "{out}");
    for v in &lines {
        assert_eq!(v["graphs"], 1, "{v}");
        assert!(
            v["train_step_s"].is_null() && v["infer_batch_s"].is_null(),
            "{v}"
        );
        assert!(v["infer_one_graph_s"].as_f64().unwrap() > 0.0, "{v}");
        assert!(
            v["infer_one_graph_floor_ratio"].as_f64().unwrap() > 0.0,
            "{v}"
        );
    }
    fails(
        &["bench", "--inference-only", "--breakdown", "--nodes", "8"],
        dir.path(),
        &["--inference-only", "--breakdown"],
    );
}

/// `bench` measures each model and size's own peak resident size: the allocator's free pages
/// returned and the high-water mark reset before each, so a small graph after a large one
/// reports its own, smaller peak (without the reset it would repeat the large one's).
#[test]
fn bench_reports_each_sizes_own_peak_memory() {
    let dir = tempfile::tempdir().unwrap();
    let out = ok(
        &[
            "bench", "--models", "mp-vin", "--preset", "cpu", "--nodes", "96,8", "--large", "0",
            "--reps", "1", "--json",
        ],
        dir.path(),
    );
    let peaks: Vec<(u64, u64)> = out
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("a JSON line"))
        .filter(|v| v.get("train_step_s").is_some())
        .map(|v| {
            assert_eq!(v["peak_is_own"], true, "{v}");
            (
                v["nodes"].as_u64().unwrap(),
                v["peak_resident_bytes"].as_u64().unwrap(),
            )
        })
        .collect();
    let [(96, large), (8, small)] = peaks[..] else {
        panic!("expected the 96-node then the 8-node line: {out}");
    };
    assert!(small > 0 && small < large, "{small} vs {large}: {out}");
}

/// `train --recompute-edges` (MP-VIN's per-edge activations recomputed in the backward, not
/// kept) trains the same run to the bit: the same losses, validation figures and test
/// result. The run's configuration records the choice; planners without per-edge tensors
/// refuse the flag in one line.
#[test]
fn recomputing_edges_trains_the_same_run_to_the_bit() {
    let f = Fixture::new();
    tiny_training_data(&f);
    for (out, extra) in [("kept", None), ("recomputed", Some("--recompute-edges"))] {
        let mut args = vec![
            "train", "--data", "tiny.npz", "--model", "mp-vin", "--out", out, "--epochs", "3",
        ];
        args.extend(extra);
        ok(&args, f.path());
    }
    let read = |p: &str| std::fs::read_to_string(f.file(p)).unwrap();
    // Every column but the last, the epoch's wall time.
    let figures = |run: &str| -> Vec<String> {
        read(&format!("{run}/metrics.csv"))
            .lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_owned())
            .collect()
    };
    assert_eq!(figures("kept"), figures("recomputed"));
    assert_eq!(read("kept/test.json"), read("recomputed/test.json"));
    let recorded = |run: &str| {
        let config: serde_json::Value =
            serde_json::from_str(&read(&format!("{run}/config.json"))).unwrap();
        config["planner"]["recompute_edges"].clone()
    };
    assert_ne!(recorded("kept"), true, "off unless asked for");
    assert_eq!(recorded("recomputed"), true);
    fails(
        &[
            "train",
            "--data",
            "tiny.npz",
            "--model",
            "gcn-vin",
            "--out",
            "g",
            "--recompute-edges",
        ],
        f.path(),
        &["recompute-edges", "mp-vin"],
    );
    assert!(!f.file("g").exists(), "a refused run writes nothing");
}
