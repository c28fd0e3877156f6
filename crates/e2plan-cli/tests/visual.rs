//! The visual tasks' commands without Python: layouts generated, views (written here the way
//! the renderer writes them) checked, summarised and drawn, bad input refused in one line.

mod common;

use common::{Fixture, fails, ok};
use e2plan_worlds::Dataset;
use e2plan_worlds::views::{ViewsMeta, write, write_features};

fn layout(f: &Fixture, world: &str, out: &str) {
    let mut args = vec![
        "generate", world, "--size", "11", "--train", "3", "--val", "1",
    ];
    args.extend(["--test", "2", "--seed", "4", "--out", out]);
    if world == "miniworld-graph" {
        args.extend(["--nodes", "80"]);
    }
    ok(&args, f.path());
}

fn views(f: &Fixture, layout: &str, out: &str) {
    views_of_side(f, layout, out, 8);
}

/// Synthetic views of `side × side` pixels: bytes that differ by graph, node and camera.
fn views_of_side(f: &Fixture, layout: &str, out: &str, side: usize) {
    let data = Dataset::read(&f.file(layout)).unwrap();
    let id = data.meta.layout.as_ref().unwrap().layout_id.clone();
    let per = side * side * 3;
    write(
        &f.file(out),
        &data,
        &ViewsMeta::new(&id, side, side, "synthetic"),
        |_, g, n| {
            (0..n * 4 * per)
                .map(|b| ((b / per) * 29 + g * 7 + (b % per) / 97) as u8)
                .collect()
        },
    )
    .unwrap();
}

/// `check-equivariance --strict` passes for a fresh Sym-MP-VIN C4 with the lift, built for
/// the layout `data` and its views file `views`.
fn fresh_lift_is_equivariant(f: &Fixture, data: &str, views: &str) {
    ok(
        &[
            "check-equivariance",
            "--data",
            data,
            "--views",
            views,
            "--model",
            "sym-mp-vin",
            "--group",
            "c4",
            "--k",
            "3",
            "--mode",
            "eval",
            "--strict",
        ],
        f.path(),
    );
}

