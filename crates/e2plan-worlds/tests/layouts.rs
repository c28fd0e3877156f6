//! The visual tasks' layouts: generated, written and read back, with their invariants.

use e2plan_worlds::{
    Dataset, GridWorldConfig, LayoutKind, MiniworldGraphConfig, SplitName, SplitSizes, ViewData,
    ViewKind, Views, generate, views::ViewsMeta,
};

fn sizes() -> SplitSizes {
    SplitSizes {
        train: 6,
        val: 2,
        test: 3,
    }
}

fn graph_layout(seed: u64) -> Dataset {
    let config = MiniworldGraphConfig {
        maze_size: 11,
        nodes: 96,
        ..Default::default()
    };
    generate::miniworld_graph(&config, sizes(), seed, &|_| {}).unwrap()
}

#[test]
fn graph_layouts_round_trip_with_their_mazes_and_the_same_seed_gives_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.npz"), dir.path().join("b.npz"));
    let d = graph_layout(3);
    d.write(&a).unwrap();
    graph_layout(3).write(&b).unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let back = Dataset::read(&a).unwrap();
    assert_eq!(back, d);
    assert_eq!(back.fingerprint(), d.fingerprint());
    let layout = back.meta.layout.as_ref().unwrap();
    assert_eq!(layout.kind, LayoutKind::MiniworldGraph);
    assert_eq!(layout.layout_id.len(), 16);
    assert_ne!(
        layout.layout_id,
        graph_layout(4).meta.layout.unwrap().layout_id
    );
    for split in SplitName::ALL {
        for (g, s) in back.split(split).iter().enumerate() {
            let walls = back.walls_of(split, g).unwrap();
            assert_eq!(walls.len(), 121);
            for (i, p) in s.graph().positions().iter().enumerate() {
                let cell = p[0].floor() as usize * 11 + p[1].floor() as usize;
                assert_eq!(walls[cell], s.graph().is_obstacle(i));
            }
        }
    }
}

#[test]
fn a_maze_that_contradicts_the_obstacles_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.npz");
    let mut d = graph_layout(5);
    // Flip the cell of the first node of the first test graph.
    let p = d.test[0].graph().positions()[0];
    let cell = p[0].floor() as usize * 11 + p[1].floor() as usize;
    d.walls[2][0][cell] = !d.walls[2][0][cell];
    d.write(&path).unwrap();
    let e = Dataset::read(&path).unwrap_err().to_string();
    assert!(
        e.contains("test/maze") && e.contains("node 0") && e.contains("wall"),
        "{e}"
    );
}

#[test]
fn grid_layouts_are_grid_world_with_an_identifier() {
    let config = GridWorldConfig { size: 9 };
    let d = generate::miniworld_grid(&config, sizes(), 1, &|_| {}).unwrap();
    let plain = generate::grid_world(&config, sizes(), 1, &|_| {}).unwrap();
    assert_eq!(d.train, plain.train);
    assert_eq!(
        d.meta.layout.as_ref().unwrap().kind,
        LayoutKind::MiniworldGrid
    );
    assert!(plain.meta.layout.is_none());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("g.npz");
    d.write(&path).unwrap();
    assert_eq!(Dataset::read(&path).unwrap(), d);
}

/// A views file for `data` whose pixel values are `(node row + view) mod 256`, so blocks can
/// be told apart.
fn write_views(data: &Dataset, path: &std::path::Path, layout_id: Option<&str>) {
    let id = layout_id.map_or_else(
        || data.meta.layout.as_ref().unwrap().layout_id.clone(),
        str::to_owned,
    );
    let mut meta = ViewsMeta::new(&id, 2, 3, "hand-made");
    // The writer refuses another layout's id; write it under the right one and edit after.
    meta.layout_id = data.meta.layout.as_ref().unwrap().layout_id.clone();
    e2plan_worlds::views::write(path, data, &meta, |_, _, rendered| {
        (0..rendered * 4 * 18)
            .map(|b| ((b / 18 / 4) + (b / 18) % 4) as u8)
            .collect()
    })
    .unwrap();
    if id != meta.layout_id {
        meta.layout_id = id;
        let json = serde_json::to_vec(&meta).unwrap();
        replace_member(path, "metadata", |_| {
            json.iter().map(|&b| b as i32).collect()
        });
    }
}

