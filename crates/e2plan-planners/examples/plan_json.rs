//! Load a trained run and plan on a graph given as JSON (`e2plan export-graph` writes one):
//! the action and value of every node.
//!
//! ```sh
//! cargo run --release -p e2plan-planners --example plan_json -- runs/tiny g.json
//! ```

use std::io::Write;
use std::path::PathBuf;

use e2plan_planners::burn::tensor::Device;
use e2plan_planners::{Run, plan};
use e2plan_worlds::GraphJson;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // The kernels' many small splits then run on this thread instead of each being handed
    // to another (same results, faster).
    e2plan_planners::use_this_thread_in_pool();
    let mut args = std::env::args().skip(1).map(PathBuf::from);
    let (Some(run_dir), Some(graph_file)) = (args.next(), args.next()) else {
        return Err("usage: plan_json RUN_DIR GRAPH.json".into());
    };
    let run = Run::open(&run_dir)?;
    let device = Device::flex();
    let model = run.best_model(&device)?;
    let (json, _) = GraphJson::read(&graph_file)?;
    let sample = json.to_sample()?;
    let answer = plan(&run.config.planner, &model, &sample, &device)?;
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "{}: {} on a graph of {} nodes (goal {})",
        run_dir.display(),
        run.config.planner.name(),
        sample.graph().num_nodes(),
        sample.graph().goal()
    )?;
    for (i, value) in answer.values.iter().enumerate() {
        match answer.actions.vector(i) {
            Some([dx, dy]) => writeln!(
                out,
                "node {i:>4}: value {value:>9.3}, move ({dx:+.3}, {dy:+.3})"
            )?,
            None => writeln!(out, "node {i:>4}: value {value:>9.3}, no move")?,
        }
    }
    Ok(())
}