#[test]
fn layouts_are_generated_inspected_with_their_views_and_drawn() {
    let f = Fixture::new();
    layout(&f, "miniworld-graph", "lg.npz");
    layout(&f, "miniworld-grid", "lm.npz");
    views(&f, "lg.npz", "gv.npz");
    views(&f, "lm.npz", "mv.npz");
    let v: serde_json::Value = serde_json::from_str(&ok(
        &["inspect", "lg.npz", "--views", "gv.npz", "--json"],
        f.path(),
    ))
    .unwrap();
    assert_eq!(v["metadata"]["layout"]["kind"], "miniworld-graph");
    assert_eq!(v["metadata"]["generator"]["kind"], "miniworld-graph");
    assert_eq!(
        v["views"]["view_order"],
        serde_json::json!(["N", "W", "S", "E"])
    );
    assert!(v["views"]["rendered"][0].as_u64().unwrap() > 0);
    let text = ok(&["inspect", "lm.npz", "--views", "mv.npz"], f.path());
    assert!(
        text.contains("miniworld-grid") && text.contains("(matches the dataset)"),
        "{text}"
    );

    let data = Dataset::read(&f.file("lg.npz")).unwrap();
    let g = data.test[1].graph();
    let free = (0..g.num_nodes())
        .find(|&i| !g.is_obstacle(i))
        .unwrap()
        .to_string();
    let wall = (0..g.num_nodes())
        .find(|&i| g.is_obstacle(i))
        .unwrap()
        .to_string();
    let args = |node: &str, out: &str| {
        [
            "render", "lg.npz", "--views", "gv.npz", "--index", "1", "--node", node, "--out", out,
        ]
        .map(String::from)
    };
    let free_args = args(&free, "node.png");
    ok(
        &free_args.iter().map(String::as_str).collect::<Vec<_>>(),
        f.path(),
    );
    let png = std::fs::read(f.file("node.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let wall_args = args(&wall, "wall.png");
    fails(
        &wall_args.iter().map(String::as_str).collect::<Vec<_>>(),
        f.path(),
        &["--node", "a wall"],
    );
    assert!(!f.file("wall.png").exists());
    ok(
        &[
            "render", "lm.npz", "--views", "mv.npz", "--node", "12", "--out", "cell.png",
        ],
        f.path(),
    );

    // Views of another layout, and a dataset that is not a layout (the fixture's grid world).
    fails(
        &["inspect", "lm.npz", "--views", "gv.npz"],
        f.path(),
        &["gv.npz", "layout_id", "another layout"],
    );
    fails(
        &["inspect", "m.npz", "--views", "mv.npz"],
        f.path(),
        &["mv.npz", "layout"],
    );
    fails(
        &[
            "generate",
            "miniworld-graph",
            "--min-goal-component",
            "2",
            "--out",
            "x.npz",
        ],
        f.path(),
        &["--min-goal-component", "2"],
    );
}

/// A small semantic layout `s.npz` (11×11 mazes, 40 nodes, 2 graphs per maze; `train`
/// mazes, 1 for validation and 1 for test) with `extra` flags.
fn semantic_layout(f: &Fixture, train: &str, extra: &[&str]) {
    let mut args = vec![
        "generate",
        "miniworld-semantic",
        "--size",
        "11",
        "--nodes",
        "40",
        "--graphs-per-maze",
        "2",
        "--train",
        train,
        "--val",
        "1",
        "--test",
        "1",
        "--out",
        "s.npz",
    ];
    args.extend(extra);
    ok(&args, f.path());
}

#[test]
fn semantic_layouts_are_generated_refused_without_their_views_and_level_b_trains() {
    let f = Fixture::new();
    semantic_layout(&f, "2", &["--level", "b"]);
    let v: serde_json::Value =
        serde_json::from_str(&ok(&["inspect", "s.npz", "--json"], f.path())).unwrap();
    assert_eq!(v["metadata"]["layout"]["kind"], "miniworld-semantic");
    assert_eq!(v["metadata"]["generator"]["level"], "b");
    assert_eq!(v["splits"][0]["graphs"], 4, "2 mazes × 2 graphs");
    assert_eq!(v["splits"][0]["obstacles_per_graph"], 0.0);
    assert!(
        v["arrays"]
            .as_array()
            .unwrap()
            .iter()
            .any(|a| a["name"] == "train/object_positions")
    );
    fails(
        &[
            "train", "--model", "mp-vin", "--data", "s.npz", "--out", "run",
        ],
        f.path(),
        &["s.npz", "miniworld-semantic", "images"],
    );
    assert!(!f.file("run").exists());
    // Level b trains from its views with the target category beside them, through the plain
    // mapper and the lift.
    views_of_side(&f, "s.npz", "sv.npz", 32);
    for (model, extra, out) in [
        ("mp-vin", [].as_slice(), "b-plain"),
        ("sym-mp-vin", ["--group", "c4"].as_slice(), "b-lift"),
    ] {
        let mut args = vec![
            "train", "--model", model, "--data", "s.npz", "--views", "sv.npz", "--epochs", "1",
            "--k", "3", "--out", out,
        ];
        args.extend(extra);
        ok(&args, f.path());
        let config: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(f.file(&format!("{out}/config.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(config["planner"]["targets"], 3, "{out}");
        assert!(ok(&["eval", "--run", out, "--data", "s.npz"], f.path()).contains("success_rate"));
    }
    // The one-hot is invariant, so the lift keeps Sym-MP-VIN equivariant from the images:
    // trained, and with fresh weights built for the level-b data.
    ok(
        &["check-equivariance", "--run", "b-lift", "--strict"],
        f.path(),
    );
    fresh_lift_is_equivariant(&f, "s.npz", "sv.npz");
    fails(
        &[
            "generate",
            "miniworld-semantic",
            "--level",
            "c",
            "--out",
            "x.npz",
        ],
        f.path(),
        &["--level", "found c"],
    );
    fails(
        &[
            "generate",
            "miniworld-semantic",
            "--distractors",
            "9",
            "--out",
            "x.npz",
        ],
        f.path(),
        &["--distractors", "9"],
    );
}

#[test]
fn planners_train_and_are_scored_from_views_with_their_map() {
    let f = Fixture::new();
    layout(&f, "miniworld-graph", "lg.npz");
    layout(&f, "miniworld-grid", "lm.npz");
    views_of_side(&f, "lg.npz", "gv.npz", 32);
    views_of_side(&f, "lm.npz", "mv.npz", 32);
    let train = |data: &str, views: &str, model: &str, extra: &[&str], out: &str| {
        let mut args = vec![
            "train", "--data", data, "--views", views, "--model", model, "--epochs", "1", "--k",
            "3", "--out", out,
        ];
        args.extend(extra);
        ok(&args, f.path())
    };
    train("lg.npz", "gv.npz", "mp-vin", &[], "plain");
    train("lg.npz", "gv.npz", "sym-mp-vin", &["--group", "d4"], "lift");
    train("lm.npz", "mv.npz", "vin", &[], "vin");
    // VIN on a graph layout: the graph discretised onto its maze's 11×11 cells, each cell
    // the mean of its rendered nodes' features; the map is scored on the cells.
    train("lg.npz", "gv.npz", "vin", &[], "graph-vin");
    let test: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("graph-vin/test.json")).unwrap())
            .unwrap();
    assert_eq!(test["map"]["nodes"], 2 * 11 * 11, "{test}");
    assert!(test["test"]["success_rate"].as_f64().is_some(), "{test}");
    fails(
        &["check-equivariance", "--run", "graph-vin"],
        f.path(),
        &["--run graph-vin", "found vin (a grid planner"],
    );
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("lift/config.json")).unwrap())
            .unwrap();
    assert_eq!(config["planner"]["model"], "visual");
    assert_eq!(config["planner"]["mapper"], "lift");
    assert_eq!(config["planner"]["planner"]["model"], "sym-mp-vin");
    let test: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("vin/test.json")).unwrap()).unwrap();
    assert!(test["map"]["accuracy"].as_f64().is_some(), "{test}");
    // Eval finds each run's own views; the map's scores stand beside the success.
    let v: serde_json::Value = serde_json::from_str(&ok(
        &[
            "eval", "--run", "plain", "--run", "lift", "--data", "lg.npz", "--json",
        ],
        f.path(),
    ))
    .unwrap();
    assert_eq!(v["maps"].as_array().unwrap().len(), 2);
    assert!(v["summary"]["map_f1"]["mean"].as_f64().is_some());
    // Resuming reads the run's own views.
    ok(&["train", "--resume", "plain", "--epochs", "2"], f.path());
    assert_eq!(
        std::fs::read_to_string(f.file("plain/metrics.csv"))
            .unwrap()
            .lines()
            .count(),
        3
    );

    // Refusals, each before a run directory is made.
    views(&f, "lg.npz", "small.npz");
    fails(
        &[
            "train",
            "--data",
            "lg.npz",
            "--views",
            "small.npz",
            "--out",
            "r1",
        ],
        f.path(),
        &["32×32", "8×8"],
    );
    fails(
        &[
            "train", "--data", "lg.npz", "--views", "gv.npz", "--mapper", "lift", "--out", "r2",
        ],
        f.path(),
        &["mapper", "lift for mp-vin"],
    );
    fails(
        &[
            "train", "--data", "lm.npz", "--views", "gv.npz", "--out", "r4",
        ],
        f.path(),
        &["gv.npz", "layout_id"],
    );
    for r in ["r1", "r2", "r4"] {
        assert!(!f.file(r).exists(), "{r} was created");
    }
    fails(
        &[
            "eval", "--run", "plain", "--data", "lg.npz", "--views", "mv.npz",
        ],
        f.path(),
        &["mv.npz", "layout_id"],
    );
}

