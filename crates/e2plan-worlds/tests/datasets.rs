//! End-to-end properties of generated, written, read and imported datasets.

use std::collections::HashSet;
use std::path::Path;

use e2plan_worlds::atomic::write_atomically;
use e2plan_worlds::gppn::{GppnActionOrder, import_gppn};
use e2plan_worlds::metric::{Budget, evaluate};
use e2plan_worlds::npz::NpzWriter;
use e2plan_worlds::{
    ActionField, Dataset, GraphWorldConfig, GridWorldConfig, ObstacleRule, Sample, SplitSizes,
    generate,
};

fn grid(seed: u64) -> Dataset {
    let sizes = SplitSizes {
        train: 60,
        val: 20,
        test: 20,
    };
    generate::grid_world(&GridWorldConfig { size: 9 }, sizes, seed, &|_| {}).unwrap()
}

fn graphs(seed: u64, nodes: usize, rule: ObstacleRule, test: usize) -> Dataset {
    let cfg = GraphWorldConfig {
        nodes,
        obstacle_rule: rule,
        ..Default::default()
    };
    generate::graph_world(
        &cfg,
        SplitSizes {
            train: 5,
            val: 5,
            test,
        },
        seed,
        &|_| {},
    )
    .unwrap()
}

fn expert_report(samples: &[Sample], discrete: bool) -> e2plan_worlds::EvalReport {
    let fields: Vec<ActionField> = samples
        .iter()
        .map(|s| {
            if discrete {
                ActionField::expert_discrete(s)
            } else {
                ActionField::expert_continuous(s)
            }
        })
        .collect();
    evaluate(samples, &fields, 0, Budget::TwiceNodes).unwrap()
}

#[test]
fn same_seed_same_bytes_other_seed_other_data() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a.npz"),
        dir.path().join("b.npz"),
        dir.path().join("c.npz"),
    );
    grid(5).write(&a).unwrap();
    grid(5).write(&b).unwrap();
    grid(6).write(&c).unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_ne!(std::fs::read(&a).unwrap(), std::fs::read(&c).unwrap());
    let (g1, g2) = (dir.path().join("g1.npz"), dir.path().join("g2.npz"));
    graphs(3, 64, ObstacleRule::Symmetric, 10)
        .write(&g1)
        .unwrap();
    graphs(3, 64, ObstacleRule::Symmetric, 10)
        .write(&g2)
        .unwrap();
    assert_eq!(std::fs::read(&g1).unwrap(), std::fs::read(&g2).unwrap());
}

#[test]
fn thread_count_does_not_change_the_data() {
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let a = one.install(|| grid(11));
    let b = grid(11);
    assert_eq!(a, b);
    let a = one.install(|| graphs(2, 50, ObstacleRule::Symmetric, 8));
    assert_eq!(a, graphs(2, 50, ObstacleRule::Symmetric, 8));
}

#[test]
fn grid_world_mazes_are_unique_and_pass_the_rejection_rule() {
    let d = grid(1);
    let mut seen = HashSet::new();
    for s in d.train.iter().chain(&d.val).chain(&d.test) {
        assert!(
            seen.insert(s.graph().obstacles().to_vec()),
            "duplicate maze layout"
        );
        let n = s.graph().num_nodes();
        let blocked = (0..n).filter(|&i| !s.is_reachable(i)).count();
        assert!(
            2 * blocked < n,
            "walls + unreachable must cover less than half"
        );
        // Values: −distance, sentinel −m² elsewhere.
        for i in 0..n {
            if !s.is_reachable(i) {
                assert_eq!(s.values()[i], -81.0);
            }
        }
    }
}

#[test]
fn expert_labels_reach_the_goal_everywhere_under_the_symmetric_rule() {
    let d = grid(2);
    for r in [expert_report(&d.test, true), expert_report(&d.test, false)] {
        assert_eq!(r.success_rate, 1.0);
        assert_eq!(r.success_rate_all_starts, 1.0);
        assert_eq!(r.action_agreement, 1.0);
        assert!((r.spl - 1.0).abs() < 1e-9);
    }
    let g = graphs(4, 128, ObstacleRule::Symmetric, 50);
    let r = expert_report(&g.test, false);
    assert_eq!(r.success_rate_all_starts, 1.0);
    assert_eq!(r.success_rate, 1.0);
    assert!((r.spl - 1.0).abs() < 1e-6);
}

