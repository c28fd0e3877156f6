//! `e2plan plan`: a trained planner's actions and values on a JSON graph.

use std::path::PathBuf;

use clap::Args;
use e2plan_planners::{Backend, Run, plan};
use e2plan_worlds::metric::{Budget, evaluate};
use e2plan_worlds::{ActionField, GraphJson};

use crate::files::{check_out, ensure_fits};
use crate::plot::draw_plan_to;
use crate::{CliError, CliResult};

/// `e2plan plan`.
#[derive(Args)]
pub struct PlanArgs {
    /// The run directory (its best checkpoint is used).
    #[arg(long)]
    pub run: PathBuf,
    /// A graph in the JSON interchange format.
    #[arg(long)]
    pub graph: PathBuf,
    /// Print `{"actions": [...], "values": [...]}`, one entry per node.
    #[arg(long)]
    pub json: bool,
    /// Also draw the planner's values and the moves its actions make to this PNG.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// cpu (burn-flex) or wgpu (a GPU; needs a build with `--features wgpu`).
    #[arg(long, value_enum, default_value_t = Backend::Cpu)]
    pub device: Backend,
}

/// `e2plan plan`.
pub fn run(args: &PlanArgs) -> CliResult {
    let run = Run::open(&args.run)?;
    let (json, _) = GraphJson::read(&args.graph)?;
    let sample = json
        .to_sample()
        .map_err(|e| CliError(format!("{}: {e}", args.graph.display())))?;
    let graph = sample.graph();
    let (nodes, edges) = (graph.num_nodes() as u64, graph.num_edges() as u64);
    ensure_fits(
        run.config.planner.inference_bytes(1, nodes, edges),
        format!("planning on {} ({nodes} nodes)", args.graph.display()),
    )?;
    let device = args.device.device()?;
    let model = run.best_model(&device)?;
    let answer = plan(&run.config.planner, &model, &sample, &device)
        .map_err(|e| CliError(format!("{}: {e}", args.graph.display())))?;
    let (field, values) = (answer.actions, answer.values);
    let actions: Vec<serde_json::Value> = match &field {
        ActionField::Continuous(a) => a.iter().map(|v| serde_json::json!(v)).collect(),
        ActionField::Discrete(a) => a
            .iter()
            .map(|v| serde_json::json!(v.map(|x| x as u8)))
            .collect(),
    };
    if let Some(png) = &args.png {
        check_out(png)?;
        draw_plan_to(&sample, &field, &values, png)?;
    }
    if args.json {
        say!(
            "{}",
            serde_json::to_string(&serde_json::json!({ "actions": actions, "values": values }))?
        );
    } else {
        let report = evaluate(
            std::slice::from_ref(&sample),
            std::slice::from_ref(&field),
            0,
            Budget::TwiceNodes,
        )?;
        say!(
            "{}: {} nodes; the planner reaches the goal from {:.2}% of {} valid starts (action agreement with Dijkstra {:.2}%)",
            args.graph.display(),
            sample.graph().num_nodes(),
            100.0 * report.success_rate_all_starts,
            report.starts,
            100.0 * report.action_agreement
        );
    }
    Ok(())
}
