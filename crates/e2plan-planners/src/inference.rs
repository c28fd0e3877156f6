//! Running a planner: action fields per graph ([`predict`]), one graph's actions and values
//! ([`plan`]), and the paper's metric on a set of graphs ([`score`]). Every function here
//! runs the planner in evaluation mode (running batch-norm statistics).

use burn::module::Module;
use burn::tensor::Device;
use e2plan_worlds::discretise::cell_of;
use e2plan_worlds::graph::{inverse_permutation, locality_order};
use e2plan_worlds::metric::{Budget, EvalReport, evaluate_within};
use e2plan_worlds::{ActionField, Sample};
use serde::{Deserialize, Serialize};

use crate::Result;
use crate::batch::GraphBatch;
use crate::planners::value_iteration::PlannerOutput;
use crate::planners::{Planner, PlannerConfig, PolicyHead};

/// Runs the planner (inference mode) on samples, `batch_size` graphs at a time, and returns
/// one action field per sample for [`e2plan_worlds::metric::evaluate`].
pub fn predict(
    model: &Planner,
    head: PolicyHead,
    samples: &[Sample],
    batch_size: usize,
    device: &Device,
) -> Vec<ActionField> {
    let model = model.for_inference();
    let mut fields = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(batch_size.max(1)) {
        let refs: Vec<&Sample> = chunk.iter().collect();
        let batch = GraphBatch::new(&refs, device);
        fields.extend(action_fields(
            &model.forward(&batch),
            head,
            &batch.node_offsets,
        ));
    }
    fields
}

/// Splits a batch's policy output into one action field per graph.
pub fn action_fields(
    out: &PlannerOutput,
    head: PolicyHead,
    node_offsets: &[usize],
) -> Vec<ActionField> {
    let values = out
        .actions
        .clone()
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32 output");
    let w = head.width();
    node_offsets
        .windows(2)
        .map(|r| {
            let rows = &values[r[0] * w..r[1] * w];
            match head {
                PolicyHead::Continuous => ActionField::Continuous(
                    rows.chunks_exact(2).map(|v| Some([v[0], v[1]])).collect(),
                ),
                PolicyHead::Discrete => ActionField::from_logits(rows).expect("4 logits per node"),
            }
        })
        .collect()
}

/// What a planner answers on one graph.
#[derive(Clone, Debug)]
pub struct Plan {
    /// The action of every node (for VIN on graphs: its cell's action).
    pub actions: ActionField,
    /// One value per node: `V`, or for an equivariant planner the maximum over `V`'s group
    /// channels, which is invariant (for VIN on graphs: its cell's value).
    pub values: Vec<f32>,
}

/// The fewest nodes of a graph that [`plan`] runs in [`locality_order`]. A choice, not a
/// measured break-even: far above every dataset's graphs (a few hundred nodes), which are
/// planned as numbered, to the same bits as before; at 20 000 nodes one table of node rows
/// is 5 MB at the cpu preset's widths and 20 MB at the paper's, past a core's L2 cache.
pub const LOCALITY_ORDER_FROM: usize = 20_000;

/// Runs `model` (built from `config`) on one sample of any size: its action field and one
/// value per node of the sample's own graph.
///
/// A graph planner given a graph of at least [`LOCALITY_ORDER_FROM`] nodes (and no camera
/// views) runs on it renumbered in [`locality_order`], so that each node's neighbours' rows
/// are near each other in memory, and the answer is given back in the graph's own
/// numbering. The planners are permutation-equivariant, so the answer is the same up to the
/// float32 round-off of summing each node's messages in another order.
///
/// # Errors
/// As [`PlannerConfig::prepare`] (a grid planner given a graph that is not its grid).
pub fn plan(
    config: &PlannerConfig,
    model: &Planner,
    sample: &Sample,
    device: &Device,
) -> Result<Plan> {
    match locality_renumbering(config, sample) {
        Some((order, renumbered)) => plan_renumbered(config, model, &renumbered, &order, device),
        None => plan_as_numbered(config, model, sample, device),
    }
}