/// Rewrites the archive with member `name` — an i32 index, or the u8 `metadata` (edited as
/// i32 bytes) — replaced by `edit` of it.
fn replace_member(path: &std::path::Path, name: &str, edit: impl Fn(Vec<i32>) -> Vec<i32>) {
    use e2plan_worlds::npz::{NpzReader, NpzWriter};
    let mut r = NpzReader::open(path).unwrap();
    let copy = path.with_extension("copy.npz");
    e2plan_worlds::atomic::write_atomically(&copy, |w| {
        let mut npz = NpzWriter::new(w);
        for n in r.names() {
            let dims = vec![None; r.info(&n).unwrap().shape.len()];
            if n.ends_with("view_index") {
                let (a, shape) = r.read::<i32>(&n, &dims).unwrap();
                let a = if n == name { edit(a) } else { a };
                let shape: Vec<usize> = shape.iter().map(|&x| x as usize).collect();
                npz.add(&n, &shape, &a)?;
            } else {
                let (mut a, shape) = r.read::<u8>(&n, &dims).unwrap();
                let mut shape: Vec<usize> = shape.iter().map(|&x| x as usize).collect();
                if n == name {
                    a = edit(a.iter().map(|&b| i32::from(b)).collect())
                        .iter()
                        .map(|&b| b as u8)
                        .collect();
                    shape = vec![a.len()];
                }
                npz.add(&n, &shape, &a)?;
            }
        }
        npz.finish().map(|_| ())
    })
    .unwrap();
    std::fs::rename(copy, path).unwrap();
}

#[test]
fn views_files_are_checked_against_their_layout() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.npz");
    let data = graph_layout(2);
    write_views(&data, &path, None);
    let mut views = Views::open(&path, &data).unwrap();
    assert_eq!(views.views_per_node(), 4);
    let s = &data.test[1];
    let free: Vec<usize> = (0..s.graph().num_nodes())
        .filter(|&i| !s.graph().is_obstacle(i))
        .collect();
    assert_eq!(views.row(SplitName::Test, 1, free[2]), Some(2));
    let obstacle = (0..s.graph().num_nodes()).find(|&i| s.graph().is_obstacle(i));
    if let Some(o) = obstacle {
        assert_eq!(views.row(SplitName::Test, 1, o), None);
    }
    let ViewData::Bytes(block) = views.block(SplitName::Test, 1).unwrap() else {
        panic!("a file of images")
    };
    assert_eq!(block.len(), free.len() * 4 * 18);
    assert_eq!(block[(2 * 4 + 3) * 18], 5, "node row 2, view 3");

    // Another layout's views.
    write_views(&data, &path, Some("0123456789abcdef"));
    let e = Views::open(&path, &data).err().unwrap().to_string();
    assert!(
        e.contains("layout_id") && e.contains("0123456789abcdef"),
        "{e}"
    );
    // A wall node given views.
    write_views(&data, &path, None);
    replace_member(&path, "val/view_index", |mut index| {
        let first_wall = index.iter().position(|&r| r == -1).unwrap();
        index[first_wall] = 0;
        index
    });
    let e = Views::open(&path, &data).err().unwrap().to_string();
    assert!(e.contains("val/view_index") && e.contains("a wall"), "{e}");
    // A dataset that is not a layout.
    let plain = generate::grid_world(&GridWorldConfig { size: 9 }, sizes(), 1, &|_| {}).unwrap();
    let e = Views::open(&path, &plain).err().unwrap().to_string();
    assert!(e.contains("not one"), "{e}");
    // The writer refuses blocks of the wrong size.
    let meta = ViewsMeta::new(&data.meta.layout.as_ref().unwrap().layout_id, 2, 3, "x");
    let e = e2plan_worlds::views::write(&path, &data, &meta, |_, _, _| vec![0; 5])
        .unwrap_err()
        .to_string();
    assert!(e.contains("block") && e.contains('5'), "{e}");
}