#[test]
fn paper_asymmetric_rule_caps_the_expert_below_full_success() {
    let g = graphs(4, 128, ObstacleRule::PaperAsymmetric, 200);
    let r = expert_report(&g.test, false);
    // The authors' release is reported at ≈84.5 % for 128 nodes; a perfect imitator of this
    // expert fails exactly where the expert's path enters an obstacle.
    assert!(
        r.success_rate_all_starts > 0.6 && r.success_rate_all_starts < 0.97,
        "{r:?}"
    );
    assert!(r.success_rate < 1.0);
}

#[test]
fn graph_world_round_trips_through_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("g.npz");
    let d = graphs(9, 100, ObstacleRule::PaperAsymmetric, 7);
    d.write(&path).unwrap();
    let back = Dataset::read(&path).unwrap();
    assert_eq!(back, d);
    let path = dir.path().join("m.npz");
    let d = grid(9);
    d.write(&path).unwrap();
    assert_eq!(Dataset::read(&path).unwrap(), d);
}

/// Writes a dataset's grid splits in the legacy GPPN layout (float64, 1 = free, one-hot policy).
fn write_gppn(
    path: &Path,
    d: &Dataset,
    order: GppnActionOrder,
    with_values: bool,
    policy_actions: usize,
) {
    write_gppn_flipping(path, d, order, with_values, policy_actions, None);
}

/// [`write_gppn`], with every `flip_every`-th label turned around (a move away from the goal:
/// never a shortest-path move), as published files hold a few non-optimal labels.
fn write_gppn_flipping(
    path: &Path,
    d: &Dataset,
    order: GppnActionOrder,
    with_values: bool,
    policy_actions: usize,
    flip_every: Option<usize>,
) {
    let mut label = 0usize;
    let m = d.meta.grid_size.unwrap();
    let news_index = |a: usize| [0usize, 2, 3, 1][a]; // cc index → news index
    write_atomically(path, |w| {
        let mut npz = NpzWriter::new(w);
        let mut k = 0;
        for split in [&d.train, &d.val, &d.test] {
            let n = split.len();
            let mut maze = Vec::new();
            let mut goal = vec![0f64; n * m * m];
            let mut policy = vec![0f64; n * policy_actions * m * m];
            let mut values = Vec::new();
            for (s, sample) in split.iter().enumerate() {
                let g = sample.graph();
                maze.extend(g.obstacles().iter().map(|&o| if o { 0.0 } else { 1.0 }));
                goal[s * m * m + g.goal()] = 1.0;
                for c in 0..m * m {
                    if let Some(a) = sample.grid_action(c) {
                        label += 1;
                        let flip = flip_every.is_some_and(|n| label.is_multiple_of(n));
                        let a = if flip {
                            (a as usize + 2) % 4
                        } else {
                            a as usize
                        };
                        let a = match order {
                            GppnActionOrder::News => news_index(a),
                            _ => a,
                        };
                        if a < policy_actions {
                            policy[(s * policy_actions + a) * m * m + c] = 1.0;
                        }
                    }
                }
                values.extend(sample.values().iter().map(|&v| v as f64));
            }
            npz.add(&format!("arr_{k}"), &[n, m, m], &maze)?;
            npz.add(&format!("arr_{}", k + 1), &[n, 1, m, m], &goal)?;
            npz.add(
                &format!("arr_{}", k + 2),
                &[n, policy_actions, 1, m, m],
                &policy,
            )?;
            k += 3;
            if with_values {
                npz.add(&format!("arr_{k}"), &[n, m, m], &values)?;
                k += 1;
            }
        }
        npz.finish().map(|_| ())
    })
    .unwrap();
}

