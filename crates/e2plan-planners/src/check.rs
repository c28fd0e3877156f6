//! The equivariance checker (`docs/equivariance.md`): for every element `g` of a finite group,
//! transform
//! the input graph, run the planner, and compare with the transformed output.
//!
//! * Positions: `p ↦ R(g)(p − c) + c + t`, with `c = t = 0` for absolute-position planners
//!   (rotations about the origin) and a random centre `c` for relative-position (R²)
//!   planners; goal and obstacle features are trivial; the edge list is unchanged (a kNN
//!   graph is E(2)-invariant).
//! * Outputs: `R`, `V`, `Q` by their field types and the action by the standard
//!   representation (continuous) or the 4-action permutation (discrete; compared under the
//!   group's 90° subgroup only, [`Group::grid_subgroup`]: 4 moves have no 45° image). A plain planner's
//!   channels are claimed invariant (trivial), so the checker shows where it is not
//!   equivariant.
//! * R² planners are also shifted by random translations (`g = e`, `t ≠ 0`), and continuous
//!   heads are swept over angles outside the group, comparing the actions (rotated by the
//!   angle) and the invariant node values — how far a finite `G` is from O(2).
//!
//! * A visual planner (encoder, mapper, planner) is checked under the rotations by whole
//!   camera steps only (C4 for four cameras): positions turned and every node's views shifted
//!   cyclically (what camera `k` saw, camera `k + 1` sees), and under translations; the
//!   stored views are permuted, never rendered again.
//!
//! Errors are the maximum absolute difference and that maximum divided by the largest
//! entry of the expected output, per quantity; a check's error is its worst quantity's.

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use e2plan_symmetry::{Element, FieldType, Group, Representation};
use e2plan_worlds::Sample;
use e2plan_worlds::seed::{Purpose, stream};
use rand::Rng;
use serde::Serialize;

use crate::batch::GraphBatch;
use crate::nn::{PositionMode, recalibrate_batch_norm};
use crate::planners::{Planner, PlannerConfig, PolicyHead};
use crate::{Error, Model, Result};

/// Batch statistics (training) or running statistics (evaluation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Mode {
    /// Training mode: batch normalisation on the batch's statistics.
    Train,
    /// Evaluation mode: running statistics.
    Eval,
}

/// What the checker does besides the group elements.
#[derive(Clone, Debug)]
pub struct CheckOptions {
    /// Random translations for relative-position planners.
    pub translations: usize,
    /// Angles (degrees) of the continuous sweep; empty for none.
    pub angles: Vec<f64>,
    /// Seed of the random centres and translations.
    pub seed: u64,
    /// Run the per-edge reference message passing instead of the fast form.
    pub reference: bool,
}

impl Default for CheckOptions {
    fn default() -> Self {
        Self {
            translations: 3,
            angles: (0..12).map(|k| 7.5 + 30.0 * k as f64).collect(),
            seed: 0,
            reference: false,
        }
    }
}

/// What was compared.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Transform {
    /// A group element about the centre.
    Element {
        /// The element, as `r^k f`.
        element: String,
    },
    /// A translation of every position.
    Translation {
        /// The shift.
        shift: [f64; 2],
    },
    /// A rotation by an angle outside the group (continuous heads).
    Angle {
        /// Degrees.
        degrees: f64,
    },
    /// No transformation, every position moved by one float32 ulp in a random direction: how
    /// much the planner amplifies round-off of its inputs (the floor any float32 check meets).
    RoundOff,
}