#[test]
fn precomputed_features_are_read_attached_and_turned_like_images() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("f.npz");
    let mut data = graph_layout(3);
    let id = data.meta.layout.as_ref().unwrap().layout_id.clone();
    // Feature j of view k of the node in row r: 100 r + 10 k + j.
    let meta = ViewsMeta::of_features(&id, 4, 5, "hand-made");
    e2plan_worlds::views::write_features(&path, &data, &meta, |_, _, rendered| {
        (0..rendered * 4 * 5)
            .map(|i| (100 * (i / 20) + 10 * ((i / 5) % 4) + i % 5) as f32)
            .collect()
    })
    .unwrap();
    let mut views = Views::open(&path, &data).unwrap();
    assert_eq!(views.kind(), ViewKind::Features { width: 5 });
    assert_eq!(views.meta().view_order, ["0°", "90°", "180°", "270°"]);
    views.attach(&mut data).unwrap();
    let v = data.train[1].views().unwrap();
    assert_eq!(v.kind(), ViewKind::Features { width: 5 });
    assert_eq!(v.node(0), None, "features are not images");
    let ViewData::Values(values) = v.data() else {
        panic!("features")
    };
    assert_eq!(values.len(), v.rendered() * 20);
    assert_eq!(values[20 + 2 * 5 + 3], 123.0, "row 1, view 2, value 3");
    // One camera step moves view k's vector to view k + 1, as it moves images.
    let ViewData::Values(turned) = v.shifted(1).data().clone() else {
        panic!("features")
    };
    assert_eq!(turned[20 + 3 * 5 + 3], 123.0);
    assert_eq!(turned[20 + 3], 133.0, "view 3 comes round to view 0");

    // The writer and the reader keep images and features apart.
    let images = ViewsMeta::new(&id, 2, 3, "x");
    let e = e2plan_worlds::views::write_features(&path, &data, &images, |_, _, _| vec![])
        .unwrap_err()
        .to_string();
    assert!(e.contains("features") && e.contains("images of 2×3"), "{e}");
    let mut both = ViewsMeta::of_features(&id, 4, 5, "x");
    both.image = images.image.clone();
    let e = e2plan_worlds::views::write_features(&path, &data, &both, |_, _, _| vec![])
        .unwrap_err()
        .to_string();
    assert!(e.contains("found both"), "{e}");
    // A file whose metadata says features but holds images.
    write_views(&data, &path, None);
    let json = serde_json::to_vec(&meta).unwrap();
    replace_member(&path, "metadata", |_| {
        json.iter().map(|&b| b as i32).collect()
    });
    let e = Views::open(&path, &data).err().unwrap().to_string();
    assert!(
        e.contains("train/features/000000") && e.contains("no such array"),
        "{e}"
    );
}

#[test]
fn grid_layout_views_are_indexed_by_row_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.npz");
    let data = generate::miniworld_grid(&GridWorldConfig { size: 9 }, sizes(), 1, &|_| {}).unwrap();
    write_views(&data, &path, None);
    let views = Views::open(&path, &data).unwrap();
    let g = data.train[0].graph();
    let free = (0..81).filter(|&i| !g.is_obstacle(i)).count();
    assert_eq!(
        views.row(SplitName::Train, 0, 80),
        None,
        "the border is wall"
    );
    assert_eq!(
        (0..81)
            .filter_map(|i| views.row(SplitName::Train, 0, i))
            .max(),
        Some(free - 1)
    );
    // Rows out of node order.
    replace_member(&path, "train/view_index", |mut index| {
        let first_free = index.iter().position(|&r| r == 0).unwrap();
        index[first_free] = 99;
        index
    });
    let e = Views::open(&path, &data).err().unwrap().to_string();
    assert!(
        e.contains("train/view_index") && e.contains("found 99"),
        "{e}"
    );
}