#[test]
fn gppn_files_import_in_both_layouts_and_orders() {
    let dir = tempfile::tempdir().unwrap();
    let d = grid(3);
    for (order, with_values, layout) in [
        (GppnActionOrder::News, false, "9-array"),
        (GppnActionOrder::FourAbsCc, true, "12-array"),
    ] {
        let path = dir.path().join(format!("{layout}.npz"));
        write_gppn(&path, &d, order, with_values, 4);
        let imp = import_gppn(&path, GppnActionOrder::Auto).unwrap();
        assert_eq!(imp.layout, layout);
        assert_eq!(imp.action_order, order, "auto-detected order");
        assert_eq!(imp.optimal_fraction, 1.0);
        for (a, b) in imp.dataset.train.iter().zip(&d.train) {
            assert_eq!(a.graph(), b.graph());
            assert_eq!(a.next(), b.next(), "labels survive the order conversion");
            assert_eq!(a.values(), b.values());
        }
        // A wrong explicit order still imports but its labels are not all optimal.
        let wrong = if order == GppnActionOrder::News {
            GppnActionOrder::FourAbsCc
        } else {
            GppnActionOrder::News
        };
        assert!(import_gppn(&path, wrong).unwrap().optimal_fraction < 1.0);
    }
}

/// A file whose labels are shortest-path moves for all but a few cells under one order is
/// detected as that order, with the fraction reported; when no order explains 99 % of the
/// labels the import asks for an explicit order.
#[test]
fn gppn_detection_tolerates_a_few_non_optimal_labels() {
    let dir = tempfile::tempdir().unwrap();
    let d = grid(3);
    let path = dir.path().join("noisy.npz");
    write_gppn_flipping(&path, &d, GppnActionOrder::News, false, 4, Some(300));
    let imp = import_gppn(&path, GppnActionOrder::Auto).unwrap();
    assert_eq!(imp.action_order, GppnActionOrder::News);
    assert!(
        imp.optimal_fraction < 1.0 && imp.optimal_fraction >= 0.99,
        "{}",
        imp.optimal_fraction
    );
    let very = dir.path().join("very-noisy.npz");
    write_gppn_flipping(&very, &d, GppnActionOrder::News, false, 4, Some(10));
    let e = import_gppn(&very, GppnActionOrder::Auto)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("99 %") && e.contains("--action-order") && !e.contains('\n'),
        "{e}"
    );
    assert!(import_gppn(&very, GppnActionOrder::News).is_ok());
}

#[test]
fn gppn_errors_name_the_layout_and_the_array() {
    let dir = tempfile::tempdir().unwrap();
    let d = grid(3);
    let path = dir.path().join("bad.npz");
    write_gppn(&path, &d, GppnActionOrder::News, false, 3);
    let e = import_gppn(&path, GppnActionOrder::Auto)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("arr_2") && e.contains("9-array") && e.contains("expected shape"),
        "{e}"
    );
    // An e2plan dataset is not a GPPN file, and a GPPN file is not an e2plan dataset.
    let ours = dir.path().join("ours.npz");
    d.write(&ours).unwrap();
    let e = import_gppn(&ours, GppnActionOrder::Auto)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("expected a GPPN file") && e.contains("metadata"),
        "{e}"
    );
    let gppn = dir.path().join("gppn.npz");
    write_gppn(&gppn, &d, GppnActionOrder::News, false, 4);
    let e = Dataset::read(&gppn).unwrap_err().to_string();
    assert!(e.contains("import gppn"), "{e}");
}

#[test]
fn corrupt_dataset_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.npz");
    grid(1).write(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.npz");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let e = Dataset::read(&cut).unwrap_err().to_string();
    assert!(e.contains("cut.npz"), "{e}");
    // Wrong shapes: the metadata claims 11×11 mazes, the arrays hold 9×9 ones.
    let tampered = dir.path().join("tampered.npz");
    rewrite(&path, &tampered, |meta| {
        meta.replace("\"grid_size\": 9", "\"grid_size\": 11")
    });
    let e = Dataset::read(&tampered).unwrap_err().to_string();
    assert!(
        e.contains("tampered.npz")
            && e.contains("train/maze")
            && e.contains("expected shape (*, 11, 11)"),
        "{e}"
    );
    rewrite(&path, &tampered, |meta| {
        meta.replace("\"format_version\": 1", "\"format_version\": 7")
    });
    let e = Dataset::read(&tampered).unwrap_err().to_string();
    assert!(e.contains("format_version") && e.contains("found 7"), "{e}");
}

