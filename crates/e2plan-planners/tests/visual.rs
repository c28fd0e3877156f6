//! Planners that navigate from images: one training step on synthetic views for every
//! mapper, gradients that reach the image encoder through both losses, and a score that
//! is always taken on the dataset's true walls, whatever the mapper predicts.

mod common;

use std::sync::Arc;

use burn::module::{ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use e2plan_planners::{
    GraphBatch, MapperKind, Model, ModelChoice, OptimizerSettings, Planner, PlannerConfig,
    PolicyHead, Preset, Trainer, ViewInput, VisualConfig, VisualTask, imitation_loss, map_loss,
    map_scores, predict, score,
};
use e2plan_symmetry::Group;
use e2plan_worlds::metric::{Budget, evaluate};
use e2plan_worlds::{
    GridWorldConfig, MiniworldGraphConfig, NodeViews, Sample, SplitSizes, generate,
};

const SIDE: usize = 9;

/// Miniworld-grid mazes of side 9 whose free cells carry four 32×32 views each: every
/// view a flat colour that depends on the cell and the camera (a stand-in for a renderer).
fn mazes(count: usize) -> Vec<Sample> {
    let sizes = SplitSizes {
        train: count,
        val: 0,
        test: 0,
    };
    let data = generate::miniworld_grid(&GridWorldConfig { size: SIDE }, sizes, 3, &|_| {})
        .expect("mazes");
    with_synthetic_views(data.train)
}

fn with_synthetic_views(samples: Vec<Sample>) -> Vec<Sample> {
    samples
        .into_iter()
        .map(|s| {
            let g = s.graph();
            let mut rows = Vec::new();
            let mut block = Vec::new();
            let mut next = 0u32;
            for i in 0..g.num_nodes() {
                if g.is_obstacle(i) {
                    rows.push(None);
                    continue;
                }
                rows.push(Some(next));
                next += 1;
                for camera in 0..4 {
                    let shade = ((i * 37 + camera * 61) % 251) as u8;
                    for _ in 0..32 * 32 {
                        block.extend([shade, 255 - shade, (camera * 60) as u8]);
                    }
                }
            }
            let views = NodeViews::new(4, 32, 32, rows, block).expect("views");
            s.with_views(Arc::new(views))
                .expect("views of the free cells")
        })
        .collect()
}

fn visual(model: Model, mapper: MapperKind) -> PlannerConfig {
    let mut choice = ModelChoice::new(model, PolicyHead::Discrete);
    if model.on_grid() {
        choice.grid = Some((SIDE, false));
    }
    if matches!(model, Model::SymMpVin | Model::SymVin) {
        choice.group = Some(Group::dihedral(4).unwrap());
    }
    let mut planner = Preset::Cpu.planner(&choice).expect("a preset planner");
    planner.set_k(3);
    let mut config = VisualConfig::new(planner);
    config.mapper = mapper;
    config.check().expect("a valid combination");
    PlannerConfig::Visual(config)
}

fn settings() -> OptimizerSettings {
    OptimizerSettings {
        batch_size: 2,
        ..Preset::Cpu.optimizer()
    }
}

#[test]
fn one_training_step_on_synthetic_views_with_every_mapper() {
    let _guard = common::serial();
    let samples = mazes(2);
    let device = Device::flex().autodiff();
    device.seed(0);
    for (model, mapper) in [
        (Model::MpVin, MapperKind::Plain),
        (Model::SymMpVin, MapperKind::Lift),
        (Model::SymMpVin, MapperKind::Plain),
        (Model::GcnVin, MapperKind::Plain),
        (Model::Vin, MapperKind::Grid),
        (Model::SymVin, MapperKind::Grid),
    ] {
        let config = visual(model, mapper);
        let mut trainer = Trainer::new(config.init(&device).unwrap(), settings(), config.head());
        let loss = trainer.epoch(&samples, 0, 1, &device);
        assert!(
            loss.is_finite(),
            "{model} with the {mapper:?} mapper: {loss}"
        );
        let maps = map_scores(&config, &trainer.model, &samples, &Device::flex())
            .unwrap()
            .expect("a visual planner has a map");
        assert_eq!(maps.nodes, 2 * SIDE * SIDE);
        assert!((0.0..=1.0).contains(&maps.accuracy));
    }
}

#[test]
fn combinations_that_cannot_be_built_are_refused() {
    let choice = |model: Model| {
        let head = if model.on_grid() {
            PolicyHead::Discrete
        } else {
            PolicyHead::Continuous
        };
        let mut c = ModelChoice::new(model, head);
        c.grid = Some((SIDE, false));
        c.group = Some(Group::cyclic(6).unwrap());
        Preset::Cpu.planner(&c).unwrap()
    };
    let with = |planner, mapper| VisualConfig {
        mapper,
        ..VisualConfig::new(planner)
    };
    for (planner, mapper, says) in [
        (choice(Model::MpVin), MapperKind::Lift, "plain"),
        (choice(Model::MpVin), MapperKind::Grid, "plain or lift"),
        (choice(Model::Vin), MapperKind::Plain, "grid"),
        (choice(Model::SymMpVin), MapperKind::Lift, "C4"),
    ] {
        let err = with(planner, mapper).check().unwrap_err().to_string();
        assert!(err.contains(says), "{err}");
    }
    // On graphs VIN reads the discretisation's cells; the semantic task is the graph
    // planners' (the grid mapper predicts occupancy, not the goal).
    let mut graph_vin = ModelChoice::new(Model::Vin, PolicyHead::Discrete);
    graph_vin.grid = Some((SIDE, true));
    let mut config = VisualConfig::new(Preset::Cpu.planner(&graph_vin).unwrap());
    config.check().expect("VIN on a discretised graph's views");
    config.task = VisualTask::Goal {
        success_radius: 1.0,
    };
    let err = config.check().unwrap_err().to_string();
    assert!(err.contains("semantic"), "{err}");
}

/// Miniworld graphs of 60 nodes on 9×9 mazes, without views.
fn bare_graphs(count: usize) -> Vec<Sample> {
    let config = MiniworldGraphConfig {
        maze_size: SIDE,
        nodes: 60,
        ..MiniworldGraphConfig::default()
    };
    let sizes = SplitSizes {
        train: count,
        val: 0,
        test: 0,
    };
    generate::miniworld_graph(&config, sizes, 5, &|_| {})
        .expect("graphs")
        .train
}

/// [`bare_graphs`] whose free nodes carry four views of precomputed features (8 values
/// each, distinct per node and camera).
fn graphs(count: usize) -> Vec<Sample> {
    bare_graphs(count)
        .into_iter()
        .map(|s| {
            let g = s.graph();
            let mut rows = Vec::new();
            let mut values = Vec::new();
            for i in 0..g.num_nodes() {
                if g.is_obstacle(i) {
                    rows.push(None);
                    continue;
                }
                rows.push(Some(values.len() as u32 / 32));
                values.extend((0..32).map(|v| (i * 32 + v) as f32 / 100.0));
            }
            let views = NodeViews::features(4, 8, rows, values).expect("views");
            s.with_views(Arc::new(views))
                .expect("views of the free nodes")
        })
        .collect()
}

/// VIN or SymVIN D4 (K = 3) on graphs discretised onto the 9×9 cells, reading images, or
/// `features` values per view.
fn graph_vin(model: Model, features: Option<usize>) -> PlannerConfig {
    let mut choice = ModelChoice::new(model, PolicyHead::Discrete);
    choice.grid = Some((SIDE, true));
    if model == Model::SymVin {
        choice.group = Some(Group::dihedral(4).unwrap());
    }
    let mut planner = Preset::Cpu.planner(&choice).unwrap();
    planner.set_k(3);
    let mut visual = VisualConfig::new(planner);
    visual.features = features;
    visual.check().expect("a valid combination");
    PlannerConfig::Visual(visual)
}

/// VIN on a graph's views: the discretised cells see the mean of their rendered nodes'
/// features (a cell without one sees the black image's zeros).
#[test]
fn the_cells_of_a_discretised_graph_average_their_nodes_views() {
    let samples = graphs(2);
    let config = graph_vin(Model::Vin, Some(8));
    let cells = config.prepare(&samples, 0).expect("graphs with views");
    let device = Device::flex();
    let refs: Vec<&Sample> = cells.iter().collect();
    let batch = GraphBatch::new(&refs, &device);
    assert_eq!(batch.num_nodes(), 2 * SIDE * SIDE);
    let views = batch.views.as_ref().expect("the cells' views");
    let pool = views.pool.as_ref().expect("cells pool their members");
    let ViewInput::Features(input) = &views.input else {
        panic!("features")
    };
    let members = views.rows.dims()[0] / 4;
    let per_member = input
        .clone()
        .select(0, views.rows.clone())
        .reshape([members, 32]);
    let got: Vec<f32> = pool.mean(per_member).into_data().try_to_vec().unwrap();
    let mut seen = 0;
    for (g, (graph, cell)) in samples.iter().zip(cells.iter()).enumerate() {
        let mut sum = vec![vec![0f32; 32]; SIDE * SIDE];
        let mut count = vec![0usize; SIDE * SIDE];
        for (i, &p) in graph.graph().positions().iter().enumerate() {
            if graph.graph().is_obstacle(i) {
                continue;
            }
            let (r, c) = e2plan_worlds::discretise::cell_of(p, SIDE);
            count[r * SIDE + c] += 1;
            for (v, s) in sum[r * SIDE + c].iter_mut().enumerate() {
                *s += (i * 32 + v) as f32 / 100.0;
            }
        }
        for c in 0..SIDE * SIDE {
            assert_eq!(cell.is_seen(c), count[c] > 0);
            seen += usize::from(count[c] > 0);
            for (v, total) in sum[c].iter().enumerate() {
                let want = total / count[c].max(1) as f32;
                let at = (g * SIDE * SIDE + c) * 32 + v;
                assert!(
                    (got[at] - want).abs() < 1e-5,
                    "cell {c} of graph {g}: {} ≠ {want}",
                    got[at]
                );
            }
        }
    }
    assert!(
        seen > SIDE * SIDE / 2 && seen < 2 * SIDE * SIDE,
        "{seen} cells seen"
    );
}

/// VIN and SymVIN train on a graph's views through the discretisation, the map is scored on
/// the cells, and the rollouts run on the graph's own walls.
#[test]
fn grid_planners_train_on_the_views_of_discretised_graphs() {
    let _guard = common::serial();
    let samples = graphs(2);
    let device = Device::flex().autodiff();
    device.seed(3);
    for model in [Model::Vin, Model::SymVin] {
        let config = graph_vin(model, Some(8));
        let cells = config.prepare(&samples, 0).unwrap();
        let mut trainer = Trainer::new(config.init(&device).unwrap(), settings(), config.head());
        let loss = trainer.epoch(&cells, 0, 1, &device);
        assert!(loss.is_finite(), "{model}: {loss}");
        let maps = map_scores(&config, &trainer.model, &samples, &Device::flex())
            .unwrap()
            .expect("a map");
        assert_eq!(maps.nodes, 2 * SIDE * SIDE);
        let report = score(&config, &trainer.model, &samples, 0, &Device::flex()).unwrap();
        assert_eq!(report.graphs, 2);
    }
}

/// Whether any parameter under the encoder's first convolution has a nonzero gradient.
fn encoder_learns(planner: &Planner, grads: &GradientsParams) -> bool {
    struct Find<'a> {
        path: Vec<String>,
        grads: &'a GradientsParams,
        found: bool,
    }
    impl ModuleVisitor for Find<'_> {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_owned());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let inside =
                self.path.iter().any(|p| p == "encoder") && self.path.iter().any(|p| p == "conv1");
            if inside && let Some(g) = self.grads.get::<D>(param.id) {
                self.found |= g.abs().sum().into_scalar::<f32>() > 0.0;
            }
        }
    }
    let mut find = Find {
        path: Vec::new(),
        grads,
        found: false,
    };
    burn::module::Module::visit(planner, &mut find);
    find.found
}

