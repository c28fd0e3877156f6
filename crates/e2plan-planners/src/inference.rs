//! Running a planner: action fields per graph ([`predict`]), one graph's actions and values
//! ([`plan`]), and the paper's metric on a set of graphs ([`score`]). Every function here
//! runs the planner in evaluation mode (running batch-norm statistics).

use burn::module::Module;
use burn::tensor::Device;
use e2plan_worlds::discretise::cell_of;
use e2plan_worlds::metric::{Budget, EvalReport, evaluate};
use e2plan_worlds::{ActionField, Sample};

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
    let model = model.valid();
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

/// Runs `model` (built from `config`) on one sample of any size: its action field and one
/// value per node of the sample's own graph.
///
/// # Errors
/// As [`PlannerConfig::prepare`] (a grid planner given a graph that is not its grid).
pub fn plan(
    config: &PlannerConfig,
    model: &Planner,
    sample: &Sample,
    device: &Device,
) -> Result<Plan> {
    let samples = std::slice::from_ref(sample);
    let inputs = config.prepare(samples, 0)?;
    let refs: Vec<&Sample> = inputs.iter().collect();
    let batch = GraphBatch::new(&refs, device);
    let out = model.valid().forward(&batch);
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

/// The paper's metric for `model` on `samples` (`docs/worlds.md`, *Metric*), always by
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
    let inputs = config.prepare(samples, seed)?;
    let fields = predict(model, config.head(), &inputs, 32, device);
    let fields = config.fields_on(samples, fields);
    Ok(evaluate(samples, &fields, seed, Budget::TwiceNodes)?)
}