#[test]
fn semantic_layouts_split_by_maze_and_round_trip_with_their_objects() {
    use e2plan_worlds::{MiniworldSemanticConfig, SemanticLevel};
    let config = MiniworldSemanticConfig {
        maze_size: 11,
        nodes: 48,
        graphs_per_maze: 3,
        level: SemanticLevel::B,
        ..Default::default()
    };
    let mazes = SplitSizes {
        train: 2,
        val: 1,
        test: 1,
    };
    let d = generate::miniworld_semantic(&config, mazes, 8, &|_| {}).unwrap();
    assert_eq!((d.train.len(), d.val.len(), d.test.len()), (6, 3, 3));
    assert_eq!(
        d.meta.layout.as_ref().unwrap().kind,
        LayoutKind::MiniworldSemantic
    );
    // Graphs of one maze share its walls and objects; the two training mazes differ.
    let (a, b) = (
        d.scene_of(SplitName::Train, 0).unwrap(),
        d.scene_of(SplitName::Train, 2).unwrap(),
    );
    assert_eq!(a.scene, 0);
    assert_eq!(a.objects, b.objects);
    assert_eq!(
        d.walls_of(SplitName::Train, 0),
        d.walls_of(SplitName::Train, 2)
    );
    assert_ne!(
        d.walls_of(SplitName::Train, 0),
        d.walls_of(SplitName::Train, 3)
    );
    assert_eq!(d.scene_of(SplitName::Train, 3).unwrap().scene, 1);
    for s in &d.train {
        assert!((0..s.graph().num_nodes()).all(|i| !s.graph().is_obstacle(i)));
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.npz");
    d.write(&path).unwrap();
    let back = Dataset::read(&path).unwrap();
    assert_eq!(back, d);
    let again = dir.path().join("t.npz");
    generate::miniworld_semantic(&config, mazes, 8, &|_| {})
        .unwrap()
        .write(&again)
        .unwrap();
    assert_eq!(
        std::fs::read(&path).unwrap(),
        std::fs::read(&again).unwrap()
    );
    // Level b: attached views name each graph's target, the index of its scene's target
    // category among the pillars; turning the views keeps it.
    let mut data = back;
    let views_path = dir.path().join("sv.npz");
    write_views(&data, &views_path, None);
    Views::open(&views_path, &data)
        .unwrap()
        .attach(&mut data)
        .unwrap();
    let mut seen = std::collections::BTreeSet::new();
    for split in SplitName::ALL {
        for (g, s) in data.split(split).iter().enumerate() {
            let target = s.views().unwrap().target().expect("level b names a target");
            let category = data.scene_of(split, g).unwrap().target;
            assert_eq!(e2plan_worlds::semantic::PILLARS[target.index], category);
            assert_eq!(target.of, 3);
            assert_eq!(s.views().unwrap().shifted(1).target(), Some(target));
            seen.insert(target.index);
        }
    }
    assert!(seen.len() > 1, "targets vary by graph: {seen:?}");
}

#[test]
fn attached_views_follow_their_nodes_and_turn_by_camera_steps() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.npz");
    let mut data = graph_layout(4);
    write_views(&data, &path, None);
    let mut views = Views::open(&path, &data).unwrap();
    views.attach(&mut data).unwrap();
    let s = &data.val[0];
    let v = s.views().expect("attached");
    assert_eq!(
        (v.cameras(), v.kind()),
        (
            4,
            ViewKind::Images {
                height: 2,
                width: 3
            }
        )
    );
    assert_eq!(v.target(), None, "only semantic level b names a target");
    let free: Vec<usize> = (0..s.graph().num_nodes())
        .filter(|&i| !s.graph().is_obstacle(i))
        .collect();
    assert_eq!(v.rendered(), free.len());
    // Pixel bytes of the writer are (node row + view) mod 256: view k of the 3rd free node.
    let node = v.node(free[2]).unwrap();
    assert_eq!(node.len(), 4 * 18);
    for k in 0..4 {
        assert!(
            node[k * 18..(k + 1) * 18]
                .iter()
                .all(|&b| b as usize == 2 + k)
        );
    }
    let obstacle = (0..s.graph().num_nodes()).find(|&i| s.graph().is_obstacle(i));
    assert!(obstacle.is_some_and(|i| v.node(i).is_none()));
    // One camera step: what view k saw, view k + 1 sees.
    let turned = v.shifted(1);
    let node = turned.node(free[2]).unwrap();
    for k in 0..4 {
        assert!(
            node[k * 18..(k + 1) * 18]
                .iter()
                .all(|&b| b as usize == 2 + (k + 3) % 4)
        );
    }
    assert_eq!(v.shifted(4), *v);
}

#[test]
fn views_that_do_not_fit_their_sample_are_refused() {
    use e2plan_worlds::NodeViews;
    use std::sync::Arc;
    assert!(NodeViews::new(4, 2, 3, vec![Some(0), None, Some(2)], vec![0; 2 * 72]).is_err());
    assert!(NodeViews::new(4, 2, 3, vec![Some(0), None, Some(1)], vec![0; 72]).is_err());
    let data = graph_layout(5);
    let s = data.test[0].clone();
    let n = s.graph().num_nodes();
    // Images for every node, walls included: refused.
    let rows: Vec<Option<u32>> = (0..n as u32).map(Some).collect();
    let all = NodeViews::new(1, 2, 3, rows, vec![0; n * 18]).unwrap();
    let e = s.clone().with_views(Arc::new(all)).unwrap_err().to_string();
    assert!(e.contains("free nodes"), "{e}");
    let short = NodeViews::new(1, 2, 3, vec![None; n - 1], Vec::new()).unwrap();
    let e = s.with_views(Arc::new(short)).unwrap_err().to_string();
    assert!(e.contains(&format!("{n} nodes")), "{e}");
}