#[test]
fn gradients_reach_the_encoder_through_both_losses() {
    let _guard = common::serial();
    let samples = mazes(2);
    let device = Device::flex().autodiff();
    device.seed(1);
    let config = visual(Model::MpVin, MapperKind::Plain);
    let planner = config.init(&device).unwrap();
    let refs: Vec<&Sample> = samples.iter().collect();
    let batch = GraphBatch::new(&refs, &device);
    assert!(batch.views.is_some());
    let (out, _) = planner.forward_mapped(&batch);
    let planning = imitation_loss(&out, &batch, PolicyHead::Discrete);
    let grads = GradientsParams::from_grads(planning.backward(), &planner);
    assert!(
        encoder_learns(&planner, &grads),
        "the planner's loss does not reach the encoder"
    );
    // burn's tape is consumed by a backward pass: the second loss gets its own forward.
    let (_, logits) = planner.forward_mapped(&batch);
    let mapping = map_loss(logits.expect("a visual planner's logits"), &batch);
    let grads = GradientsParams::from_grads(mapping.backward(), &planner);
    assert!(
        encoder_learns(&planner, &grads),
        "the map loss does not reach the encoder"
    );
    // VIN on a graph's images: through the mean over each cell's nodes too.
    let config = graph_vin(Model::Vin, None);
    let planner = config.init(&device).unwrap();
    let graphs = with_synthetic_views(bare_graphs(2));
    let cells = config.prepare(&graphs, 0).unwrap();
    let refs: Vec<&Sample> = cells.iter().collect();
    let batch = GraphBatch::new(&refs, &device);
    let (out, logits) = planner.forward_mapped(&batch);
    let loss = imitation_loss(&out, &batch, PolicyHead::Discrete)
        + map_loss(logits.expect("logits"), &batch);
    let grads = GradientsParams::from_grads(loss.backward(), &planner);
    assert!(
        encoder_learns(&planner, &grads),
        "VIN's losses on a graph do not reach the encoder"
    );
}