/// [`plan`] on `renumbered`, a sample renumbered by `order` (new node `k` is node
/// `order[k]`), the answer given back in the sample's own numbering.
fn plan_renumbered(
    config: &PlannerConfig,
    model: &Planner,
    renumbered: &Sample,
    order: &[u32],
    device: &Device,
) -> Result<Plan> {
    let Plan { actions, values } = plan_as_numbered(config, model, renumbered, device)?;
    let new_of = inverse_permutation(order, order.len());
    let actions = match actions {
        ActionField::Discrete(a) => ActionField::Discrete(numbered_back(&a, &new_of)),
        ActionField::Continuous(a) => ActionField::Continuous(numbered_back(&a, &new_of)),
    };
    Ok(Plan {
        actions,
        values: numbered_back(&values, &new_of),
    })
}

/// Where [`plan`] runs `sample` renumbered — a graph planner, a graph of at least
/// [`LOCALITY_ORDER_FROM`] nodes, no camera views — the [`locality_order`] (new node `k` is
/// node `order[k]`) and the renumbered sample; `None` where it plans the sample as numbered.
pub fn locality_renumbering(config: &PlannerConfig, sample: &Sample) -> Option<(Vec<u32>, Sample)> {
    let plain = sample.views().is_none() && sample.cell_views().is_none();
    if sample.graph().num_nodes() < LOCALITY_ORDER_FROM || config.grid().is_some() || !plain {
        return None;
    }
    let order = locality_order(sample.graph().positions());
    let renumbered = sample.relabelled(&order)?;
    Some((order, renumbered))
}

/// Per-node values of a renumbered graph in the graph's own numbering (`new_of[i]`: node
/// `i`'s number in the renumbered graph).
fn numbered_back<T: Clone>(renumbered: &[T], new_of: &[u32]) -> Vec<T> {
    new_of
        .iter()
        .map(|&k| renumbered[k as usize].clone())
        .collect()
}

/// [`plan`] on the sample as it is numbered.
fn plan_as_numbered(
    config: &PlannerConfig,
    model: &Planner,
    sample: &Sample,
    device: &Device,
) -> Result<Plan> {
    let samples = std::slice::from_ref(sample);
    let inputs = config.prepare(samples, 0)?;
    let refs: Vec<&Sample> = inputs.iter().collect();
    let batch = GraphBatch::new(&refs, device);
    let out = model.for_inference().forward(&batch);
    let cell_values = out
        .values
        .clone()
        .max_dim(1)
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32 output");
    let fields = action_fields(&out, config.head(), &batch.node_offsets);
    let actions = config.fields_on(samples, fields).remove(0);
    let values = match config.grid() {
        Some((m, true)) => sample
            .graph()
            .positions()
            .iter()
            .map(|&p| {
                let (r, col) = cell_of(p, m);
                cell_values[r * m + col]
            })
            .collect(),
        _ => cell_values,
    };
    Ok(Plan { actions, values })
}

/// The paper's metric for `model` on `samples` (`docs/worlds.md`, *Metric*; for the semantic
/// task with its success radius), always by
/// rollouts on the samples' own graphs (for VIN on graphs: through the discretisation), with
/// random starts from `seed`.
///
/// # Errors
/// As [`PlannerConfig::prepare`], and [`crate::Error::Worlds`] when the metric refuses the
/// fields.
pub fn score(
    config: &PlannerConfig,
    model: &Planner,
    samples: &[Sample],
    seed: u64,
    device: &Device,
) -> Result<EvalReport> {
    score_with(config, model, samples, seed, device, Walls::Block)
}

/// Whether walls stop the agent in the rollouts of [`score_with`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Walls {
    /// A move onto an obstacle node leaves the agent where it is (the metric of every number
    /// e2plan reports).
    #[default]
    Block,
    /// Obstacle nodes can be entered, as in the authors' release of the visual tasks, whose
    /// rollout consults the predicted map (for comparison only; the graph's edges are kept).
    Ignore,
}