/// Copies a Grid World dataset file, passing its metadata JSON through `edit`.
fn rewrite(src: &Path, dst: &Path, edit: impl Fn(&str) -> String) {
    let mut r = e2plan_worlds::npz::NpzReader::open(src).unwrap();
    let (meta, _) = r.read::<u8>("metadata", &[None]).unwrap();
    let meta = edit(std::str::from_utf8(&meta).unwrap()).into_bytes();
    write_atomically(dst, |w| {
        let mut npz = NpzWriter::new(w);
        npz.add("metadata", &[meta.len()], &meta)?;
        for split in ["train", "val", "test"] {
            let shape = |s: Vec<u64>| s.iter().map(|&x| x as usize).collect::<Vec<_>>();
            let (a, sa) = r
                .read::<u8>(&format!("{split}/maze"), &[None, None, None])
                .unwrap();
            npz.add(&format!("{split}/maze"), &shape(sa), &a)?;
            let (a, sa) = r
                .read::<i64>(&format!("{split}/goal"), &[None, None])
                .unwrap();
            npz.add(&format!("{split}/goal"), &shape(sa), &a)?;
            let (a, sa) = r
                .read::<f32>(&format!("{split}/values"), &[None, None, None])
                .unwrap();
            npz.add(&format!("{split}/values"), &shape(sa), &a)?;
            let (a, sa) = r
                .read::<i8>(&format!("{split}/labels"), &[None, None, None])
                .unwrap();
            npz.add(&format!("{split}/labels"), &shape(sa), &a)?;
        }
        npz.finish().map(|_| ())
    })
    .unwrap();
}

#[test]
fn exported_json_graphs_round_trip_to_the_same_sample() {
    let d = graphs(12, 90, ObstacleRule::Symmetric, 5);
    for s in &d.test {
        let json = serde_json::to_string(&e2plan_worlds::GraphJson::from_sample(s)).unwrap();
        let back: e2plan_worlds::GraphJson = serde_json::from_str(&json).unwrap();
        assert_eq!(&back.to_sample().unwrap(), s);
    }
    let g = grid(12);
    let json = e2plan_worlds::GraphJson::from_sample(&g.test[0]);
    let mut s = json.to_sample().unwrap();
    // Values are recomputed with the Graph World sentinel; moves and graph are the same.
    assert_eq!(s.next(), g.test[0].next());
    assert_eq!(s.graph(), g.test[0].graph());
    s = e2plan_worlds::GraphJson {
        labels: None,
        ..json
    }
    .to_sample()
    .unwrap();
    assert_eq!(s.graph(), g.test[0].graph());
}