#[test]
fn the_score_is_taken_on_the_true_walls_whatever_the_mapper_says() {
    let _guard = common::serial();
    let samples = mazes(3);
    let device = Device::flex();
    device.seed(2);
    let config = visual(Model::MpVin, MapperKind::Plain);
    let planner = config.init(&device).unwrap();
    // The untrained mapper calls some walls free ...
    let maps = map_scores(&config, &planner, &samples, &device)
        .unwrap()
        .unwrap();
    assert!(maps.recall < 1.0, "every wall predicted: {maps:?}");
    // ... and yet the rollouts run on the dataset's graphs, whose walls block.
    let fields = predict(&planner, PolicyHead::Discrete, &samples, 32, &device);
    let on_true_walls = evaluate(&samples, &fields, 0, Budget::TwiceNodes).unwrap();
    assert_eq!(
        score(&config, &planner, &samples, 0, &device).unwrap(),
        on_true_walls
    );
    // Without views a visual planner has nothing to read: refused, not guessed.
    let bare: Vec<Sample> = mazes(1)
        .into_iter()
        .map(|s| Sample::new(s.graph().clone(), s.values().to_vec(), s.next().to_vec()).unwrap())
        .collect();
    let err = score(&config, &planner, &bare, 0, &device)
        .unwrap_err()
        .to_string();
    assert!(err.contains("views"), "{err}");
}