/// [`score`] with a choice of whether walls block the rollouts.
///
/// # Errors
/// As [`score`].
pub fn score_with(
    config: &PlannerConfig,
    model: &Planner,
    samples: &[Sample],
    seed: u64,
    device: &Device,
    walls: Walls,
) -> Result<EvalReport> {
    let fields = choose_actions(config, model, samples, seed, device)?;
    score_actions(config, samples, &fields, seed, walls)
}

/// The moves `model` chooses on every node of `samples`, on each sample's own graph (for VIN
/// on graphs: through the discretisation) — what [`score_with`] rolls out; several scorings
/// of one model on the same samples share them.
///
/// # Errors
/// As [`PlannerConfig::prepare`].
pub fn choose_actions(
    config: &PlannerConfig,
    model: &Planner,
    samples: &[Sample],
    seed: u64,
    device: &Device,
) -> Result<Vec<ActionField>> {
    let inputs = config.prepare(samples, seed)?;
    let fields = predict(model, config.head(), &inputs, 32, device);
    Ok(config.fields_on(samples, fields))
}

/// The paper's metric of the moves `fields` ([`choose_actions`]) on `samples`, random starts
/// from `seed`, the walls blocking or not, with the success radius of `config`'s task.
///
/// # Errors
/// [`crate::Error::Worlds`] when the metric refuses the fields.
pub fn score_actions(
    config: &PlannerConfig,
    samples: &[Sample],
    fields: &[ActionField],
    seed: u64,
    walls: Walls,
) -> Result<EvalReport> {
    let radius = config.visual().map_or(0.0, |v| v.success_radius());
    Ok(match walls {
        Walls::Block => evaluate_within(samples, fields, seed, Budget::TwiceNodes, radius)?,
        Walls::Ignore => {
            let open: Vec<Sample> = samples.iter().map(Sample::with_walls_ignored).collect();
            evaluate_within(&open, fields, seed, Budget::TwiceNodes, radius)?
        }
    })
}

/// How well a visual planner's mapper predicted occupancy (a node is predicted occupied
/// where its logit is positive), counted over every node of the graphs. Nodes that were not
/// rendered (walls) are seen by the mapper as one black image, which reveals that they are
/// walls: `rendered_accuracy` counts the rendered (free) nodes alone, where the mapper has to
/// recognise free space from the images. For VIN and SymVIN on a graph the nodes counted are
/// the cells of its discretisation (a cell is occupied when an obstacle node falls in it), and
/// "rendered" are the cells holding a rendered node.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapReport {
    /// Nodes counted.
    pub nodes: usize,
    /// Correct predictions over all nodes.
    pub accuracy: f64,
    /// Of the nodes predicted occupied, the fraction that are (1 when none is predicted).
    pub precision: f64,
    /// Of the occupied nodes, the fraction predicted so (1 when none is occupied).
    pub recall: f64,
    /// The harmonic mean of precision and recall.
    pub f1: f64,
    /// Correct predictions over the rendered nodes (all free).
    pub rendered_accuracy: f64,
}