/// One comparison.
#[derive(Clone, Debug, Serialize)]
pub struct Check {
    /// The transformation.
    #[serde(flatten)]
    pub transform: Transform,
    /// Largest absolute difference over the compared quantities.
    pub max_abs: f64,
    /// Largest relative difference over the compared quantities.
    pub max_rel: f64,
    /// The quantity with the largest relative difference.
    pub worst_quantity: &'static str,
    /// The relative difference of each compared quantity (`R`, `V`, `Q`, `action`), in
    /// that order: a planner with a plain policy layer keeps the first three exact.
    pub quantities: Vec<(&'static str, f64)>,
}

impl Check {
    /// The relative difference of one quantity, if it was compared.
    pub fn quantity(&self, name: &str) -> Option<f64> {
        self.quantities
            .iter()
            .find(|(n, _)| *n == name)
            .map(|&(_, rel)| rel)
    }
}

/// The checker's findings.
#[derive(Clone, Debug, Serialize)]
pub struct EquivarianceReport {
    /// The planner (`mp-vin`, `sym-mp-vin`, …).
    pub model: String,
    /// The group checked.
    pub group: Group,
    /// Training or evaluation mode.
    pub mode: Mode,
    /// One check per group element, translation and angle.
    pub checks: Vec<Check>,
}

impl EquivarianceReport {
    /// The group-element and translation checks (those exact equivariance must pass).
    pub fn exact(&self) -> impl Iterator<Item = &Check> {
        self.checks.iter().filter(|c| {
            matches!(
                c.transform,
                Transform::Element { .. } | Transform::Translation { .. }
            )
        })
    }