#[test]
fn from_images_the_lift_keeps_sym_mp_vin_equivariant_and_the_plain_mapper_does_not() {
    use e2plan_planners::{CheckOptions, Mode, calibrate_batch_norm, check_equivariance};
    let _guard = common::serial();
    let samples = mazes(2);
    let device = Device::flex().autodiff();
    device.seed(4);
    let group = Group::dihedral(4).unwrap();
    let options = CheckOptions {
        translations: 2,
        ..CheckOptions::default()
    };
    for (mapper, equivariant) in [(MapperKind::Lift, true), (MapperKind::Plain, false)] {
        let config = visual(Model::SymMpVin, mapper);
        let planner = calibrate_batch_norm(&config.init(&device).unwrap(), &samples, 10);
        let report =
            check_equivariance(&config, &planner, &samples, group, Mode::Eval, &options).unwrap();
        // The rotations by whole camera steps (4 of D4's 8 elements) and the translations.
        let elements = report
            .checks
            .iter()
            .filter(|c| matches!(c.transform, e2plan_planners::Transform::Element { .. }))
            .count();
        assert_eq!(elements, 4);
        assert_eq!(
            report.passes(1e-4),
            equivariant,
            "{mapper:?}: {:?}",
            report.worst()
        );
    }
}

#[test]
fn the_semantic_task_finds_its_goal_in_the_images_and_scores_within_its_radius() {
    use e2plan_planners::VisualTask;
    use e2plan_worlds::MiniworldSemanticConfig;
    use e2plan_worlds::metric::evaluate_within;
    let _guard = common::serial();
    let config = MiniworldSemanticConfig {
        maze_size: 11,
        nodes: 40,
        graphs_per_maze: 2,
        ..Default::default()
    };
    let sizes = SplitSizes {
        train: 1,
        val: 0,
        test: 0,
    };
    let data = generate::miniworld_semantic(&config, sizes, 0, &|_| {}).unwrap();
    let samples = with_synthetic_views(data.train);
    let device = Device::flex().autodiff();
    device.seed(5);
    let mut choice = ModelChoice::new(Model::MpVin, PolicyHead::Continuous);
    choice.group = None;
    let mut planner = Preset::Cpu.planner(&choice).unwrap();
    planner.set_k(3);
    let mut visual = VisualConfig::new(planner);
    visual.task = VisualTask::Goal {
        success_radius: 1.0,
    };
    let config = PlannerConfig::Visual(visual);
    let mut trainer = Trainer::new(config.init(&device).unwrap(), settings(), config.head());
    assert_eq!(trainer.model.map_weight(), 0.0, "no map to learn");
    assert!(trainer.epoch(&samples, 0, 1, &device).is_finite());
    let eval = Device::flex();
    assert!(
        map_scores(&config, &trainer.model, &samples, &eval)
            .unwrap()
            .is_none()
    );
    // The goal flag of the data is never read: the planner gives the same actions with it
    // moved to another node.
    let moved: Vec<Sample> = samples
        .iter()
        .map(|s| {
            let g = s.graph();
            let other = (g.goal() + 1) % g.num_nodes();
            let graph = e2plan_worlds::Graph::new(
                g.positions().to_vec(),
                (0..g.num_nodes())
                    .flat_map(|i| g.successors(i).map(move |j| [i as u32, j as u32]))
                    .collect(),
                other as u32,
                vec![false; g.num_nodes()],
            )
            .unwrap();
            let mut t =
                Sample::new(graph, vec![0.0; g.num_nodes()], vec![None; g.num_nodes()]).unwrap();
            t.set_views(Arc::new(s.views().unwrap().clone())).unwrap();
            t
        })
        .collect();
    let a = predict(&trainer.model, PolicyHead::Continuous, &samples, 8, &eval);
    let b = predict(&trainer.model, PolicyHead::Continuous, &moved, 8, &eval);
    assert_eq!(a, b);
    // Scored with the success radius.
    let within = evaluate_within(&samples, &a, 0, Budget::TwiceNodes, 1.0).unwrap();
    assert_eq!(
        score(&config, &trainer.model, &samples, 0, &eval).unwrap(),
        within
    );
}