/// The mapper's occupancy scores on `samples`, or `None` for a planner without a mapper.
///
/// # Errors
/// As [`PlannerConfig::prepare`].
pub fn map_scores(
    config: &PlannerConfig,
    model: &Planner,
    samples: &[Sample],
    device: &Device,
) -> Result<Option<MapReport>> {
    let Planner::Visual(visual) = model else {
        return Ok(None);
    };
    if visual.finds_goal() {
        return Ok(None); // the semantic task has no map
    }
    let inputs = config.prepare(samples, 0)?;
    let visual = visual.valid();
    let (mut tp, mut fp, mut fn_, mut tn) = (0usize, 0usize, 0usize, 0usize);
    let (mut rendered, mut rendered_right) = (0usize, 0usize);
    for chunk in inputs.chunks(32) {
        let refs: Vec<&Sample> = chunk.iter().collect();
        let batch = GraphBatch::new(&refs, device);
        let logits: Vec<f32> = visual
            .occupancy_logits(&batch)
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32 logits");
        let mut at = 0;
        for s in chunk {
            let g = s.graph();
            for i in 0..g.num_nodes() {
                let said = logits[at + i] > 0.0;
                let is = g.is_obstacle(i);
                match (said, is) {
                    (true, true) => tp += 1,
                    (true, false) => fp += 1,
                    (false, true) => fn_ += 1,
                    (false, false) => tn += 1,
                }
                if s.is_seen(i) {
                    rendered += 1;
                    rendered_right += usize::from(said == is);
                }
            }
            at += g.num_nodes();
        }
    }
    let ratio = |a: usize, b: usize| if b == 0 { 1.0 } else { a as f64 / b as f64 };
    let (precision, recall) = (ratio(tp, tp + fp), ratio(tp, tp + fn_));
    let nodes = tp + fp + fn_ + tn;
    Ok(Some(MapReport {
        nodes,
        accuracy: ratio(tp + tn, nodes),
        precision,
        recall,
        f1: if precision + recall > 0.0 {
            2.0 * precision * recall / (precision + recall)
        } else {
            0.0
        },
        rendered_accuracy: ratio(rendered_right, rendered),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Model, ModelChoice, Preset};
    use e2plan_worlds::generate::graph_world_sample;
    use e2plan_worlds::{GraphWorldConfig, SplitName};

    /// A graph planned renumbered (in locality order, and reversed) answers as the graph
    /// planned as numbered, node by node in the graph's own numbering, up to round-off.
    #[test]
    fn planning_in_another_node_order_gives_the_same_answer_per_node() {
        let device = Device::flex();
        let world = GraphWorldConfig {
            nodes: 90,
            ..GraphWorldConfig::default()
        };
        let sample = graph_world_sample(&world, 4, SplitName::Test, 0).unwrap();
        let n = sample.graph().num_nodes();
        for model in [Model::MpVin, Model::GcnVin, Model::SymMpVin] {
            let mut choice = ModelChoice::new(model, PolicyHead::Continuous);
            if model == Model::SymMpVin {
                choice.group = Some(e2plan_symmetry::Group::cyclic(4).unwrap());
            }
            let config = Preset::Cpu.planner(&choice).unwrap();
            let planner = config.init(&device).unwrap();
            let numbered = plan_as_numbered(&config, &planner, &sample, &device).unwrap();
            let reversed: Vec<u32> = (0..n as u32).rev().collect();
            for order in [locality_order(sample.graph().positions()), reversed] {
                let relabelled = sample.relabelled(&order).unwrap();
                let renumbered = plan_renumbered(&config, &planner, &relabelled, &order, &device);
                let renumbered = renumbered.unwrap();
                let scale = numbered.values.iter().fold(1f32, |m, v| m.max(v.abs()));
                for (i, (a, b)) in renumbered.values.iter().zip(&numbered.values).enumerate() {
                    assert!(
                        (a - b).abs() <= 1e-4 * scale,
                        "{model:?}: node {i}: {a} vs {b}"
                    );
                }
                let (ActionField::Continuous(a), ActionField::Continuous(b)) =
                    (&renumbered.actions, &numbered.actions)
                else {
                    panic!("continuous actions");
                };
                for (i, (a, b)) in a.iter().zip(b).enumerate() {
                    let (a, b) = (a.unwrap(), b.unwrap());
                    let d = (a[0] - b[0]).abs().max((a[1] - b[1]).abs());
                    assert!(
                        d <= 1e-4 * (1.0 + b[0].abs() + b[1].abs()),
                        "{model:?}: node {i}"
                    );
                }
            }
        }
    }
}
