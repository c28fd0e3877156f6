//! The visual tasks' commands without Python: layouts generated, views (written here the way
//! the renderer writes them) checked, summarised and drawn, bad input refused in one line.

mod common;

use common::{Fixture, fails, ok};
use e2plan_worlds::Dataset;
use e2plan_worlds::views::{ViewsMeta, write};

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
    let data = Dataset::read(&f.file(layout)).unwrap();
    let id = data.meta.layout.as_ref().unwrap().layout_id.clone();
    write(
        &f.file(out),
        &data,
        &ViewsMeta::new(&id, 8, 8, "synthetic"),
        |_, g, n| (0..n * 4 * 8 * 8 * 3).map(|b| (b + g) as u8).collect(),
    )
    .unwrap();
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

#[test]
fn semantic_layouts_are_generated_rendered_from_views_only_and_refused_for_goal_training() {
    let f = Fixture::new();
    ok(
        &[
            "generate",
            "miniworld-semantic",
            "--size",
            "11",
            "--nodes",
            "40",
            "--graphs-per-maze",
            "2",
            "--train",
            "2",
            "--val",
            "1",
            "--test",
            "1",
            "--level",
            "b",
            "--out",
            "s.npz",
        ],
        f.path(),
    );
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