    /// The largest relative difference of each quantity over the group-element and
    /// translation checks, in the checks' order of quantities.
    pub fn worst_per_quantity(&self) -> Vec<(&'static str, f64)> {
        let mut out: Vec<(&'static str, f64)> = Vec::new();
        for (name, rel) in self.exact().flat_map(|c| c.quantities.iter().copied()) {
            match out.iter_mut().find(|(n, _)| *n == name) {
                Some((_, worst)) => *worst = worst.max(rel),
                None => out.push((name, rel)),
            }
        }
        out
    }

    /// The relative output change from a one-ulp change of the positions.
    pub fn round_off(&self) -> Option<f64> {
        self.checks
            .iter()
            .find(|c| c.transform == Transform::RoundOff)
            .map(|c| c.max_rel)
    }

    /// The exact check with the largest relative error.
    pub fn worst(&self) -> Option<&Check> {
        self.exact().max_by(|a, b| a.max_rel.total_cmp(&b.max_rel))
    }

    /// Whether every group element and translation is within `tolerance` (relative).
    pub fn passes(&self, tolerance: f64) -> bool {
        self.exact().all(|c| c.max_rel <= tolerance)
    }
}

/// How each output transforms.
struct OutputTypes {
    reward: FieldType,
    values: FieldType,
    q: FieldType,
    actions: FieldType,
}

fn output_types(config: &PlannerConfig, group: Group) -> Result<(OutputTypes, bool)> {
    // A plain planner's channels are claimed invariant; its actions rotate.
    let plain = |l_q: usize, head: PolicyHead| -> Result<OutputTypes> {
        let trivial = |n| FieldType::repeated(&Representation::trivial(group), n);
        let action = match head {
            PolicyHead::Continuous => Representation::standard(group),
            PolicyHead::Discrete => Representation::grid_actions(group.grid_subgroup().sub())
                .map_err(|source| Error::Symmetry {
                    model: config.model(),
                    group,
                    source,
                })?,
        };
        Ok(OutputTypes {
            reward: trivial(1),
            values: trivial(1),
            q: trivial(l_q),
            actions: FieldType::repeated(&action, 1),
        })
    };
    Ok(match config {
        PlannerConfig::SymMpVin(c) => {
            if c.group != group {
                return Err(Error::setting(
                    "group",
                    format!(
                        "the planner's own group {} (a Sym-MP-VIN is checked under its group)",
                        c.group
                    ),
                    group,
                ));
            }
            let t = c.types().map_err(|source| Error::Symmetry {
                model: Model::SymMpVin,
                group,
                source,
            })?;
            (
                OutputTypes {
                    reward: t.value.clone(),
                    values: t.value,
                    q: t.q,
                    actions: t.action,
                },
                c.positions == PositionMode::Relative,
            )
        }
        PlannerConfig::MpVin(c) => (plain(c.l_q, c.head)?, c.positions == PositionMode::Relative),
        PlannerConfig::GnnVin(c) => (plain(c.l_q, c.head)?, false),
        PlannerConfig::Visual(c) => return output_types(&c.planner, group),
        PlannerConfig::Vin(_) | PlannerConfig::SymVin(_) => {
            return Err(Error::setting(
                "model",
                "a graph planner for check-equivariance (mp-vin, sym-mp-vin, gcn-vin, gat-vin)",
                format!(
                    "{} (a grid planner: its inputs cannot be rotated off the grid; its tests rotate the mazes)",
                    config.name()
                ),
            ));
        }
    })
}

/// The outputs of one forward pass, on the host.
struct Outputs {
    reward: Vec<f32>,
    values: Vec<f32>,
    q: Vec<f32>,
    actions: Vec<f32>,
}

fn host(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32 output")
}

/// A rigid motion of the plane, `p ↦ M (p − c) + c + t`.
#[derive(Clone, Copy)]
struct Motion {
    matrix: [[f64; 2]; 2],
    centre: [f64; 2],
    shift: [f64; 2],
}

impl Motion {
    fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        let (m, c) = (self.matrix, self.centre);
        let d = [p[0] - c[0], p[1] - c[1]];
        [
            m[0][0] * d[0] + m[0][1] * d[1] + c[0] + self.shift[0],
            m[1][0] * d[0] + m[1][1] * d[1] + c[1] + self.shift[1],
        ]
    }
}

fn rotation(degrees: f64) -> [[f64; 2]; 2] {
    let (s, c) = degrees.to_radians().sin_cos();
    [[c, -s], [s, c]]
}

/// Estimates the batch-norm running statistics of a fresh planner on `samples`: `passes`
/// training-mode forward passes, no weight change. Fresh running statistics (mean 0,
/// variance 1) leave an untrained planner's evaluation mode unnormalised — its activations
/// grow to ~1e12 over K iterations — which is not the evaluation mode of any trained model.
pub fn calibrate_batch_norm(model: &Planner, samples: &[Sample], passes: usize) -> Planner {
    let refs: Vec<&Sample> = samples.iter().collect();
    recalibrate_batch_norm(model, &[refs], passes, &Device::flex().autodiff())
}

/// Checks `model` (built from `config`) on `samples` under every element of `group`.
///
/// # Errors
/// [`Error::Setting`] for a grid planner, a Sym-MP-VIN checked under another group, or no
/// graphs; [`Error::Symmetry`] for a discrete head with a group that cannot act on 4 actions.
pub fn check_equivariance(
    config: &PlannerConfig,
    model: &Planner,
    samples: &[Sample],
    group: Group,
    mode: Mode,
    options: &CheckOptions,
) -> Result<EquivarianceReport> {
    crate::planners::check_group_order(group)?;
    let (types, relative) = output_types(config, group)?;
    if samples.is_empty() {
        return Err(Error::setting(
            "graphs",
            "at least one graph to check on",
            "none",
        ));
    }
    // A visual planner sees the world through K cameras: only the rotations by whole camera
    // steps have an image (its views shifted); reflections and other angles have none.
    let cameras = config.visual().map(|v| v.cameras);
    if let Some(k) = cameras {
        config.prepare(samples, 0)?;
        if !group.rotation_order().is_multiple_of(k) {
            return Err(Error::setting(
                "group",
                format!("a group whose rotations hold the cameras' C{k}"),
                group,
            ));
        }
    }
    let camera_steps = |g: Element| -> Option<usize> {
        let Some(k) = cameras else { return Some(0) };
        let per_step = group.rotation_order() / k;
        (!g.flip && g.rotation.is_multiple_of(per_step)).then(|| g.rotation / per_step)
    };
    let turned: Vec<Vec<Sample>> = match cameras {
        None => Vec::new(),
        Some(k) => (0..k)
            .map(|steps| {
                samples
                    .iter()
                    .map(|s| {
                        let views = s.views().expect("checked by prepare").shifted(steps);
                        s.clone()
                            .with_views(std::sync::Arc::new(views))
                            .expect("the same nodes")
                    })
                    .collect()
            })
            .collect(),
    };
    let refs: Vec<&Sample> = samples.iter().collect();
    let (device, model) = match mode {
        Mode::Train => {
            let device = Device::flex().autodiff();
            let model = model.clone().fork(&device).train();
            (device, model)
        }
        Mode::Eval => (Device::flex(), model.clone().valid()),
    };
    // Evaluation mode checks the planner as evaluation runs it (dense weights assembled once).
    let inference = (mode == Mode::Eval).then(|| model.for_inference());
    let positions: Vec<[f64; 2]> = samples
        .iter()
        .flat_map(|s| s.graph().positions().iter())
        .map(|p| [f64::from(p[0]), f64::from(p[1])])
        .collect();
    let run_turned = |motion: Option<Motion>, jitter: &[f64], steps: usize| -> Outputs {
        let mut batch = match turned.get(steps) {
            Some(views) => GraphBatch::new(&views.iter().collect::<Vec<_>>(), &device),
            None => GraphBatch::new(&refs, &device),
        };
        if let Some(m) = motion {
            let moved: Vec<f32> = positions
                .iter()
                .enumerate()
                .flat_map(|(i, &p)| {
                    let q = m.apply(p);
                    let nudge = |x: f64, k: usize| {
                        let x = x as f32;
                        match jitter.get(2 * i + k) {
                            Some(&s) if s > 0.0 => f32::from_bits(x.to_bits() + 1),
                            Some(_) if x.to_bits() > 0 => f32::from_bits(x.to_bits() - 1),
                            _ => x,
                        }
                    };
                    [nudge(q[0], 0), nudge(q[1], 1)]
                })
                .collect();
            batch.positions =
                Tensor::from_data(TensorData::new(moved, [positions.len(), 2]), &device);
        }
        let out = if options.reference {
            model.forward_reference(&batch)
        } else if let Some(inference) = &inference {
            inference.forward(&batch)
        } else {
            model.forward(&batch)
        };
        Outputs {
            reward: host(out.reward),
            values: host(out.values),
            q: host(out.q),
            actions: host(out.actions),
        }
    };
    let run_moved = |motion: Option<Motion>, jitter: &[f64]| run_turned(motion, jitter, 0);
    let run = |motion: Option<Motion>| run_moved(motion, &[]);
    let base = run(None);
    let mut rng = stream(options.seed, Purpose::EquivarianceCheck, 0, 0);
    let jitter: Vec<f64> = (0..2 * positions.len())
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let identity = Motion {
        matrix: [[1.0, 0.0], [0.0, 1.0]],
        centre: [0.0, 0.0],
        shift: [0.0, 0.0],
    };
    let mut probe = compare_element(
        &types,
        group.identity(),
        &base,
        &run_moved(Some(identity), &jitter),
    );
    probe.transform = Transform::RoundOff;
    let mut point = |scale: f64| {
        [
            rng.random_range(-scale..scale),
            rng.random_range(-scale..scale),
        ]
    };
    let centre = if relative { point(10.0) } else { [0.0, 0.0] };
    let mut checks = Vec::new();
    for g in group.elements() {
        let Some(steps) = camera_steps(g) else {
            continue;
        };
        let motion = Motion {
            matrix: group.matrix(g),
            centre,
            shift: [0.0, 0.0],
        };
        let moved = run_turned(Some(motion), &[], steps);
        checks.push(compare_element(&types, g, &base, &moved));
    }
    if relative {
        for _ in 0..options.translations {
            let shift = point(10.0);
            let motion = Motion {
                matrix: [[1.0, 0.0], [0.0, 1.0]],
                centre: [0.0, 0.0],
                shift,
            };
            let moved = run(Some(motion));
            let mut check = compare_element(&types, group.identity(), &base, &moved);
            check.transform = Transform::Translation { shift };
            checks.push(check);
        }
    }
    if config.head() == PolicyHead::Continuous && cameras.is_none() {
        for &degrees in &options.angles {
            let matrix = rotation(degrees);
            let moved = run(Some(Motion {
                matrix,
                centre,
                shift: [0.0, 0.0],
            }));
            checks.push(compare_angle(&types, degrees, matrix, &base, &moved));
        }
    }
    checks.push(probe);
    Ok(EquivarianceReport {
        model: config.name().into(),
        group,
        mode,
        checks,
    })
}

/// `(max |a − b|, max |b|)`.
fn difference(found: &[f32], expected: &[f64]) -> (f64, f64) {
    found
        .iter()
        .zip(expected)
        .fold((0.0, 0.0), |(d, s), (&f, &e)| {
            (f64::max(d, (f64::from(f) - e).abs()), f64::max(s, e.abs()))
        })
}

/// `ρ(g) x` for every row of `x` (`[rows, dim]`).
fn transform_rows(t: &FieldType, g: Element, x: &[f32]) -> Vec<f64> {
    let m = t.matrix(g);
    let d = t.dim();
    let mut out = vec![0.0; x.len()];
    for (row, o) in x.chunks(d).zip(out.chunks_mut(d)) {
        for (a, oa) in o.iter_mut().enumerate() {
            *oa = (0..d).map(|c| m[(a, c)] * f64::from(row[c])).sum();
        }
    }
    out
}

struct Tally {
    max_abs: f64,
    max_rel: f64,
    worst: &'static str,
    quantities: Vec<(&'static str, f64)>,
}

impl Tally {
    fn new() -> Self {
        Self {
            max_abs: 0.0,
            max_rel: -1.0,
            worst: "none",
            quantities: Vec::new(),
        }
    }