#[test]
fn precomputed_features_train_without_the_encoder_and_keep_the_lift_equivariant() {
    let f = Fixture::new();
    layout(&f, "miniworld-graph", "lg.npz");
    let data = Dataset::read(&f.file("lg.npz")).unwrap();
    let id = data.meta.layout.as_ref().unwrap().layout_id.clone();
    // Another simulator's encoder, say: 6 values per view, different by graph, node and view.
    write_features(
        &f.file("gf.npz"),
        &data,
        &ViewsMeta::of_features(&id, 4, 6, "synthetic"),
        |_, g, n| {
            (0..n * 4 * 6)
                .map(|i| ((i * 7 + g * 3) % 11) as f32 / 11.0 - 0.5)
                .collect()
        },
    )
    .unwrap();
    let v: serde_json::Value = serde_json::from_str(&ok(
        &["inspect", "lg.npz", "--views", "gf.npz", "--json"],
        f.path(),
    ))
    .unwrap();
    assert_eq!(v["views"]["features"], 6, "{v}");
    assert!(v["views"].get("image").is_none(), "{v}");
    let text = ok(&["inspect", "lg.npz", "--views", "gf.npz"], f.path());
    assert!(text.contains("precomputed features, 6 f32 each"), "{text}");
    let train = |model: &str, extra: &[&str], out: &str| {
        let mut args = vec![
            "train", "--data", "lg.npz", "--views", "gf.npz", "--model", model, "--epochs", "1",
            "--k", "3", "--out", out,
        ];
        args.extend(extra);
        ok(&args, f.path())
    };
    train("mp-vin", &[], "plain");
    train("sym-mp-vin", &["--group", "d4"], "lift");
    for run in ["plain", "lift"] {
        let config: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(f.file(&format!("{run}/config.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(config["planner"]["features"], 6, "{run}");
        let test: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(f.file(&format!("{run}/test.json"))).unwrap(),
        )
        .unwrap();
        assert!(test["map"]["f1"].as_f64().is_some(), "{test}");
    }
    assert!(ok(&["eval", "--run", "plain", "--data", "lg.npz"], f.path()).contains("map_f1"));
    // A turn of the robot moves each feature vector to the next camera, as it moves images:
    // a trained run, and fresh weights built for the views file's features.
    ok(
        &["check-equivariance", "--run", "lift", "--strict"],
        f.path(),
    );
    fresh_lift_is_equivariant(&f, "lg.npz", "gf.npz");
    // Images for a planner of features, and the reverse, are refused in one line.
    views_of_side(&f, "lg.npz", "gv.npz", 32);
    fails(
        &[
            "eval", "--run", "plain", "--data", "lg.npz", "--views", "gv.npz",
        ],
        f.path(),
        &["feature vectors of 6 values", "images of 32×32 pixels"],
    );
    fails(
        &[
            "check-equivariance",
            "--run",
            "lift",
            "--views",
            "gv.npz",
            "--data",
            "lg.npz",
        ],
        f.path(),
        &["feature vectors of 6 values", "images of 32×32 pixels"],
    );
    fails(
        &[
            "render", "lg.npz", "--views", "gf.npz", "--index", "0", "--node", "0", "--out",
            "n.png",
        ],
        f.path(),
        &["gf.npz", "feature vectors of 6 values", "no picture"],
    );
    assert!(!f.file("n.png").exists());
}

#[test]
fn the_semantic_task_trains_from_its_views_with_its_success_radius() {
    let f = Fixture::new();
    semantic_layout(&f, "1", &[]);
    views_of_side(&f, "s.npz", "sv.npz", 32);
    ok(
        &[
            "train",
            "--data",
            "s.npz",
            "--views",
            "sv.npz",
            "--model",
            "sym-mp-vin",
            "--group",
            "c4",
            "--epochs",
            "1",
            "--k",
            "3",
            "--out",
            "run",
        ],
        f.path(),
    );
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("run/config.json")).unwrap()).unwrap();
    assert_eq!(
        config["planner"]["task"],
        serde_json::json!({"kind": "goal", "success_radius": 1.0})
    );
    let test: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.file("run/test.json")).unwrap()).unwrap();
    assert!(
        test.get("map").is_none(),
        "no map in the semantic task: {test}"
    );
    let text = ok(&["eval", "--run", "run", "--data", "s.npz"], f.path());
    assert!(
        text.contains("success_rate") && !text.contains("map_"),
        "{text}"
    );
}