/// Copies a Graph World dataset file, passing the positions of the test split through `edit`.
/// A copy of a Graph World file with the test split's f32 array `array` (`positions` or
/// `values`) edited.
fn rewrite_graph(src: &Path, dst: &Path, array: &str, edit: impl Fn(&mut Vec<f32>)) {
    let mut r = e2plan_worlds::npz::NpzReader::open(src).unwrap();
    let shape = |s: Vec<u64>| s.iter().map(|&x| x as usize).collect::<Vec<_>>();
    write_atomically(dst, |w| {
        let mut npz = NpzWriter::new(w);
        let (a, sa) = r.read::<u8>("metadata", &[None]).unwrap();
        npz.add("metadata", &shape(sa), &a)?;
        for split in ["train", "val", "test"] {
            let name = |k: &str| format!("{split}/{k}");
            for k in ["node_offsets", "edge_offsets"] {
                let (a, sa) = r.read::<i64>(&name(k), &[None]).unwrap();
                npz.add(&name(k), &shape(sa), &a)?;
            }
            let (mut a, sa) = r.read::<f32>(&name("positions"), &[None, None]).unwrap();
            if split == "test" && array == "positions" {
                edit(&mut a);
            }
            npz.add(&name("positions"), &shape(sa), &a)?;
            for k in ["edges", "goal"] {
                let (a, sa) = r
                    .read::<u32>(&name(k), &[None; 2][..if k == "goal" { 1 } else { 2 }])
                    .unwrap();
                npz.add(&name(k), &shape(sa), &a)?;
            }
            let (a, sa) = r.read::<u8>(&name("obstacle"), &[None]).unwrap();
            npz.add(&name("obstacle"), &shape(sa), &a)?;
            let (mut a, sa) = r.read::<f32>(&name("values"), &[None]).unwrap();
            if split == "test" && array == "values" {
                edit(&mut a);
            }
            npz.add(&name("values"), &shape(sa), &a)?;
            let (a, sa) = r.read::<i32>(&name("next"), &[None]).unwrap();
            npz.add(&name("next"), &shape(sa), &a)?;
            let (a, sa) = r.read::<f32>(&name("labels"), &[None, None]).unwrap();
            npz.add(&name("labels"), &shape(sa), &a)?;
        }
        npz.finish().map(|_| ())
    })
    .unwrap();
}

#[test]
fn nan_positions_in_a_dataset_file_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("g.npz");
    graphs(1, 40, ObstacleRule::Symmetric, 3)
        .write(&path)
        .unwrap();
    let copy = dir.path().join("copy.npz");
    rewrite_graph(&path, &copy, "positions", |_| {});
    assert!(Dataset::read(&copy).is_ok(), "the copy itself is valid");
    let nan = dir.path().join("nan.npz");
    // Node 5 of test graph 1 (40 nodes per graph).
    rewrite_graph(&path, &nan, "positions", |p| p[2 * (40 + 5)] = f32::NAN);
    let e = Dataset::read(&nan).unwrap_err().to_string();
    assert!(
        e.contains("nan.npz") && e.contains("graph 1") && e.contains("positions[5]"),
        "{e}"
    );
    // Finite, but so large that the planners' float32 arithmetic would overflow.
    let huge = dir.path().join("huge.npz");
    rewrite_graph(&path, &huge, "positions", |p| p[2 * (40 + 5)] = 3e38);
    let e = Dataset::read(&huge).unwrap_err().to_string();
    assert!(e.contains("positions[5]") && e.contains("1e6"), "{e}");
    // An expert value that is NaN: neither a path length nor the −∞ of an unreachable node.
    let values = dir.path().join("nan-values.npz");
    rewrite_graph(&path, &values, "values", |v| v[40 + 7] = f32::NAN);
    let e = Dataset::read(&values).unwrap_err().to_string();
    assert!(
        e.contains("nan-values.npz") && e.contains("graph 1") && e.contains("node 7"),
        "{e}"
    );
}