    fn add(&mut self, name: &'static str, found: &[f32], expected: &[f64]) {
        let (d, scale) = difference(found, expected);
        let rel = d / scale.max(1e-12);
        self.max_abs = self.max_abs.max(d);
        self.quantities.push((name, rel));
        if rel > self.max_rel {
            self.max_rel = rel;
            self.worst = name;
        }
    }

    fn into_check(self, transform: Transform) -> Check {
        Check {
            transform,
            max_abs: self.max_abs,
            max_rel: self.max_rel.max(0.0),
            worst_quantity: self.worst,
            quantities: self.quantities,
        }
    }
}

fn compare_element(types: &OutputTypes, g: Element, base: &Outputs, moved: &Outputs) -> Check {
    let mut tally = Tally::new();
    for (name, t, b, m) in [
        ("R", &types.reward, &base.reward, &moved.reward),
        ("V", &types.values, &base.values, &moved.values),
        ("Q", &types.q, &base.q, &moved.q),
    ] {
        tally.add(name, m, &transform_rows(t, g, b));
    }
    // Discrete actions are a field of the 90° subgroup only: compared under its elements.
    let group = types.values.group();
    let actions = types.actions.group();
    let exact = if actions == group {
        Some(g)
    } else {
        let embedding = group.grid_subgroup();
        actions.elements().find(|&h| embedding.map(h) == g)
    };
    if let Some(h) = exact {
        tally.add(
            "action",
            &moved.actions,
            &transform_rows(&types.actions, h, &base.actions),
        );
    }
    tally.into_check(Transform::Element {
        element: g.to_string(),
    })
}

fn compare_angle(
    types: &OutputTypes,
    degrees: f64,
    matrix: [[f64; 2]; 2],
    base: &Outputs,
    moved: &Outputs,
) -> Check {
    let mut tally = Tally::new();
    // Node values: the max over V's channels (invariant under any permutation of them).
    let d = types.values.dim();
    let node_max = |v: &[f32]| -> Vec<f32> {
        v.chunks(d)
            .map(|r| r.iter().copied().fold(f32::MIN, f32::max))
            .collect()
    };
    let expected: Vec<f64> = node_max(&base.values)
        .iter()
        .map(|&x| f64::from(x))
        .collect();
    tally.add("V", &node_max(&moved.values), &expected);
    let turned: Vec<f64> = base
        .actions
        .chunks(2)
        .flat_map(|a| {
            let (x, y) = (f64::from(a[0]), f64::from(a[1]));
            [
                matrix[0][0] * x + matrix[0][1] * y,
                matrix[1][0] * x + matrix[1][1] * y,
            ]
        })
        .collect();
    tally.add("action", &moved.actions, &turned);
    tally.into_check(Transform::Angle { degrees })
}