/// `e2plan repro` on a visual experiment: a method from views and its known-map control,
/// scored with the walls blocking and ignored, the map beside; the layout's views are those
/// the test writes where the harness renders them (the renderer itself runs in `.ci/run`).
#[test]
fn the_harness_trains_and_scores_visual_experiments() {
    let f = Fixture::new();
    f.write(
        "tiny-visual.toml",
        r#"
name = "tiny-visual"
title = "Tiny visual"
section = "§V-C"

[datasets.m]
world = "miniworld-grid"
size = 11
seed = 4

[budgets.smoke]
seeds = 1
preset = "cpu"
epochs = 1
train = 3
val = 1
test = 2
[budgets.cpu]
seeds = 1
preset = "cpu"
epochs = 1
train = 3
val = 1
test = 2
[budgets.paper]
seeds = 1
preset = "paper"
epochs = 1
train = 3
val = 1
test = 2

[[methods]]
name = "VIN"
model = "vin"
views = true

[[methods]]
name = "VIN, known map"
model = "vin"

[[columns]]
name = "Miniworld grid 11×11"
train = "m"
walls_ignored = true
"#,
    );
    let stem = "miniworld-grid-11-seed4-3-1-2";
    std::fs::create_dir_all(f.file("o/data")).unwrap();
    layout(&f, "miniworld-grid", &format!("o/data/{stem}.npz"));
    views_of_side(
        &f,
        &format!("o/data/{stem}.npz"),
        &format!("o/data/{stem}-views.npz"),
        32,
    );
    let repro = [
        "repro",
        "tiny-visual.toml",
        "--budget",
        "smoke",
        "--out",
        "o",
    ];
    ok(&repro, f.path());
    let md = std::fs::read_to_string(f.file("o/results.md")).unwrap();
    assert!(
        md.contains("| success, walls ignored % | map accuracy, rendered nodes % | map F1 % |"),
        "{md}"
    );
    let row = |name: &str| {
        md.lines()
            .find(|l| l.starts_with(&format!("| {name} |")))
            .unwrap_or_else(|| panic!("no row {name} in {md}"))
            .split('|')
            .map(|c| c.trim().to_owned())
            .collect::<Vec<_>>()
    };
    let (visual, known) = (row("VIN"), row("VIN, known map"));
    for cell in &visual[2..9] {
        assert!(cell.parse::<f64>().is_ok(), "a number expected: {visual:?}");
    }
    assert_eq!(&known[7..9], ["–", "–"], "no map without views: {known:?}");
    assert!(known[6].parse::<f64>().is_ok(), "{known:?}");
    let run = f.file(&format!("o/runs/{stem}/vin-views-grid-cpu-e1-s0"));
    let ignored: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join(format!("eval-{stem}-walls-ignore.json"))).unwrap(),
    )
    .unwrap();
    assert_eq!(ignored["rollout_walls"], "ignore");
    assert!(ignored["map"]["rendered_accuracy"].is_number());
    // The README's visual summary: its own named block, walls blocking and ignored side by
    // side; the unnamed block is left alone.
    std::fs::write(
        f.file("R.md"),
        "<!-- e2plan repro summary: begin -->\nkept\n<!-- e2plan repro summary: end -->\n\
         <!-- e2plan repro summary visual: begin -->\nold\n<!-- e2plan repro summary visual: end -->\n",
    )
    .unwrap();
    let mut summary = repro.to_vec();
    summary.extend([
        "--report-only",
        "--summary",
        "R.md",
        "--summary-block",
        "visual",
    ]);
    ok(&summary, f.path());
    let readme = std::fs::read_to_string(f.file("R.md")).unwrap();
    assert!(readme.contains("begin -->\nkept\n"), "{readme}");
    assert!(
        readme.contains("| method | Miniworld grid 11×11 | Miniworld grid 11×11, walls ignored |"),
        "{readme}"
    );
    let line = readme
        .lines()
        .find(|l| l.starts_with("| VIN |"))
        .expect("a VIN row");
    let cells: Vec<&str> = line.split('|').map(str::trim).collect();
    assert!(
        cells[2].parse::<f64>().is_ok() && cells[3].parse::<f64>().is_ok(),
        "{line}"
    );
    assert!(
        readme.contains("\"Walls ignored\" is the same planners' success"),
        "{readme}"
    );
    assert!(
        readme.contains("--summary R.md --summary-block visual`"),
        "{readme}"
    );
    // Done is done: the second invocation trains and scores nothing.
    let again = ok(&repro, f.path());
    assert!(!again.contains("started"), "{again}");
    // A layout without its views and a renderer that cannot start: one line, nothing lost.
    std::fs::remove_file(f.file(&format!("o/data/{stem}-views.npz"))).unwrap();
    let mut no_python = repro.to_vec();
    no_python.extend(["--python", "/nonexistent/python3"]);
    fails(
        &no_python,
        f.path(),
        &[
            "/nonexistent/python3",
            "cannot start the renderer's Python",
            "miniworld==2.1.0",
        ],
    );
    assert!(f.file("o/results.md").exists());
}