/// A member whose `.npy` header declares more elements than the archive stores (here an
/// element count that overflows 64 bits) is refused before anything is allocated for it.
#[test]
fn a_header_declaring_an_impossible_shape_is_refused_before_allocating() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("g.npz");
    grid(2).write(&path).unwrap();
    let mut r = e2plan_worlds::npz::NpzReader::open(&path).unwrap();
    let (meta, _) = r.read::<u8>("metadata", &[None]).unwrap();
    let liar = dir.path().join("liar.npz");
    let mut zip = zip::ZipWriter::new(std::fs::File::create(&liar).unwrap());
    let stored =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    zip.start_file("metadata.npy", stored).unwrap();
    let mut buf = Vec::new();
    {
        use npyz::WriterBuilder;
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[meta.len() as u64])
            .writer(&mut buf)
            .begin_nd()
            .unwrap();
        w.extend(meta.iter()).unwrap();
        w.finish().unwrap();
    }
    zip.write_all(&buf).unwrap();
    for shape in [
        "(4294967296, 4294967296, 4294967296)",
        "(1099511627776, 9, 9)",
    ] {
        let name = if shape.starts_with("(4") {
            "train/maze.npy"
        } else {
            "val/maze.npy"
        };
        zip.start_file(name, stored).unwrap();
        let dict = format!("{{'descr': '|u1', 'fortran_order': False, 'shape': {shape}, }}");
        let mut header = dict.into_bytes();
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(b' ');
        }
        header.push(b'\n');
        zip.write_all(b"\x93NUMPY\x01\x00").unwrap();
        zip.write_all(&(header.len() as u16).to_le_bytes()).unwrap();
        zip.write_all(&header).unwrap();
        zip.write_all(&[0u8; 81]).unwrap();
    }
    zip.finish().unwrap();
    let e = Dataset::read(&liar).unwrap_err().to_string();
    assert!(
        e.contains("liar.npz") && e.contains("train/maze") && e.contains("more data than"),
        "{e}"
    );
    // A header the npy parser cannot read: its error, which spans many lines, is cut to one.
    let garbled = dir.path().join("garbled.npz");
    let mut zip = zip::ZipWriter::new(std::fs::File::create(&garbled).unwrap());
    zip.start_file("metadata.npy", stored).unwrap();
    zip.write_all(&buf).unwrap();
    zip.start_file("train/maze.npy", stored).unwrap();
    let mut header =
        b"{'descr': '|u1', 'fortran_order': False, 'shape': (2, 9, 9), 'x': ]".to_vec();
    while !(10 + header.len() + 1).is_multiple_of(64) {
        header.push(b' ');
    }
    header.push(b'\n');
    zip.write_all(b"\x93NUMPY\x01\x00").unwrap();
    zip.write_all(&(header.len() as u16).to_le_bytes()).unwrap();
    zip.write_all(&header).unwrap();
    zip.write_all(&[0u8; 162]).unwrap();
    zip.finish().unwrap();
    let e = Dataset::read(&garbled).unwrap_err().to_string();
    assert!(
        e.contains("train/maze") && e.contains("not a valid .npy array") && !e.contains('\n'),
        "{e}"
    );
}

#[test]
fn graphs_of_different_sizes_share_one_file() {
    let dir = tempfile::tempdir().unwrap();
    let mut d = graphs(5, 30, ObstacleRule::Symmetric, 2);
    let big = graphs(5, 77, ObstacleRule::Symmetric, 3);
    d.test.extend(big.test);
    d.meta.splits.test = d.test.len();
    let path = dir.path().join("mixed.npz");
    d.write(&path).unwrap();
    let back = Dataset::read(&path).unwrap();
    let sizes: Vec<usize> = back.test.iter().map(|s| s.graph().num_nodes()).collect();
    assert_eq!(sizes, [30, 30, 77, 77, 77]);
    assert_eq!(back, d);
}

/// A sample renumbered in locality order keeps every node's position, value and expert move
/// (the move's target renumbered with it), and its goal.
#[test]
fn a_relabelled_sample_keeps_each_nodes_labels() {
    let world = e2plan_worlds::GraphWorldConfig {
        nodes: 60,
        ..Default::default()
    };
    let sample =
        e2plan_worlds::generate::graph_world_sample(&world, 1, e2plan_worlds::SplitName::Train, 0)
            .unwrap();
    let g = sample.graph();
    let order = e2plan_worlds::graph::locality_order(g.positions());
    assert_ne!(order, (0..60).collect::<Vec<u32>>(), "a real renumbering");
    let r = sample.relabelled(&order).unwrap();
    let rg = r.graph();
    assert_eq!(
        rg.positions()[..],
        order
            .iter()
            .map(|&k| g.positions()[k as usize])
            .collect::<Vec<_>>()[..]
    );
    assert_eq!(rg.positions()[rg.goal()], g.positions()[g.goal()]);
    assert_eq!(rg.num_edges(), g.num_edges());
    for (k, &old) in order.iter().enumerate() {
        let old = old as usize;
        assert_eq!(r.values()[k], sample.values()[old]);
        assert_eq!(r.label(k), sample.label(old), "node {k} (was {old})");
        let moved = r.next()[k].map(|j| rg.positions()[j as usize]);
        assert_eq!(moved, sample.next()[old].map(|j| g.positions()[j as usize]));
    }
}
