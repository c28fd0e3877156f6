//! Train a tiny MP-VIN R² on generated Graph World graphs into a run directory, as
//! `e2plan train` does, and print its test success.
//!
//! ```sh
//! cargo run --release -p e2plan-planners --example train_tiny -- runs/tiny
//! ```
//!
//! The run directory then works with every command that reads runs (`e2plan eval`, `e2plan
//! plan`, the `plan_json` example).

use std::path::PathBuf;

use e2plan_planners::{Backend, Model, ModelChoice, PolicyHead, Preset, Run, RunConfig};
use e2plan_worlds::{GraphWorldConfig, SplitSizes, generate};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // The kernels' many small splits then run on this thread instead of each being handed
    // to another (same results, faster).
    e2plan_planners::use_this_thread_in_pool();
    let out = PathBuf::from(std::env::args().nth(1).unwrap_or("runs/tiny".into()));
    // Small graphs, so that a few epochs are seconds on a laptop CPU.
    let world = GraphWorldConfig {
        nodes: 36,
        k: 6,
        extent: 8.0,
        ..Default::default()
    };
    let sizes = SplitSizes {
        train: 128,
        val: 32,
        test: 32,
    };
    let data = generate::graph_world(&world, sizes, 0, &|_| {})?;
    let data_file = out.with_extension("npz");
    if let Some(dir) = data_file.parent() {
        std::fs::create_dir_all(dir)?;
    }
    data.write(&data_file)?;

    // The cpu preset's MP-VIN R², with fewer value-iteration steps for these small graphs.
    let preset = Preset::Cpu;
    let mut planner = preset.planner(&ModelChoice::new(Model::MpVin, PolicyHead::Continuous))?;
    planner.set_k(10);
    let config = RunConfig {
        preset,
        planner,
        optimizer: preset.optimizer(),
        epochs: 4,
        seed: 0,
        data: data_file,
        data_fingerprint: Some(data.fingerprint()),
        backend: Backend::Cpu,
        precise_bn: 0,
        views: None,
    };
    let run = Run::create(&out, config)?;
    let test = run.train(
        &data,
        &mut |m| {
            println!(
                "epoch {}: loss {:.4}, validation success {:.2} %",
                m.epoch,
                m.train_loss,
                100.0 * m.val.success_rate
            )
        },
        &|_, _, _| {},
    )?;
    println!(
        "test success {:.2} % (all starts {:.2} %) → {}",
        100.0 * test.success_rate,
        100.0 * test.success_rate_all_starts,
        out.display()
    );
    Ok(())
}
